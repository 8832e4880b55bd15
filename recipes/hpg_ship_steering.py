"""Hierarchical policy gradient on ship steering: flat REINFORCE against REINFORCE + Q-learning.

    python recipes/hpg_ship_steering.py                    # the full experiment (both learners, both tasks)
    python recipes/hpg_ship_steering.py --preset smoke     # under a minute, what CI runs
    python recipes/hpg_ship_steering.py --tasks gate --learners hierarchical   # one curve
    python recipes/hpg_ship_steering.py --out runs/x --resume                  # continue from the checkpoint

The thesis's experiment (chapter 5): 20,000 episodes per learner and task, success counted per
1000 episodes. Flat: one Gaussian linear policy over a 10 x 10 x 10 x 5 tiling, a normalised
REINFORCE step with the optimal baseline every 1000 episodes, step size 10 * 0.9^t, episodes of
at most 6000 steps. Hierarchical: epsilon-greedy (0.2) Q-learning over a 20 x 20 tiling chooses
up to 10 calls of two rotated (and, for the region task, shortened) subtasks, each a Gaussian
linear policy over 5 x 5 x 10 x 5 tiles with 3 offsets, stepped every 500 of its episodes. The
default steps the subtasks by 3, gives the top level 8 offset tilings, keeps the subtasks' sigma
fixed at 1 and anneals epsilon from 0.2 to 0 over the 20,000 episodes; ``--preset paper`` uses the
thesis's step 1, one tiling, a learned sigma and a constant epsilon of 0.2
(docs/hpg_ship_steering.md, deviations 6-8). The Q-learning step size (0.5) is not given in the thesis.

Writes config.json, metrics.csv, summary.json, checkpoint.pt and learning_curve_<task>.png
into --out (default runs/hpg_ship_steering/<timestamp>).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Literal

import torch
from tqdm import tqdm

from torchrl_hrl.envs.ship_steering import TASKS
from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    parse_preset_config,
    run_dir,
    save_checkpoint,
    write_config,
    write_json,
)
from torchrl_hrl.hpg import FlatShipLearner, HierarchicalShipLearner
from torchrl_hrl.plotting import plot_curves

Task = Literal["gate", "region"]
Learner = Literal["flat", "hierarchical"]


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    tasks: tuple[Task, ...] = ("gate", "region")
    learners: tuple[Learner, ...] = ("flat", "hierarchical")
    # budget: episodes per (learner, task); a round of `window` episodes is one curve point,
    # one flat gradient step and one batch of parallel hierarchical episodes
    episodes: int = 20_000
    window: int = 1000
    eval_every: int = 5  # rounds between greedy evaluations (0: only at the end)
    eval_episodes: int = 1000
    # flat learner (thesis 5.1.1)
    flat_tiles: tuple[int, int, int, int] = (10, 10, 10, 5)
    flat_lr: float = 10.0
    flat_lr_decay: float = 0.9
    flat_max_steps: int = 6000
    # hierarchical learner (thesis 5.1.2, 5.2)
    top_tiles: tuple[int, int] = (20, 20)
    top_tilings: int = 8  # thesis: 1 (deviation 6 in docs/hpg_ship_steering.md)
    epsilon: float = 0.2
    epsilon_final: float = 0.0  # annealed linearly from `epsilon` over `epsilon_decay_episodes`; thesis: 0.2 (deviation 8)
    epsilon_decay_episodes: int = 20_000
    q_lr: float = 0.5  # not given in the thesis
    max_calls: int = 10
    low_tiles: tuple[int, int, int, int] = (5, 5, 10, 5)
    low_tilings: int = 3
    low_batch: int = 500
    low_lr: float = 3.0  # thesis: 1 (deviation 6)
    low_max_steps: int = 600
    region_distances: int = 5
    # both: the Gaussian's initial sigma (not given in the thesis) and whether it is learned
    init_std: float = 1.0
    learn_std: bool = True  # the flat learner's sigma
    low_learn_std: bool = False  # the subtasks' sigma; thesis: learned (deviation 7)


PRESETS = {
    "default": {},
    "smoke": dict(episodes=200, window=100, eval_every=0, eval_episodes=100, flat_max_steps=600,
                  low_max_steps=200, low_batch=50),
    # The thesis's settings: the default differs in the subtasks' step size, the top-level offset
    # tilings (docs/hpg_ship_steering.md, deviation 6), the subtasks' fixed sigma (deviation 7) and
    # the annealed epsilon (deviation 8).
    "paper": dict(low_lr=1.0, top_tilings=1, low_learn_std=True, epsilon_final=0.2),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv)


def make_learner(cfg: Config, task: str, learner: str, generator: torch.Generator):
    if learner == "flat":
        return FlatShipLearner(dataclasses.replace(TASKS[task], max_steps=cfg.flat_max_steps),
                               tiles=cfg.flat_tiles, lr=cfg.flat_lr, lr_decay=cfg.flat_lr_decay,
                               init_std=cfg.init_std, learn_std=cfg.learn_std, generator=generator)
    return HierarchicalShipLearner(
        TASKS[task], num_distances=cfg.region_distances if task == "region" else 1, max_calls=cfg.max_calls,
        top_tiles=cfg.top_tiles, top_tilings=cfg.top_tilings, epsilon=cfg.epsilon, q_lr=cfg.q_lr,
        low_tiles=cfg.low_tiles,
        low_tilings=cfg.low_tilings, low_batch=cfg.low_batch, low_lr=cfg.low_lr,
        low_max_steps=cfg.low_max_steps, init_std=cfg.init_std, learn_std=cfg.low_learn_std, generator=generator)


def annealed_epsilon(cfg: Config, episodes: int) -> float:
    """The top level's epsilon after ``episodes`` training episodes: linear from ``epsilon`` to ``epsilon_final``."""
    progress = min(episodes / max(cfg.epsilon_decay_episodes, 1), 1.0)
    return cfg.epsilon + progress * (cfg.epsilon_final - cfg.epsilon)


def evaluate(agent, n: int, seed: int) -> dict[str, float]:
    """Greedy episodes (mean actions, epsilon 0), no learning, from fixed seeded starts.

    The agent's generator is set aside meanwhile, so evaluating never changes the training run.
    """
    saved = agent.generator.get_state()
    agent.generator.manual_seed(seed)
    try:
        if isinstance(agent, FlatShipLearner):
            return agent.run(n, learn=False, deterministic=True)
        return agent.run(n, learn=False, explore=False)
    finally:
        agent.generator.set_state(saved)


def main(cfg: Config) -> dict:
    torch.set_num_threads(1)
    if cfg.episodes % cfg.window:
        raise SystemExit(f"--episodes ({cfg.episodes}) must be a multiple of --window ({cfg.window})")
    out = run_dir("hpg_ship_steering", cfg.out)
    ckpt_path = out / "checkpoint.pt"
    runs = [(t, learner) for t in cfg.tasks for learner in cfg.learners]
    rounds = cfg.episodes // cfg.window
    ckpt = load_checkpoint(ckpt_path) if cfg.resume else None
    results: dict = dict(ckpt["results"]) if ckpt else {}
    frames = int(ckpt["frames"]) if ckpt else 0
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name="hpg_ship_steering",
                        resume_frames=frames if cfg.resume else None)
    torch.manual_seed(cfg.seed)
    bar = tqdm(total=len(runs) * rounds, initial=frames // cfg.window, desc="hpg_ship_steering", unit="round")
    for i, (task, learner) in enumerate(runs):
        name = f"{task}/{learner}"
        if name in results and (results[name]["episodes"] >= cfg.episodes or ckpt.get("current") != name):
            continue  # done (only the last checkpointed run can be extended to more episodes)
        generator = torch.Generator().manual_seed(cfg.seed * 1000 + i)
        agent = make_learner(cfg, task, learner, generator)
        start_round, wall = 0, 0.0
        if ckpt and ckpt.get("current") == name:
            agent.load_state_dict(ckpt["agent"])
            generator.set_state(ckpt["generator"])
            start_round, wall = int(ckpt["round"]), float(ckpt["wall"])
        for r in range(start_round, rounds):
            t0 = time.perf_counter()
            if learner == "hierarchical":
                agent.q.epsilon = annealed_epsilon(cfg, r * cfg.window)
            stats = agent.run(cfg.window)
            if learner == "hierarchical":
                stats["epsilon"] = agent.q.epsilon
            metrics = {f"train/{name}/{k}": v for k, v in stats.items()}
            last = r == rounds - 1
            if last or (cfg.eval_every and (r + 1) % cfg.eval_every == 0):
                ev = evaluate(agent, cfg.eval_episodes, seed=10_000 + cfg.seed)
                metrics.update({f"eval/{name}/{k}": ev[k] for k in ("success", "return_mean")})
            wall += time.perf_counter() - t0
            frames += cfg.window
            metrics[f"time/{name}/wall_seconds"] = wall
            metrics[f"train/{name}/episodes"] = (r + 1) * cfg.window
            log.log(metrics, frames=frames)
            speed = (r + 1 - start_round) * cfg.window / max(wall, 1e-9)
            bar.set_postfix(run=name, success=f"{stats['success']:.2f}", episodes_per_s=f"{speed:.0f}")
            bar.update(1)
            if last:
                train = log.series(f"train/{name}/success")[1][-rounds:]
                results[name] = {"final_success": train[-1], "best_success": max(train),
                                 "eval_success": metrics[f"eval/{name}/success"], "wall_seconds": wall,
                                 "episodes": cfg.episodes}
            save_checkpoint(ckpt_path, {"frames": frames, "results": results, "current": name, "round": r + 1,
                                        "wall": wall, "agent": agent.state_dict(),
                                        "generator": generator.get_state()})
    bar.close()

    for task in cfg.tasks:
        curves = {}
        for learner in cfg.learners:
            key = f"train/{task}/{learner}/success"
            rows = [r for r in log.rows if key in r]
            curves[learner] = ([r[f"train/{task}/{learner}/episodes"] for r in rows], [r[key] for r in rows])
        plot_curves(out / f"learning_curve_{task}.png", curves, xlabel="episodes",
                    ylabel=f"successes per {cfg.window} episodes (fraction)",
                    title=f"ship steering, {task} task, seed {cfg.seed}")
    wall = sum(v["wall_seconds"] for v in results.values())
    summary = {**{f"{k}/{m}": v for k, res in results.items() for m, v in res.items()},
               "frames": frames, "wall_seconds": wall, "frames_per_second": frames / max(wall, 1e-9),
               "seed": cfg.seed, "preset": cfg.preset}
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
