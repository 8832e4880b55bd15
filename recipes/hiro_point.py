"""HIRO on the point navigation task: two-level TD3 with off-policy goal correction.

    python recipes/hiro_point.py                      # the default run (about 2-3 min on 2 cores)
    python recipes/hiro_point.py --preset smoke       # under a minute, what CI runs
    python recipes/hiro_point.py --preset paper       # HIRO's agent settings (300-300 nets, ...)
    python recipes/hiro_point.py --out runs/x --resume   # continue a run from its checkpoint

    python recipes/hiro_point.py --device cuda        # nets and replay on the GPU, envs on the CPU

Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt, policy.pt,
learning_curve.png and trajectory.png into --out (default runs/hiro_point/<timestamp>).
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
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hiro import HIRO, GoalSpace, TD3Settings, make_hiro
from torchrl_hrl.plotting import plot_curves, plot_topdown
from torchrl_hrl.saved_policy import hiro_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: HIRO's agent settings); flags override them."""
    maze: Literal["open", "u"] = "open"
    """The arena: open (a far corner) or u (HIRO's AntMaze layout at half scale)."""
    max_steps: int | None = None
    """Episode length (default: the maze's own, see TASKS)."""
    eval_target: tuple[float, float] | None = None
    """Target of the evaluation episodes (default: the maze's own)."""
    target_low: tuple[float, float] | None = None
    """Lower corner of the training targets' box (default: the maze's own)."""
    target_high: tuple[float, float] | None = None
    """Upper corner of the training targets' box (default: the maze's own)."""
    total_frames: int = 24_000
    """Env frames to collect in all (a resumed run counts the frames before it)."""
    eval_every: int = 4_000
    """Evaluate every this many frames (and at the end)."""
    checkpoint_every: int = 8_000
    """Write checkpoint.pt every this many frames (and at the end, and on Ctrl-C / SIGTERM)."""
    num_envs: int = 8
    """Points stepped as one batch."""
    frames_per_batch: int = 400
    """Frames per collector batch (all envs together); updates follow each batch."""
    warmup_frames: int = 2_000
    """Frames collected with the untrained (noisy) policy before the first update."""
    low_updates_per_frame: float = 0.25
    """Low-level updates per collected frame."""
    high_updates_per_segment: float = 1.0
    """High-level updates per completed segment."""
    eval_episodes: int = 20
    """Deterministic evaluation episodes, from fixed seeded starts."""
    c: int = 10
    """The high level's period."""
    goal_bound: float = 5.0
    """Relative goals lie in [-goal_bound, goal_bound] on x and y."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of every actor and critic."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actors."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    batch_size: int = 128
    """Minibatch size of every update."""
    buffer_size: int = 200_000
    """Replay capacity per level."""
    low_noise: float = 0.2
    """Std of the low-level exploration, fraction of the action half-range."""
    high_noise: float = 0.3
    """Std of the goal exploration, fraction of the goal half-range."""
    high_reward_scale: float = 0.1
    """The high level's reward: this times the segment's summed env reward."""
    correction: bool = True
    """HIRO's off-policy goal correction (--no-correction: the ablation)."""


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


def build_agent(cfg: Config, env: PointNavEnv, device: torch.device | str = "cpu") -> HIRO:
    gb = cfg.goal_bound
    return make_hiro(
        env.full_observation_spec, env.full_action_spec,
        GoalSpace(dims=[0, 1], low=[-gb, -gb], high=[gb, gb]),
        c=cfg.c, high_keys=("observation", "target"),
        td3=TD3Settings(num_cells=cfg.num_cells, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                        batch_size=cfg.batch_size, buffer_size=cfg.buffer_size),
        low_sigma=cfg.low_noise, high_sigma=cfg.high_noise * gb,
        high_reward_scale=cfg.high_reward_scale, correction=cfg.correction, device=device,
    )


def evaluate(agent: HIRO, cfg: Config) -> tuple[dict[str, float], torch.Tensor]:
    """Deterministic episodes on the evaluation target from fixed seeded starts."""
    env = agent.wrap_env(make_env(cfg, cfg.eval_episodes, target=cfg.eval_target))
    env.set_seed(cfg.seed + 10_000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.max_steps, agent.policy, break_when_any_done=False,
                         auto_cast_to_device=True)
    final = td["next"][:, -1]
    metrics = {
        "eval/success": final["success"].float().mean().item(),
        "eval/final_distance": (final["observation"] - final["target"]).norm(dim=-1).mean().item(),
        "eval/return": td["next", "reward"].sum(-2).mean().item(),
    }
    return metrics, td[0]


def main(cfg: Config) -> dict:
    cfg = with_task_defaults(cfg)
    run = Run.start("hiro_point", cfg)
    base = make_env(cfg, cfg.num_envs)
    agent = build_agent(cfg, base, run.device)
    state = LoopState.from_dict(run.restore(agent))
    # The collector starts fresh episodes: a segment carried in the checkpoint has no continuation.
    agent.segments.reset()
    collector = Collector(agent.wrap_env(base), agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - state.frames, policy_device=run.device,
                          env_device="cpu", storing_device=run.device,
                          auto_register_policy_transforms=False)
    # A resumed run meets new starts, not the first ones again. The collector reset its env when
    # built: reset again so that the first episodes follow the seed.
    collector.set_seed(cfg.seed + state.frames)
    collector.reset()

    step = agent.training_step(warmup_frames=cfg.warmup_frames,
                               low_updates_per_frame=cfg.low_updates_per_frame,
                               high_updates_per_segment=cfg.high_updates_per_segment)

    last_episode = {}

    def evaluate_now(st: LoopState) -> dict[str, float]:
        metrics, last_episode["td"] = evaluate(agent, cfg)
        return metrics

    state = train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
                  eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                  evaluate=evaluate_now, desc="hiro_point",
                  policy=hiro_export(agent, base.full_observation_spec, base.full_action_spec,
                                     low_sigma=cfg.low_noise, high_sigma=cfg.high_noise * cfg.goal_bound,
                                     recipe="hiro_point"),
                  show=("eval/success",))

    plot_curves(run.dir / "learning_curve.png", {"HIRO": run.log.series("eval/success")},
                ylabel="evaluation success", title=f"HIRO, point task ({cfg.maze}), seed {cfg.seed}")
    if "td" in last_episode:
        ep, env = last_episode["td"].cpu(), make_env(cfg, 1)
        plot_topdown(run.dir / "trajectory.png",
                     positions=torch.cat([ep["observation"][:1], ep["next", "observation"]]),
                     subgoals=(ep["observation"] + ep["goal"])[ep["goal_refreshed"].squeeze(-1)],
                     target=cfg.eval_target, walls=env.walls, success_radius=env.success_radius,
                     bounds=(env.bounds_low.tolist(), env.bounds_high.tolist()),
                     title="deterministic evaluation episode")
    return run.finish({**state.eval_metrics, "frames": state.frames,
                       "wall_seconds": state.wall_seconds,
                       "frames_per_second": state.frames_per_second})


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
