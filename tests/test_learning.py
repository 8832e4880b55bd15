"""Learning tests on the point task: each asserts a success rate that an untrained agent misses."""

from __future__ import annotations

import pytest
import torch
from recipes_util import load_recipe
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hiro import GoalSpace, TD3Settings, make_hiro
from torchrl_hrl.modules import GoalRefresh

C, BOUND = 10, 3.0


class UniformGoal(nn.Module):
    """A stand-in high level: a uniform random relative goal in the box."""

    def forward(self, observation):
        return (2 * torch.rand(*observation.shape[:-1], 2) - 1) * BOUND


def subgoal_success(agent, n=64, tol=0.5) -> float:
    """Fraction of random nearby subgoals (|g| <= BOUND per axis) the deterministic low level
    reaches within tol after c steps from random starts."""
    env = agent.wrap_env(PointNavEnv(batch_size=[n], start_noise=4.0))
    env.set_seed(123)
    policy = TensorDictSequential(GoalRefresh(TensorDictModule(UniformGoal(), ["observation"], ["goal"]), C),
                                  agent.low_actor)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(C, policy, break_when_any_done=False)
    aimed = td["observation"][:, 0] + td["goal"][:, 0]
    return ((td["next", "observation"][:, -1] - aimed).norm(dim=-1) < tol).float().mean().item()


def test_low_level_alone_learns_to_reach_nearby_subgoals():
    torch.manual_seed(0)
    base = PointNavEnv(batch_size=[8], start_noise=4.0)
    agent = make_hiro(base.full_observation_spec, base.full_action_spec,
                      GoalSpace(dims=[0, 1], low=[-BOUND, -BOUND], high=[BOUND, BOUND]), c=C,
                      td3=TD3Settings(num_cells=(64, 64), actor_lr=1e-3, batch_size=128), low_sigma=0.2)
    env = agent.wrap_env(base)
    before = subgoal_success(agent)
    explore = TensorDictSequential(
        GoalRefresh(TensorDictModule(UniformGoal(), ["observation"], ["goal"]), C), agent.low_actor,
        AdditiveGaussianModule(spec=agent.action_spec, sigma_init=0.2, sigma_end=0.2))
    env.set_seed(0)
    collector = Collector(env, explore, frames_per_batch=400, total_frames=6_000,
                          auto_register_policy_transforms=False)
    for batch in collector:
        agent.extend(batch)
        agent.update(low_updates=100, high_updates=0)
    collector.shutdown()
    after = subgoal_success(agent)
    assert before < 0.2, before
    assert after >= 0.9, (before, after)


def test_hiro_reaches_the_far_target(tmp_path):
    """Full HIRO, default preset (24k frames, about a minute on 2 cores): success >= 0.8 over
    20 deterministic evaluation episodes at the far target (8, 8)."""
    recipe = load_recipe("hiro_point")
    cfg = recipe.parse_config(["--out", str(tmp_path / "run"), "--seed", "0"])
    assert cfg.eval_episodes >= 20
    summary = recipe.main(cfg)
    assert summary["frames"] <= 24_000
    assert summary["eval/success"] >= 0.8, summary


@pytest.mark.slow
def test_hiro_solves_the_u_maze(tmp_path):
    """HIRO's AntMaze layout at half scale with the point (about 6 minutes on 2 idle cores; run
    with `make test ARGS="-m slow"`). Seed 0 reached success 1.0 from 80k frames on."""
    recipe = load_recipe("hiro_point")
    cfg = recipe.parse_config(["--maze", "u", "--total-frames", "150000", "--eval-every", "10000",
                               "--out", str(tmp_path / "run"), "--seed", "0"])
    summary = recipe.main(cfg)
    assert summary["eval/success"] >= 0.8, summary
