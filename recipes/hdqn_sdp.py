"""h-DQN vs flat DQN on the six-state stochastic decision process (Kulkarni et al. 2016, section 4.1).

    python recipes/hdqn_sdp.py                       # the default run: 5 seeds x 2 agents (a few min on 2 cores)
    python recipes/hdqn_sdp.py --preset smoke        # under a minute, what CI runs
    python recipes/hdqn_sdp.py --preset paper        # 10 seeds, a longer budget
    python recipes/hdqn_sdp.py --out runs/x --resume # skip the (agent, seed) runs the checkpoint already holds

Writes config.json, metrics.csv (mean and std over seeds), <agent>/seed<k>/metrics.csv,
summary.json, checkpoint.pt and reward_curve.png into --out (default runs/hdqn_sdp/<timestamp>).
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.envs import Compose, InitTracker, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm import tqdm

from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv, optimal_expected_reward
from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    parse_preset_config,
    run_dir,
    save_checkpoint,
    write_config,
    write_json,
)
from torchrl_hrl.hdqn import make_flat_dqn, make_hdqn
from torchrl_hrl.transforms.goal_reached import GoalReached

AGENTS = ("hdqn", "dqn")
#: Kulkarni et al. (2016), Figure 3: average extrinsic reward per episode late in training.
PAPER = {"hdqn": 0.13, "dqn": 0.01}


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0  # the runs use seeds seed .. seed + num_seeds - 1
    num_seeds: int = 5
    agents: tuple[str, ...] = AGENTS
    logger: str = "csv"
    # budget (per agent and seed)
    total_frames: int = 40_000
    num_envs: int = 16
    warmup_frames: int = 1_000
    updates_per_step: int = 1  # gradient steps per level per batched env step
    log_every: int = 2_000
    eval_episodes: int = 500
    eval_max_steps: int = 200
    # agent
    num_cells: tuple[int, ...] = (64,)
    lr: float = 1e-3
    gamma: float = 0.99
    meta_gamma: float = 0.99
    tau: float = 0.01
    batch_size: int = 64
    buffer_size: int = 50_000
    eps_end: float = 0.1
    anneal_frames: int = 20_000  # both levels' eps from 1 to eps_end (and the flat agent's)


PRESETS = {
    "default": {},
    "smoke": dict(num_seeds=2, total_frames=4_000, warmup_frames=500, log_every=1_000, eval_episodes=100,
                  anneal_frames=2_000),
    "paper": dict(num_seeds=10, total_frames=200_000, anneal_frames=50_000, log_every=10_000),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv)
    bad = [a for a in cfg.agents if a not in AGENTS]
    if bad:
        raise SystemExit(f"--agents must be among {AGENTS}, got {bad}")
    return cfg


def make_env(num_envs: int, max_steps: int | None = None) -> TransformedEnv:
    return TransformedEnv(StochasticDecisionEnv(batch_size=[num_envs], max_steps=max_steps),
                          Compose(InitTracker(), GoalReached(), RewardSum()))


def make_agent(name: str, env, cfg: Config):
    common = dict(num_cells=cfg.num_cells, lr=cfg.lr, gamma=cfg.gamma, tau=cfg.tau, batch_size=cfg.batch_size,
                  buffer_size=cfg.buffer_size, eps_end=cfg.eps_end)
    if name == "hdqn":
        return make_hdqn(env, meta_gamma=cfg.meta_gamma, meta_batch_size=cfg.batch_size,
                         meta_buffer_size=cfg.buffer_size, meta_anneal_frames=cfg.anneal_frames,
                         controller_anneal_frames=cfg.anneal_frames, **common)
    return make_flat_dqn(env, anneal_frames=cfg.anneal_frames, **common)


@torch.no_grad()
def evaluate(agent, cfg: Config, seed: int) -> dict[str, float]:
    """Greedy episodes (no exploration) from s2, one per parallel chain, until all reached s1."""
    env = make_env(cfg.eval_episodes, max_steps=cfg.eval_max_steps)
    env.set_seed(seed + 10_000)
    td = env.reset()
    total = torch.zeros(cfg.eval_episodes)
    visited = torch.zeros(cfg.eval_episodes, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(cfg.eval_max_steps):
            td = env.step(agent.policy(td))
            total += td["next", "reward"].squeeze(-1)
            visited |= td["next", "visited"].squeeze(-1)
            if td["next", "done"].all():
                break
            td = step_mdp(td)
    return {"eval/episode_reward": total.mean().item(), "eval/visited_s6": visited.float().mean().item()}


def train_one(name: str, seed: int, cfg: Config, log: MetricsWriter, desc: str) -> dict:
    """One agent, one seed: the training loop; returns its curve and final metrics."""
    torch.manual_seed(seed)
    env = make_env(cfg.num_envs)
    env.set_seed(seed)
    agent = make_agent(name, env, cfg)
    td = env.reset()
    frames, episodes, window = 0, 0, []
    curve = {"frames": [], "train/episode_reward": [], "eval/episode_reward": []}
    start = time.perf_counter()
    bar = tqdm(total=cfg.total_frames, desc=desc, leave=False, mininterval=1.0)
    next_log = cfg.log_every
    while frames < cfg.total_frames:
        td = agent.policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        agent.extend(td)
        done = td["next", "done"].squeeze(-1)
        if done.any():
            window += td["next", "episode_reward"].squeeze(-1)[done].tolist()
            episodes += int(done.sum())
        td = td_next
        frames += cfg.num_envs
        agent.exploration_step(cfg.num_envs)
        losses = {}
        if frames >= cfg.warmup_frames:
            for _ in range(cfg.updates_per_step):
                losses = agent.update()
        bar.update(cfg.num_envs)
        if frames >= next_log or frames >= cfg.total_frames:
            next_log += cfg.log_every
            wall = time.perf_counter() - start
            metrics = {
                "train/episode_reward": sum(window) / max(len(window), 1),
                "train/episodes": episodes,
                **{f"train/{k}": v for k, v in {**agent.epsilon(), **losses}.items()},
                **evaluate(agent, cfg, seed),
                "time/wall_seconds": wall,
                "time/frames_per_second": frames / max(wall, 1e-9),
            }
            log.log(metrics, frames)
            curve["frames"].append(frames)
            curve["train/episode_reward"].append(metrics["train/episode_reward"])
            curve["eval/episode_reward"].append(metrics["eval/episode_reward"])
            bar.set_postfix(reward=f"{metrics['train/episode_reward']:.3f}",
                            eval=f"{metrics['eval/episode_reward']:.3f}", fps=f"{metrics['time/frames_per_second']:.0f}")
            window = []
    bar.close()
    wall = time.perf_counter() - start
    return {"curve": curve, "final": {k: curve[k][-1] for k in ("train/episode_reward", "eval/episode_reward")},
            "frames": frames, "episodes": episodes, "wall_seconds": wall, "model": agent.state_dict()}


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


def plot(path, runs: dict, cfg: Config, optimum: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    colors = {"hdqn": "tab:blue", "dqn": "tab:orange"}
    for ax, metric, title in zip(axes, ("train/episode_reward", "eval/episode_reward"),
                                 ("training episodes (with exploration)", "greedy evaluation"), strict=True):
        for name, seeds in runs.items():
            x = torch.tensor(next(iter(seeds.values()))["curve"]["frames"], dtype=torch.float64)
            y = torch.tensor([r["curve"][metric] for r in seeds.values()], dtype=torch.float64)
            m, s = y.mean(0), (y.std(0, unbiased=False) if len(y) > 1 else torch.zeros_like(y[0]))
            label = {"hdqn": "h-DQN", "dqn": "flat DQN"}[name]
            ax.plot(x, m, color=colors[name], label=f"{label} (mean of {len(y)} seeds)")
            ax.fill_between(x, m - s, m + s, color=colors[name], alpha=0.25)
        ax.axhline(optimum, color="k", ls="--", lw=1, label=f"optimum {optimum:.3f}")
        ax.axhline(PAPER["hdqn"], color="tab:blue", ls=":", lw=1, label="paper h-DQN 0.13")
        ax.axhline(PAPER["dqn"], color="tab:orange", ls=":", lw=1, label="paper Q-learning 0.01")
        ax.set_xlabel("training frames (env steps)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("extrinsic reward per episode")
    axes[0].legend(fontsize=7, loc="center right")
    fig.suptitle(f"h-DQN vs flat DQN, stochastic decision process (mean ± std, preset {cfg.preset})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(cfg: Config) -> dict:
    torch.set_num_threads(1)
    out = run_dir("hdqn_sdp", cfg.out)
    write_config(out, cfg)
    ckpt = out / "checkpoint.pt"
    done_runs: dict = load_checkpoint(ckpt)["runs"] if cfg.resume else {}
    seeds = list(range(cfg.seed, cfg.seed + cfg.num_seeds))
    runs: dict[str, dict[int, dict]] = {name: {} for name in cfg.agents}
    for name in cfg.agents:
        for seed in seeds:
            key = f"{name}/seed{seed}"
            if key in done_runs:
                runs[name][seed] = done_runs[key]
                continue
            log = MetricsWriter(run_dir("", str(out / name / f"seed{seed}")), logger=cfg.logger, exp_name=key)
            runs[name][seed] = train_one(name, seed, cfg, log, desc=key)
            done_runs[key] = runs[name][seed]
            save_checkpoint(ckpt, {"runs": done_runs})
    # Mean and std over seeds at every logged frame count.
    log = MetricsWriter(out)
    some = next(iter(runs.values()))
    frames = next(iter(some.values()))["curve"]["frames"]
    for i, f in enumerate(frames):
        row = {}
        for name, by_seed in runs.items():
            for metric in ("train/episode_reward", "eval/episode_reward"):
                m, s = mean_std([r["curve"][metric][i] for r in by_seed.values()])
                prefix, base = metric.split("/")
                row[f"{prefix}/{name}_{base}_mean"], row[f"{prefix}/{name}_{base}_std"] = m, s
        log.log(row, f)
    optimum = optimal_expected_reward()
    plot(out / "reward_curve.png", runs, cfg, optimum)
    summary = {"preset": cfg.preset, "seeds": seeds, "optimum": optimum, "paper": PAPER,
               "frames_per_run": cfg.total_frames}
    for name, by_seed in runs.items():
        for metric in ("train/episode_reward", "eval/episode_reward"):
            m, s = mean_std([r["final"][metric] for r in by_seed.values()])
            prefix, base = metric.split("/")
            summary[f"{prefix}/{name}_{base}_mean"], summary[f"{prefix}/{name}_{base}_std"] = m, s
            summary[f"{prefix}/{name}_{base}_per_seed"] = [r["final"][metric] for r in by_seed.values()]
        wall = sum(r["wall_seconds"] for r in by_seed.values())
        summary[f"time/{name}_wall_seconds"] = wall
        summary[f"time/{name}_frames_per_second"] = sum(r["frames"] for r in by_seed.values()) / max(wall, 1e-9)
    summary["frames"] = sum(r["frames"] for s in runs.values() for r in s.values())
    summary["wall_seconds"] = sum(summary[f"time/{n}_wall_seconds"] for n in runs)
    summary["frames_per_second"] = summary["frames"] / max(summary["wall_seconds"], 1e-9)
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
