"""Hierarchical policy gradient on ship steering: flat REINFORCE against REINFORCE + Q-learning.

    python recipes/hpg_ship_steering.py                    # the experiment: 2 learners x 2 tasks
    python recipes/hpg_ship_steering.py --preset smoke     # under a minute, what CI runs
    python recipes/hpg_ship_steering.py --tasks gate --learners hierarchical   # one curve
    python recipes/hpg_ship_steering.py --out runs/x --resume   # continue from the checkpoint
    python recipes/hpg_ship_steering.py --device cuda           # envs, policies and Q on the GPU

The thesis's experiment (chapter 5): 20,000 episodes per learner and task, success counted per
1000 episodes. Flat: one Gaussian linear policy over a 10 x 10 x 10 x 5 tiling, a normalised
REINFORCE step with the optimal baseline every 1000 episodes, step size 10 * 0.9^t, episodes of
at most 6000 steps. Hierarchical: epsilon-greedy (0.2) Q-learning over a 20 x 20 tiling chooses
up to 10 calls of two rotated (and, for the region task, shortened) subtasks, each a Gaussian
linear policy over 5 x 5 x 10 x 5 tiles with 3 offsets, stepped every 500 of its episodes. The
default steps the subtasks by 3, gives the top level 8 offset tilings, keeps the subtasks' sigma
fixed at 1 and anneals epsilon from 0.2 to 0 over the 20,000 episodes; ``--preset paper`` uses the
thesis's step 1, one tiling, a learned sigma and a constant epsilon of 0.2
(docs/hpg_ship_steering.md, deviations 6-8). The Q-learning step size (0.5) is not in the thesis.

Both learners step ShipSteeringEnv with TileCoding (torchrl_hrl.hpg). The runs (task, learner) go
one after another through the library's training loop; its frames are episodes, counted over the
runs in order, and a batch is a round of ``--window`` episodes played (and learned from) at once.
Writes config.json, metrics.csv (a row per round), summary.json, checkpoint.pt, policy.pt and
learning_curve_<task>.png into --out (default runs/hpg_ship_steering/<timestamp>).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict

from torchrl_hrl.envs.ship_steering import TASKS
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hpg import (
    FlatShipLearner,
    HierarchicalShipLearner,
    make_flat_ship_learner,
    make_hierarchical_ship_learner,
)
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.saved_policy import hpg_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train

Task = Literal["gate", "region"]
Learner = Literal["flat", "hierarchical"]


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: the thesis's settings); flags override them."""
    tasks: tuple[Task, ...] = ("gate", "region")
    """The top-level tasks, each run with every learner."""
    learners: tuple[Learner, ...] = ("flat", "hierarchical")
    """The learners: flat REINFORCE and the hierarchical REINFORCE + Q-learning."""
    total_frames: int = 20_000
    """Episodes per (task, learner) run: this recipe's frames are episodes (thesis: 20,000)."""
    window: int = 1000
    """Episodes per round: one curve point, one flat gradient step, one batch of parallel ships."""
    eval_every: int = 5_000
    """Greedy evaluation every this many episodes of a run (and at its end)."""
    checkpoint_every: int = 1_000
    """Write checkpoint.pt every this many episodes (and at the end, and on Ctrl-C / SIGTERM)."""
    eval_episodes: int = 1000
    """Greedy evaluation episodes, from fixed seeded starts."""
    flat_tiles: tuple[int, int, int, int] = (10, 10, 10, 5)
    """Flat learner (thesis 5.1.1): tiles per dimension of (x, y, theta, theta_dot)."""
    flat_lr: float = 10.0
    """Flat learner: the step alpha_t = flat_lr * flat_lr_decay ** t."""
    flat_lr_decay: float = 0.9
    """Flat learner: the step's decay per update."""
    flat_max_steps: int = 6000
    """Flat learner: steps per episode (T_max of eq. 4.11)."""
    top_tiles: tuple[int, int] = (20, 20)
    """Hierarchical learner (thesis 5.1.2, 5.2): the top level's tiling of (x, y)."""
    top_tilings: int = 8
    """Offset tilings of the top level (thesis: 1; deviation 6 in docs/hpg_ship_steering.md)."""
    epsilon: float = 0.2
    """The top level's exploration at the start."""
    epsilon_final: float = 0.0
    """Epsilon after epsilon_decay_episodes, annealed linearly (thesis: 0.2 always, deviation 8)."""
    epsilon_decay_episodes: int = 20_000
    """Episodes over which epsilon goes from epsilon to epsilon_final."""
    q_lr: float = 0.5
    """The top level's Q-learning step size (not given in the thesis)."""
    max_calls: int = 10
    """Subtask calls per top-level episode."""
    low_tiles: tuple[int, int, int, int] = (5, 5, 10, 5)
    """The subtasks' tiles per dimension of (x', y', theta', theta_dot)."""
    low_tilings: int = 3
    """The subtasks' offset tilings."""
    low_batch: int = 500
    """Subtask episodes per REINFORCE step (at least)."""
    low_lr: float = 3.0
    """The subtasks' constant normalised step (thesis: 1; deviation 6)."""
    low_max_steps: int = 600
    """Steps per subtask call."""
    region_distances: int = 5
    """Start distances of the region task's subtask calls (the gate task: 1)."""
    init_std: float = 1.0
    """Both learners: the Gaussian's initial sigma (not given in the thesis)."""
    learn_std: bool = True
    """Whether the flat learner learns its sigma."""
    low_learn_std: bool = False
    """Whether the subtasks learn their sigma (thesis: learned; deviation 7)."""


PRESETS = {
    "default": {},
    # Short episodes and few calls: every env step costs the same whatever the number of ships.
    "smoke": dict(
        total_frames=200,
        window=100,
        eval_every=200,
        checkpoint_every=100,
        eval_episodes=50,
        flat_max_steps=300,
        low_max_steps=80,
        max_calls=5,
        low_batch=50,
    ),
    # The thesis's settings: the default differs in the subtasks' step size, the top-level offset
    # tilings (docs/hpg_ship_steering.md, deviation 6), the subtasks' fixed sigma (deviation 7) and
    # the annealed epsilon (deviation 8).
    "paper": dict(low_lr=1.0, top_tilings=1, low_learn_std=True, epsilon_final=0.2),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv)
    for name in ("window", "eval_episodes"):
        if getattr(cfg, name) < 1:
            raise SystemExit(
                f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}"
            )
    for name in ("total_frames", "eval_every", "checkpoint_every"):
        if getattr(cfg, name) % cfg.window:
            raise SystemExit(
                f"error: --{name.replace('_', '-')} ({getattr(cfg, name)}) must be a multiple of "
                f"--window ({cfg.window})"
            )
    if not cfg.tasks or not cfg.learners:
        raise SystemExit("error: --tasks and --learners must each name at least one")
    return cfg


Agent = FlatShipLearner | HierarchicalShipLearner


def make_learner(
    cfg: Config, task: str, learner: str, generator: torch.Generator, device: torch.device
) -> Agent:
    if learner == "flat":
        return make_flat_ship_learner(
            dataclasses.replace(TASKS[task], max_steps=cfg.flat_max_steps),
            tiles=cfg.flat_tiles,
            lr=cfg.flat_lr,
            lr_decay=cfg.flat_lr_decay,
            init_std=cfg.init_std,
            learn_std=cfg.learn_std,
            generator=generator,
            device=device,
        )
    return make_hierarchical_ship_learner(
        task,
        num_distances=cfg.region_distances if task == "region" else 1,
        max_calls=cfg.max_calls,
        top_tiles=cfg.top_tiles,
        top_tilings=cfg.top_tilings,
        epsilon=cfg.epsilon,
        q_lr=cfg.q_lr,
        low_tiles=cfg.low_tiles,
        low_tilings=cfg.low_tilings,
        low_batch=cfg.low_batch,
        low_lr=cfg.low_lr,
        low_max_steps=cfg.low_max_steps,
        init_std=cfg.init_std,
        learn_std=cfg.low_learn_std,
        generator=generator,
        device=device,
    )


def annealed_epsilon(cfg: Config, episodes: int) -> float:
    """The top level's epsilon after ``episodes`` training episodes (linear, then constant)."""
    progress = min(episodes / max(cfg.epsilon_decay_episodes, 1), 1.0)
    return cfg.epsilon + progress * (cfg.epsilon_final - cfg.epsilon)


def evaluate(agent: Agent, n: int, seed: int) -> dict[str, float]:
    """Greedy episodes (mean actions, epsilon 0), no learning, from fixed seeded starts.

    The agent's generator (starts, noise, exploration) is set aside meanwhile, so evaluating
    never changes the training run.
    """
    saved = agent.generator.get_state()
    agent.generator.manual_seed(seed)
    try:
        if isinstance(agent, FlatShipLearner):
            return agent.run(n, learn=False, deterministic=True)
        return agent.run(n, learn=False, explore=False)
    finally:
        agent.generator.set_state(saved)


class Runs:
    """What the loop checkpoints: the finished runs' results and the current run's learner.

    ``results[name]`` holds a finished run's final numbers and the frames (episodes, counted over
    the runs) it started and ended at; the current run is saved with its learner, generator, start
    frame and the loop's wall seconds at its start.
    """

    def __init__(self):
        self.results: dict[str, dict[str, float]] = {}
        self.current: dict | None = None  # name, agent, generator, start, wall_start
        self.saved: dict | None = None  # the checkpoint's current run, until that run is rebuilt

    def state_dict(self) -> dict:
        cur = self.current
        return {
            "results": self.results,
            "current": None
            if cur is None
            else {
                "name": cur["name"],
                "agent": cur["agent"].state_dict(),
                "generator": cur["generator"].get_state(),
                "start": cur["start"],
                "wall_start": cur["wall_start"],
            },
        }

    def load_state_dict(self, state: dict) -> None:
        self.results = {k: dict(v) for k, v in state["results"].items()}
        self.saved = state["current"]


def rounds(count: int, window: int):
    """The loop's batches: ``count`` rounds of ``window`` episodes.

    The learners play and learn within a round (the hierarchical one updates its top level after
    every wave of subtask calls), so a batch only says how many episodes the round plays; ``step``
    plays them.
    """
    for _ in range(count):
        yield TensorDict(batch_size=[window])


def main(cfg: Config) -> dict:
    run = Run.start("hpg_ship_steering", cfg)
    runs = Runs()
    state = LoopState.from_dict(run.restore(runs))
    names = [f"{task}/{learner}" for task in cfg.tasks for learner in cfg.learners]
    offset = 0  # frames (episodes) at the start of the next run
    for i, name in enumerate(names):
        task, learner = name.split("/")
        saved = runs.saved if runs.saved is not None and runs.saved["name"] == name else None
        done = runs.results.get(name)
        if done is not None and (saved is None or done["episodes"] >= cfg.total_frames):
            offset = int(done["end"])  # finished (only the last checkpointed run can be extended)
            continue
        generator = torch.Generator(device=run.device).manual_seed(cfg.seed * 1000 + i)
        agent = make_learner(cfg, task, learner, generator, run.device)
        start, wall_start = offset, state.wall_seconds
        if saved is not None:
            agent.load_state_dict(saved["agent"])
            generator.set_state(saved["generator"])
            start, wall_start = int(saved["start"]), float(saved["wall_start"])
        runs.current = {
            "name": name,
            "agent": agent,
            "generator": generator,
            "start": start,
            "wall_start": wall_start,
        }
        end = start + cfg.total_frames

        def step(
            batch: TensorDict, st: LoopState, agent=agent, name=name, start=start
        ) -> dict[str, float]:
            if isinstance(agent, HierarchicalShipLearner):
                agent.q.epsilon = annealed_epsilon(cfg, st.frames - batch.numel() - start)
            stats = agent.run(batch.numel())
            if isinstance(agent, HierarchicalShipLearner):
                stats["epsilon"] = agent.q.epsilon
            return {
                **{f"train/{name}/{k}": v for k, v in stats.items()},
                f"train/{name}/episodes": st.frames - start,
            }

        def greedy(st: LoopState, agent=agent, name=name) -> dict[str, float]:
            ev = evaluate(agent, cfg.eval_episodes, seed=10_000 + cfg.seed)
            return {f"eval/{name}/{k}": ev[k] for k in ("success", "return_mean")}

        policy = hpg_export(agent, recipe="hpg_ship_steering")
        state = train(
            rounds(max(end - state.frames, 0) // cfg.window, cfg.window),
            runs,
            step,
            run=run,
            state=state,
            total_frames=end,
            eval_every=cfg.eval_every,
            checkpoint_every=cfg.checkpoint_every,
            evaluate=greedy,
            policy=policy,
            desc=name,
            show=(f"eval/{name}/success",),
        )
        train_success = [
            r[f"train/{name}/success"]
            for r in run.log.rows
            if f"train/{name}/success" in r and start < r["frames"] <= end
        ]
        runs.results[name] = {
            "final_success": train_success[-1],
            "best_success": max(train_success),
            "eval_success": state.eval_metrics[f"eval/{name}/success"],
            "wall_seconds": state.wall_seconds - wall_start,
            "episodes": end - start,
            "start": start,
            "end": end,
        }
        run.save(runs, state.to_dict())
        offset = end

    for task in cfg.tasks:
        curves = {}
        for learner in cfg.learners:
            key = f"train/{task}/{learner}/success"
            rows = [r for r in run.log.rows if key in r]
            curves[learner] = (
                [r[f"train/{task}/{learner}/episodes"] for r in rows],
                [r[key] for r in rows],
            )
        plot_curves(
            run.dir / f"learning_curve_{task}.png",
            curves,
            xlabel="episodes",
            ylabel=f"successes per {cfg.window} episodes (fraction)",
            title=f"ship steering, {task} task, seed {cfg.seed}",
        )
    results = {k: v for k, v in runs.results.items() if k in names}
    wall = sum(v["wall_seconds"] for v in results.values())
    return run.finish(
        {
            **{
                f"{k}/{m}": v
                for k, res in results.items()
                for m, v in res.items()
                if m not in ("start", "end")
            },
            "frames": state.frames,
            "wall_seconds": wall,
            "frames_per_second": state.frames / max(wall, 1e-9),
            "device": str(run.device),
        }
    )


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
