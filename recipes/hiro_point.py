"""HIRO on the point navigation task: two-level TD3 with off-policy goal correction.

    python recipes/hiro_point.py                      # the default run (about 2-3 min on 2 cores)
    python recipes/hiro_point.py --preset smoke       # under a minute, what CI runs
    python recipes/hiro_point.py --preset paper       # HIRO's agent settings (300-300 nets, ...)
    python recipes/hiro_point.py --out runs/x --resume   # continue a run from its checkpoint

Writes config.json, metrics.csv, summary.json, checkpoint.pt, learning_curve.png and
trajectory.png into --out (default runs/hiro_point/<timestamp>).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import (
    MetricsWriter,
    parse_preset_config,
    run_dir,
    write_config,
    write_json,
)
from torchrl_hrl.hiro import make_hiro
from torchrl_hrl.hiro_training import LoopState, resume, train
from torchrl_hrl.plotting import plot_curves, plot_topdown


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    # task
    maze: Literal["open", "u"] = "open"
    # None picks the maze's own (see TASKS): episode length, evaluation target, training box
    max_steps: int | None = None
    eval_target: tuple[float, float] | None = None
    target_low: tuple[float, float] | None = None
    target_high: tuple[float, float] | None = None
    # budget
    total_frames: int = 24_000
    num_envs: int = 8
    frames_per_batch: int = 400
    warmup_frames: int = 2_000
    low_updates_per_frame: float = 0.25
    high_updates_per_segment: float = 1.0
    eval_every: int = 4_000
    eval_episodes: int = 20
    checkpoint_every: int = 8_000
    # agent
    c: int = 10
    goal_bound: float = 5.0
    num_cells: tuple[int, ...] = (64, 64)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 128
    buffer_size: int = 200_000
    low_noise: float = 0.2  # std of the low-level exploration, fraction of the action half-range
    high_noise: float = 0.3  # std of the goal exploration, fraction of the goal half-range
    high_reward_scale: float = 0.1
    correction: bool = True


# Open arena: a far corner. U-maze: HIRO's AntMaze at half scale (cells of 4 instead of 8),
# trained on targets over the whole maze and evaluated at the end of the corridor.
TASKS = {
    "open": dict(max_steps=50, eval_target=(8.0, 8.0), target_low=(-10.0, -10.0),
                 target_high=(10.0, 10.0)),
    "u": dict(max_steps=100, eval_target=(0.0, 8.0), target_low=(-2.0, -2.0),
              target_high=(10.0, 10.0)),
}

PRESETS = {
    "default": {},
    "smoke": dict(total_frames=2_400, warmup_frames=800, eval_every=1_200, eval_episodes=5,
                  checkpoint_every=1_200, num_cells=(32, 32)),
    # HIRO's agent (300-300, lr 1e-4/1e-3, batch 100, updates every step / every c steps);
    # the noise fractions are the paper's sigma = 1 over Ant's +-30 actions and +-10 goals.
    "paper": dict(num_cells=(300, 300), actor_lr=1e-4, critic_lr=1e-3, batch_size=100,
                  low_updates_per_frame=1.0, high_updates_per_segment=1.0, low_noise=1 / 30,
                  high_noise=0.1, num_envs=1, frames_per_batch=100, total_frames=200_000,
                  eval_every=10_000, checkpoint_every=20_000),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv)


def with_task_defaults(cfg: Config) -> Config:
    """Fill the task settings left at None from the maze's TASKS entry."""
    task = {k: v for k, v in TASKS[cfg.maze].items() if getattr(cfg, k) is None}
    return dataclasses.replace(cfg, **task)


def make_env(cfg: Config, num_envs: int, target=None) -> PointNavEnv:
    return PointNavEnv(batch_size=[num_envs], maze=None if cfg.maze == "open" else cfg.maze,
                       max_steps=cfg.max_steps, target=target, target_low=cfg.target_low,
                       target_high=cfg.target_high)


def evaluate(agent, cfg: Config) -> tuple[dict[str, float], torch.Tensor]:
    """Deterministic episodes on the evaluation target from fixed seeded starts."""
    env = agent.wrap_env(make_env(cfg, cfg.eval_episodes, target=cfg.eval_target))
    env.set_seed(cfg.seed + 10_000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.max_steps, agent.policy, break_when_any_done=False)
    final = td["next"][:, -1]
    metrics = {
        "eval/success": final["success"].float().mean().item(),
        "eval/final_distance": (final["observation"] - final["target"]).norm(dim=-1).mean().item(),
        "eval/return": td["next", "reward"].sum(-2).mean().item(),
    }
    return metrics, td[0]


def main(cfg: Config) -> dict:
    cfg = with_task_defaults(cfg)
    out = run_dir("hiro_point", cfg.out)
    torch.manual_seed(cfg.seed)
    gb = cfg.goal_bound
    agent = make_hiro(
        make_env(cfg, cfg.num_envs), goal_dims=[0, 1], goal_low=[-gb, -gb], goal_high=[gb, gb],
        c=cfg.c, high_keys=("observation", "target"), num_cells=cfg.num_cells,
        actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, batch_size=cfg.batch_size,
        buffer_size=cfg.buffer_size, low_sigma=cfg.low_noise, high_sigma=cfg.high_noise * gb,
        high_reward_scale=cfg.high_reward_scale, correction=cfg.correction,
    )
    ckpt = out / "checkpoint.pt"
    state = resume(agent, ckpt) if cfg.resume else LoopState()
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name="hiro_point",
                        resume_frames=state.frames if cfg.resume else None)
    agent.env.set_seed(cfg.seed + state.frames)
    collector = Collector(agent.env, agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=max(cfg.total_frames - state.frames, 1),
                          auto_register_policy_transforms=False)
    state = train(agent, collector, lambda: evaluate(agent, cfg), log, state,
                  total_frames=cfg.total_frames, warmup_frames=cfg.warmup_frames,
                  low_updates_per_frame=cfg.low_updates_per_frame,
                  high_updates_per_segment=cfg.high_updates_per_segment, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every, checkpoint_path=ckpt, desc="hiro_point")
    collector.shutdown()

    plot_curves(out / "learning_curve.png", {"HIRO": log.series("eval/success")},
                ylabel="evaluation success", title=f"HIRO, point task ({cfg.maze}), seed {cfg.seed}")
    if state.last_eval is not None:
        ep, env = state.last_eval, make_env(cfg, 1)
        plot_topdown(out / "trajectory.png",
                     positions=torch.cat([ep["observation"][:1], ep["next", "observation"]]),
                     subgoals=(ep["observation"] + ep["goal"])[ep["goal_refreshed"].squeeze(-1)],
                     target=cfg.eval_target, walls=env.walls, success_radius=env.success_radius,
                     title="deterministic evaluation episode")
    summary = {**state.eval_metrics, "frames": state.frames, "wall_seconds": state.wall_seconds,
               "frames_per_second": state.frames / max(state.wall_seconds, 1e-9), "seed": cfg.seed,
               "preset": cfg.preset}
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
