"""HAC (Hierarchical Actor-Critic) on MountainCarContinuous or the point task, with 2 or 3 levels.

    python recipes/hac.py --env mountaincar --levels 3       # the default run
    python recipes/hac.py --env point --levels 2
    python recipes/hac.py --preset smoke                     # under a minute, what CI runs
    python recipes/hac.py --preset paper                     # the paper's agent settings
    python recipes/hac.py --out runs/x --resume              # continue a run from its checkpoint

Writes config.json, metrics.csv, summary.json, checkpoint.pt and success.png (evaluation and
training success vs episodes) into --out (default runs/hac/<timestamp>).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.envs import GymEnv, ObservationNorm, TransformedEnv
from tqdm import tqdm

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    parse_preset_config,
    rng_state,
    run_dir,
    save_checkpoint,
    set_rng_state,
    write_config,
    write_json,
)
from torchrl_hrl.hac import HAC, make_hac
from torchrl_hrl.plotting import plot_curves


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    env: Literal["mountaincar", "point"] = "mountaincar"
    levels: int = 3
    horizon: int | None = None  # None: TASKS[env][levels]
    # budget
    episodes: int = 300
    updates_per_episode: int = 40
    eval_every: int = 10  # episodes
    eval_episodes: int = 5
    checkpoint_every: int = 50
    # agent
    num_cells: tuple[int, ...] = (64, 64, 64)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.98
    tau: float = 0.05
    batch_size: int = 256
    buffer_size: int = 500_000
    action_noise: float = 0.1
    subgoal_noise: float = 0.1
    random_action_prob: float = 0.2
    subgoal_test_prob: float = 0.3
    num_hindsight_goals: int = 3


# Observations are scaled to [-1, 1] (ObservationNorm), so goals and thresholds are in those units.
# MountainCar: end goal = position >= 0.45 (the env's own success), as |p - 0.9167| <= 0.0834 in scaled
# units; subgoals are (position, velocity). Point: end goal = the target within a box inside the
# env's success radius of 1 (0.0707 scaled per axis); subgoals are positions.
TASKS = {
    "mountaincar": dict(horizon={2: 20, 3: 10}, end_goal=(0.9167,), end_threshold=(0.0834,), end_goal_dims=[0],
                        subgoal_dims=[0, 1], subgoal_threshold=(0.05, 0.3)),
    "point": dict(horizon={2: 10, 3: 5}, end_goal=None, end_threshold=(0.0707, 0.0707), end_goal_dims=[0, 1],
                  subgoal_dims=[0, 1], subgoal_threshold=(0.05, 0.05)),
}

PRESETS = {
    "default": {},
    "smoke": dict(env="point", levels=2, episodes=12, updates_per_episode=10, eval_every=6, eval_episodes=3,
                  checkpoint_every=6, num_cells=(32, 32), batch_size=64),
    # The paper's agent: 3 hidden layers of 64, Adam 1e-3, no target networks (tau = 1), lambda = 0.3,
    # 40 updates of 1024 per episode (the authors' code, from memory; see docs/hac.md).
    "paper": dict(num_cells=(64, 64, 64), actor_lr=1e-3, critic_lr=1e-3, tau=1.0, batch_size=1024,
                  updates_per_episode=40, subgoal_test_prob=0.3, episodes=1000),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv)
    if cfg.levels not in (1, 2, 3, 4):
        raise SystemExit(f"--levels must be 1..4, got {cfg.levels}")
    return cfg


def horizon(cfg: Config) -> int:
    return cfg.horizon or TASKS[cfg.env]["horizon"].get(cfg.levels, 10)


def make_env(cfg: Config):
    if cfg.env == "mountaincar":
        base = GymEnv("MountainCarContinuous-v0")
        return TransformedEnv(base, ObservationNorm(loc=torch.tensor([-0.3, 0.0]), scale=torch.tensor([0.9, 0.07]),
                                                    in_keys=["observation"], standard_normal=True))
    base = PointNavEnv(max_steps=horizon(cfg) ** cfg.levels)
    return TransformedEnv(base, ObservationNorm(loc=0.0, scale=10.0, in_keys=["observation", "target"],
                                                standard_normal=True))


def make_agent(cfg: Config) -> HAC:
    task = TASKS[cfg.env]
    return make_hac(
        make_env(cfg), num_levels=cfg.levels, horizon=horizon(cfg), end_goal_dims=task["end_goal_dims"],
        subgoal_dims=task["subgoal_dims"], end_threshold=task["end_threshold"],
        subgoal_threshold=task["subgoal_threshold"], subgoal_low=-1.0, subgoal_high=1.0,
        end_goal=task["end_goal"], end_goal_key=None if task["end_goal"] else "target",
        num_cells=cfg.num_cells, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma, tau=cfg.tau,
        batch_size=cfg.batch_size, buffer_size=cfg.buffer_size, action_noise=cfg.action_noise,
        subgoal_noise=cfg.subgoal_noise, random_action_prob=cfg.random_action_prob,
        subgoal_test_prob=cfg.subgoal_test_prob, num_hindsight_goals=cfg.num_hindsight_goals, seed=cfg.seed,
    )


def evaluate(agent: HAC, cfg: Config) -> dict[str, float]:
    """Deterministic episodes (no noise, no subgoal tests, nothing stored) from fixed seeded starts."""
    results = []
    for j in range(cfg.eval_episodes):
        agent.env.set_seed(10_000_000 + 1000 * cfg.seed + j)
        with torch.no_grad():
            results.append(agent.run_episode(explore=False, store=False))
    return {"eval/success": sum(r["success"] for r in results) / len(results),
            "eval/steps": sum(r["steps"] for r in results) / len(results)}


def main(cfg: Config) -> dict:
    torch.set_num_threads(1)
    out = run_dir("hac", cfg.out)
    torch.manual_seed(cfg.seed)
    agent = make_agent(cfg)
    ckpt = out / "checkpoint.pt"
    wall, train_success = 0.0, []
    if cfg.resume:
        state = load_checkpoint(ckpt)
        agent.load_state_dict(state["agent"])
        set_rng_state(state["rng"])
        wall, train_success = float(state["wall_seconds"]), [bool(x) for x in state["train_success"]]
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name="hac", resume_frames=agent.env_steps if cfg.resume else None)
    eval_metrics: dict[str, float] = {}
    bar = tqdm(total=cfg.episodes, initial=agent.episodes, desc=f"hac {cfg.env} k={cfg.levels}")
    start = time.perf_counter() - wall
    while agent.episodes < cfg.episodes:
        # One seed per episode: a resumed run meets the same starts (and targets) as an uninterrupted one.
        agent.env.set_seed(cfg.seed * 1_000_003 + agent.episodes)
        episode = agent.run_episode(explore=True, store=True)
        losses = agent.update(cfg.updates_per_episode)
        train_success.append(episode["success"])
        recent = train_success[-10:]
        row = {"train/episodes": agent.episodes, "train/success": float(episode["success"]),
               "train/steps": episode["steps"], "train/success_last10": sum(recent) / len(recent),
               **{f"train/{k}": v for k, v in losses.items() if k.endswith("loss_value") or k.endswith("loss_actor")}}
        if agent.episodes % cfg.eval_every == 0 or agent.episodes == cfg.episodes:
            eval_metrics = evaluate(agent, cfg)
            row.update(eval_metrics)
        wall = time.perf_counter() - start
        row["time/wall_seconds"] = wall
        row["time/steps_per_second"] = agent.env_steps / max(wall, 1e-9)
        log.log(row, frames=agent.env_steps)
        if not all(math.isfinite(v) for v in row.values()):
            raise FloatingPointError(f"non-finite metric at episode {agent.episodes}: {row}")
        bar.update(1)
        bar.set_postfix(success10=f"{row['train/success_last10']:.2f}", eval=eval_metrics.get("eval/success", 0.0),
                        steps_s=f"{row['time/steps_per_second']:.0f}")
        if agent.episodes % cfg.checkpoint_every == 0 or agent.episodes == cfg.episodes:
            save_checkpoint(ckpt, {"agent": agent.state_dict(), "rng": rng_state(), "wall_seconds": wall,
                                   "train_success": torch.tensor(train_success)})
    bar.close()

    episodes_eval = [r["train/episodes"] for r in log.rows if "eval/success" in r]
    success_eval = [r["eval/success"] for r in log.rows if "eval/success" in r]
    train_ep = [r["train/episodes"] for r in log.rows]
    train_rate = [r["train/success_last10"] for r in log.rows]
    plot_curves(out / "success.png", {"evaluation (deterministic)": (episodes_eval, success_eval),
                                      "training (last 10 episodes)": (train_ep, train_rate)},
                xlabel="training episodes", ylabel="success rate",
                title=f"HAC, {cfg.env}, {cfg.levels} levels, seed {cfg.seed}")
    first = next((e for e, s in zip(episodes_eval, success_eval, strict=True) if s >= 1.0), None)
    summary = {**eval_metrics, "episodes": agent.episodes, "frames": agent.env_steps, "wall_seconds": wall,
               "frames_per_second": agent.env_steps / max(wall, 1e-9), "seed": cfg.seed, "preset": cfg.preset,
               "env": cfg.env, "levels": cfg.levels, "train/success_rate": sum(train_success) / len(train_success),
               "first_episode_eval_success_1": first}
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
