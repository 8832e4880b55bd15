"""How a trained predator-prey policy moves: its greedy shaped reward a step, captures, and moves.

    python benchmarks/predator_prey_greedy.py RUN_DIR [RUN_DIR ...] [--episodes 10] [--seed 123]

For each run folder of ``recipes/igasil_pettingzoo.py --env predator_prey`` (its ``policy.pt``),
greedy episodes on a fresh env with the distance shaping of the recipe's default (0.1): the mean
shaped reward a step (random predators make about -0.16, a scripted pair that chases the nearest
prey about -0.01), joint captures per episode, and how often the predators chose each move
(no-op, -x, +x, -y, +y). ``eval/return`` counts captures alone and is 0 most of the time early
in training; this says whether the predators move toward the prey at all, or have collapsed
onto one or two moves.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torchrl_hrl.envs.pettingzoo_envs import make_pettingzoo_env
from torchrl_hrl.saved_policy import load_policy

MOVES = ("no-op", "-x", "+x", "-y", "+y")


def greedy_stats(run: Path, episodes: int = 10, seed: int = 123, shaping: float = 0.1) -> dict:
    env = make_pettingzoo_env("predator_prey", seed=seed, max_cycles=60, distance_shaping=shaping)
    policy = load_policy(run / "policy.pt", env)
    rewards, captures, moves = [], 0.0, torch.zeros(len(MOVES))
    for _ in range(episodes):
        td = env.rollout(60, policy, break_when_any_done=True)
        rewards.append(td["next", "predator", "reward"][:, 0].mean().item())
        captures += td["next", "predator", "info", "joint_capture"][:, 0].sum().item()
        moves += td["predator", "action"].reshape(-1, len(MOVES)).sum(0)
    env.close()
    return {"shaped_reward_per_step": sum(rewards) / episodes, "captures_per_episode": captures / episodes,
            "moves": dict(zip(MOVES, moves.tolist(), strict=True))}


def main(argv: list[str] | None = None) -> dict[str, dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=123)
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    for run in a.runs:
        if not (run / "policy.pt").exists():
            p.error(f"{run} has no policy.pt")
    out = {}
    print("| run | greedy shaped reward a step | captures per episode | moves (" + ", ".join(MOVES) + ") |")
    print("|---|---|---|---|")
    for run in a.runs:
        out[str(run)] = row = greedy_stats(run, a.episodes, a.seed)
        print(f"| {run} | {row['shaped_reward_per_step']:.3f} | {row['captures_per_episode']:.2f} | "
              + ", ".join(f"{v:.0f}" for v in row["moves"].values()) + " |")
    return out


if __name__ == "__main__":
    main()
