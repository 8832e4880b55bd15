"""Delayed-reward MuJoCo tasks (GASIL's and RUDDER's setting): a gymnasium env whose reward is held
back and released every ``delay`` steps, its observation normalised with fixed statistics."""

from __future__ import annotations

import functools

import torch
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ObservationNorm,
    RewardSum,
    SerialEnv,
    TransformedEnv,
)

from torchrl_hrl.transforms.delayed_reward import DelayedReward

__all__ = ["make_delayed_mujoco_env", "observation_norm_state"]


def make_delayed_mujoco_env(env_id: str, *, delay: int, max_episode_steps: int, num_envs: int = 1,
                            norm_state: dict | None = None, norm_seed: int = 0,
                            norm_steps: int = 1000) -> TransformedEnv:
    """``num_envs`` copies of ``env_id`` (a SerialEnv when more than one) with a delayed reward.

    Transforms: DoubleToFloat, DelayedReward (the env's own reward kept at ``undelayed_reward``),
    RewardSum (at the episode's end the delayed sum is the whole return), ObservationNorm (last).
    The normaliser takes ``norm_state`` (``{"loc", "scale"}``) or, without it, the statistics of
    ``norm_steps`` uniformly random steps from envs seeded with ``norm_seed``.
    """
    make = functools.partial(GymEnv, env_id, max_episode_steps=max_episode_steps)
    env = TransformedEnv(
        make() if num_envs == 1 else SerialEnv(num_envs, make),
        Compose(DoubleToFloat(), DelayedReward(delay, original_key="undelayed_reward"),
                RewardSum(), ObservationNorm(in_keys=["observation"], standard_normal=True)),
    )
    if norm_state is None:
        env.set_seed(norm_seed)
        obs = env.base_env.rollout(norm_steps, break_when_any_done=False)["observation"]
        obs = obs.float().reshape(-1, obs.shape[-1])
        norm_state = {"loc": obs.mean(0), "scale": obs.std(0).clamp(min=1e-3)}
    norm = env.transform[-1]
    norm.loc, norm.scale = norm_state["loc"].clone(), norm_state["scale"].clone()
    return env


def observation_norm_state(env: TransformedEnv) -> dict[str, torch.Tensor]:
    """The statistics of the env's last transform, an ObservationNorm (a copy)."""
    norm = env.transform[-1]
    return {"loc": norm.loc.detach().clone(), "scale": norm.scale.detach().clone()}
