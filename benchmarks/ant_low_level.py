"""Does HIRO's low level learn to reach subgoals that the Ant can reach? The low level alone.

    python benchmarks/ant_low_level.py --goal-space xy --seed 0            # 300k frames, resumable
    python benchmarks/ant_low_level.py --goal-space xy --seed 0 --resume   # continue the run in --out
    python benchmarks/ant_low_level.py --preset smoke --out /tmp/x         # a few seconds

The high level is replaced by random relative goals the Ant can cover in ``c`` steps, and only the
low level trains: HIRO's low level as ``recipes/hiro_ant.py`` builds it (TD3, 300-300, HIRO's
noise and learning rates, one update per frame after the warm-up, x and y hidden from it, the
intrinsic reward ``-||s + g - s'||`` over the goal dims, the goal transition ``h``).

Goals: the x-y part is drawn uniformly over the ring ``--goal-min <= |g_xy| <= --goal-max``
(default 0.5 to 1.0: plain TD3 made the same Ant walk at 0.55 m/s at 160k frames and 1.6 m/s at
300k, i.e. 0.55 to 1.6 units in the c = 10 steps of 0.1 s of a segment;
benchmarks/ant_walk_td3.py); in the ``full`` goal space (the paper's 15 dims: x, y, z, the torso
quaternion, the hip and ankle angles) the other 13 relative dims are 0, "keep the rest of the pose
as it is". A segment succeeds when the torso's x-y ends within ``--success-radius`` (0.4) of the
subgoal's x-y after its c steps; since ``--goal-min`` > ``--success-radius``, standing still never
succeeds.

The env is the plain Ant (``torchrl_hrl.envs.ant``: floor, no walls, so that walls never stop a
reachable subgoal), HIRO's actuators and dt, episodes of ``--max-episode-steps`` (100 = 10
segments), never terminating.

Logged (metrics.csv, a row per collector batch): ``train/intrinsic_reward`` (mean over the batch),
the low level's TD3 losses; every ``--eval-every`` frames, from ``--eval-episodes`` deterministic
episodes with the same seeded starts and goals each time: ``eval/success`` (fraction of segments
that reach their subgoal), ``eval/xy_progress`` (``<dxy, g_xy> / |g_xy|^2`` per segment: 0 = no
motion toward the subgoal, 1 = all the way), ``eval/xy_distance`` (x-y distance to the subgoal
after c steps) and ``eval/intrinsic_reward`` (mean per step). ``checkpoint.pt`` every
``--checkpoint-every`` frames, at the end and on Ctrl-C/SIGTERM; ``success.png`` and
``summary.json`` at the end.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, GymWrapper, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hrl.envs.ant import ANT_GOAL_SPACES, ANT_OBS_DIM, AntEnv, ant_mjcf
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hiro import HIRO, GoalSpace, TD3Settings, make_hiro
from torchrl_hrl.modules import GoalRefresh
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.training import LoopState, Run, RunConfig, train


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke"] = "default"
    """Named defaults (smoke: a few hundred frames, tiny networks); other flags override them."""
    out: str | None = None
    """Run folder (default /work/runs/ant_low_level/<goal-space>_seed<seed>, outside the checkout)."""
    goal_space: Literal["full", "xy"] = "xy"
    """The low level's goals: HIRO's 15 position and joint dims, or the torso's x-y."""
    goal_min: float = 0.5
    """Smallest x-y length of a random subgoal."""
    goal_max: float = 1.0
    """Largest x-y length of a random subgoal."""
    success_radius: float = 0.4
    """A segment reaches its subgoal when the torso's x-y ends this close to it."""
    total_frames: int = 300_000
    """Env frames to collect in all (a resumed run counts the frames before it)."""
    eval_every: int = 10_000
    """Evaluate every this many frames (and at the end)."""
    checkpoint_every: int = 25_000
    """Write checkpoint.pt every this many frames (and at the end, and on Ctrl-C / SIGTERM)."""
    c: int = 10
    """Steps per subgoal (HIRO's c)."""
    max_episode_steps: int = 100
    """Episode length in steps."""
    warmup_frames: int = 2_500
    """Frames before the first update (HIRO's)."""
    frames_per_batch: int = 100
    """Frames per collector batch; one low-level update per frame follows it."""
    eval_episodes: int = 10
    """Deterministic evaluation episodes (same starts and subgoals each time)."""
    num_cells: tuple[int, ...] = (300, 300)
    """Hidden layers of the low level's actor and critics."""
    low_sigma: float = 1.0
    """Exploration noise std in action units (HIRO's 1.0 on the +-30 actuators)."""

    def check(self) -> None:
        super().check()
        if not 0 < self.goal_min <= self.goal_max:
            raise SystemExit(f"error: need 0 < --goal-min <= --goal-max, got {self.goal_min}, "
                             f"{self.goal_max}")
        if self.success_radius <= 0:
            raise SystemExit(f"error: --success-radius must be > 0, got {self.success_radius}")
        for name in ("c", "max_episode_steps", "frames_per_batch", "eval_episodes"):
            if getattr(self, name) < 1:
                raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1, "
                                 f"got {getattr(self, name)}")
        if self.max_episode_steps % self.c:
            raise SystemExit(f"error: --max-episode-steps must be a multiple of --c ({self.c}), "
                             f"got {self.max_episode_steps}")


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=400, warmup_frames=200, eval_every=200, checkpoint_every=200,
                  eval_episodes=1, max_episode_steps=20, num_cells=(16, 16)),
}


class FloorAnt(AntEnv):
    """The project's Ant on an open floor: no task, reward 0, episodes never terminate."""

    def __init__(self, *, max_episode_steps: int):
        super().__init__(ant_mjcf(), max_episode_steps=max_episode_steps)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (ANT_OBS_DIM,), np.float32)

    def _task_step(self) -> tuple[float, dict]:
        return 0.0, {}


class RingGoal(nn.Module):
    """A stand-in high level: a relative goal whose x-y is uniform over a ring, the rest 0.

    Args:
        num_dims: goal dims (x and y first).
        radii: the ring's inner and outer x-y radius.
        generator: draws the goals (``None``: torch's global RNG).
    """

    def __init__(self, num_dims: int, radii: tuple[float, float],
                 generator: torch.Generator | None = None):
        super().__init__()
        self.num_dims, self.radii, self.generator = num_dims, radii, generator

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-1]
        r_min, r_max = self.radii
        u = torch.rand((*batch, 2), generator=self.generator)
        # area-uniform radius: r^2 uniform between r_min^2 and r_max^2
        radius = (r_min**2 + u[..., 0] * (r_max**2 - r_min**2)).sqrt()
        angle = 2 * math.pi * u[..., 1]
        goal = observation.new_zeros((*batch, self.num_dims))
        goal[..., 0], goal[..., 1] = radius * angle.cos(), radius * angle.sin()
        return goal


def make_env(cfg: Config, agent: HIRO) -> EnvBase:
    return TransformedEnv(GymWrapper(FloorAnt(max_episode_steps=cfg.max_episode_steps)),
                          agent.make_transforms())


def build_agent(cfg: Config, device: torch.device | str = "cpu") -> HIRO:
    """HIRO's low level as recipes/hiro_ant.py builds it (the high level is never trained)."""
    probe = GymWrapper(FloorAnt(max_episode_steps=cfg.max_episode_steps))
    dims, bound = ANT_GOAL_SPACES[cfg.goal_space]
    agent = make_hiro(
        probe.full_observation_spec, probe.full_action_spec,
        GoalSpace(dims=dims, low=[-b for b in bound], high=bound), c=cfg.c,
        high_keys=("observation",), low_observation_dims=list(range(2, ANT_OBS_DIM)),
        td3=TD3Settings(num_cells=cfg.num_cells), low_sigma=cfg.low_sigma, device=device)
    probe.close()
    return agent


def goal_module(cfg: Config, generator: torch.Generator | None = None) -> TensorDictModule:
    dims, _ = ANT_GOAL_SPACES[cfg.goal_space]
    return TensorDictModule(RingGoal(len(dims), (cfg.goal_min, cfg.goal_max), generator),
                            ["observation"], ["goal"])


def evaluate(agent: HIRO, env: EnvBase, cfg: Config) -> dict[str, float]:
    """Deterministic episodes from the same seeded starts, with the same subgoals, every time."""
    env.set_seed(cfg.seed + 10_000)
    goals = goal_module(cfg, torch.Generator().manual_seed(cfg.seed + 10_000))
    policy = TensorDictSequential(GoalRefresh(goals, cfg.c), agent.low_actor)
    success, progress, distance, intrinsic = [], [], [], []
    c = cfg.c
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(cfg.eval_episodes):
            td = env.rollout(cfg.max_episode_steps, policy, break_when_any_done=False)
            start, goal = td["observation"][::c, :2], td["goal"][::c, :2]
            end = td["next", "observation"][c - 1 :: c, :2]
            miss = (start + goal - end).norm(dim=-1)
            success.append((miss < cfg.success_radius).float().mean())
            progress.append((((end - start) * goal).sum(-1) / goal.pow(2).sum(-1)).mean())
            distance.append(miss.mean())
            intrinsic.append(td["next", "intrinsic_reward"].mean())
    mean = lambda xs: torch.stack(xs).mean().item()  # noqa: E731
    return {"eval/success": mean(success), "eval/xy_progress": mean(progress),
            "eval/xy_distance": mean(distance), "eval/intrinsic_reward": mean(intrinsic)}


def main(cfg: Config) -> dict:
    if cfg.out is None:
        cfg = dataclasses.replace(cfg, out=f"/work/runs/ant_low_level/{cfg.goal_space}_seed{cfg.seed}")
    run = Run.start("ant_low_level", cfg)
    agent = build_agent(cfg, run.device)
    state = LoopState.from_dict(run.restore(agent))
    agent.segments.reset()  # a segment in the checkpoint has no continuation in fresh episodes
    explore = TensorDictSequential(
        GoalRefresh(goal_module(cfg), cfg.c), agent.low_actor,
        AdditiveGaussianModule(spec=agent.action_spec, sigma_init=cfg.low_sigma,
                               sigma_end=cfg.low_sigma))
    env = make_env(cfg, agent)
    env.set_seed(cfg.seed + state.frames)  # a resumed run meets new starts
    collector = Collector(env, explore, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - state.frames,
                          auto_register_policy_transforms=False)
    collector.reset()
    eval_env = make_env(cfg, agent)

    def step(batch, st: LoopState) -> dict[str, float]:
        agent.extend(batch)
        metrics = {"train/intrinsic_reward": batch["next", "intrinsic_reward"].mean().item()}
        if st.frames > cfg.warmup_frames:
            losses = agent.update(low_updates=batch.numel(), high_updates=0)
            metrics.update(losses)
        return metrics

    state = train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
                  eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda st: evaluate(agent, eval_env, cfg), policy=agent.low_actor,
                  desc=f"low level {cfg.goal_space}", show=("eval/success", "eval/xy_progress"))
    plot_curves(run.dir / "success.png", {cfg.goal_space: run.log.series("eval/success")},
                ylabel="subgoals reached after c steps",
                title=f"HIRO's low level alone, {cfg.goal_space} goals, seed {cfg.seed}")
    return run.finish({**state.eval_metrics, "frames": state.frames,
                       "wall_seconds": state.wall_seconds,
                       "frames_per_second": state.frames_per_second})


def parse_config(argv: Sequence[str]) -> Config:
    return parse_preset_config(Config, PRESETS, list(argv), default="default")


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
