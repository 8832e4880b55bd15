"""Environments of the hierarchical-RL literature, shipped as ``torchrl_hrl.envs``.

Importing this package registers HIRO's Ant tasks with gymnasium (idempotently):

* ``torchrl_hrl/AntMaze-v0``: :class:`~torchrl_hrl.envs.ant_maze.AntMazeEnv`,
  observation ``Dict(observation=Box(30), target=Box(2))``;
* ``torchrl_hrl/AntPush-v0``: :class:`~torchrl_hrl.envs.ant_maze.AntPushEnv`, same spaces;
* ``torchrl_hrl/AntFall-v0``: :class:`~torchrl_hrl.envs.ant_maze.AntFallEnv`,
  ``Dict(observation=Box(30), target=Box(3))`` (x, y, z);
* ``torchrl_hrl/AntGather-v0``: :class:`~torchrl_hrl.envs.ant_gather.AntGatherEnv`,
  ``Dict(observation=Box(50))`` (no goal).

The registered ids truncate through gymnasium's ``TimeLimit`` at 500 steps (the envs' own
``max_episode_steps`` is set to ``None`` there), so ``gym.make(id, max_episode_steps=N)`` changes
the episode length; constructing a class directly truncates at its ``max_episode_steps=500``.
"""

import gymnasium as _gym

from torchrl_hrl.envs.ant import AntEnv
from torchrl_hrl.envs.ant_gather import AntGatherEnv
from torchrl_hrl.envs.ant_maze import (
    AntFallEnv,
    AntMazeEnv,
    AntMazeTaskEnv,
    AntPushEnv,
    plot_task,
)
from torchrl_hrl.envs.cooperative import (
    COOPERATIVE_TASKS,
    CooperativeTask,
    cooperative_env_names,
    make_cooperative_env,
)
from torchrl_hrl.envs.delayed_choice import DelayedChoiceEnv
from torchrl_hrl.envs.matrix_game import (
    CLIMBING,
    MATRIX_GAMES,
    PENALTY_KS,
    BatchedMatrixGameEnv,
    MatrixGameEnv,
    matrix_payoff,
    penalty_payoff,
)
from torchrl_hrl.envs.pettingzoo_envs import (
    DirectAgentsPettingZooWrapper,
    make_pettingzoo_env,
    pettingzoo_env_names,
)
from torchrl_hrl.envs.point_nav import U_MAZE, PointNavEnv, maze_walls
from torchrl_hrl.envs.ship_steering import ShipSteeringEnv, ShipTask
from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv, optimal_expected_reward

#: gymnasium id -> entry point of HIRO's Ant tasks.
ANT_ENV_IDS = {
    "torchrl_hrl/AntMaze-v0": "torchrl_hrl.envs.ant_maze:AntMazeEnv",
    "torchrl_hrl/AntPush-v0": "torchrl_hrl.envs.ant_maze:AntPushEnv",
    "torchrl_hrl/AntFall-v0": "torchrl_hrl.envs.ant_maze:AntFallEnv",
    "torchrl_hrl/AntGather-v0": "torchrl_hrl.envs.ant_gather:AntGatherEnv",
}
#: HIRO's episode length for all four tasks.
ANT_EPISODE_STEPS = 500


def register_ant_envs() -> None:
    """Register the Ant ids with gymnasium; a no-op for ids already registered."""
    for env_id, entry_point in ANT_ENV_IDS.items():
        if env_id not in _gym.registry:
            _gym.register(id=env_id, entry_point=entry_point, max_episode_steps=ANT_EPISODE_STEPS,
                          kwargs={"max_episode_steps": None})


register_ant_envs()

__all__ = [
    "ANT_ENV_IDS",
    "AntEnv",
    "AntFallEnv",
    "AntGatherEnv",
    "AntMazeEnv",
    "AntMazeTaskEnv",
    "AntPushEnv",
    "BatchedMatrixGameEnv",
    "CLIMBING",
    "COOPERATIVE_TASKS",
    "CooperativeTask",
    "DelayedChoiceEnv",
    "DirectAgentsPettingZooWrapper",
    "MATRIX_GAMES",
    "MatrixGameEnv",
    "PENALTY_KS",
    "PointNavEnv",
    "ShipSteeringEnv",
    "ShipTask",
    "StochasticDecisionEnv",
    "U_MAZE",
    "cooperative_env_names",
    "make_cooperative_env",
    "make_pettingzoo_env",
    "matrix_payoff",
    "maze_walls",
    "optimal_expected_reward",
    "penalty_payoff",
    "pettingzoo_env_names",
    "plot_task",
    "register_ant_envs",
]
