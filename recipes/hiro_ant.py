"""HIRO on its Ant tasks (AntMaze, AntPush, AntFall, AntGather): the project's main job.

    python recipes/hiro_ant.py                          # AntMaze, HIRO's settings (--preset paper)
    python recipes/hiro_ant.py --env AntPush --total-frames 2000000
    python recipes/hiro_ant.py --preset smoke           # under a minute, what CI runs
    python recipes/hiro_ant.py --workers 4              # TorchRL multi-process collection
    python recipes/hiro_ant.py --ray --workers 4        # TorchRL's Ray collector (pip install .[ray])
    python recipes/hiro_ant.py --compile                # torch.compile the updates and the policy
    python recipes/hiro_ant.py --out runs/x --resume    # continue a run from its checkpoint
    python recipes/hiro_ant.py --device cuda            # nets and replay on GPU, envs on the CPU
    python recipes/hiro_ant.py --device cuda --compile --cudagraphs   # and replay CUDA graphs

Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt, policy.pt,
learning_curve.png and trajectory.png (top-down, with the subgoals) into --out (default
runs/hiro_ant/<timestamp>).
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs.ant import ANT_GOAL_SPACES
from torchrl_hrl.envs.ant_maze import plot_task
from torchrl_hrl.envs.torchrl_factory import make_torchrl_env
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hiro import HIRO, GoalSpace, TD3Settings, make_hiro
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.saved_policy import hiro_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train


@dataclass
class Config(RunConfig):
    preset: Literal["paper", "smoke"] = "paper"
    """Named defaults (paper: HIRO's settings; smoke: under a minute); other flags override them."""
    env: Literal["AntMaze", "AntPush", "AntFall", "AntGather"] = "AntMaze"
    """HIRO's Ant task."""
    total_frames: int = 10_000_000
    """Env frames to collect in all (HIRO: about 10M; a resumed run counts the frames before it)."""
    eval_every: int = 50_000
    """Evaluate every this many frames (and at the end)."""
    checkpoint_every: int = 100_000
    """Write checkpoint.pt every this many frames (and at the end, and on Ctrl-C / SIGTERM)."""
    workers: int = 0
    """Collection processes: 0 = the training process; N = TorchRL multi-process (--ray: Ray)."""
    ray: bool = False
    """Collect with TorchRL's Ray collector (pip install '.[ray]')."""
    frames_per_batch: int = 100
    """Frames per collector batch; updates follow each batch."""
    compile: bool = False
    """torch.compile both levels' update steps and the policy the collector runs."""
    cudagraphs: bool = False
    """Replay both levels' update steps and the collector's policy from CUDA graphs (--device cuda)."""
    max_episode_steps: int = 500
    """Episode length (HIRO: 500)."""
    warmup_frames: int = 2_500
    """Frames collected before the first update (HIRO's 5 warm-up episodes of 500 steps)."""
    low_updates_per_frame: float = 1.0
    """Low-level updates per collected frame (HIRO: every step)."""
    high_updates_per_segment: float = 1.0
    """High-level updates per completed segment (HIRO: every c steps)."""
    eval_episodes: int = 10
    """Deterministic evaluation episodes per evaluation target."""
    c: int = 10
    """The high level's period."""
    goal_space: Literal["full", "xy"] = "full"
    """The high level's relative goals: 15 position and joint dims (paper) or the torso's x-y."""
    num_cells: tuple[int, ...] = (300, 300)
    """Hidden layers of every actor and critic."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actors."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    batch_size: int = 100
    """Minibatch size of every update."""
    buffer_size: int = 200_000
    """Replay capacity per level."""
    low_sigma: float = 1.0
    """Std of the low-level exploration noise, in action units."""
    high_sigma: float = 1.0
    """Std of the goal exploration noise, in goal units."""
    high_reward_scale: float = 0.1
    """The high level's reward: this times the segment's summed env reward."""
    correction: bool = True
    """HIRO's off-policy goal correction (--no-correction: the ablation)."""
    correction_dtype: Literal["float32", "bfloat16"] = "float32"
    """The correction's candidate scoring in this dtype (bfloat16: faster on CPUs with AMX)."""


#: --correction-dtype: float32 is the actor's own (no autocast).
CORRECTION_DTYPES = {"float32": None, "bfloat16": torch.bfloat16}

PRESETS = {
    "paper": {},
    "smoke": dict(total_frames=1_000, warmup_frames=300, eval_every=1_000, eval_episodes=2,
                  checkpoint_every=1_000, num_cells=(32, 32), max_episode_steps=100),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv, default="paper")
    for name in ("frames_per_batch", "eval_episodes", "max_episode_steps"):
        if getattr(cfg, name) < 1:
            flag, value = name.replace("_", "-"), getattr(cfg, name)
            raise SystemExit(f"error: --{flag} must be >= 1, got {value}")
    if cfg.workers < 0:
        raise SystemExit(f"error: --workers must be >= 0, got {cfg.workers}")
    if cfg.cudagraphs and torch.device(cfg.device).type != "cuda":
        raise SystemExit(f"error: --cudagraphs needs --device cuda, got --device {cfg.device} "
                         "(a CUDA graph is captured on a GPU)")
    return cfg


def goal_space(cfg: Config) -> GoalSpace:
    """The relative goals of ``--goal-space``."""
    dims, bound = ANT_GOAL_SPACES[cfg.goal_space]
    return GoalSpace(dims=dims, low=[-b for b in bound], high=bound)


def env_id(cfg: Config) -> str:
    return f"torchrl_hrl/{cfg.env}-v0"


def task(cfg: Config):
    """The task's facts: evaluation targets, goal dims, success radius, geometry for plots."""
    env = gym.make(env_id(cfg)).unwrapped
    env.close()
    return env


def base_env_factory(cfg: Config) -> Callable[..., EnvBase]:
    """The one way this recipe builds its envs (``target=``, ``transforms=`` as keywords).

    It pickles: the training process, the collector's workers, Ray and the evaluation all call it.
    """
    return functools.partial(make_torchrl_env, env_id(cfg), max_episode_steps=cfg.max_episode_steps)


def env_factory(cfg: Config, agent: HIRO) -> Callable[..., EnvBase]:
    """The task env with HIRO's transforms (``target=`` picks a fixed target)."""
    return functools.partial(base_env_factory(cfg), transforms=agent.make_transforms)


def evaluate(agent: HIRO, cfg: Config, info, targets=None) -> tuple[dict[str, float], object]:
    """Deterministic episodes at each evaluation target (``targets``, default the task's); the
    last target's success is eval/success and its last episode is returned."""
    metrics, episode = {}, None
    targets = list(info.EVAL_TARGETS if targets is None else targets) or [None]
    make_env = env_factory(cfg, agent)
    for i, target in enumerate(targets):
        env = make_env(target=target)
        env.set_seed(cfg.seed + 10_000)
        finals, returns = [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            for _ in range(cfg.eval_episodes):
                td = env.rollout(cfg.max_episode_steps, agent.policy, auto_cast_to_device=True)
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


def plot_episode(info, episode, path, *, title: str, target=None) -> None:
    """The torso's x-y path of one evaluation episode, its subgoals and its target (default the
    task's headline target)."""
    ep = episode.cpu()
    obs = ep["observation"][:, list(info.GOAL_DIMS)[:2]]
    positions = torch.cat([obs[:1], ep["next", "observation"][:, :2]])
    subgoals = (ep["observation"][:, :2] + ep["goal"][:, :2])[ep["goal_refreshed"].squeeze(-1)]
    if target is None and info.EVAL_TARGETS:
        target = list(info.EVAL_TARGETS)[-1]
    plot_task(info, path, positions=positions, subgoals=subgoals, target=target, title=title)


def make_collector(cfg: Config, agent: HIRO, frames_done: int = 0,
                   device: torch.device | str = "cpu"):
    """The collector for the frames still to collect, its envs seeded with ``seed + frames_done``.

    Every backend gets its envs from :func:`env_factory`; a resumed run meets new starts, not the
    first ones again.
    """
    env_fn = env_factory(cfg, agent)
    common = dict(frames_per_batch=cfg.frames_per_batch,
                  total_frames=cfg.total_frames - frames_done, policy_device=device,
                  env_device="cpu", storing_device=device,
                  # the collector compiles its policy on its first batch (no recompiles after:
                  # tests/test_hiro_ant_compile.py counts them)
                  compile_policy={"warmup": 1} if cfg.compile else None,
                  cudagraph_policy=cfg.cudagraphs or None)
    seed = cfg.seed + frames_done
    if cfg.ray:
        try:
            import ray
        except ImportError as err:
            raise SystemExit("--ray needs Ray: pip install '.[ray]'") from err
        from torchrl.collectors.distributed import RayCollector

        collector = RayCollector([env_fn] * max(cfg.workers, 1), agent.policy, sync=True, **common)
        collector.set_seed(seed)
        # The remote collectors reset their envs when built: start again from the seeded state.
        ray.get([remote.reset.remote() for remote in collector.remote_collectors])
        return collector
    if cfg.workers > 0:
        collector = Collector([env_fn] * cfg.workers, agent.policy, num_collectors=cfg.workers,
                              sync=True, **common)
        collector.set_seed(seed)  # seeds every worker's env (seed, seed + 1, ...) and resets them
        return collector
    collector = Collector(env_fn, agent.policy, auto_register_policy_transforms=False, **common)
    collector.set_seed(seed)
    collector.reset()  # the collector reset its env when built: start again from the seeded state
    return collector


def task_specs(cfg: Config):
    """The task env's observation and action specs, which policy.pt records."""
    probe = base_env_factory(cfg)()
    specs = probe.full_observation_spec, probe.full_action_spec
    probe.close()
    return specs


def build_agent(cfg: Config, info, device: torch.device | str = "cpu") -> HIRO:
    """HIRO on the task: relative goals of ``--goal-space``, x and y hidden from the low level."""
    gather = not info.EVAL_TARGETS
    observation_spec, action_spec = task_specs(cfg)
    return make_hiro(
        observation_spec, action_spec,
        goal_space(cfg), c=cfg.c,
        high_keys=("observation",) if gather else ("observation", "target"),
        # x and y are hidden from the low level
        low_observation_dims=list(range(2, info.observation_space["observation"].shape[0])),
        td3=TD3Settings(num_cells=cfg.num_cells, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                        batch_size=cfg.batch_size, buffer_size=cfg.buffer_size,
                        compile=cfg.compile, cudagraphs=cfg.cudagraphs),
        low_sigma=cfg.low_sigma, high_sigma=cfg.high_sigma, high_reward_scale=cfg.high_reward_scale,
        correction=cfg.correction, correction_dtype=CORRECTION_DTYPES[cfg.correction_dtype],
        device=device,
    )


def main(cfg: Config) -> dict:
    run = Run.start("hiro_ant", cfg, exp_name=f"hiro_{cfg.env}")
    info = task(cfg)
    gather = not info.EVAL_TARGETS
    agent = build_agent(cfg, info, run.device)
    state = LoopState.from_dict(run.restore(agent))
    # The collector starts fresh episodes: a segment carried in the checkpoint has no continuation.
    agent.segments.reset()
    collector = make_collector(cfg, agent, state.frames, run.device)
    last_episode = {}

    def evaluate_now(st: LoopState) -> dict[str, float]:
        metrics, last_episode["td"] = evaluate(agent, cfg, info)
        return metrics

    step = agent.training_step(warmup_frames=cfg.warmup_frames,
                               low_updates_per_frame=cfg.low_updates_per_frame,
                               high_updates_per_segment=cfg.high_updates_per_segment)
    state = train(collector, agent, step, run=run, state=state,
                  total_frames=cfg.total_frames, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every, evaluate=evaluate_now,
                  policy=hiro_export(agent, *task_specs(cfg), low_sigma=cfg.low_sigma,
                                     high_sigma=cfg.high_sigma, recipe="hiro_ant"),
                  desc=f"hiro {cfg.env}")

    metric = "eval/return" if gather else "eval/success"
    plot_curves(run.dir / "learning_curve.png", {"HIRO": run.log.series(metric)}, ylabel=metric,
                title=f"HIRO on {cfg.env}, seed {cfg.seed}")
    if "td" in last_episode:
        plot_episode(info, last_episode["td"], run.dir / "trajectory.png",
                     title=f"{cfg.env}: deterministic evaluation episode")
    return run.finish({**state.eval_metrics, "frames": state.frames,
                       "wall_seconds": state.wall_seconds,
                       "frames_per_second": state.frames_per_second, "env": cfg.env})


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
