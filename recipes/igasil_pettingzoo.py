"""IGASIL and its baselines on PettingZoo tasks: the climbing and penalty games, predator-prey.

    python recipes/igasil_pettingzoo.py --env climbing                  # IGASIL, the default preset
    python recipes/igasil_pettingzoo.py --env penalty --k -100 --method iddpg
    python recipes/igasil_pettingzoo.py --env predator_prey --method maddpg
    python recipes/igasil_pettingzoo.py --preset smoke                  # seconds, what CI runs
    python recipes/igasil_pettingzoo.py --out runs/x --resume           # continue a run

Methods: ``igasil`` (independent DDPG + self-imitation of each agent's best episodes), ``iddpg``
(the same learners without imitation, IGASIL with lambda = 0), ``maddpg`` (centralised critics)
and ``iql`` (independent DQN learners). The matrix games step ``--num-envs`` games at once in the
torch twin of their PettingZoo env (``--backend pettingzoo`` steps the PettingZoo env itself
through TorchRL's PettingZooWrapper; the two give the same payoffs); predator-prey is the mpe2
scenario through PettingZooWrapper.

Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt, policy.pt and
learning_curve.png into --out (default runs/igasil_pettingzoo/<timestamp>). On the matrix games
``eval/joint_action`` is the greedy joint action (row * n + column) and ``eval/payoff`` its payoff.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs.matrix_game import matrix_payoff
from torchrl_hrl.envs.pettingzoo_envs import make_pettingzoo_env
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.igasil import SelfImitationSettings, make_igasil
from torchrl_hrl.independent_q import make_independent_q
from torchrl_hrl.multiagent_ddpg import make_multiagent_ddpg
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.saved_policy import multiagent_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train

METHODS = ("igasil", "iddpg", "maddpg", "iql")
MATRIX = ("climbing", "penalty")


@dataclass
class Config(RunConfig):
    env: Literal["climbing", "penalty", "predator_prey"] = "climbing"
    """The task."""
    method: Literal["igasil", "iddpg", "maddpg", "iql"] = "igasil"
    """The learner (see the module docstring)."""
    k: float = -100.0
    """The penalty game's miscoordination payoff (the sources: 0, -25, -50, -75, -100)."""
    episode_length: int = 1
    """Steps per episode (matrix games: stateless, 1 by default; predator-prey: 60)."""
    backend: Literal["torch", "pettingzoo"] = "torch"
    """Matrix games: the batched torch twin or the PettingZoo env through PettingZooWrapper."""
    num_envs: int = 32
    """Matrix games stepped at once (torch backend)."""
    total_frames: int = 4_800
    eval_every: int = 960
    checkpoint_every: int = 960
    frames_per_batch: int = 32
    """Frames per collector batch; the updates follow each batch."""
    updates_per_batch: int = 4
    """Gradient steps after each batch."""
    warmup_frames: int = 256
    """Frames collected before the first update."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of every network."""
    lr: float = 1e-2
    """Adam learning rate of actors and critics (Q-networks for iql)."""
    gamma: float = 0.95
    """Discount."""
    batch_size: int = 256
    """Transitions per update."""
    logit_penalty: float = 1e-3
    """DDPG actors: weight of mean(logits ** 2) in the actor loss (MADDPG's code: 1e-3)."""
    buffer_size: int = 20_000
    """Replay capacity (transitions)."""
    imitation_coef: float = 8.0
    """IGASIL's lambda once ramped (8: chosen on held-out seeds of both matrix games, docs/igasil.md)."""
    imitation_ramp_frames: int = 500
    """Frames over which lambda rises from 0."""
    curriculum_frames: int = 1_000
    """Frames over which the good pairs' weight base rises from 0.8 to 1."""
    priority_decay: float = 0.01
    """Each stored good return loses this fraction of its magnitude per batch in which an episode
    ends (inserted or not: with --rank-by capture_payoff most are not)."""
    subtrajectory_length: int = 0
    """IGASIL's sub-trajectory buffer: pieces of this many steps (0: whole episodes)."""
    reward_form: Literal["logit", "neg_log_one_minus_expert_prob", "log_expert_prob"] = "logit"
    """IGASIL's r_imit: log D - log(1 - D), the survival bonus -log(1 - D), or log D."""
    imitation_clip: float = 0.0
    """Clip r_imit to [-c, c] before lambda (0: no clipping)."""
    center_imitation: bool = False
    """Subtract each agent's mean r_imit over the replay sample (no per-step offset; not in the source)."""
    eval_episodes: int = 5
    """Greedy evaluation episodes (predator-prey)."""
    distance_shaping: float = 0.0
    """Predator-prey: weight of the shared nearest-prey distance penalty (mpe2 simple_tag's 0.1;
    the predator-prey default, since random predators never capture together)."""
    rank_by: Literal["reward", "capture_payoff"] = "reward"
    """IGASIL's good-trajectory ranking: the (shaped) reward the agents learn from, or, on
    predator-prey, the capture payoffs alone (then only episodes whose payoffs sum above 0 are
    kept, and IGASIL is plain DDPG until the predators have made such a capture)."""


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=320, eval_every=160, checkpoint_every=160, num_envs=8,
                  frames_per_batch=8, warmup_frames=32, batch_size=32, num_cells=(16,),
                  eval_episodes=1),
    "paper": dict(total_frames=20_000),
}
#: Predator-prey's own defaults (episodes of 60 steps, MADDPG's batch of 1,024; 10 updates per 100
#: frames at lr 1e-3, where MADDPG's one at 1e-2 let the greedy predators collapse onto one move;
#: IGASIL ranks its good episodes by the capture payoffs and imitates with the authors' code's
#: survival form -log(1 - D), the one variant that did not collapse: docs/igasil.md).
PREDATOR_PREY = dict(episode_length=60, total_frames=300_000, eval_every=15_000, checkpoint_every=15_000,
                     frames_per_batch=100, updates_per_batch=10, lr=1e-3, warmup_frames=6_000,
                     batch_size=1024, buffer_size=1_000_000, imitation_ramp_frames=50_000,
                     curriculum_frames=150_000, imitation_coef=1.0, distance_shaping=0.1,
                     rank_by="capture_payoff", reward_form="neg_log_one_minus_expert_prob")


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults (predator-prey has its own); other flags override them."""
    presets = PRESETS
    if "predator_prey" in argv:
        presets = {name: {**PREDATOR_PREY, **values} if name != "smoke" else
                   {**PREDATOR_PREY, **values, "frames_per_batch": 60, "batch_size": 32,
                    "warmup_frames": 60, "total_frames": 240, "eval_every": 120,
                    "checkpoint_every": 120}
                   for name, values in PRESETS.items()}
    cfg = parse_preset_config(Config, presets, argv)
    for name in ("num_envs", "frames_per_batch", "updates_per_batch", "episode_length",
                 "eval_episodes", "batch_size", "buffer_size"):
        if getattr(cfg, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    if cfg.rank_by == "capture_payoff" and cfg.env != "predator_prey":
        raise SystemExit(f"error: --rank-by capture_payoff is predator-prey's, not {cfg.env}'s")
    if cfg.env in MATRIX and cfg.backend == "torch" and cfg.frames_per_batch % cfg.num_envs:
        raise SystemExit(f"error: --frames-per-batch must be a multiple of --num-envs "
                         f"({cfg.num_envs}), got {cfg.frames_per_batch}")
    return cfg


def make_env(cfg: Config) -> EnvBase:
    kwargs = {"k": cfg.k} if cfg.env == "penalty" else {}
    if cfg.env in MATRIX:
        kwargs["episode_length"] = cfg.episode_length
        batched = cfg.num_envs if cfg.backend == "torch" else None
        return make_pettingzoo_env(cfg.env, batched=batched, seed=cfg.seed, **kwargs)
    return make_pettingzoo_env(cfg.env, seed=cfg.seed, max_cycles=cfg.episode_length,
                               distance_shaping=cfg.distance_shaping)


def the_group(env: EnvBase) -> str:
    """The env's one learning group (``"agent"`` in the matrix games, ``"predator"``)."""
    groups = list(env.group_map)
    if len(groups) != 1:
        raise SystemExit(f"error: this recipe trains one agent group, the env has {groups}")
    return groups[0]


def make_agent(cfg: Config, env: EnvBase, device):
    specs = (env.full_observation_spec, env.full_action_spec)
    group = the_group(env)
    common = dict(group=group, num_cells=cfg.num_cells, gamma=cfg.gamma,
                  batch_size=cfg.batch_size, buffer_size=cfg.buffer_size, device=device)
    if cfg.method == "iql":
        return make_independent_q(*specs, lr=cfg.lr, anneal_frames=cfg.total_frames // 2,
                                  eps_end=0.05, **common)
    ddpg = make_multiagent_ddpg(*specs, centralised_critic=cfg.method == "maddpg",
                                actor_lr=cfg.lr, critic_lr=cfg.lr,
                                logit_penalty=cfg.logit_penalty, **common)
    if cfg.method != "igasil":
        return ddpg
    settings = SelfImitationSettings(
        imitation_coef=cfg.imitation_coef, imitation_ramp_frames=cfg.imitation_ramp_frames,
        curriculum_frames=cfg.curriculum_frames, priority_decay=cfg.priority_decay,
        subtrajectory_length=cfg.subtrajectory_length or None, reward_form=cfg.reward_form,
        clip=(-cfg.imitation_clip, cfg.imitation_clip) if cfg.imitation_clip > 0 else None,
        center=cfg.center_imitation,
        **({"rank_key": (group, "info", "capture_payoff"), "min_return": 0.0}
           if cfg.rank_by == "capture_payoff" else {}))
    return make_igasil(ddpg, max_episode_length=cfg.episode_length, settings=settings)


def make_step(agent, cfg: Config, group: str):
    def step(batch, state: LoopState) -> dict[str, float]:
        agent.extend(batch)
        metrics = {"train/reward": batch.get(("next", group, "reward")).float().mean().item()}
        if state.frames >= cfg.warmup_frames:
            for _ in range(cfg.updates_per_batch):
                losses = agent.update()
            metrics.update({f"train/{k}": v for k, v in losses.items()})
        return metrics

    return step


@torch.no_grad()
def evaluate_matrix(agent, cfg: Config, group: str, n_agents: int, obs_dim: int
                    ) -> dict[str, float]:
    """The greedy joint action of the stateless game and its payoff."""
    payoff = torch.tensor(matrix_payoff(cfg.env, **({"k": cfg.k} if cfg.env == "penalty" else {})),
                          dtype=torch.float32)
    td = TensorDict({(group, "observation"): torch.ones(1, n_agents, obs_dim)}, [1])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        action = agent.policy(td).get((group, "action")).argmax(-1)[0]
    a, b = action.tolist()
    n = payoff.shape[0]
    return {"eval/joint_action": float(a * n + b), "eval/payoff": payoff[a, b].item(),
            "eval/optimal": float(payoff[a, b].item() == payoff.max().item())}


@torch.no_grad()
def evaluate_episodes(agent, cfg: Config, group: str) -> dict[str, float]:
    """Greedy episodes on a fresh env: the mean capture return (the payoffs alone, without the
    distance shaping), joint captures per episode and the share of them worth 11 (the env's
    capture table, ``info/captures``, at each episode's end)."""
    env = make_env(cfg)
    env.set_seed(cfg.seed + 10_000)
    returns, tables = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(cfg.eval_episodes):
            rollout = env.rollout(10_000, agent.policy, break_when_any_done=True)
            returns.append(rollout.get(("next", group, "info", "capture_payoff"))[:, 0].sum().item())
            tables.append(rollout.get(("next", group, "info", "captures"))[-1, 0])
    env.close()
    table = torch.stack(tables).sum(0)
    return {"eval/return": sum(returns) / len(returns),
            "eval/captures": table.sum().item() / len(returns),
            "eval/share_11": (table[0, 0] / table.sum().clamp_min(1)).item()}


def evaluate(agent, cfg: Config) -> dict[str, float]:
    """The task's deterministic evaluation of ``agent.policy`` (what evaluate.py runs too)."""
    env = make_env(cfg)
    group = the_group(env)
    if cfg.env in MATRIX:
        n_agents, obs_dim = env.full_observation_spec[group, "observation"].shape[-2:]
        return evaluate_matrix(agent, cfg, group, n_agents, obs_dim)
    env.close()
    return evaluate_episodes(agent, cfg, group)


def main(cfg: Config) -> dict:
    run = Run.start("igasil_pettingzoo", cfg)
    env = make_env(cfg)
    group = the_group(env)
    agent = make_agent(cfg, env, run.device)
    state = LoopState.from_dict(run.restore(agent))
    show = ("eval/payoff",) if cfg.env in MATRIX else ("eval/return", "eval/share_11")
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch,
                          total_frames=cfg.total_frames - state.frames, policy_device=run.device,
                          env_device="cpu", storing_device=run.device,
                          auto_register_policy_transforms=False)
    collector.set_seed(cfg.seed + state.frames)
    state = train(collector, agent, make_step(agent, cfg, group), run=run, state=state,
                  total_frames=cfg.total_frames, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda _state: evaluate(agent, cfg),
                  policy=multiagent_export(agent, env, num_cells=cfg.num_cells,
                                           recipe="igasil_pettingzoo"),
                  desc=f"{cfg.method} {cfg.env}", show=show)
    key = show[0]
    plot_curves(run.dir / "learning_curve.png", {cfg.method: run.log.series(key)}, ylabel=key,
                title=f"{cfg.method} on {cfg.env} (seed {cfg.seed})")
    summary = {"frames": state.frames, "wall_seconds": state.wall_seconds, **state.eval_metrics}
    run.finish(summary)
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
