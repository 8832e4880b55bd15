"""HIRO on its Ant tasks (AntMaze, AntPush, AntFall, AntGather): the project's main job.

    python recipes/hiro_ant.py                          # AntMaze, HIRO's settings (--preset paper)
    python recipes/hiro_ant.py --env AntPush --total-frames 2000000
    python recipes/hiro_ant.py --preset smoke           # under a minute, what CI runs
    python recipes/hiro_ant.py --workers 4              # TorchRL multi-process collection
    python recipes/hiro_ant.py --ray --workers 4        # TorchRL's Ray collector (pip install .[ray])
    python recipes/hiro_ant.py --compile                # torch.compile the update steps
    python recipes/hiro_ant.py --out runs/x --resume    # continue a run from its checkpoint

Writes config.json, metrics.csv, summary.json, checkpoint.pt, learning_curve.png and
trajectory.png (top-down, with the subgoals) into --out (default runs/hiro_ant/<timestamp>).
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs.ant_maze import plot_task
from torchrl_hrl.envs.torchrl_factory import make_torchrl_env
from torchrl_hrl.experiment import (
    MetricsWriter,
    parse_preset_config,
    run_dir,
    write_config,
    write_json,
)
from torchrl_hrl.hiro import make_hiro
from torchrl_hrl.hiro_training import LoopState, resume, train
from torchrl_hrl.plotting import plot_curves

# Relative goals over the position and joint dims, qpos[:15]: x, y, z, the torso quaternion,
# then (hip, ankle) for each of the four legs.
GOAL_DIMS = list(range(15))
GOAL_BOUND = [10.0, 10.0, 0.5, 1.0, 1.0, 1.0, 1.0] + [0.5, 0.3] * 4


@dataclass
class Config:
    preset: Literal["paper", "smoke"] = "paper"
    env: Literal["AntMaze", "AntPush", "AntFall", "AntGather"] = "AntMaze"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    # collection: 0 workers = single process; N = TorchRL multi-process (or Ray with --ray)
    workers: int = 0
    ray: bool = False
    frames_per_batch: int = 100
    compile: bool = False
    max_episode_steps: int = 500
    # budget (HIRO: about 10M steps)
    total_frames: int = 10_000_000
    warmup_frames: int = 2_500  # HIRO's 5 warm-up episodes of 500 steps
    low_updates_per_frame: float = 1.0  # the low level updates every step
    high_updates_per_segment: float = 1.0  # the high level every c steps
    eval_every: int = 50_000
    eval_episodes: int = 10
    checkpoint_every: int = 100_000
    # HIRO's agent
    c: int = 10
    num_cells: tuple[int, ...] = (300, 300)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    batch_size: int = 100
    buffer_size: int = 200_000
    low_sigma: float = 1.0
    high_sigma: float = 1.0
    high_reward_scale: float = 0.1
    correction: bool = True


PRESETS = {
    "paper": {},
    "smoke": dict(total_frames=1_000, warmup_frames=300, eval_every=1_000, eval_episodes=2,
                  checkpoint_every=1_000, num_cells=(32, 32), max_episode_steps=100),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv, default="paper")


def env_id(cfg: Config) -> str:
    return f"torchrl_hrl/{cfg.env}-v0"


def task(cfg: Config):
    """The task's facts: evaluation targets, goal dims, success radius, geometry for plots."""
    env = gym.make(env_id(cfg)).unwrapped
    env.close()
    return env


def evaluate(agent, cfg: Config, info) -> tuple[dict[str, float], object]:
    """Deterministic episodes at each evaluation target; the headline target's success is eval/success."""
    metrics, episode = {}, None
    targets = list(info.EVAL_TARGETS) or [None]
    for i, target in enumerate(targets):
        env = agent.wrap_env(make_torchrl_env(env_id(cfg), max_episode_steps=cfg.max_episode_steps, target=target))
        env.set_seed(cfg.seed + 10_000)
        finals, returns = [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for _ in range(cfg.eval_episodes):
                td = env.rollout(cfg.max_episode_steps, agent.policy)
                finals.append(td["next", "observation"][-1])
                returns.append(td["next", "reward"].sum().item())
        env.close()
        name = "" if target is None else "_" + "_".join(f"{v:g}" for v in target)
        metrics[f"eval/return{name}"] = sum(returns) / len(returns)
        if target is not None:
            dist = (torch.stack(finals)[:, list(info.GOAL_DIMS)] - torch.tensor(target)).norm(dim=-1)
            metrics[f"eval/success{name}"] = (dist < info.SUCCESS_RADIUS).float().mean().item()
            metrics[f"eval/final_distance{name}"] = dist.mean().item()
        if i == len(targets) - 1:  # the headline target is listed last
            episode = td
            metrics["eval/return"] = metrics[f"eval/return{name}"]
            if target is not None:
                metrics["eval/success"] = metrics[f"eval/success{name}"]
    return metrics, episode


def make_collector(cfg: Config, agent, remaining: int):
    env_fn = functools.partial(make_torchrl_env, env_id(cfg), max_episode_steps=cfg.max_episode_steps,
                               transforms=agent.make_transforms)
    common = dict(frames_per_batch=cfg.frames_per_batch, total_frames=max(remaining, 1))
    if cfg.ray:
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise SystemExit("--ray needs Ray: pip install '.[ray]'") from err
        from torchrl.collectors.distributed import RayCollector

        return RayCollector([env_fn] * max(cfg.workers, 1), agent.policy, sync=True, **common)
    if cfg.workers > 0:
        return Collector([env_fn] * cfg.workers, agent.policy, num_collectors=cfg.workers, sync=True,
                         **common)
    agent.env.set_seed(cfg.seed)
    return Collector(agent.env, agent.policy, auto_register_policy_transforms=False, **common)


def build_agent(cfg: Config, info):
    """HIRO on the task: relative goals over qpos[:15], x and y hidden from the low level."""
    gather = not info.EVAL_TARGETS
    return make_hiro(
        make_torchrl_env(env_id(cfg), max_episode_steps=cfg.max_episode_steps), goal_dims=GOAL_DIMS,
        goal_low=[-b for b in GOAL_BOUND], goal_high=GOAL_BOUND, c=cfg.c,
        high_keys=("observation",) if gather else ("observation", "target"),
        # x and y are hidden from the low level
        low_observation_dims=list(range(2, info.observation_space["observation"].shape[0])),
        num_cells=cfg.num_cells, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
        batch_size=cfg.batch_size, buffer_size=cfg.buffer_size, low_sigma=cfg.low_sigma,
        high_sigma=cfg.high_sigma, high_reward_scale=cfg.high_reward_scale,
        correction=cfg.correction, compile=cfg.compile,
    )


def main(cfg: Config) -> dict:
    out = run_dir("hiro_ant", cfg.out)
    torch.manual_seed(cfg.seed)
    info = task(cfg)
    gather = not info.EVAL_TARGETS
    agent = build_agent(cfg, info)
    ckpt = out / "checkpoint.pt"
    state = resume(agent, ckpt) if cfg.resume else LoopState()
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name=f"hiro_{cfg.env}",
                        resume_frames=state.frames if cfg.resume else None)
    collector = make_collector(cfg, agent, cfg.total_frames - state.frames)
    state = train(agent, collector, lambda: evaluate(agent, cfg, info), log, state,
                  total_frames=cfg.total_frames, warmup_frames=cfg.warmup_frames,
                  low_updates_per_frame=cfg.low_updates_per_frame,
                  high_updates_per_segment=cfg.high_updates_per_segment, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every, checkpoint_path=ckpt, desc=f"hiro {cfg.env}")
    collector.shutdown()

    metric = "eval/return" if gather else "eval/success"
    plot_curves(out / "learning_curve.png", {"HIRO": log.series(metric)}, ylabel=metric,
                title=f"HIRO on {cfg.env}, seed {cfg.seed}")
    if state.last_eval is not None:
        ep = state.last_eval
        obs = ep["observation"][:, list(info.GOAL_DIMS)[:2]]
        positions = torch.cat([obs[:1], ep["next", "observation"][:, :2]])
        subgoals = (ep["observation"][:, :2] + ep["goal"][:, :2])[ep["goal_refreshed"].squeeze(-1)]
        target = list(info.EVAL_TARGETS)[-1] if not gather else None
        plot_task(info, out / "trajectory.png", positions=positions, subgoals=subgoals, target=target,
                  title=f"{cfg.env}: deterministic evaluation episode")
    summary = {**state.eval_metrics, "frames": state.frames, "wall_seconds": state.wall_seconds,
               "frames_per_second": state.frames / max(state.wall_seconds, 1e-9), "seed": cfg.seed,
               "preset": cfg.preset, "env": cfg.env}
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
