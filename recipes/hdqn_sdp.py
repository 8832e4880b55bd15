"""h-DQN vs flat DQN on the six-state stochastic decision process (Kulkarni et al. 2016, 4.1).

    python recipes/hdqn_sdp.py                     # the default study: 5 seeds x 2 agents
    python recipes/hdqn_sdp.py --preset smoke      # under a minute, what CI runs
    python recipes/hdqn_sdp.py --preset paper      # 10 seeds, a longer budget
    python recipes/hdqn_sdp.py --out runs/x --resume   # finished runs are kept, a cut one goes on
    python recipes/hdqn_sdp.py --device cuda       # nets and replay on the GPU, chains on the CPU

Every (agent, seed) run is a run of the library's training loop in <out>/<agent>/seed<k> (its
config.json, metrics.csv with a row per collector batch, checkpoint.pt, policy.pt): a TorchRL
Collector steps 16 chains with the agent's policy, and each batch is filed into the replay
buffers before the updates. The top of --out (default runs/hdqn_sdp/<timestamp>) holds the
study: config.json, metrics.csv (mean and std over seeds at each evaluation), summary.json,
checkpoint.pt (the finished runs' results) and reward_curve.png.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv, optimal_expected_reward
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hdqn import FlatDQNAgent, HDQNAgent, hdqn_transforms, make_flat_dqn, make_hdqn
from torchrl_hrl.saved_policy import dqn_export
from torchrl_hrl.training import LoopState, Run, RunConfig, crossed, train

AGENTS = ("hdqn", "dqn")
#: Kulkarni et al. (2016), Figure 3: average extrinsic reward per episode late in training.
PAPER = {"hdqn": 0.13, "dqn": 0.01}
CURVES = ("train/episode_reward", "eval/episode_reward")


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: 10 seeds, 200k frames); flags override them."""
    total_frames: int = 40_000
    """Env frames per (agent, seed) run."""
    eval_every: int = 2_000
    """Evaluate, and log the mean reward of the training episodes, every this many frames."""
    checkpoint_every: int = 10_000
    """Write each run's checkpoint.pt every this many frames (and at its end, on Ctrl-C/SIGTERM)."""
    num_seeds: int = 5
    """The runs use seeds seed .. seed + num_seeds - 1."""
    agents: tuple[str, ...] = AGENTS
    """Which agents to train: hdqn and/or dqn (the flat baseline)."""
    num_envs: int = 16
    """Chains stepped as one batch."""
    frames_per_batch: int = 16
    """Frames per collector batch (a multiple of num_envs; 16: one step of every chain)."""
    warmup_frames: int = 1_000
    """Frames collected before the first update."""
    updates_per_step: int = 1
    """Gradient steps per level per batched env step."""
    eval_episodes: int = 500
    """Greedy evaluation episodes from s2, stepped in parallel."""
    eval_max_steps: int = 200
    """Cap of an evaluation episode (a capped episode pays 0)."""
    num_cells: tuple[int, ...] = (64,)
    """Hidden layers of every Q-network."""
    lr: float = 1e-3
    """Adam learning rate."""
    gamma: float = 0.99
    """The controller's (and the flat DQN's) discount per step."""
    meta_gamma: float = 0.99
    """The meta-controller's discount per option."""
    tau: float = 0.01
    """Soft target-network update rate."""
    batch_size: int = 64
    """Minibatch size of every update."""
    buffer_size: int = 50_000
    """Replay capacity per level."""
    eps_end: float = 0.1
    """Final exploration rate of every level."""
    anneal_frames: int = 20_000
    """Frames over which every level's epsilon goes from 1 to eps_end."""


PRESETS = {
    "default": {},
    "smoke": dict(num_seeds=2, total_frames=4_000, warmup_frames=500, eval_every=1_000,
                  eval_episodes=100, anneal_frames=2_000, checkpoint_every=2_000),
    "paper": dict(num_seeds=10, total_frames=200_000, anneal_frames=50_000, eval_every=10_000,
                  checkpoint_every=50_000),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv)
    bad = [a for a in cfg.agents if a not in AGENTS]
    if bad:
        raise SystemExit(f"--agents must be among {AGENTS}, got {bad}")
    if cfg.num_envs < 1 or cfg.frames_per_batch % cfg.num_envs:
        raise SystemExit(f"--frames-per-batch must be a multiple of --num-envs ({cfg.num_envs}), "
                         f"got {cfg.frames_per_batch}")
    return cfg


def make_env(name: str, num_envs: int, max_steps: int | None = None) -> TransformedEnv:
    """The chains, with h-DQN's transforms for the hierarchical agent, and the episode reward."""
    base = StochasticDecisionEnv(batch_size=[num_envs], max_steps=max_steps)
    transforms = [*hdqn_transforms(), RewardSum()] if name == "hdqn" else [RewardSum()]
    return TransformedEnv(base, Compose(*transforms))


def make_agent(name: str, env: TransformedEnv, cfg: Config,
               device="cpu") -> HDQNAgent | FlatDQNAgent:
    common = dict(action_key=env.action_key, reward_key=env.reward_key, num_cells=cfg.num_cells,
                  lr=cfg.lr, gamma=cfg.gamma, tau=cfg.tau, batch_size=cfg.batch_size,
                  buffer_size=cfg.buffer_size, eps_end=cfg.eps_end, device=device)
    specs = (env.full_observation_spec, env.action_spec)
    if name == "hdqn":
        return make_hdqn(*specs, meta_gamma=cfg.meta_gamma, meta_batch_size=cfg.batch_size,
                         meta_buffer_size=cfg.buffer_size, meta_anneal_frames=cfg.anneal_frames,
                         controller_anneal_frames=cfg.anneal_frames, **common)
    return make_flat_dqn(*specs, anneal_frames=cfg.anneal_frames, **common)


def make_collector(env, agent, cfg: Config, frames: int, seed: int, device="cpu") -> Collector:
    """The run's collector for the frames left; ``seed`` and ``frames`` seed its chains."""
    # Each batch is copied into the replay buffers before the next one is collected, so the
    # collector may hand out its own buffer (no clone) and skip trajectory ids: +10-25 % frames/s.
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - frames, policy_device=device,
                          env_device="cpu", storing_device=device, return_same_td=True,
                          track_traj_ids=False, auto_register_policy_transforms=False)
    # A resumed run meets new episodes, not the first ones again; reset so they follow the seed.
    collector.set_seed(seed + frames)
    collector.reset()
    return collector


def make_step(agent, cfg: Config):
    """The loop's ``step``: file the batch, anneal epsilon, update; the training episodes' mean
    reward since the last evaluation is logged at each evaluation."""

    def step(batch, state: LoopState) -> dict[str, float]:
        agent.extend(batch)
        done = batch["next", "done"].squeeze(-1)
        window = state.extra.setdefault("window", [])
        window += batch["next", "episode_reward"].squeeze(-1)[done].tolist()
        state.extra["episodes"] = state.extra.get("episodes", 0) + int(done.sum())
        agent.exploration_step(batch.numel())
        losses = {}
        if state.frames >= cfg.warmup_frames:
            for _ in range(cfg.updates_per_step * batch.numel() // cfg.num_envs):
                losses = agent.update()
        metrics = {"train/episodes": state.extra["episodes"],
                   **{f"train/{k}": v for k, v in {**agent.epsilon(), **losses}.items()}}
        if crossed(state.frames, batch.numel(), cfg.eval_every) or state.frames >= cfg.total_frames:
            metrics["train/episode_reward"] = sum(window) / max(len(window), 1)
            window.clear()
        return metrics

    return step


@torch.no_grad()
def evaluate(name: str, agent, cfg: Config, seed: int, device="cpu") -> dict[str, float]:
    """Greedy episodes (no exploration) from s2, one per parallel chain, until all reached s1."""
    env = make_env(name, cfg.eval_episodes, max_steps=cfg.eval_max_steps)
    env.set_seed(seed + 10_000)
    td = env.reset()
    total = torch.zeros(cfg.eval_episodes)
    visited = torch.zeros(cfg.eval_episodes, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(cfg.eval_max_steps):
            td = env.step(agent.policy(td.to(device)).to("cpu"))
            total += td["next", "reward"].squeeze(-1)
            visited |= td["next", "visited"].squeeze(-1)
            if td["next", "done"].all():
                break
            td = step_mdp(td)
    return {"eval/episode_reward": total.mean().item(),
            "eval/visited_s6": visited.float().mean().item()}


def train_one(name: str, seed: int, cfg: Config, folder: Path) -> dict:
    """One agent, one seed, through the training loop in ``folder``; returns its curve, totals."""
    resume = cfg.resume and (folder / Run.CHECKPOINT).exists()
    sub = dataclasses.replace(cfg, out=str(folder), seed=seed, agents=(name,), num_seeds=1,
                              resume=resume)
    run = Run.start("hdqn_sdp", sub, exp_name=f"{name}_seed{seed}")
    env = make_env(name, cfg.num_envs)
    agent = make_agent(name, env, cfg, run.device)
    state = LoopState.from_dict(run.restore(agent))
    if not resume:
        run.save(agent, state.to_dict())  # a run cut before its first checkpoint still resumes
    collector = make_collector(env, agent, cfg, state.frames, seed, run.device)
    state = train(collector, agent, make_step(agent, cfg), run=run, state=state,
                  total_frames=cfg.total_frames, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda st: evaluate(name, agent, cfg, seed, run.device),
                  policy=dqn_export(agent, env, num_cells=cfg.num_cells, recipe="hdqn_sdp"),
                  desc=f"{name}/seed{seed}", show=("eval/episode_reward",))
    frames, _ = run.log.series("eval/episode_reward")
    curve = {"frames": frames, **{k: run.log.series(k)[1] for k in CURVES}}
    return {"curve": curve, "final": {k: curve[k][-1] for k in CURVES}, "frames": state.frames,
            "wall_seconds": state.wall_seconds}


class Study:
    """The top folder's checkpoint: the results of the (agent, seed) runs that finished."""

    def __init__(self):
        self.runs: dict[str, dict] = {}

    def state_dict(self) -> dict:
        return {"runs": self.runs}

    def load_state_dict(self, state: dict) -> None:
        self.runs = dict(state["runs"])


def mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


def plot(path, runs: dict, cfg: Config, optimum: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    colors = {"hdqn": "tab:blue", "dqn": "tab:orange"}
    titles = ("training episodes (with exploration)", "greedy evaluation")
    for ax, metric, title in zip(axes, CURVES, titles, strict=True):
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
    fig.suptitle("h-DQN vs flat DQN, stochastic decision process "
                 f"(mean ± std, preset {cfg.preset})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(cfg: Config) -> dict:
    top = Run.start("hdqn_sdp", cfg)
    study = Study()
    top.restore(study)
    # The study's own frame count stays 0: the runs count theirs, and the top metrics.csv is
    # rewritten whole at the end.
    top.save(study, {"frames": 0})
    seeds = list(range(cfg.seed, cfg.seed + cfg.num_seeds))
    runs: dict[str, dict[int, dict]] = {name: {} for name in cfg.agents}
    for name in cfg.agents:
        for seed in seeds:
            key = f"{name}/seed{seed}"
            if key not in study.runs or study.runs[key]["frames"] < cfg.total_frames:
                study.runs[key] = train_one(name, seed, cfg, top.dir / name / f"seed{seed}")
                top.save(study, {"frames": 0})
            runs[name][seed] = study.runs[key]
    # Mean and std over seeds at every evaluation.
    frames = next(iter(next(iter(runs.values())).values()))["curve"]["frames"]
    for i, f in enumerate(frames):
        row = {}
        for name, by_seed in runs.items():
            for metric in CURVES:
                prefix, base = metric.split("/")
                row[f"{prefix}/{name}_{base}_mean"], row[f"{prefix}/{name}_{base}_std"] = mean_std(
                    [r["curve"][metric][i] for r in by_seed.values()])
        top.log.log(row, int(f))
    optimum = optimal_expected_reward()
    plot(top.dir / "reward_curve.png", runs, cfg, optimum)
    summary = {"seeds": seeds, "optimum": optimum, "paper": PAPER,
               "frames_per_run": cfg.total_frames}
    for name, by_seed in runs.items():
        for metric in CURVES:
            prefix, base = metric.split("/")
            finals = [r["final"][metric] for r in by_seed.values()]
            m, s = mean_std(finals)
            summary[f"{prefix}/{name}_{base}_mean"], summary[f"{prefix}/{name}_{base}_std"] = m, s
            summary[f"{prefix}/{name}_{base}_per_seed"] = finals
        wall = sum(r["wall_seconds"] for r in by_seed.values())
        summary[f"time/{name}_wall_seconds"] = wall
        frames_done = sum(r["frames"] for r in by_seed.values())
        summary[f"time/{name}_frames_per_second"] = frames_done / max(wall, 1e-9)
    summary["frames"] = sum(r["frames"] for s in runs.values() for r in s.values())
    summary["wall_seconds"] = sum(summary[f"time/{n}_wall_seconds"] for n in runs)
    summary["frames_per_second"] = summary["frames"] / max(summary["wall_seconds"], 1e-9)
    return top.finish(summary)


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
