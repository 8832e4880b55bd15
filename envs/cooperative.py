"""Cooperative multi-agent tasks laid out for value decomposition (QMIX, VDN, QPD, COMA).

Three PettingZoo tasks through TorchRL's ``PettingZooWrapper``, each with what TorchRL's
``QMixerLoss`` and the mixers read:

* ``"spread"``: mpe2 ``simple_spread_v4``, three agents in one group ``"agent"`` cover three
  landmarks; ``local_ratio=0`` so every agent is paid the team reward; 25 steps.
* ``"speaker_listener"``: mpe2 ``simple_speaker_listener_v4``, two heterogeneous groups
  ``"speaker"`` (3 messages) and ``"listener"`` (5 moves) paid one shared reward; 25 steps.
* ``"pursuit"``: SISL ``pursuit_v5``, eight pursuers (group ``"pursuer"``) chasing 30 random
  evaders on a 16 x 16 grid, ``shared_reward=True`` (each pursuer gets the mean); 500 steps
  or until every evader is caught. mpe2's ``simple_reference_v3`` has only two agents and
  every other mpe2 task with three or more agents is competitive, so the third task comes from
  SISL: discrete moves, shared reward and, since pettingzoo 1.27, a global ``state()``.

Every task gives, for an env of batch size ``B`` (``[]`` for one env, ``[num_envs]`` batched):

* per group: ``(group, "observation")`` ``[*B, n, D]`` (pursuit's 7 x 7 x 3 views flattened),
  ``(group, "action")`` one-hot ``[*B, n, A]`` (or indices ``[*B, n]``), and
  ``("next", group, "reward")`` / ``"done"`` / ``"terminated"`` / ``"truncated"`` ``[*B, n, 1]``;
* at the root: ``"state"`` ``[*B, S]`` (the task's global state, flattened),
  ``("next", "reward")`` ``[*B, 1]`` (the team reward, :class:`TeamReward`) and ``"done"`` /
  ``"terminated"`` / ``"truncated"`` ``[*B, 1]`` (set when any agent's are). The mpe2 tasks only
  truncate (at 25 steps), so ``"terminated"`` stays ``False`` and TD targets keep bootstrapping.

The groups are the top-level entries of ``env.full_action_spec`` (``env.group_map`` names the
agents of an unbatched env only). TorchRL's ``QMixerLoss`` mixes the values of one group:
``"spread"`` and ``"pursuit"`` have one, ``"speaker_listener"`` has two.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from torchrl.envs import (
    Compose,
    EnvBase,
    FlattenObservation,
    ParallelEnv,
    SerialEnv,
    Transform,
    TransformedEnv,
)

from torchrl_hrl.envs.pettingzoo_envs import wrap_parallel_env
from torchrl_hrl.transforms.team_reward import TeamReward

__all__ = [
    "COOPERATIVE_TASKS",
    "CooperativeTask",
    "cooperative_env_names",
    "make_cooperative_env",
]


@dataclass(frozen=True)
class CooperativeTask:
    """How :func:`make_cooperative_env` builds one task.

    Attributes:
        parallel_env (Callable[..., pettingzoo.ParallelEnv]): builds the PettingZoo parallel
            env from the task arguments.
        defaults (dict): the task arguments this library sets; the caller's kwargs override them.
        shared (Callable[[dict], bool]): whether the task pays every agent the same under the
            final arguments (then :class:`TeamReward` checks it; otherwise it takes the mean).
    """

    parallel_env: Callable[..., Any]
    defaults: dict = field(default_factory=dict)
    shared: Callable[[dict], bool] = lambda kwargs: True


def _mpe2(module: str) -> Callable[..., Any]:
    """mpe2's ``<module>.parallel_env``, imported on first use."""

    def parallel_env(**kwargs):
        return importlib.import_module(f"mpe2.{module}").parallel_env(**kwargs)

    return parallel_env


def _registered(env_id: str) -> Callable[..., Any]:
    """The parallel env PettingZoo's registry holds under ``env_id``."""

    def parallel_env(**kwargs):
        import pettingzoo

        return pettingzoo.make("parallel", env_id, **kwargs)

    return parallel_env


#: name -> how :func:`make_cooperative_env` builds it.
COOPERATIVE_TASKS: dict[str, CooperativeTask] = {
    "spread": CooperativeTask(
        _mpe2("simple_spread_v4"),
        {"N": 3, "local_ratio": 0.0, "max_cycles": 25, "continuous_actions": False},
        shared=lambda kwargs: kwargs["local_ratio"] == 0,
    ),
    "speaker_listener": CooperativeTask(
        _mpe2("simple_speaker_listener_v4"), {"max_cycles": 25, "continuous_actions": False}
    ),
    "pursuit": CooperativeTask(
        _registered("sisl/pursuit-v5"),
        {"shared_reward": True},
        shared=lambda kwargs: kwargs["shared_reward"],
    ),
}


def cooperative_env_names() -> list[str]:
    """The names :func:`make_cooperative_env` builds.

    Examples:
        >>> cooperative_env_names()
        ['pursuit', 'speaker_listener', 'spread']
    """
    return sorted(COOPERATIVE_TASKS)


def _wrapped_task(name: str, categorical_actions: bool, kwargs: dict, seed: int | None = None):
    """One task as a ``PettingZooWrapper`` with the global state.

    Module level, with plain arguments, so that ``ParallelEnv`` can pickle it for its workers.
    """
    return wrap_parallel_env(COOPERATIVE_TASKS[name].parallel_env(**kwargs), return_state=True,
                             categorical_actions=categorical_actions, seed=seed)


def _flatten_features(env: EnvBase) -> list[Transform]:
    """FlattenObservation for every observation or state with more than one feature dim."""
    specs = env.full_observation_spec
    transforms = []
    for key in env.observation_keys:
        path = key if isinstance(key, tuple) else (key,)
        # The parent's shape holds the batch and, inside a group, the agent dim.
        parent = specs[path[:-1]] if len(path) > 1 else specs
        feature_dims = specs[key].ndim - parent.ndim
        if feature_dims > 1:
            transforms.append(FlattenObservation(-feature_dims, -1, in_keys=[key]))
    return transforms


def make_cooperative_env(
    name: str,
    *,
    num_envs: int = 1,
    seed: int | None = None,
    parallel: bool = False,
    categorical_actions: bool = False,
    **kwargs,
) -> EnvBase:
    """The cooperative task ``name`` as a TorchRL env laid out for value decomposition.

    A ``PettingZooWrapper(<task>, return_state=True)`` (or a ``SerialEnv`` / ``ParallelEnv`` of
    ``num_envs`` of them) inside a ``TransformedEnv`` that flattens multi-dimensional
    observations and the state to vectors and writes the team reward at ``("next", "reward")``
    with :class:`TeamReward`. The key layout is in this module's docstring.

    Args:
        name (str): one of :func:`cooperative_env_names`.

    Keyword Args:
        num_envs (int, optional): how many copies step together. ``1`` (default) gives one env
            of batch size ``[]``; more give a ``SerialEnv`` of batch size ``[num_envs]``.
        seed (int, optional): the env's seed (the copies of a batched env get the seeds
            TorchRL's ``set_seed`` chains from it).
        parallel (bool, optional): a ``ParallelEnv`` (one process per copy) instead of a
            ``SerialEnv``. Defaults to ``False``.
        categorical_actions (bool, optional): actions as indices ``[*B, n]`` instead of one-hot
            ``[*B, n, A]``. Defaults to ``False``.
        **kwargs: the task's own arguments, overriding this library's defaults (see
            :data:`COOPERATIVE_TASKS`), e.g. ``N=4`` or ``max_cycles=50`` for ``"spread"``.
            ``continuous_actions`` is refused: the value-decomposition methods need discrete
            actions.

    Examples:
        >>> env = make_cooperative_env("spread", seed=0)
        >>> td = env.rollout(25)
        >>> td["next", "reward"].shape, td["next", "agent", "reward"].shape, td["state"].shape
        (torch.Size([25, 1]), torch.Size([25, 3, 1]), torch.Size([25, 54]))
        >>> bool((td["next", "agent", "reward"] == td["next", "reward"].unsqueeze(-2)).all())
        True
        >>> td["next", "truncated"][-1].item()
        True
        >>> batched = make_cooperative_env("speaker_listener", num_envs=2, categorical_actions=True)
        >>> batched.batch_size, batched.full_action_spec["listener", "action"].shape
        (torch.Size([2]), torch.Size([2, 1]))
    """
    if not isinstance(name, str):
        raise TypeError(f"name must be a str, one of {cooperative_env_names()}, got {name!r}")
    if name not in COOPERATIVE_TASKS:
        raise ValueError(f"name must be one of {cooperative_env_names()}, got {name!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int (>= 1), got {num_envs!r}")
    for flag, value in (("parallel", parallel), ("categorical_actions", categorical_actions)):
        if not isinstance(value, bool):
            raise TypeError(f"{flag} must be a bool, got {value!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise TypeError(f"seed must be an int or None, got {seed!r}")
    if "continuous_actions" in kwargs:
        raise ValueError("continuous_actions is not an option here: the value-decomposition "
                         "methods need discrete actions")
    task = COOPERATIVE_TASKS[name]
    task_kwargs = {**task.defaults, **kwargs}
    if num_envs == 1 and not parallel:
        env = _wrapped_task(name, categorical_actions, task_kwargs, seed=seed)
    else:
        make_one = functools.partial(_wrapped_task, name, categorical_actions, task_kwargs)
        batched = ParallelEnv if parallel else SerialEnv
        env = batched(num_envs, make_one)
        if seed is not None:
            env.set_seed(seed)
    group_rewards = [key for key in env.reward_keys if isinstance(key, tuple)]
    team_reward = TeamReward(group_rewards, shared=task.shared(task_kwargs))
    return TransformedEnv(env, Compose(*_flatten_features(env), team_reward))
