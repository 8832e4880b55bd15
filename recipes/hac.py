"""HAC (Hierarchical Actor-Critic) on MountainCarContinuous or the point task, with 2 or 3 levels.

    python recipes/hac.py --env mountaincar --levels 3       # the default run
    python recipes/hac.py --env point --levels 2 --eval-every 500
    python recipes/hac.py --preset smoke                     # under a minute, what CI runs
    python recipes/hac.py --preset paper                     # the paper's agent settings
    python recipes/hac.py --num-envs 8                       # 8 envs stepped as one batch
    python recipes/hac.py --out runs/x --resume              # continue a run from its checkpoint

A TorchRL collector steps the env(s) with HAC's policy; the env carries the levels' goals and
attempt counters (torchrl_hrl.hac.HACLevelEpisodes). After each batch the level episodes that ended
become hindsight transitions, and each level gets ``--updates-per-episode`` updates per HAC episode
that ended. Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt,
policy.pt and success.png into --out (default runs/hac/<timestamp>).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import torch
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, GymEnv, ObservationNorm, SerialEnv, TransformedEnv

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.experiment import parse_preset_config
from torchrl_hrl.hac import HAC, make_hac
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.saved_policy import hac_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: the paper's agent settings); flags override."""
    env: Literal["mountaincar", "point"] = "mountaincar"
    """The task: MountainCarContinuous-v0, or PointNavEnv with a random target each episode."""
    levels: int = 3
    """Levels of the hierarchy (1 to 4)."""
    horizon: int | None = None
    """H, attempts per level per goal (default, 2 / 3 levels: mountaincar 20 / 10, point 10 / 5)."""
    total_frames: int = 100_000
    """Env steps to collect in all (a resumed run counts the steps before it)."""
    eval_every: int = 4_000
    """Evaluate every this many env steps (and at the end)."""
    checkpoint_every: int = 20_000
    """Write checkpoint.pt every this many env steps (and at the end, and on Ctrl-C / SIGTERM)."""
    num_envs: int = 1
    """Envs stepped as one batch (1: one episode at a time, as in the paper)."""
    frames_per_batch: int = 50
    """Env steps per env in a collector batch (times --num-envs in all); updates follow a batch."""
    updates_per_episode: int = 40
    """Minibatch updates per level for each HAC episode that ended in the batch."""
    eval_episodes: int = 5
    """Deterministic evaluation episodes (no noise, no subgoal tests), from fixed seeded starts."""
    num_cells: tuple[int, ...] = (64, 64, 64)
    """Hidden layers of every actor and critic."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actors."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critics."""
    gamma: float = 0.98
    """Discount."""
    tau: float = 0.05
    """SoftUpdate rate of the target critics (1.0: no target network, as in the paper)."""
    batch_size: int = 256
    """Minibatch size of every update."""
    buffer_size: int = 500_000
    """Replay buffer capacity per level."""
    action_noise: float = 0.1
    """Gaussian exploration std of the primitive actions, as a fraction of the box's half-width."""
    subgoal_noise: float = 0.1
    """Gaussian exploration std of the subgoals, as a fraction of the box's half-width."""
    random_action_prob: float = 0.2
    """Probability of a uniform random action while exploring."""
    subgoal_test_prob: float = 0.3
    """lambda, the probability of testing a subgoal."""
    num_hindsight_goals: int = 3
    """Hindsight goals per level episode (HER)."""


# Observations are scaled to [-1, 1] (ObservationNorm), so goals and thresholds are in those units.
# MountainCar: end goal = position >= 0.45 (the env's own success), as |p - 0.9167| <= 0.0834 in
# scaled units; subgoals are (position, velocity). Point: end goal = the target within a box inside
# the env's success radius of 1 (0.0707 scaled per axis); subgoals are positions.
TASKS = {
    "mountaincar": dict(horizon={2: 20, 3: 10}, end_goal=(0.9167,), end_threshold=(0.0834,),
                        end_goal_dims=[0], subgoal_dims=[0, 1], subgoal_threshold=(0.05, 0.3)),
    "point": dict(horizon={2: 10, 3: 5}, end_goal=None, end_threshold=(0.0707, 0.0707),
                  end_goal_dims=[0, 1], subgoal_dims=[0, 1], subgoal_threshold=(0.05, 0.05)),
}
#: Evaluation starts: the env seeded with this plus 1000 * seed, the same at every evaluation.
EVAL_SEED_BASE = 10_000_000

PRESETS = {
    "default": {},
    "smoke": dict(env="point", levels=2, total_frames=800, eval_every=400, eval_episodes=3,
                  checkpoint_every=400, updates_per_episode=10, num_cells=(32, 32), batch_size=64),
    # The paper's agent: 3 hidden layers of 64, Adam 1e-3, no target networks (tau = 1),
    # lambda = 0.3, 40 updates of 1024 per episode (the authors' code, from memory: docs/hac.md).
    "paper": dict(num_cells=(64, 64, 64), actor_lr=1e-3, critic_lr=1e-3, tau=1.0, batch_size=1024,
                  updates_per_episode=40, subgoal_test_prob=0.3, total_frames=400_000),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    cfg = parse_preset_config(Config, PRESETS, argv)
    if cfg.levels not in (1, 2, 3, 4):
        raise SystemExit(f"error: --levels must be 1..4, got {cfg.levels}")
    for name in ("num_envs", "frames_per_batch", "eval_episodes"):
        if getattr(cfg, name) < 1:
            flag = name.replace("_", "-")
            raise SystemExit(f"error: --{flag} must be >= 1, got {getattr(cfg, name)}")
    if cfg.updates_per_episode < 0:
        raise SystemExit("error: --updates-per-episode must be >= 0, got "
                         f"{cfg.updates_per_episode}")
    if cfg.horizon is not None and cfg.horizon < 1:
        raise SystemExit(f"error: --horizon must be >= 1, got {cfg.horizon}")
    return cfg


def horizon(cfg: Config) -> int:
    return cfg.horizon or TASKS[cfg.env]["horizon"].get(cfg.levels, 10)


def make_base_env(cfg: Config, num_envs: int) -> EnvBase:
    """The task's env(s), observations scaled to [-1, 1]; the caller appends HAC's transform."""
    if cfg.env == "mountaincar":
        def one():
            return GymEnv("MountainCarContinuous-v0")

        base = one() if num_envs == 1 else SerialEnv(num_envs, one)
        norm = ObservationNorm(loc=torch.tensor([-0.3, 0.0]), scale=torch.tensor([0.9, 0.07]),
                               in_keys=["observation"], standard_normal=True)
        return TransformedEnv(base, norm)
    base = PointNavEnv(batch_size=[num_envs], max_steps=horizon(cfg) ** cfg.levels)
    norm = ObservationNorm(loc=0.0, scale=10.0, in_keys=["observation", "target"],
                           standard_normal=True)
    return TransformedEnv(base, norm)


def make_agent(cfg: Config, env: EnvBase, device: torch.device) -> HAC:
    task = TASKS[cfg.env]
    return make_hac(
        env.observation_spec, env.full_action_spec, num_levels=cfg.levels, horizon=horizon(cfg),
        end_goal_dims=task["end_goal_dims"], subgoal_dims=task["subgoal_dims"],
        end_threshold=task["end_threshold"], subgoal_threshold=task["subgoal_threshold"],
        subgoal_low=-1.0, subgoal_high=1.0, end_goal=task["end_goal"],
        end_goal_key=None if task["end_goal"] else "target", num_cells=cfg.num_cells,
        actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma, tau=cfg.tau,
        batch_size=cfg.batch_size, buffer_size=cfg.buffer_size, action_noise=cfg.action_noise,
        subgoal_noise=cfg.subgoal_noise, random_action_prob=cfg.random_action_prob,
        subgoal_test_prob=cfg.subgoal_test_prob, num_hindsight_goals=cfg.num_hindsight_goals,
        seed=cfg.seed, action_key=env.action_key, device=device,
    )


def evaluate(agent, eval_env, cfg: Config) -> dict[str, float]:
    """A deterministic HAC episode per env of ``eval_env``, from the same seeded starts each time."""
    eval_env.set_seed(EVAL_SEED_BASE + 1000 * cfg.seed)
    out = agent.evaluate(eval_env)
    return {"eval/success": out["success"].float().mean().item(),
            "eval/steps": out["steps"].float().mean().item()}

def main(cfg: Config) -> dict:
    run = Run.start("hac", cfg)
    env = make_base_env(cfg, cfg.num_envs)
    agent = make_agent(cfg, env, run.device)
    env.append_transform(agent.make_transform())
    eval_env = make_base_env(cfg, cfg.eval_episodes)
    eval_env.append_transform(agent.make_transform())
    state = LoopState.from_dict(run.restore(agent))
    env.set_seed(cfg.seed + state.frames)  # a resumed run meets new starts, not the first ones
    collector = Collector(env, agent.policy, frames_per_batch=cfg.frames_per_batch * cfg.num_envs,
                          total_frames=cfg.total_frames - state.frames, policy_device=run.device,
                          env_device="cpu", storing_device=run.device,
                          auto_register_policy_transforms=False)

    def step(batch, st: LoopState) -> dict[str, float]:
        episodes = agent.extend(batch)
        success = episodes["success"].float()
        losses = agent.update(cfg.updates_per_episode * success.numel())
        history = st.extra.setdefault("train_success", [])
        history += success.tolist()
        metrics = {"train/episodes": agent.episodes}
        if success.numel():
            metrics.update({"train/success": success.mean(),
                            "train/steps": episodes["steps"].float().mean(),
                            "train/success_last10": sum(history[-10:]) / len(history[-10:])})
        metrics.update({f"train/{k}": v for k, v in losses.items()
                        if k.endswith(("loss_value", "loss_actor"))})
        return metrics

    state = train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
                  eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda st: evaluate(agent, eval_env, cfg),
                  policy=hac_export(agent, env, recipe="hac"),
                  desc=f"hac {cfg.env} k={cfg.levels}",
                  show=("eval/success",))

    frames_eval, success_eval = run.log.series("eval/success")
    curves = {"evaluation (deterministic)": (frames_eval, success_eval),
              "training (last 10 episodes)": run.log.series("train/success_last10")}
    plot_curves(run.dir / "success.png", curves, xlabel="env steps", ylabel="success rate",
                title=f"HAC, {cfg.env}, {cfg.levels} levels, seed {cfg.seed}")
    solved = next((f for f, s in zip(frames_eval, success_eval, strict=True) if s >= 1.0), None)
    episodes_at = {r["frames"]: r["train/episodes"] for r in run.log.rows if "train/episodes" in r}
    history = state.extra.get("train_success", [])
    return run.finish({
        **state.eval_metrics, "episodes": agent.episodes, "frames": state.frames,
        "wall_seconds": state.wall_seconds, "frames_per_second": state.frames_per_second,
        "env": cfg.env, "levels": cfg.levels,
        "train/success_rate": sum(history) / max(len(history), 1),
        "first_frames_eval_success_1": solved,
        "first_episode_eval_success_1": episodes_at.get(solved) if solved is not None else None,
    })


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
