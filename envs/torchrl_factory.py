"""Build a registered task as a TorchRL env, picklable for multi-process and Ray collectors.

A worker process unpickles ``functools.partial(make_torchrl_env, ...)``; importing this module
imports ``torchrl_hrl.envs``, which registers the gymnasium ids in that process too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from torchrl.envs import EnvBase, GymEnv, Transform, TransformedEnv

import torchrl_hrl.envs  # noqa: F401  (registers the torchrl_hrl/... ids)


def make_torchrl_env(
    env_id: str,
    *,
    max_episode_steps: int | None = None,
    target: Sequence[float] | None = None,
    transforms: Callable[[], Transform] | None = None,
) -> EnvBase:
    """``GymEnv(env_id)``, optionally with a fixed ``target`` and the transforms ``transforms()`` builds.

    Examples:
        >>> env = make_torchrl_env("torchrl_hrl/AntMaze-v0", max_episode_steps=10, target=(0.0, 16.0))
        >>> td = env.rollout(3)
        >>> td["next", "target"][0].tolist()
        [0.0, 16.0]
    """
    kwargs = {} if target is None else {"target": tuple(float(t) for t in target)}
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    env = GymEnv(env_id, **kwargs)
    return env if transforms is None else TransformedEnv(env, transforms())
