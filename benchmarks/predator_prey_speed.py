"""Frames per second of the predator-prey env, raw and through TorchRL's PettingZooWrapper.

    python benchmarks/predator_prey_speed.py [--frames 6000] [--repeats 3] [--seed 0]

A frame is one env step (both predators act; 60-step episodes, reset when they end). Random
actions, one process, one torch thread:
  * raw: the PettingZoo ``parallel_env()``, stepped with a dict of uniform discrete actions
    drawn from numpy;
  * torchrl: ``PettingZooWrapper(parallel_env(), categorical_actions=False)`` stepped by
    ``env.rollout(frames, break_when_any_done=False)`` with its random one-hot actions;
  * project: the same through ``wrap_parallel_env`` (what the recipes use: the wrapper with
    direct reads of the agent lists, ``DirectAgentsPettingZooWrapper``).
Each is repeated ``--repeats`` times, interleaved; the median is printed as wall-clock frames/s
and as frames per CPU second of this process (steadier on a shared machine).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np
import torch
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from tqdm import tqdm

from torchrl_hrl.envs.pettingzoo_envs import wrap_parallel_env
from torchrl_hrl.envs.predator_prey import parallel_env


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def raw_run(frames: int, seed: int) -> None:
    env = parallel_env()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(frames):
        if not env.agents:
            env.reset()
        env.step({name: int(rng.integers(5)) for name in env.agents})


def torchrl_run(frames: int, seed: int) -> None:
    torch.manual_seed(seed)
    env = PettingZooWrapper(parallel_env(), categorical_actions=False, seed=seed)
    env.rollout(frames, break_when_any_done=False)


def project_run(frames: int, seed: int) -> None:
    torch.manual_seed(seed)
    env = wrap_parallel_env(parallel_env(), seed=seed)
    env.rollout(frames, break_when_any_done=False)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeats < 1:
        parser.error("--frames and --repeats must be >= 1")
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    runs = {"raw": raw_run, "torchrl": torchrl_run, "project": project_run}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    with tqdm(total=args.repeats * len(runs), desc="predator-prey speed") as bar:
        for repeat in range(args.repeats):
            for name, run in runs.items():
                seed = args.seed + repeat
                times[name].append(timed(lambda run=run, seed=seed: run(args.frames, seed)))
                bar.update()
    print(f"{args.frames} frames, median of {args.repeats}:")
    for name, results in times.items():
        wall = statistics.median(w for w, _ in results)
        cpu = statistics.median(c for _, c in results)
        print(f"  {name:8s} {args.frames / wall:8.0f} frames/s wall   "
              f"{args.frames / cpu:8.0f} frames/CPU-s")


if __name__ == "__main__":
    main()
