"""Goal-conditioned learning with hindsight relabeling on the point task: TD3+HER, GCSL, TD3.

    python recipes/goal_relabel.py                    # the default run (three methods, about 3 min on 2 cores)
    python recipes/goal_relabel.py --preset smoke     # under a minute, what CI runs
    python recipes/goal_relabel.py --preset paper     # HER's agent settings (256-256, batch 256, ...)
    python recipes/goal_relabel.py --methods gcsl td3_her --strategy final
    python recipes/goal_relabel.py --out runs/x --resume   # skip the methods a checkpoint holds

Every method learns a goal-conditioned policy pi(observation, target) on PointNavEnv with a
random target per episode and the sparse reward 0 within success_radius of the target, -1
otherwise (the TD3 methods; GCSL needs no reward). Each method starts from the same seed.
Writes config.json, metrics.csv, summary.json, checkpoint.pt and success_vs_frames.png into
--out (default runs/goal_relabel/<timestamp>).
"""

from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    parse_preset_config,
    run_dir,
    save_checkpoint,
    write_config,
    write_json,
)
from torchrl_hrl.goal_relabel import METHODS, make_goal_relabel_agent
from torchrl_hrl.plotting import plot_curves

LABELS = {"td3_her": "TD3 + HER", "gcsl": "GCSL", "td3": "TD3 (no relabeling)"}


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    threads: int = 1  # torch intra-op threads (small nets: more threads mostly contend)
    methods: tuple[Literal["td3_her", "gcsl", "td3"], ...] = METHODS
    # task: PointNavEnv's open arena, a random target per episode
    arena: float = 10.0
    max_steps: int = 50
    success_radius: float = 0.5
    # budget (per method); each collector batch holds whole episodes
    total_frames: int = 24_000
    num_envs: int = 8
    warmup_frames: int = 1_200  # uniformly random actions first
    updates_per_frame: float = 0.25
    eval_every: int = 1_200
    eval_episodes: int = 50
    # agent
    strategy: Literal["final", "future", "episode"] = "future"
    her_ratio: float = 0.8
    num_cells: tuple[int, ...] = (64, 64)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.98
    batch_size: int = 128
    buffer_size: int = 100_000
    exploration_sigma: float = 0.3


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=1_200, warmup_frames=400, eval_every=400, eval_episodes=20, num_cells=(32, 32),
                  batch_size=64),
    # HER's agent (Andrychowicz et al. 2017: 3x256 nets, lr 1e-3, batch 256, gamma 0.98, relabel 80%,
    # 'future'), here 2x256 on the point task with a longer budget.
    "paper": dict(num_cells=(256, 256), batch_size=256, total_frames=100_000, buffer_size=1_000_000,
                  eval_every=4_000, exploration_sigma=0.2),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv)


def make_env(cfg: Config, num_envs: int) -> PointNavEnv:
    a = cfg.arena
    return PointNavEnv(batch_size=[num_envs], arena=a, max_steps=cfg.max_steps, target_low=(-a, -a),
                       target_high=(a, a), success_radius=cfg.success_radius)


def evaluate(actor, cfg: Config) -> dict[str, float]:
    """Deterministic episodes on the same seeded targets and starts for every method."""
    env = make_env(cfg, cfg.eval_episodes)
    env.set_seed(cfg.seed + 10_000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.max_steps, actor, break_when_any_done=False)
    nxt = td["next"]
    return {
        "success": nxt["success"][:, -1].float().mean().item(),  # at the episode's last step
        "success_any": nxt["success"].any(-2).float().mean().item(),  # within the radius at some step
        "final_distance": (nxt["observation"][:, -1] - nxt["target"][:, -1]).norm(dim=-1).mean().item(),
    }


def train_method(method: str, cfg: Config, log: MetricsWriter) -> tuple[dict, dict]:
    """One method from the run's seed; returns its final metrics and its state for the checkpoint."""
    torch.manual_seed(cfg.seed)
    env = make_env(cfg, cfg.num_envs)
    agent = make_goal_relabel_agent(
        env, method, success_radius=cfg.success_radius, goal_key="target", strategy=cfg.strategy,
        her_ratio=cfg.her_ratio, num_cells=cfg.num_cells, gamma=cfg.gamma, actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr, exploration_sigma=cfg.exploration_sigma, batch_size=cfg.batch_size,
        buffer_size=cfg.buffer_size)
    env.set_seed(cfg.seed)
    per_batch = cfg.num_envs * cfg.max_steps
    collector = Collector(env, agent.policy, frames_per_batch=per_batch, total_frames=cfg.total_frames,
                          init_random_frames=cfg.warmup_frames, auto_register_policy_transforms=False)
    frames, wall, metrics = 0, 0.0, {}
    start = time.time()
    bar = tqdm(total=cfg.total_frames, unit="f", desc=method, dynamic_ncols=True)
    for batch in collector:
        n = batch.numel()
        frames += n
        agent.extend(batch)
        train = agent.update(round(n * cfg.updates_per_frame)) if frames >= cfg.warmup_frames else {}
        collector.update_policy_weights_()
        if frames // cfg.eval_every > (frames - n) // cfg.eval_every or frames >= cfg.total_frames:
            wall += time.time() - start
            metrics = {f"eval/{method}_{k}": v for k, v in evaluate(agent.actor, cfg).items()}
            log.log({**{f"train/{method}_{k[6:]}": v for k, v in train.items()}, **metrics,
                     f"time/{method}_wall_seconds": wall, f"time/{method}_frames_per_second": frames / wall},
                    frames)
            start = time.time()
        bar.update(n)
        bar.set_postfix(fps=f"{frames / max(wall + time.time() - start, 1e-9):.0f}",
                        success=f"{metrics.get(f'eval/{method}_success', float('nan')):.2f}")
        if frames >= cfg.total_frames:
            break
    wall += time.time() - start
    bar.close()
    collector.shutdown()
    summary = {**metrics, f"{method}/frames": frames, f"{method}/wall_seconds": wall,
               f"{method}/frames_per_second": frames / max(wall, 1e-9)}
    return summary, agent.state_dict()


def previous_rows(out, methods: list[str]) -> list[dict[str, float]]:
    """The metrics.csv rows of ``methods`` (kept on resume)."""
    path = out / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
    return [r for r in rows if any(k.startswith(f"eval/{m}_") for k in r for m in methods)]


def main(cfg: Config) -> dict:
    cfg = check_config(cfg)
    torch.set_num_threads(cfg.threads)
    out = run_dir("goal_relabel", cfg.out)
    ckpt_path = out / "checkpoint.pt"
    ckpt = {"completed": {}, "agents": {}}
    if cfg.resume:
        ckpt = load_checkpoint(ckpt_path)
    done_methods = [m for m in cfg.methods if m in ckpt["completed"]]
    kept = previous_rows(out, done_methods)
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name="goal_relabel")
    for row in kept:
        log.log({k: v for k, v in row.items() if k != "frames"}, int(row["frames"]))
    summary = {"seed": cfg.seed, "preset": cfg.preset, "frames_per_method": cfg.total_frames}
    for method in cfg.methods:
        if method in ckpt["completed"]:
            summary.update(ckpt["completed"][method])
            continue
        result, state = train_method(method, cfg, log)
        summary.update(result)
        ckpt["completed"][method] = result
        ckpt["agents"][method] = state
        save_checkpoint(ckpt_path, ckpt)

    curves = {LABELS[m]: log.series(f"eval/{m}_success") for m in cfg.methods}
    plot_curves(out / "success_vs_frames.png", curves, ylabel="evaluation success (last step)",
                title=f"point task, sparse goal reward, seed {cfg.seed}")
    summary["wall_seconds"] = sum(summary[f"{m}/wall_seconds"] for m in cfg.methods)
    summary["frames"] = sum(summary[f"{m}/frames"] for m in cfg.methods)
    summary["frames_per_second"] = summary["frames"] / max(summary["wall_seconds"], 1e-9)
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


def check_config(cfg: Config) -> Config:
    """Whole episodes per collector batch keep HER's episodes inside one batch."""
    per_batch = cfg.num_envs * cfg.max_steps
    for name in ("total_frames", "eval_every"):
        if getattr(cfg, name) % per_batch:
            raise SystemExit(f"--{name.replace('_', '-')} must be a multiple of num_envs * max_steps = {per_batch}")
    if not cfg.methods:
        raise SystemExit("--methods must name at least one of " + ", ".join(METHODS))
    return cfg


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
