"""Does HIRO's low level learn to follow subgoals on the Ant, on its own, at a small budget?

    python benchmarks/ant_low_level.py --frames 30000 --seed 0

The high level is replaced by uniform random relative goals in HIRO's goal box (what the high
level proposes during warm-up); only the low level trains (TD3, paper settings, one update per
frame). Before and after training, and every --eval-every frames, the deterministic low level runs
from seeded resets with fresh random goals, and the script prints, per c-step segment:

* ``intrinsic``: the mean intrinsic reward -||s + g - s'|| over the 15 goal dims;
* ``xy_progress``: the fraction of the commanded x-y displacement achieved after c steps,
  ``<dxy, g_xy> / ||g_xy||^2`` (0 = no motion toward the subgoal, 1 = reached it);
* ``xy_distance``: the x-y distance to the subgoal's position after c steps.

This separates "the low level cannot walk yet" from "the high level proposes bad goals" when
HIRO's Ant runs show no success at small budgets (docs/hiro.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hrl.modules import GoalRefresh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)


class UniformGoal(nn.Module):
    """A stand-in high level: a uniform random relative goal in the box [-bound, bound]."""

    def __init__(self, bound: list[float]):
        super().__init__()
        self.register_buffer("bound", torch.tensor(bound))

    def forward(self, observation):
        return (2 * torch.rand(*observation.shape[:-1], self.bound.shape[0]) - 1) * self.bound


def subgoal_metrics(agent, recipe, cfg, random_high, episodes: int, steps: int) -> dict[str, float]:
    env = recipe.env_factory(cfg, agent)(max_episode_steps=steps)
    env.set_seed(cfg.seed + 10_000)
    policy = TensorDictSequential(GoalRefresh(random_high, cfg.c), agent.low_actor)
    intrinsic, progress, distance = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(steps, policy)
            intrinsic.append(td["next", "intrinsic_reward"].mean())
            obs, goal = td["observation"][:: cfg.c, :2], td["goal"][:: cfg.c, :2]
            end = td["next", "observation"][cfg.c - 1 :: cfg.c, :2]
            n = min(len(obs), len(end))
            moved = end[:n] - obs[:n]
            progress.append(((moved * goal[:n]).sum(-1) / goal[:n].pow(2).sum(-1)).mean())
            distance.append((obs[:n] + goal[:n] - end[:n]).norm(dim=-1).mean())
    env.close()
    mean = lambda xs: torch.stack(xs).mean().item()  # noqa: E731
    return {"intrinsic": mean(intrinsic), "xy_progress": mean(progress), "xy_distance": mean(distance)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="AntMaze")
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    recipe = load_recipe("hiro_ant")
    cfg = recipe.parse_config(["--env", args.env, "--seed", str(args.seed)])
    torch.manual_seed(cfg.seed)
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    random_high = TensorDictModule(UniformGoal(recipe.GOAL_BOUND), ["observation"], ["goal"])
    explore = TensorDictSequential(
        GoalRefresh(random_high, cfg.c), agent.low_actor,
        AdditiveGaussianModule(spec=agent.action_spec, sigma_init=cfg.low_sigma, sigma_end=cfg.low_sigma))
    collector = Collector(recipe.env_factory(cfg, agent), explore, frames_per_batch=cfg.frames_per_batch,
                          total_frames=args.frames, auto_register_policy_transforms=False)
    collector.set_seed(cfg.seed)
    collector.reset()  # the collector reset its env when built: start again from the seeded state

    def report(frames):
        m = subgoal_metrics(agent, recipe, cfg, random_high, args.episodes, args.steps)
        print(f"frames {frames:>7d}  intrinsic {m['intrinsic']:8.3f}  xy_progress {m['xy_progress']:6.3f}  "
              f"xy_distance {m['xy_distance']:6.2f}", flush=True)

    report(0)
    frames, start = 0, time.perf_counter()
    for batch in collector:
        agent.extend(batch)
        frames += batch.numel()
        if frames > cfg.warmup_frames:
            agent.update(low_updates=batch.numel(), high_updates=0)
        if frames % args.eval_every == 0:
            report(frames)
    collector.shutdown()
    print(f"{args.env}, seed {args.seed}, {frames} frames, {time.perf_counter() - start:.0f} s of training")


if __name__ == "__main__":
    main()
