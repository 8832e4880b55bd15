"""PPO, PPO + GASIL and GAIL on delayed-reward MuJoCo (HalfCheetah-v5, Hopper-v5).

    python recipes/gasil_mujoco.py --env halfcheetah --method ppo      # PPO on delayed HalfCheetah
    python recipes/gasil_mujoco.py --env hopper --method gasil         # PPO + GASIL on delayed Hopper
    python recipes/gasil_mujoco.py --preset smoke                      # under a minute, what CI runs
    python recipes/gasil_mujoco.py --preset paper --seed 1             # 1M frames, the source's budget
    python recipes/gasil_mujoco.py --method gail --demos runs/x/demos.pt   # GAIL from a saved policy
    python recipes/gasil_mujoco.py --out runs/x --resume               # continue a run from its checkpoint

The reward is delayed (DelayedReward, k = 20): paid every 20 steps and at the episode's end. Every
ppo / gasil run saves deterministic episodes of its final policy to demos.pt, the demonstrations a
gail run imitates. Writes config.json, metrics.csv, summary.json, checkpoint.pt, demos.pt and
learning_curve.png into --out (default runs/gasil_mujoco/<timestamp>).
"""

from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymEnv,
    ObservationNorm,
    RewardSum,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    parse_preset_config,
    rng_state,
    run_dir,
    save_checkpoint,
    set_rng_state,
    write_config,
    write_json,
)
from torchrl_hrl.gasil import make_gail, make_gasil, make_ppo, ppo_update
from torchrl_hrl.plotting import plot_curves
from torchrl_hrl.transforms.delayed_reward import DelayedReward

ENVS = {"halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5"}


@dataclass
class Config:
    preset: Literal["default", "smoke", "paper"] = "default"
    out: str | None = None
    resume: bool = False
    seed: int = 0
    logger: str = "csv"  # or tensorboard / wandb (TorchRL loggers)
    # task
    env: Literal["halfcheetah", "hopper"] = "halfcheetah"
    method: Literal["ppo", "gasil", "gail"] = "gasil"
    delay: int = 20  # reward released every `delay` steps and at the episode's end
    max_episode_steps: int = 1000
    demos: str | None = None  # gail: a demos.pt written by a ppo / gasil run
    demo_episodes: int = 4  # episodes of the final policy saved to demos.pt
    # budget
    total_frames: int = 200_000
    num_envs: int = 8  # stepped together in one process (SerialEnv)
    frames_per_batch: int = 2048
    eval_every: int = 20_480
    eval_episodes: int = 3
    checkpoint_every: int = 51_200
    obs_norm_steps: int = 2_000  # random steps for the observation normaliser's statistics
    # PPO
    num_cells: tuple[int, ...] = (64, 64)
    lr: float = 3e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    critic_coeff: float = 0.5
    entropy_coeff: float = 0.0
    epochs: int = 10
    minibatch_size: int = 256  # 80 Adam steps per 2048 frames (common MuJoCo PPO settings: 64)
    reward_scale: float = 0.1
    # GASIL / GAIL
    alpha: float = 0.5  # weight of the imitation reward
    # -log D_p (GASIL, >= 0), "logit" (IGASIL, 0 at D = 0.5) or "log_expert_prob" (<= 0): see docs/gasil.md
    form: Literal["neg_log_policy_prob", "neg_log_one_minus_expert_prob", "log_expert_prob", "logit"] = (
        "neg_log_policy_prob")
    # subtract the batch mean of the imitation reward: no survival bonus (or early-end reward) from it
    center_imitation: bool = False
    # gasil: frames of PPO on the env reward alone before the imitation reward is switched on (the
    # buffer and the discriminator learn from the start)
    imitation_start_frames: int = 0
    # gasil: anneal alpha linearly from --alpha to this value over --total-frames (None: constant alpha)
    alpha_final: float | None = None
    buffer_episodes: int = 10  # K, good trajectories kept
    return_decay: float = 1.0
    disc_cells: tuple[int, ...] = (64, 64)
    disc_lr: float = 3e-4
    disc_updates: int = 20
    disc_batch_size: int = 256
    grad_penalty: bool = False
    gp_lambda: float = 10.0


PRESETS = {
    "default": {},
    "smoke": dict(total_frames=3072, frames_per_batch=1024, num_envs=4, max_episode_steps=200, eval_every=1024,
                  eval_episodes=1, checkpoint_every=1024, obs_norm_steps=200, num_cells=(32, 32),
                  disc_cells=(32, 32), epochs=2, minibatch_size=256, disc_updates=4, demo_episodes=1),
    # The source's budget (1M frames per run); the agent is the same as the default one.
    "paper": dict(total_frames=1_000_000, eval_every=51_200, checkpoint_every=102_400, eval_episodes=5),
}


def parse_config(argv: list[str]) -> Config:
    """``--preset`` picks the defaults; any other flag overrides them."""
    return parse_preset_config(Config, PRESETS, argv)


def make_env(cfg: Config, norm_state: dict | None = None, num_envs: int = 1) -> TransformedEnv:
    """Delayed-reward gymnasium env(s); the observation normaliser gets ``norm_state`` or fresh stats.

    ``num_envs > 1`` steps that many copies in one process (SerialEnv): the policy runs once per
    step for all of them, which is what makes collection fast on a small CPU.
    """
    make = functools.partial(GymEnv, ENVS[cfg.env], max_episode_steps=cfg.max_episode_steps)
    env = TransformedEnv(
        make() if num_envs == 1 else SerialEnv(num_envs, make),
        Compose(DoubleToFloat(), DelayedReward(cfg.delay, original_key="undelayed_reward"),
                RewardSum(),  # at the episode end the delayed sum is the whole return
                ObservationNorm(in_keys=["observation"], standard_normal=True)),
    )
    norm = env.transform[-1]
    if norm_state is None:  # statistics of a uniformly random policy, from seeded envs
        env.set_seed(cfg.seed + 20_000)
        obs = env.base_env.rollout(cfg.obs_norm_steps, break_when_any_done=False)["observation"].float()
        obs = obs.reshape(-1, obs.shape[-1])
        norm_state = {"loc": obs.mean(0), "scale": obs.std(0).clamp(min=1e-3)}
    norm.loc, norm.scale = (norm_state["loc"].clone(), norm_state["scale"].clone())
    return env


def norm_state(env: TransformedEnv) -> dict:
    norm = env.transform[-1]
    return {"loc": norm.loc.detach().clone(), "scale": norm.scale.detach().clone()}


@torch.no_grad()
def rollout_episodes(env, actor, n: int, max_steps: int) -> list:
    """``n`` deterministic episodes, one after the other."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return [env.rollout(max_steps, actor, break_when_any_done=True) for _ in range(n)]


def evaluate(env, actor, cfg: Config) -> dict[str, float]:
    eps = rollout_episodes(env, actor, cfg.eval_episodes, cfg.max_episode_steps)
    returns = torch.stack([ep["next", "undelayed_reward"].sum() for ep in eps])
    return {"eval/return": returns.mean().item(), "eval/return_std": returns.std(unbiased=False).item(),
            "eval/episode_length": float(sum(ep.shape[0] for ep in eps)) / len(eps)}


def make_agent(cfg: Config, env, demos: dict | None):
    ppo = dict(num_cells=cfg.num_cells, lr=cfg.lr, gamma=cfg.gamma, lmbda=cfg.lmbda,
               clip_epsilon=cfg.clip_epsilon, critic_coeff=cfg.critic_coeff,
               entropy_coeff=cfg.entropy_coeff, reward_scale=cfg.reward_scale)
    disc = dict(alpha=cfg.alpha, form=cfg.form, center=cfg.center_imitation, disc_cells=cfg.disc_cells,
                disc_lr=cfg.disc_lr, disc_updates=cfg.disc_updates, disc_batch_size=cfg.disc_batch_size,
                use_grad_penalty=cfg.grad_penalty, gp_lambda=cfg.gp_lambda)
    if cfg.method == "ppo":
        return make_ppo(env, **ppo)
    if cfg.method == "gasil":
        return make_gasil(env, capacity=cfg.buffer_episodes, max_episode_length=cfg.max_episode_steps,
                          return_decay=cfg.return_decay, **disc, **ppo)
    pairs = TensorDict(observation=demos["observation"], action=demos["action"],
                       batch_size=demos["observation"].shape[:1])
    return make_gail(env, pairs, **disc, **ppo)


def annealed_alpha(cfg: Config, frames: int) -> float:
    """``--alpha`` at frame 0, ``--alpha-final`` at ``--total-frames``, linear in between."""
    t = min(frames / cfg.total_frames, 1.0)
    return cfg.alpha + (cfg.alpha_final - cfg.alpha) * t


def load_demos(cfg: Config) -> dict | None:
    if cfg.method != "gail":
        return None
    if cfg.demos is None:
        raise SystemExit("--method gail needs --demos PATH (a demos.pt written by a ppo or gasil run)")
    demos = torch.load(cfg.demos, weights_only=True)
    if demos["env"] != cfg.env:
        raise SystemExit(f"--demos were recorded on {demos['env']!r}, this run is on {cfg.env!r}")
    return demos


def main(cfg: Config) -> dict:
    if (cfg.imitation_start_frames and cfg.method != "gasil") or cfg.imitation_start_frames < 0:
        raise SystemExit("--imitation-start-frames takes a count >= 0 and only with --method gasil "
                         "(gail has no env reward to learn from meanwhile)")
    if cfg.alpha_final is not None and cfg.method != "gasil":
        raise SystemExit("--alpha-final anneals GASIL's imitation weight: only with --method gasil")
    torch.set_num_threads(1)
    out = run_dir("gasil_mujoco", cfg.out)
    torch.manual_seed(cfg.seed)
    demos = load_demos(cfg)
    ckpt_path = out / "checkpoint.pt"
    ckpt = load_checkpoint(ckpt_path) if cfg.resume else None
    env = make_env(cfg, demos["norm"] if demos else ckpt["norm"] if ckpt else None, num_envs=cfg.num_envs)
    eval_env = make_env(cfg, norm_state(env))  # one env, the training env's normaliser
    agent = make_agent(cfg, env, demos)
    frames, wall = 0, 0.0
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        if agent.buffer is not None:  # the envs restart: unfinished episode tails cannot continue
            agent.buffer.clear_pending()
        set_rng_state(ckpt["rng"])
        frames, wall = int(ckpt["frames"]), float(ckpt["wall_seconds"])
    write_config(out, cfg)
    log = MetricsWriter(out, logger=cfg.logger, exp_name="gasil_mujoco", resume_frames=frames if cfg.resume else None)
    env.set_seed(cfg.seed + frames)
    eval_env.set_seed(cfg.seed + 10_000)
    collector = Collector(env, agent.actor, frames_per_batch=cfg.frames_per_batch,
                          total_frames=max(cfg.total_frames - frames, 1), auto_register_policy_transforms=False)
    desc = f"{cfg.method} {cfg.env}"
    bar = tqdm(total=cfg.total_frames, initial=frames, unit="f", desc=desc, dynamic_ncols=True)
    start, eval_metrics, train_returns = time.time() - wall, {}, []
    for batch in collector:
        if frames >= cfg.total_frames:
            break
        n = batch.numel()
        frames += n
        t0 = time.time()
        done = batch["next", "done"].squeeze(-1)
        train_returns = batch["next", "episode_reward"][done].flatten().tolist() or train_returns
        metrics: dict[str, float] = {}
        if agent.buffer is not None:
            agent.buffer.extend(batch)
            if cfg.method == "gasil":
                agent.buffer.decay_returns()
            if len(agent.buffer) > 0:
                metrics.update(agent.discriminator_updater.step(batch, agent.buffer.sample(n)))
        if cfg.alpha_final is not None:  # the weight of this batch's imitation reward
            agent.discriminator_reward.coef = annealed_alpha(cfg, frames)
            metrics["train/alpha"] = agent.discriminator_reward.coef
        agent.shape_reward(batch, imitate=frames - n >= cfg.imitation_start_frames)
        metrics.update(ppo_update(agent, batch, epochs=cfg.epochs, minibatch_size=cfg.minibatch_size))
        if agent.discriminator_reward is not None:
            metrics["train/imitation_reward"] = batch["next", "imitation_reward"].mean().item()
        if cfg.method == "gasil":
            rets = agent.buffer.returns()
            metrics["train/buffer_best_return"] = rets[0] if rets else float("nan")
            metrics["train/buffer_worst_return"] = rets[-1] if rets else float("nan")
        metrics["train/episode_return"] = sum(train_returns) / len(train_returns) if train_returns else float("nan")
        metrics["time/update_seconds"] = time.time() - t0
        boundary = frames // cfg.eval_every > (frames - n) // cfg.eval_every or frames >= cfg.total_frames
        if boundary:
            eval_metrics = evaluate(eval_env, agent.actor, cfg)
            metrics.update(eval_metrics)
        elapsed = time.time() - start
        metrics["time/frames_per_second"] = frames / max(elapsed, 1e-9)
        log.log(metrics, frames)
        if frames // cfg.checkpoint_every > (frames - n) // cfg.checkpoint_every or frames >= cfg.total_frames:
            save_checkpoint(ckpt_path, {"agent": agent.state_dict(), "rng": rng_state(), "frames": frames,
                                        "wall_seconds": elapsed, "norm": norm_state(env)})
        collector.update_policy_weights_()
        bar.update(n)
        bar.set_postfix(fps=f"{metrics['time/frames_per_second']:.0f}",
                        eval_return=f"{eval_metrics.get('eval/return', float('nan')):.0f}")
    bar.close()
    collector.shutdown()
    wall = time.time() - start

    if cfg.method != "gail":  # the demonstrations a gail run imitates
        eps = rollout_episodes(eval_env, agent.actor, cfg.demo_episodes, cfg.max_episode_steps)
        save_checkpoint(out / "demos.pt", {
            "observation": torch.cat([ep["observation"] for ep in eps]),
            "action": torch.cat([ep["action"] for ep in eps]),
            "returns": torch.stack([ep["next", "undelayed_reward"].sum() for ep in eps]),
            "norm": norm_state(env), "env": cfg.env, "method": cfg.method, "seed": cfg.seed})
    plot_curves(out / "learning_curve.png", {cfg.method.upper(): log.series("eval/return")},
                ylabel="evaluation return (undelayed)",
                title=f"{cfg.method} on delayed {ENVS[cfg.env]}, seed {cfg.seed}")
    summary = {**eval_metrics, "frames": frames, "wall_seconds": wall, "frames_per_second": frames / max(wall, 1e-9),
               "seed": cfg.seed, "preset": cfg.preset, "env": cfg.env, "method": cfg.method}
    write_json(out / "summary.json", summary)
    print(f"summary: {summary}\nwritten to {out}")
    return summary


if __name__ == "__main__":
    main(parse_config(sys.argv[1:]))
