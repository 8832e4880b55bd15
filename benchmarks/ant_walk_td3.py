"""Can the project's Ant walk? Plain TD3 on it and on gymnasium's Ant-v5, same algorithm and budget.

    python benchmarks/ant_walk_td3.py --env project --seed 0           # HIRO's Ant (±30 actuators)
    python benchmarks/ant_walk_td3.py --env v5 --seed 0                # gymnasium's Ant-v5 (±1)
    python benchmarks/ant_walk_td3.py --env project --seed 0 --resume  # continue the run in --out
    python benchmarks/ant_walk_td3.py --env v5 --preset smoke --out /tmp/x  # a few seconds

One level, no goals: if TD3 at HIRO's settings cannot make this Ant walk forward, HIRO's low level
cannot make it follow subgoals either. Ant-v5 is the reference a user knows.

Envs (both 1,000-step episodes, both ending early when the torso leaves the healthy height):

* ``project``: the plain Ant of ``torchrl_hrl.envs.ant`` (``AntEnv`` on ``ant_mjcf()``: the floor
  and the Ant, no maze), dt = 0.1 s, actuators ±30 with gear 1. Its reward is Ant-v5's
  definition with the control cost scaled to the actuator range::

      r = x_velocity + 1.0 * healthy - 0.5 * sum((a / 30) ** 2),
      healthy = 0.2 <= torso z <= 1.0 (and the state is finite); not healthy ends the episode

  where ``x_velocity = (x_after - x_before) / dt`` is the torso's. Ant-v5's contact cost
  (5e-4 * sum of its clipped contact forces squared, at most 0.04 per step) is left out. The
  observation is HIRO's 30 numbers; the networks drop x and y from it, as HIRO's low level does.
* ``v5``: ``gym.make("Ant-v5")`` unchanged (dt = 0.05 s, actuators ±1, 105 observations).

TD3 with TorchRL's pieces at HIRO's settings: actor and critic MLPs 300-300, batch 100, Adam at
1e-4 (actor) and 1e-3 (critic), tau 0.005, policy delay 2, gamma 0.99, a Huber critic loss
(TD3Loss's default, and HIRO's), a replay buffer of HIRO's 200,000 frames, 10,000 uniform random
warm-up frames, one update per collected frame after the warm-up. Noise is a fraction of the
action half-range, so that both envs get the same: HIRO's exploration sigma of 1.0 on the ±30
actuators is 1/30 of the half-range (1.0 raw on ``project``, 0.033 on ``v5``), and HIRO's target
policy noise of 0.2 clipped at 0.5 on the same actuators becomes 0.2/30 and 0.5/30 of it.

The run goes through the library's training loop (torchrl_hrl.training): ``metrics.csv`` in the
run folder gets a row per collector batch (the mean TD3 losses of its updates, and
``train/episode_return`` of the exploring episodes that ended in it); every ``--eval-every``
frames the row also holds ``eval/return``, ``eval/x_distance`` (torso x displacement per
episode), ``eval/distance_per_second`` (that displacement over the episode's simulated time,
steps x dt: the number to compare across the two envs) and ``eval/episode_steps``, from 5
deterministic episodes from the same seeded starts each time. ``checkpoint.pt`` (the stored part
of the replay buffer, not its capacity) is written every ``--checkpoint-every`` frames, at the
end and on Ctrl-C or SIGTERM, ``policy.pt`` beside it; at the end come
``distance_per_second.png`` and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, DoubleToFloat, EnvBase, GymWrapper, RewardSum, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import TD3Loss

from torchrl_hrl.envs.ant import ANT_OBS_DIM, CTRL_LIMIT, AntEnv, ant_mjcf
from torchrl_hrl.experiment import (
    load_replay_buffer_state,
    parse_preset_config,
    replay_buffer_state,
)
from torchrl_hrl.modules.networks import make_actor, make_critic
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.training import LoopState, Run, RunConfig, train

#: HIRO's exploration and target-policy noise on its ±30 actuators, as fractions of the half-range.
SIGMA_FRACTION = 1.0 / CTRL_LIMIT
TARGET_NOISE_FRACTION = 0.2 / CTRL_LIMIT
TARGET_NOISE_CLIP_FRACTION = 0.5 / CTRL_LIMIT
#: The keys TD3 trains on: what the replay buffer (and so the checkpoint) stores.
BUFFER_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"),
               ("next", "done"), ("next", "terminated"))
#: Flags that may change when a run is resumed; every other flag must match its config.json.
RESUME_MAY_CHANGE = {"resume", "total_frames", "threads", "out", "device", "logger"}


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke"] = "default"
    """Named defaults (smoke: 400 frames, tiny networks, seconds); other flags override them."""
    env: Literal["project", "v5"] = "project"
    """The project's Ant (HIRO's, ±30 actuators, forward reward) or gymnasium's Ant-v5."""
    out: str | None = None
    """Run folder (default /work/runs/ant_walk/<env>_seed<seed>, outside the checkout)."""
    total_frames: int = 300_000
    """Env frames to collect in all (a resumed run counts the frames before it)."""
    eval_every: int = 10_000
    """Evaluate every this many frames (and at the end)."""
    checkpoint_every: int = 25_000
    """Write checkpoint.pt every this many frames (and at the end, and on Ctrl-C / SIGTERM)."""
    max_episode_steps: int = 1000
    """Episode truncation (Ant-v5's 1,000 for both envs)."""
    warmup_frames: int = 10_000
    """Uniform random frames before the first update."""
    frames_per_batch: int = 1000
    """Frames per collector batch; its updates (one per frame) follow it."""
    eval_episodes: int = 5
    """Deterministic evaluation episodes, from the same seeded starts each time."""
    num_cells: tuple[int, ...] = (300, 300)
    """Hidden layers of the actor and of each critic (HIRO's 300-300)."""
    batch_size: int = 100
    """TD3 minibatch."""
    buffer_size: int = 200_000
    """Replay capacity in frames (HIRO's)."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Soft-update rate of the target networks."""
    policy_delay: int = 2
    """Critic updates per actor (and target) update."""
    sigma_fraction: float = SIGMA_FRACTION
    """Exploration noise std as a fraction of the action half-range (HIRO's 1.0 of 30)."""

    def check(self) -> None:
        """Exit with one line naming the first bad value."""
        super().check()
        for name in ("max_episode_steps", "frames_per_batch", "eval_episodes", "batch_size",
                     "buffer_size", "policy_delay"):
            self._refuse_if(getattr(self, name) < 1, name, "an integer >= 1")
        for name in ("warmup_frames", "sigma_fraction"):
            self._refuse_if(getattr(self, name) < 0, name, ">= 0")
        self._refuse_if(not self.num_cells or min(self.num_cells) < 1, "num_cells",
                        "positive layer sizes")
        for name in ("total_frames", "warmup_frames"):
            self._refuse_if(getattr(self, name) % self.frames_per_batch, name,
                            f"a multiple of --frames-per-batch ({self.frames_per_batch})")

    def _refuse_if(self, bad: bool, name: str, allowed: str) -> None:
        if bad:
            raise SystemExit(f"error: {_flag(name)} must be {allowed}, got {getattr(self, name)!r}")


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=400, warmup_frames=200, eval_every=200, checkpoint_every=200,
                  eval_episodes=1, max_episode_steps=50, num_cells=(16, 16), frames_per_batch=100,
                  batch_size=32, buffer_size=10_000),
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


class ForwardAntEnv(AntEnv):
    """The project's plain Ant (floor, no maze) with Ant-v5's forward-walking reward.

    ``r = x_velocity + healthy_reward * healthy - ctrl_cost_weight * sum((a / 30) ** 2)``; the
    episode terminates when the torso height leaves ``healthy_z`` (Ant-v5's rule and constants).
    ``info`` carries ``x_position`` and ``x_velocity`` (float64, as Ant-v5's).

    Keyword Args:
        max_episode_steps: truncation (Ant-v5's 1,000 by default).

    Examples:
        >>> env = ForwardAntEnv(max_episode_steps=3)
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, sorted(info)
        ((30,), ['x_position'])
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        >>> sorted(info), terminated, truncated
        (['x_position', 'x_velocity'], False, False)
    """

    HEALTHY_Z = (0.2, 1.0)
    HEALTHY_REWARD = 1.0
    CTRL_COST_WEIGHT = 0.5

    def __init__(self, *, max_episode_steps: int = 1000):
        super().__init__(ant_mjcf(), max_episode_steps=max_episode_steps)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (ANT_OBS_DIM,), np.float32)
        self._x_before = 0.0
        self._action = np.zeros(self.model.nu)

    @property
    def healthy(self) -> bool:
        z = self.data.qpos[2]
        finite = np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()
        return bool(finite and self.HEALTHY_Z[0] <= z <= self.HEALTHY_Z[1])

    def step(self, action):
        self._x_before = float(self.data.qpos[0])
        self._action = np.asarray(action, dtype=np.float64).reshape(self.model.nu)
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, not self.healthy, truncated, info

    def _task_step(self) -> tuple[float, dict]:
        x = float(self.data.qpos[0])
        x_velocity = (x - self._x_before) / self.dt
        ctrl_cost = self.CTRL_COST_WEIGHT * float(np.sum(np.square(self._action / CTRL_LIMIT)))
        reward = x_velocity + self.HEALTHY_REWARD * self.healthy - ctrl_cost
        return reward, {"x_position": np.float64(x), "x_velocity": np.float64(x_velocity)}

    def _reset_info(self) -> dict:
        return {"x_position": np.float64(self.data.qpos[0])}


def make_env(name: str, max_episode_steps: int, *,
             x_velocity: bool = False) -> tuple[EnvBase, float]:
    """The TorchRL env (float32 observations, episode return summed) and its control dt.

    ``x_velocity=True`` also reads the torso's x velocity from ``info`` into
    ``("next", "x_velocity")``.
    """
    if name == "project":
        gym_env = ForwardAntEnv(max_episode_steps=max_episode_steps)
        dt = gym_env.dt
    else:
        gym_env = gym.make("Ant-v5", max_episode_steps=max_episode_steps)
        dt = float(gym_env.unwrapped.dt)
    env = GymWrapper(gym_env)
    if x_velocity:
        spec = {"x_velocity": Unbounded((), dtype=torch.float64)}
        env.set_info_dict_reader(default_info_dict_reader(["x_velocity"], spec=spec))
    return TransformedEnv(env, Compose(DoubleToFloat(), RewardSum())), dt


@dataclass
class TD3Agent:
    """Plain TD3: what acts, what learns and what the training loop checkpoints.

    Attributes:
        actor: the deterministic actor (evaluation).
        policy: the actor followed by Gaussian exploration noise (collection).
        updater: TD3Loss's optimiser steps (critics every update, actor and targets every
            ``policy_delay``).
        buffer: the replay buffer of collected frames.
    """

    actor: TensorDictModule
    policy: TensorDictSequential
    updater: OffPolicyUpdater
    buffer: TensorDictReplayBuffer

    def state_dict(self) -> dict:
        return {"updater": self.updater.state_dict(), "buffer": replay_buffer_state(self.buffer)}

    def load_state_dict(self, state: dict) -> None:
        self.updater.load_state_dict(state["updater"])
        load_replay_buffer_state(self.buffer, state["buffer"])


def make_td3(cfg: Config, env: EnvBase, device: torch.device) -> TD3Agent:
    """TD3 at HIRO's settings for ``env``'s specs, on ``device``."""
    spec = env.action_spec.to(device)
    half_range = float((spec.space.high - spec.space.low).max()) / 2
    n_obs = env.observation_spec["observation"].shape[-1]
    n_act = spec.shape[-1]
    # The project's observation starts with the torso's x and y: hidden from the networks, as
    # from HIRO's low level (Ant-v5 already leaves them out).
    obs_dims = list(range(2, n_obs)) if cfg.env == "project" else None
    n_in = len(obs_dims) if obs_dims else n_obs
    actor = make_actor(["observation"], "action", spec, n_in, num_cells=cfg.num_cells,
                       observation_dims=obs_dims).to(device)
    critic = make_critic(["observation", "action"], n_in + n_act, num_cells=cfg.num_cells,
                         observation_dims=obs_dims).to(device)
    sigma = cfg.sigma_fraction * half_range
    policy = TensorDictSequential(
        actor, AdditiveGaussianModule(spec=spec, sigma_init=sigma, sigma_end=sigma, device=device))
    loss = TD3Loss(actor, critic, action_spec=spec, policy_noise=TARGET_NOISE_FRACTION * half_range,
                   noise_clip=TARGET_NOISE_CLIP_FRACTION * half_range, loss_function="smooth_l1")
    updater = OffPolicyUpdater(loss, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                               gamma=cfg.gamma, tau=cfg.tau, policy_delay=cfg.policy_delay)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device=device),
                                    batch_size=cfg.batch_size)
    return TD3Agent(actor, policy, updater, buffer)


def evaluate(actor: TensorDictModule, env: EnvBase, dt: float, cfg: Config) -> dict[str, float]:
    """Deterministic episodes from the same seeded starts every time."""
    env.set_seed(cfg.seed + 10_000)
    returns, distances, speeds, steps = [], [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(cfg.eval_episodes):
            td = env.rollout(cfg.max_episode_steps, actor, auto_cast_to_device=True)
            distance = td["next", "x_velocity"].sum().item() * dt
            returns.append(td["next", "reward"].sum().item())
            distances.append(distance)
            speeds.append(distance / (td.numel() * dt))
            steps.append(td.numel())
    return {"eval/return": float(np.mean(returns)), "eval/x_distance": float(np.mean(distances)),
            "eval/distance_per_second": float(np.mean(speeds)),
            "eval/episode_steps": float(np.mean(steps))}


def check_resume_flags(cfg: Config) -> None:
    """A resumed run keeps its flags (but the budget, threads and device): refuse other ones."""
    path = Path(cfg.out) / "config.json"
    if not cfg.resume or not path.is_file():
        return
    saved, now = json.loads(path.read_text()), json.loads(json.dumps(dataclasses.asdict(cfg)))
    changed = sorted(k for k in saved if k not in RESUME_MAY_CHANGE and saved[k] != now.get(k))
    if changed:
        diffs = ", ".join(f"{_flag(k)} {saved[k]!r} -> {now.get(k)!r}" for k in changed)
        raise SystemExit(f"error: --resume: these flags differ from the run's config.json: {diffs}")


def main(cfg: Config) -> dict:
    if cfg.out is None:
        cfg = dataclasses.replace(cfg, out=f"/work/runs/ant_walk/{cfg.env}_seed{cfg.seed}")
    check_resume_flags(cfg)
    run = Run.start("ant_walk_td3", cfg)
    env, dt = make_env(cfg.env, cfg.max_episode_steps)
    eval_env, _ = make_env(cfg.env, cfg.max_episode_steps, x_velocity=True)
    agent = make_td3(cfg, env, run.device)
    state = LoopState.from_dict(run.restore(agent))
    # A resumed run meets new starts, not the first ones again.
    env.set_seed(cfg.seed + state.frames)
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - state.frames,
                          init_random_frames=max(0, cfg.warmup_frames - state.frames),
                          policy_device=run.device, env_device="cpu", storing_device=run.device,
                          # The policy is stateless: it needs no InitTracker on the env.
                          auto_register_policy_transforms=False)

    def step(batch, st: LoopState) -> dict[str, float]:
        agent.buffer.extend(batch.select(*BUFFER_KEYS).reshape(-1))
        metrics = {}
        done = batch["next", "done"].squeeze(-1)
        if done.any():
            metrics["train/episode_return"] = batch["next", "episode_reward"][done].mean().item()
        if st.frames > cfg.warmup_frames:  # one update per frame once the warm-up is over
            losses: dict[str, list[float]] = {}
            for _ in range(batch.numel()):
                for k, v in agent.updater.step(agent.buffer.sample()).items():
                    losses.setdefault(f"train/{k}", []).append(v.item())
            metrics.update({k: float(np.mean(v)) for k, v in losses.items()})
        return metrics

    state = train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
                  eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda st: evaluate(agent.actor, eval_env, dt, cfg), policy=agent.actor,
                  desc=f"TD3 Ant {cfg.env}", show=("eval/distance_per_second", "eval/return"))
    plot_curves(run.dir / "distance_per_second.png",
                {cfg.env: run.log.series("eval/distance_per_second")},
                ylabel="x distance per second of simulated time",
                title=f"TD3 on the {cfg.env} Ant, seed {cfg.seed}")
    return run.finish({**state.eval_metrics, "env": cfg.env, "dt": dt, "frames": state.frames,
                       "wall_seconds": state.wall_seconds,
                       "frames_per_second": state.frames_per_second})


def parse_config(argv: Sequence[str]) -> Config:
    return parse_preset_config(Config, PRESETS, list(argv), default="default")


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
