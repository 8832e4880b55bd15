"""PPO, PPO + GASIL and GAIL on delayed-reward MuJoCo (HalfCheetah-v5, Hopper-v5).

    python recipes/gasil_mujoco.py --env halfcheetah --method ppo   # PPO on delayed HalfCheetah
    python recipes/gasil_mujoco.py --env hopper --method gasil      # PPO + GASIL on delayed Hopper
    python recipes/gasil_mujoco.py --preset smoke                   # under a minute, what CI runs
    python recipes/gasil_mujoco.py --preset paper --seed 1          # 1M frames, the source's budget
    python recipes/gasil_mujoco.py --method gail --demos runs/x/demos.pt   # GAIL from a policy
    python recipes/gasil_mujoco.py --out runs/x --resume            # continue a run
    python recipes/gasil_mujoco.py --device cuda                    # networks, batches on the GPU

The reward is delayed (DelayedReward, k = 20): paid every 20 steps and at the episode's end.
``--method`` picks what is built: PPO alone, or PPO composed with the imitation reward of GASIL
(the top-K good-trajectory buffer) or of GAIL (fixed expert pairs). Every ppo / gasil run saves
deterministic episodes of its final policy to demos.pt, the demonstrations a gail run imitates.
Writes config.json, metrics.csv (a row per batch), summary.json, checkpoint.pt, policy.pt,
demos.pt and learning_curve.png into --out (default runs/gasil_mujoco/<timestamp>).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import (
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs.delayed_mujoco import make_delayed_mujoco_env, observation_norm_state
from torchrl_hrl.experiment import parse_preset_config, save_checkpoint
from torchrl_hrl.gasil import DiscriminatorSettings, ImitationPPO, make_gail, make_gasil
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.ppo import PPO, make_ppo, ppo_update
from torchrl_hrl.saved_policy import ppo_export
from torchrl_hrl.training import LoopState, Run, RunConfig, train

ENVS = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5"}


@dataclass
class Config(RunConfig):
    preset: Literal["default", "smoke", "paper"] = "default"
    """Named defaults (smoke: under a minute; paper: the source's 1M frames); flags override."""
    env: Literal["halfcheetah", "hopper"] = "halfcheetah"
    """The MuJoCo task."""
    method: Literal["ppo", "gasil", "gail"] = "gasil"
    """PPO alone, PPO + GASIL's self-imitation reward, or GAIL's imitation of --demos."""
    delay: int = 20
    """The reward is released every this many steps and at the episode's end."""
    max_episode_steps: int = 1000
    """Episode time limit."""
    demos: str | None = None
    """gail: a demos.pt written by a ppo / gasil run."""
    demo_episodes: int = 4
    """Deterministic episodes of the final policy saved to demos.pt."""
    total_frames: int = 200_000
    """Env frames to collect in all (a resumed run counts the frames before it)."""
    num_envs: int = 8
    """Envs stepped together in one process (SerialEnv): one policy call per step for all."""
    frames_per_batch: int = 2048
    """Frames per collector batch (all envs together); one PPO update follows each."""
    eval_every: int = 20_480
    """Evaluate every this many frames (and at the end)."""
    eval_episodes: int = 3
    """Deterministic evaluation episodes."""
    checkpoint_every: int = 51_200
    """Write checkpoint.pt every this many frames (and at the end, and on Ctrl-C / SIGTERM)."""
    obs_norm_steps: int = 2_000
    """Random steps for the observation normaliser's statistics."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of the actor and the critic."""
    lr: float = 3e-4
    """Adam learning rate of PPO."""
    gamma: float = 0.99
    """Discount."""
    lmbda: float = 0.95
    """GAE's lambda."""
    clip_epsilon: float = 0.2
    """PPO's ratio clip."""
    critic_coeff: float = 0.5
    """Weight of the critic loss."""
    entropy_coeff: float = 0.0
    """Weight of the entropy bonus (0: none)."""
    epochs: int = 10
    """PPO epochs per batch."""
    minibatch_size: int = 256
    """Frames per PPO minibatch: 80 Adam steps per 2048 frames (common MuJoCo settings: 64)."""
    reward_scale: float = 0.1
    """PPO's reward is this times the env reward (plus the imitation reward)."""
    alpha: float = 0.5
    """gasil / gail: the weight of the imitation reward."""
    form: Literal[
        "neg_log_policy_prob", "neg_log_one_minus_expert_prob", "log_expert_prob", "logit"
    ] = "neg_log_policy_prob"
    """The imitation reward: -log D_p (GASIL, >= 0), logit (IGASIL, 0 at D = 0.5) or
    log_expert_prob (<= 0); see docs/gasil.md."""
    center_imitation: bool = False
    """Subtract the imitation reward's batch mean: no survival bonus (or early-end reward)."""
    imitation_start_frames: int = 0
    """gasil: frames of PPO on the env reward alone before the imitation reward is switched on (the
    buffer and the discriminator learn from the start)."""
    alpha_final: float | None = None
    """gasil: anneal alpha linearly from --alpha to this over --total-frames (None: constant)."""
    buffer_episodes: int = 10
    """gasil: K, the good trajectories kept."""
    return_decay: float = 1.0
    """gasil: the stored returns decay by this factor per batch (1: no decay)."""
    disc_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of the discriminator."""
    disc_lr: float = 3e-4
    """Adam learning rate of the discriminator."""
    disc_updates: int = 20
    """Discriminator minibatch steps per batch."""
    disc_batch_size: int = 256
    """Pairs per side per discriminator minibatch."""
    grad_penalty: bool = False
    """GAILLoss's gradient penalty on the discriminator."""
    gp_lambda: float = 10.0
    """Its weight."""

    def check(self) -> None:
        super().check()
        start = self.imitation_start_frames
        if start < 0 or (start and self.method != "gasil"):
            raise SystemExit("--imitation-start-frames takes a count >= 0 and only with --method "
                             "gasil (gail has no env reward to learn from meanwhile)")
        if self.alpha_final is not None and self.method != "gasil":
            raise SystemExit("--alpha-final anneals GASIL's imitation weight: only with "
                             "--method gasil")


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=3072, frames_per_batch=1024, num_envs=4, max_episode_steps=200,
                  eval_every=1024, eval_episodes=1, checkpoint_every=1024, obs_norm_steps=200,
                  num_cells=(32, 32), disc_cells=(32, 32), epochs=2, minibatch_size=256,
                  disc_updates=4, demo_episodes=1),
    # The source's budget (1M frames per run); the agent is the same as the default one.
    "paper": dict(total_frames=1_000_000, eval_every=51_200, checkpoint_every=102_400,
                  eval_episodes=5),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv)


def make_env(cfg: Config, norm_state: dict | None = None, num_envs: int = 1) -> TransformedEnv:
    """Delayed-reward gymnasium env(s); the observation normaliser gets ``norm_state`` or new stats.

    ``num_envs > 1`` steps that many copies in one process (SerialEnv): the policy runs once per
    step for all of them, which is what makes collection fast on a small CPU.
    """
    return make_delayed_mujoco_env(ENVS[cfg.env], delay=cfg.delay,
                                   max_episode_steps=cfg.max_episode_steps, num_envs=num_envs,
                                   norm_state=norm_state, norm_seed=cfg.seed + 20_000,
                                   norm_steps=cfg.obs_norm_steps)



@dataclass
class Checkpointed:
    """What checkpoint.pt holds: the agent and the observation normaliser it was trained with."""

    agent: PPO | ImitationPPO
    env: TransformedEnv

    def state_dict(self) -> dict:
        return {"agent": self.agent.state_dict(), "norm": observation_norm_state(self.env)}

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        norm = self.env.transform[-1]
        norm.loc, norm.scale = state["norm"]["loc"].clone(), state["norm"]["scale"].clone()


@torch.no_grad()
def rollout_episodes(env, actor, n: int, max_steps: int) -> list:
    """``n`` deterministic episodes, one after the other, on the CPU (wherever the actor is)."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return [env.rollout(max_steps, actor, break_when_any_done=True,
                            auto_cast_to_device=True).cpu() for _ in range(n)]


def evaluate(env, actor, cfg: Config) -> dict[str, float]:
    eps = rollout_episodes(env, actor, cfg.eval_episodes, cfg.max_episode_steps)
    returns = torch.stack([ep["next", "undelayed_reward"].sum() for ep in eps])
    return {"eval/return": returns.mean().item(),
            "eval/return_std": returns.std(unbiased=False).item(),
            "eval/episode_length": float(sum(ep.shape[0] for ep in eps)) / len(eps)}


def make_agent(cfg: Config, env, demos: dict | None, device: torch.device) -> PPO | ImitationPPO:
    """``--method`` picks the composition: PPO alone, or PPO + GASIL's or GAIL's imitation."""
    specs = (env.observation_spec, env.full_action_spec)
    ppo = make_ppo(*specs, num_cells=cfg.num_cells, lr=cfg.lr, gamma=cfg.gamma, lmbda=cfg.lmbda,
                   clip_epsilon=cfg.clip_epsilon, critic_coeff=cfg.critic_coeff,
                   entropy_coeff=cfg.entropy_coeff, reward_scale=cfg.reward_scale,
                   action_key=env.action_key, reward_key=env.reward_key, device=device)
    if cfg.method == "ppo":
        return ppo
    disc = DiscriminatorSettings(num_cells=cfg.disc_cells, lr=cfg.disc_lr,
                                 num_updates=cfg.disc_updates, batch_size=cfg.disc_batch_size,
                                 use_grad_penalty=cfg.grad_penalty, gp_lambda=cfg.gp_lambda)
    imitation = dict(alpha=cfg.alpha, form=cfg.form, center=cfg.center_imitation,
                     discriminator=disc)
    if cfg.method == "gasil":
        return make_gasil(ppo, *specs, capacity=cfg.buffer_episodes,
                          max_episode_length=cfg.max_episode_steps, return_decay=cfg.return_decay,
                          **imitation)
    pairs = TensorDict(observation=demos["observation"], action=demos["action"],
                       batch_size=demos["observation"].shape[:1])
    return make_gail(ppo, *specs, pairs, **imitation)


def annealed_alpha(cfg: Config, frames: int) -> float:
    """``--alpha`` at frame 0, ``--alpha-final`` at ``--total-frames``, linear in between."""
    t = min(frames / cfg.total_frames, 1.0)
    return cfg.alpha + (cfg.alpha_final - cfg.alpha) * t


def load_demos(cfg: Config) -> dict | None:
    if cfg.method != "gail":
        return None
    if cfg.demos is None:
        raise SystemExit("--method gail needs --demos PATH (a demos.pt written by a ppo or gasil "
                         "run)")
    demos = torch.load(cfg.demos, weights_only=True)
    if demos["env"] != cfg.env:
        raise SystemExit(f"--demos were recorded on {demos['env']!r}, this run is on {cfg.env!r}")
    return demos


def main(cfg: Config) -> dict:
    demos = load_demos(cfg)  # before the run folder is made: a bad --demos changes nothing
    run = Run.start("gasil_mujoco", cfg)
    saved = run.resume_state["agent"]["norm"] if run.resume_state is not None else None
    env = make_env(cfg, demos["norm"] if demos else saved, num_envs=cfg.num_envs)
    eval_env = make_env(cfg, observation_norm_state(env))  # one env, the training env's normaliser
    agent = make_agent(cfg, env, demos, run.device)
    ppo, imitation = (agent, None) if isinstance(agent, PPO) else (agent.ppo, agent.imitation)
    state = LoopState.from_dict(run.restore(Checkpointed(agent, env)))
    if imitation is not None:  # the envs restart: unfinished episode tails cannot continue
        imitation.demonstrations.clear_pending()
    env.set_seed(cfg.seed + state.frames)
    eval_env.set_seed(cfg.seed + 10_000)
    collector = Collector(env, ppo.actor, frames_per_batch=cfg.frames_per_batch,
                          total_frames=max(cfg.total_frames - state.frames, 1),
                          auto_register_policy_transforms=False, policy_device=run.device,
                          storing_device=run.device)
    train_returns: list[float] = []

    def step(batch, st: LoopState) -> dict[str, float]:
        nonlocal train_returns
        done = batch["next", "done"].squeeze(-1)
        train_returns = batch["next", "episode_reward"][done].flatten().tolist() or train_returns
        metrics: dict[str, float] = {}
        if imitation is None:
            ppo.scale_reward(batch)
        else:
            metrics.update(imitation.update(batch))
            if cfg.alpha_final is not None:  # the weight of this batch's imitation reward
                imitation.reward.coef = annealed_alpha(cfg, st.frames)
                metrics["train/alpha"] = imitation.reward.coef
            imitate = st.frames - batch.numel() >= cfg.imitation_start_frames
            imitation.shape_reward(batch, imitate=imitate)
        metrics.update(ppo_update(ppo, batch, epochs=cfg.epochs, minibatch_size=cfg.minibatch_size))
        if imitation is not None:
            metrics["train/imitation_reward"] = batch["next", "imitation_reward"].mean().item()
        if cfg.method == "gasil":
            rets = imitation.demonstrations.returns()
            metrics["train/buffer_best_return"] = rets[0] if rets else float("nan")
            metrics["train/buffer_worst_return"] = rets[-1] if rets else float("nan")
        metrics["train/episode_return"] = (sum(train_returns) / len(train_returns) if train_returns
                                           else float("nan"))
        return metrics

    state = train(collector, Checkpointed(agent, env), step, run=run, state=state,
                  total_frames=cfg.total_frames, eval_every=cfg.eval_every,
                  checkpoint_every=cfg.checkpoint_every,
                  evaluate=lambda st: evaluate(eval_env, ppo.actor, cfg),
                  policy=ppo_export(ppo.actor, env, num_cells=cfg.num_cells,
                                    action_key=env.action_key, recipe="gasil_mujoco"),
                  desc=f"{cfg.method} {cfg.env}", show=("eval/return",))

    if cfg.method != "gail":  # the demonstrations a gail run imitates
        eps = rollout_episodes(eval_env, ppo.actor, cfg.demo_episodes, cfg.max_episode_steps)
        save_checkpoint(run.dir / "demos.pt", {
            "observation": torch.cat([ep["observation"] for ep in eps]),
            "action": torch.cat([ep["action"] for ep in eps]),
            "returns": torch.stack([ep["next", "undelayed_reward"].sum() for ep in eps]),
            "norm": observation_norm_state(env), "env": cfg.env, "method": cfg.method, "seed": cfg.seed})
    plot_curves(run.dir / "learning_curve.png",
                {cfg.method.upper(): run.log.series("eval/return")},
                ylabel="evaluation return (undelayed)",
                title=f"{cfg.method} on delayed {ENVS[cfg.env]}, seed {cfg.seed}")
    return run.finish({**state.eval_metrics, "frames": state.frames,
                       "wall_seconds": state.wall_seconds,
                       "frames_per_second": state.frames_per_second, "env": cfg.env,
                       "method": cfg.method})


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
