"""QPD, COMA, QMIX, VDN and independent Q-learning on cooperative PettingZoo tasks.

    python recipes/qpd_pettingzoo.py --env spread --method qmix          # the default preset
    python recipes/qpd_pettingzoo.py --env speaker_listener --method coma
    python recipes/qpd_pettingzoo.py --preset smoke                      # seconds, what CI runs
    python recipes/qpd_pettingzoo.py --preset paper --method vdn         # EPyMARL's MPE budget
    python recipes/qpd_pettingzoo.py --out runs/x --resume               # continue a run

Tasks (``torchrl_hrl.envs.cooperative``): ``spread`` (mpe2 simple_spread, 3 agents, team reward),
``speaker_listener`` (two one-agent groups of different sizes) and ``pursuit`` (SISL, 8
pursuers). Every env frame is one joint step of ``--num-envs`` copies stepped in a SerialEnv.

Methods: ``qpd`` (``torchrl_hrl.qpd.make_qpd``: a multi-channel critic decomposed by path
integrated gradients; several groups natively), ``coma`` (``torchrl_hrl.coma.make_coma``,
on-policy: one update per collector batch), ``qmix`` / ``vdn``
(``torchrl_hrl.value_decomposition.make_value_decomposition`` over TorchRL's QMixerLoss) and
``iql`` (``torchrl_hrl.independent_q.make_independent_q``, one learner per group). QMIX, VDN and
COMA read one agent group: on a task with several they merge the groups into one padded group
(observations zero-padded with a group id appended, actions over the largest action set with a
mask of the actions each agent has); independent learners need no merge.

Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt, policy.pt (the
acting policy, self-describing: ``python recipes/evaluate.py RUN_DIR`` reloads and evaluates it)
and learning_curve.png (``eval/return``: the mean team return of ``--eval-episodes`` greedy
episodes) into --out (default runs/qpd_pettingzoo/<timestamp>); for qpd also credit.png, one
greedy episode's per-agent attributed values over time.
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.coma import make_coma
from torchrl_hrl.envs.cooperative import make_cooperative_env
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.independent_q import IndependentQ, make_independent_q
from torchrl_hrl.plotting import _pyplot, plot_curves
from torchrl_hrl.saved_policy import cooperative_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train
from torchrl_hrl.value_decomposition import make_value_decomposition

METHODS = ("qpd", "coma", "qmix", "vdn", "iql")
TASKS = ("spread", "speaker_listener", "pursuit")
#: Each task's own episode length (what --max-cycles 0 keeps).
EPISODE_LENGTH = {"spread": 25, "speaker_listener": 25, "pursuit": 500}


@dataclass
class Config(RunConfig):
    env: Literal["spread", "speaker_listener", "pursuit"] = "spread"
    """The cooperative task."""
    method: Literal["qpd", "coma", "qmix", "vdn", "iql"] = "qmix"
    """The learner (see the module docstring)."""
    max_cycles: int = 0
    """Steps per episode (0: the task's own: 25 for the mpe2 tasks, 500 for pursuit)."""
    num_envs: int = 4
    """Env copies stepped together (a SerialEnv)."""
    total_frames: int = 150_000
    eval_every: int = 10_000
    checkpoint_every: int = 10_000
    frames_per_batch: int = 100
    """Frames per collector batch (a multiple of --num-envs); updates follow each batch."""
    updates_per_batch: int = 4
    """Gradient steps after each batch (off-policy methods; COMA takes one per batch)."""
    warmup_frames: int = 1_000
    """Frames collected before the first off-policy update."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of the agents' networks."""
    lr: float = 5e-4
    """Adam learning rate of every network."""
    gamma: float = 0.99
    """Discount."""
    batch_size: int = 32
    """Transitions per update of QMIX, VDN and IQL."""
    episodes_per_update: int = 32
    """Episodes per QPD update (QPD samples whole episodes)."""
    window: int = 12
    """QPD: observations in each agent's window (the authors: 12)."""
    qpd_end: Literal["anchored", "origin", "last_step"] = "anchored"
    """QPD: where each episode's integration path ends (torchrl_hrl.objectives.qpd.QPDLoss)."""
    qpd_horizon: int = 0
    """QPD: the agents regress on this many segments of credit plus their own value there (0: the whole path, the paper)."""
    qpd_critic_interactions: bool = False
    """QPD: the critic's encoders also read each agent's action x observation products (not in the paper)."""
    qpd_terminal_at_end: bool = False
    """QPD: no bootstrap past any episode end, the time limit's included (the authors' SMAC code)."""
    buffer_size: int = 50_000
    """Replay capacity (transitions)."""
    target_update_interval: int = 0
    """QMIX/VDN: copy the target networks every this many updates (0: soft updates, tau 0.01)."""
    anneal_frames: int = 50_000
    """Frames over which ε (COMA: the policy's floor) anneals."""
    eval_episodes: int = 10
    """Greedy evaluation episodes."""


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=200, eval_every=100, checkpoint_every=100, num_envs=2,
                  frames_per_batch=50, warmup_frames=50, batch_size=16, buffer_size=1_000,
                  num_cells=(16,), anneal_frames=200, eval_episodes=1, updates_per_batch=1,
                  episodes_per_update=2, window=4),
    # EPyMARL's MPE budget: 2M env steps, evaluated every 50k on 100 episodes; 128 hidden units.
    "paper": dict(total_frames=2_000_000, eval_every=50_000, checkpoint_every=50_000,
                  num_cells=(128, 128), anneal_frames=200_000, buffer_size=200_000,
                  eval_episodes=100),
}


def parse_config(argv: list[str]) -> Config:
    cfg = parse_preset_config(Config, PRESETS, argv)
    for name in ("num_envs", "frames_per_batch", "updates_per_batch", "eval_episodes",
                 "batch_size", "buffer_size", "anneal_frames", "episodes_per_update", "window"):
        if getattr(cfg, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1, "
                             f"got {getattr(cfg, name)}")
    if cfg.target_update_interval < 0:
        raise SystemExit(f"error: --target-update-interval must be >= 0 (0: soft updates), got "
                         f"{cfg.target_update_interval}")
    if cfg.qpd_horizon < 0:
        raise SystemExit(f"error: --qpd-horizon must be >= 0 (0: the whole path), got {cfg.qpd_horizon}")
    if cfg.max_cycles < 0:
        raise SystemExit(f"error: --max-cycles must be >= 0 (0: the task's own), got {cfg.max_cycles}")
    if cfg.frames_per_batch % cfg.num_envs:
        raise SystemExit(f"error: --frames-per-batch must be a multiple of --num-envs "
                         f"({cfg.num_envs}), got {cfg.frames_per_batch}")
    if cfg.method == "qpd" and importlib.util.find_spec("torchrl_hrl.qpd") is None:
        raise SystemExit("error: --method qpd needs torchrl_hrl.qpd, which this install lacks")
    return cfg


def agent_groups(env: EnvBase) -> list[str]:
    """The env's agent groups, in its action spec's order."""
    return [k for k, v in env.full_action_spec.items() if isinstance(v, Composite)]


def make_env(cfg: Config, agent=None, *, num_envs: int | None = None, seed: int | None = None):
    """The task (``num_envs`` copies), with the transforms the agent's acting needs (QPD's
    observation window)."""
    kwargs = {"max_cycles": cfg.max_cycles} if cfg.max_cycles else {}
    env = make_cooperative_env(cfg.env, num_envs=num_envs or cfg.num_envs,
                               seed=cfg.seed if seed is None else seed, **kwargs)
    if agent is not None and hasattr(agent, "make_transforms"):
        env.append_transform(agent.make_transforms())
    return env


@dataclass
class IndependentGroups:
    """One independent Q-learner per agent group; ``policy`` runs them all."""

    learners: dict[str, IndependentQ]
    policy: TensorDictSequential

    def extend(self, frames: TensorDictBase) -> int:
        return [learner.extend(frames) for learner in self.learners.values()][0]

    def update(self) -> dict[str, float]:
        out = {}
        for group, learner in self.learners.items():
            prefix = "" if len(self.learners) == 1 else f"{group}_"
            out.update({f"{prefix}{k}": v for k, v in learner.update().items()})
        return out

    def state_dict(self) -> dict:
        return {group: learner.state_dict() for group, learner in self.learners.items()}

    def load_state_dict(self, state: dict) -> None:
        for group, learner in self.learners.items():
            learner.load_state_dict(state[group])


def make_agent(cfg: Config, env: EnvBase, device):
    specs = (env.full_observation_spec, env.full_action_spec)
    groups = agent_groups(env)
    if cfg.method == "qpd":
        from torchrl_hrl.qpd import make_qpd

        length = cfg.max_cycles or EPISODE_LENGTH[cfg.env]
        return make_qpd(*specs, groups=groups, window=cfg.window, hidden_size=cfg.num_cells[0],
                        critic_cells=cfg.num_cells[0], gamma=cfg.gamma, end=cfg.qpd_end,
                        terminal_at_episode_end=cfg.qpd_terminal_at_end,
                        horizon=cfg.qpd_horizon or None,
                        critic_interactions=cfg.qpd_critic_interactions,
                        agent_lr=cfg.lr,
                        critic_lr=cfg.lr, batch_size=cfg.episodes_per_update,
                        buffer_size=max(cfg.buffer_size // length, cfg.episodes_per_update),
                        max_episode_length=length, anneal_frames=cfg.anneal_frames,
                        device=device)
    if cfg.method == "coma":
        return make_coma(*specs, groups=groups, actor_cells=cfg.num_cells, actor_lr=cfg.lr,
                         critic_lr=cfg.lr, gamma=cfg.gamma, anneal_frames=cfg.anneal_frames,
                         device=device)
    common = dict(num_cells=cfg.num_cells, lr=cfg.lr, gamma=cfg.gamma, batch_size=cfg.batch_size,
                  buffer_size=cfg.buffer_size, anneal_frames=cfg.anneal_frames, eps_end=0.05,
                  device=device)
    if cfg.method == "iql":
        learners = {g: make_independent_q(*specs, group=g, share_params=True, **common)
                    for g in groups}
        policy = TensorDictSequential(*(learner.policy for learner in learners.values()))
        return IndependentGroups(learners, policy)
    return make_value_decomposition(*specs, groups=groups, mixer=cfg.method,
                                    target_update_interval=cfg.target_update_interval or None,
                                    **common)


def make_step(agent, cfg: Config):
    def step(batch, state: LoopState) -> dict[str, float]:
        metrics = {"train/reward": batch.get(("next", "reward")).float().mean().item()}
        if cfg.method == "coma":
            # COMA's loss wants time last: one env gives [T], a batched env [n_envs, T].
            losses = agent.update(batch if batch.batch_dims == 2 else batch.unsqueeze(0))
        else:
            agent.extend(batch)
            losses = {}
            if state.frames >= cfg.warmup_frames:
                for _ in range(cfg.updates_per_batch):
                    losses = agent.update()
        metrics.update({f"train/{k}": v for k, v in losses.items()})
        return metrics

    return step


@torch.no_grad()
def greedy_episodes(agent, cfg: Config, episodes: int) -> list[TensorDictBase]:
    """``episodes`` deterministic episodes on a fresh env seeded apart from training."""
    env = make_env(cfg, agent, num_envs=1, seed=cfg.seed + 10_000)
    out = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            out.append(env.rollout(100_000, agent.policy, break_when_any_done=True))
    env.close()
    return out


def evaluate(agent, cfg: Config) -> dict[str, float]:
    """The mean team return of ``cfg.eval_episodes`` greedy episodes."""
    returns = [ep.get(("next", "reward")).sum().item()
               for ep in greedy_episodes(agent, cfg, cfg.eval_episodes)]
    return {"eval/return": sum(returns) / len(returns)}


def plot_credit(path, agent, cfg: Config) -> None:
    """One greedy episode's per-agent attributed values ``Q_i(t)`` (QPD's decomposition)."""
    episode = greedy_episodes(agent, cfg, 1)[0].unsqueeze(0)
    episode.set(("collector", "mask"), torch.ones(episode.batch_size, dtype=torch.bool))
    credit = agent.loss.decompose(episode)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for group in agent_groups(make_env(cfg, num_envs=1)):
        values = credit.get((group, "attributed_value"))[0]
        for i in range(values.shape[-1]):
            ax.plot(values[:, i].tolist(), label=f"{group} {i}")
    gap = (credit.get("q_tot") - credit.get("q_tot_end"))[0]
    ax.plot(gap.tolist(), "k--", label="Q_tot(x_t) - Q_tot(path end)")
    ax.set_xlabel("step t")
    ax.set_ylabel("attributed Q_i(t)")
    ax.set_title(f"QPD credit on {cfg.env}, one greedy episode (seed {cfg.seed})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(cfg: Config) -> dict:
    run = Run.start("qpd_pettingzoo", cfg)
    base = make_env(cfg, num_envs=1)
    agent = make_agent(cfg, base, run.device)
    export = cooperative_export(agent.learners if isinstance(agent, IndependentGroups) else agent,
                                base, recipe="qpd_pettingzoo")
    base.close()
    env = make_env(cfg, agent)
    state = LoopState.from_dict(run.restore(agent))
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - state.frames, policy_device=run.device,
                          env_device="cpu", storing_device=run.device,
                          auto_register_policy_transforms=False)
    collector.set_seed(cfg.seed + state.frames)
    state = train(collector, agent, make_step(agent, cfg), run=run, state=state,
                  total_frames=cfg.total_frames, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda _state: evaluate(agent, cfg), policy=export,
                  desc=f"{cfg.method} {cfg.env}", show=("eval/return",))
    plot_curves(run.dir / "learning_curve.png", {cfg.method: run.log.series("eval/return")},
                ylabel="eval/return", title=f"{cfg.method} on {cfg.env} (seed {cfg.seed})")
    if cfg.method == "qpd":
        plot_credit(run.dir / "credit.png", agent, cfg)
    summary = {"frames": state.frames, "wall_seconds": state.wall_seconds,
               "frames_per_second": state.frames_per_second, **state.eval_metrics}
    run.finish(summary)
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
