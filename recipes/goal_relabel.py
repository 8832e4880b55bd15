"""Goal-conditioned learning with hindsight relabeling on the point task: TD3+HER, GCSL, TD3.

    python recipes/goal_relabel.py                    # the default run (three methods, ~4 min)
    python recipes/goal_relabel.py --preset smoke     # under a minute, what CI runs
    python recipes/goal_relabel.py --preset paper     # HER's agent settings (256-256, batch 256)
    python recipes/goal_relabel.py --methods gcsl td3_her --strategy final
    python recipes/goal_relabel.py --device cuda      # networks and replay on the GPU, env on CPU
    python recipes/goal_relabel.py --out runs/x --resume   # skip the methods a checkpoint holds

Every method learns a goal-conditioned policy pi(observation, target) on PointNavEnv with a
random target per episode and the sparse reward 0 within success_radius of the target, -1
otherwise (the TD3 methods; GCSL needs no reward). Each method starts from the same seed and
runs through the library's training loop, one after another; the loop's frames are counted over
the methods in order (``train/<method>_frames`` counts a method's own). A resumed run skips the
methods its checkpoint holds and reruns an interrupted one from its start (the replay buffers are
not checkpointed). Writes config.json, metrics.csv (a row per collector batch), summary.json,
checkpoint.pt, policy.pt and success_vs_frames.png into --out (default
runs/goal_relabel/<timestamp>).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import MetricsWriter, parse_preset_config
from torchrl_hrl.goal_relabel import METHODS, GoalRelabelAgent, make_goal_relabel_agent
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.saved_policy import PolicyExport
from torchrl_hrl.training import LoopState, Run, RunConfig, train

LABELS = {"td3_her": "TD3 + HER", "gcsl": "GCSL", "td3": "TD3 (no relabeling)"}


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: HER's agent scale); flags override them."""
    methods: tuple[Literal["td3_her", "gcsl", "td3"], ...] = METHODS
    """The methods, run one after another, each from the run's seed."""
    arena: float = 10.0
    """Task: PointNavEnv's open arena is [-arena, arena]^2, a random target per episode."""
    max_steps: int = 50
    """Steps per episode (truncation only)."""
    success_radius: float = 0.5
    """The target counts as reached within this distance (the sparse reward and the success)."""
    total_frames: int = 24_000
    """Frames per method, a multiple of num_envs * max_steps (batches hold whole episodes)."""
    eval_every: int = 1_200
    """Evaluate every this many frames of a method (and at its end)."""
    checkpoint_every: int = 24_000
    """Write checkpoint.pt every this many frames (and at a method's end, on Ctrl-C / SIGTERM)."""
    num_envs: int = 8
    """Envs stepped as one batch."""
    warmup_frames: int = 1_200
    """Uniformly random actions for the first frames of each method, and no updates."""
    updates_per_frame: float = 0.25
    """Gradient steps per collected frame."""
    eval_episodes: int = 50
    """Deterministic evaluation episodes, on the same seeded targets and starts for every method."""
    strategy: Literal["final", "future", "episode"] = "future"
    """HER's goal strategy for td3_her."""
    her_ratio: float = 0.8
    """Fraction of each TD3+HER batch that is relabeled."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of the actor and the critic."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor (GCSL's too)."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    gamma: float = 0.98
    """Discount."""
    batch_size: int = 128
    """Transitions per update."""
    buffer_size: int = 100_000
    """Frames kept in the replay buffer."""
    exploration_sigma: float = 0.3
    """Std of the additive Gaussian action noise, as a fraction of the action half-range."""


PRESETS = {
    "default": {},
    "smoke": dict(
        total_frames=1_200,
        warmup_frames=400,
        eval_every=400,
        checkpoint_every=1_200,
        eval_episodes=20,
        num_cells=(32, 32),
        batch_size=64,
    ),
    # HER's agent (Andrychowicz et al. 2017: 3x256 nets, lr 1e-3, batch 256, gamma 0.98,
    # relabel 80%, 'future'), here 2x256 on the point task with a longer budget.
    "paper": dict(
        num_cells=(256, 256),
        batch_size=256,
        total_frames=100_000,
        checkpoint_every=100_000,
        buffer_size=1_000_000,
        eval_every=4_000,
        exploration_sigma=0.2,
    ),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return check_config(parse_preset_config(Config, PRESETS, argv))


def check_config(cfg: Config) -> Config:
    """Whole episodes per collector batch keep HER's episodes inside one batch."""
    if not cfg.methods:
        raise SystemExit("error: --methods must name at least one of " + ", ".join(METHODS))
    for name in ("num_envs", "max_steps", "eval_episodes"):
        if getattr(cfg, name) < 1:
            raise SystemExit(
                f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}"
            )
    per_batch = cfg.num_envs * cfg.max_steps
    for name in ("total_frames", "eval_every"):
        if getattr(cfg, name) % per_batch:
            raise SystemExit(
                f"error: --{name.replace('_', '-')} must be a multiple of num_envs * max_steps = "
                f"{per_batch}"
            )
    return cfg


def make_env(cfg: Config, num_envs: int) -> PointNavEnv:
    a = cfg.arena
    return PointNavEnv(
        batch_size=[num_envs],
        arena=a,
        max_steps=cfg.max_steps,
        target_low=(-a, -a),
        target_high=(a, a),
        success_radius=cfg.success_radius,
    )


def make_agent(
    cfg: Config, env: PointNavEnv, method: str, device: torch.device
) -> GoalRelabelAgent:
    return make_goal_relabel_agent(
        env.full_observation_spec,
        env.full_action_spec,
        method,
        success_radius=cfg.success_radius,
        goal_key="target",
        strategy=cfg.strategy,
        her_ratio=cfg.her_ratio,
        num_cells=cfg.num_cells,
        gamma=cfg.gamma,
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        exploration_sigma=cfg.exploration_sigma,
        batch_size=cfg.batch_size,
        buffer_size=cfg.buffer_size,
        device=device,
    )


def evaluate(actor, cfg: Config) -> dict[str, float]:
    """Deterministic episodes on the same seeded targets and starts for every method."""
    env = make_env(cfg, cfg.eval_episodes)
    env.set_seed(cfg.seed + 10_000)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(cfg.max_steps, actor, break_when_any_done=False, auto_cast_to_device=True)
    nxt = td["next"]
    return {
        "success": nxt["success"][:, -1].float().mean().item(),  # at the episode's last step
        "success_any": nxt["success"]
        .any(-2)
        .float()
        .mean()
        .item(),  # within the radius at some step
        "final_distance": (nxt["observation"][:, -1] - nxt["target"][:, -1])
        .norm(dim=-1)
        .mean()
        .item(),
    }


class Methods:
    """What the loop checkpoints: each finished method's results and networks, and the running one.

    ``results[method]`` holds a finished method's final metrics and the frames (counted over the
    methods) it started and ended at; ``running`` is the method being trained, its agent and start.
    """

    def __init__(self):
        self.results: dict[str, dict[str, float]] = {}
        self.agents: dict[str, dict] = {}
        self.running: tuple[str, GoalRelabelAgent, int] | None = None

    def state_dict(self) -> dict:
        running = None
        if self.running is not None:
            method, agent, start = self.running
            running = {"method": method, "agent": agent.state_dict(), "start": start}
        return {"results": self.results, "agents": self.agents, "running": running}

    def load_state_dict(self, state: dict) -> None:
        self.results = {k: dict(v) for k, v in state["results"].items()}
        self.agents = dict(state["agents"])
        self.running = None  # an interrupted method reruns from its start

    @property
    def end(self) -> int:
        """The frames at which the finished methods ended (where the next one starts)."""
        return max((int(r["end"]) for r in self.results.values()), default=0)


def train_method(
    method: str, cfg: Config, run: Run, methods: Methods, state: LoopState
) -> LoopState:
    """One method from the run's seed, through the training loop, from ``methods.end`` frames on."""
    start = methods.end
    torch.manual_seed(cfg.seed)
    env = make_env(cfg, cfg.num_envs)
    agent = make_agent(cfg, env, method, run.device)
    env.set_seed(cfg.seed)
    methods.running = (method, agent, start)
    collector = Collector(
        env,
        agent.policy,
        frames_per_batch=cfg.num_envs * cfg.max_steps,
        total_frames=cfg.total_frames,
        init_random_frames=cfg.warmup_frames,
        policy_device=run.device,
        env_device="cpu",
        storing_device=run.device,
        auto_register_policy_transforms=False,
    )

    def step(batch, st: LoopState) -> dict[str, float]:
        agent.extend(batch)
        frames = st.frames - start
        losses = (
            agent.update(round(batch.numel() * cfg.updates_per_frame))
            if frames >= cfg.warmup_frames
            else {}
        )
        return {
            **{f"train/{method}_{k[6:]}": v for k, v in losses.items()},
            f"train/{method}_frames": frames,
        }

    def greedy(st: LoopState) -> dict[str, float]:
        return {f"eval/{method}_{k}": v for k, v in evaluate(agent.actor, cfg).items()}

    wall = state.wall_seconds
    state = train(
        collector,
        methods,
        step,
        run=run,
        state=state,
        total_frames=start + cfg.total_frames,
        eval_every=cfg.eval_every,
        checkpoint_every=cfg.checkpoint_every,
        evaluate=greedy,
        policy=PolicyExport(
            agent.actor,
            "goal_relabel",
            dict(observation_spec=env.full_observation_spec, action_spec=env.full_action_spec,
                 method=method, success_radius=cfg.success_radius, goal_key="target",
                 num_cells=cfg.num_cells, exploration_sigma=cfg.exploration_sigma),
            dict(observation_spec=env.full_observation_spec, action_spec=env.full_action_spec),
            recipe="goal_relabel",
        ),
        desc=method,
        show=(f"eval/{method}_success",),
    )
    wall = state.wall_seconds - wall
    methods.results[method] = {
        **state.eval_metrics,
        f"{method}/frames": state.frames - start,
        f"{method}/wall_seconds": wall,
        f"{method}/frames_per_second": (state.frames - start) / max(wall, 1e-9),
        "start": start,
        "end": state.frames,
    }
    methods.agents[method] = agent.state_dict()
    methods.running = None
    run.save(methods, state.to_dict())
    return state


def main(cfg: Config) -> dict:
    cfg = check_config(cfg)
    run = Run.start("goal_relabel", cfg)
    methods = Methods()
    state = LoopState.from_dict(run.restore(methods))
    if cfg.resume and state.frames != methods.end:
        # an interrupted method reruns from its start: its rows go, the finished methods' stay
        run.log = MetricsWriter(
            run.dir, logger=cfg.logger, exp_name="goal_relabel", resume_frames=methods.end
        )
        state = LoopState(
            frames=methods.end, batches=state.batches, wall_seconds=state.wall_seconds
        )
    for method in cfg.methods:
        if method not in methods.results:
            state = train_method(method, cfg, run, methods, state)

    curves = {}
    for m in cfg.methods:
        rows = [r for r in run.log.rows if f"eval/{m}_success" in r]
        curves[LABELS[m]] = (
            [r[f"train/{m}_frames"] for r in rows],
            [r[f"eval/{m}_success"] for r in rows],
        )
    plot_curves(
        run.dir / "success_vs_frames.png",
        curves,
        ylabel="evaluation success (last step)",
        title=f"point task, sparse goal reward, seed {cfg.seed}",
    )
    summary = {"frames_per_method": cfg.total_frames, "device": str(run.device)}
    for m in cfg.methods:
        summary.update({k: v for k, v in methods.results[m].items() if k not in ("start", "end")})
    summary["wall_seconds"] = sum(summary[f"{m}/wall_seconds"] for m in cfg.methods)
    summary["frames"] = sum(summary[f"{m}/frames"] for m in cfg.methods)
    summary["frames_per_second"] = summary["frames"] / max(summary["wall_seconds"], 1e-9)
    return run.finish(summary)


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
