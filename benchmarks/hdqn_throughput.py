"""Frames per second of h-DQN and of the flat DQN baseline, as recipes/hdqn_sdp.py trains them.

    python benchmarks/hdqn_throughput.py [--frames 6000] [--repeats 3] [--frames-per-batch 16]

For each agent, built by the recipe (16 chains, its default settings), in one process:
  * collector: a TorchRL Collector steps the env with the agent's policy; each batch is filed
    into the replay buffers (``extend``) and epsilon is annealed, without updates ("collect") and
    with the recipe's updates (one per level per batched env step, "train");
  * step loop: the same, stepping the env by hand with ``env.step_and_maybe_reset`` (the loop
    h-DQN ran before it had a collector).
Buffers are filled with ``--warmup-frames`` first (untimed). Every measurement is repeated, the
agents interleaved, and the median is printed as wall-clock frames/s and as frames per CPU
second of the process (steadier on a shared machine), with the ratio flat DQN / h-DQN.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)

recipe = load_recipe("hdqn_sdp")


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def build(name: str, cfg, seed: int):
    torch.manual_seed(seed)
    env = recipe.make_env(name, cfg.num_envs)
    return env, recipe.make_agent(name, env, cfg)


def updates(agent, cfg, frames: int, update: bool) -> None:
    agent.exploration_step(frames)
    if update:
        for _ in range(cfg.updates_per_step * frames // cfg.num_envs):
            agent.update()


def collector_run(name: str, cfg, seed: int, frames: int, warmup: int):
    env, agent = build(name, cfg, seed)
    collector = recipe.make_collector(env, agent, cfg, 0, seed)
    batches = iter(collector)

    def run(n: int, update: bool) -> None:
        for _ in range(n // cfg.frames_per_batch):
            batch = next(batches)
            agent.extend(batch)
            updates(agent, cfg, batch.numel(), update)

    run(warmup, update=False)
    collect = timed(lambda: run(frames, update=False))
    train = timed(lambda: run(frames, update=True))
    collector.shutdown()
    return collect, train


def step_loop_run(name: str, cfg, seed: int, frames: int, warmup: int):
    env, agent = build(name, cfg, seed)
    env.set_seed(seed)
    state = {"td": env.reset()}

    def run(n: int, update: bool) -> None:
        td = state["td"]
        for _ in range(n // cfg.num_envs):
            td, td_next = env.step_and_maybe_reset(agent.policy(td))
            agent.extend(td)
            td = td_next
            updates(agent, cfg, cfg.num_envs, update)
        state["td"] = td

    run(warmup, update=False)
    return timed(lambda: run(frames, update=False)), timed(lambda: run(frames, update=True))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=6_000, help="timed frames per measurement")
    p.add_argument("--warmup-frames", type=int, default=1_024,
                   help="untimed frames first (fills the buffers)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--frames-per-batch", type=int, default=None,
                   help="the collector's (default: the recipe's)")
    a = p.parse_args()
    torch.set_num_threads(1)
    args = [] if a.frames_per_batch is None else ["--frames-per-batch", str(a.frames_per_batch)]
    cfg = recipe.parse_config(args)
    loops = {"collector": collector_run, "step loop": step_loop_run}
    results: dict[tuple[str, str, str], list[tuple[float, float]]] = {}
    for rep in range(a.repeats):
        for loop, fn in loops.items():
            for name in ("hdqn", "dqn"):
                collect, train = fn(name, cfg, rep, a.frames, a.warmup_frames)
                results.setdefault((loop, "collect", name), []).append(collect)
                results.setdefault((loop, "train", name), []).append(train)
    print(f"frames/s, median of {a.repeats} (wall | per CPU second), {a.frames} frames each, "
          f"{cfg.num_envs} chains, frames_per_batch {cfg.frames_per_batch}, torch threads 1")
    print(f"{'loop':10s} {'phase':8s} {'h-DQN':>17s} {'flat DQN':>17s} {'DQN / h-DQN':>13s}")
    for loop in loops:
        for phase in ("collect", "train"):
            wall, cpu = {}, {}
            for name in ("hdqn", "dqn"):
                runs = results[(loop, phase, name)]
                wall[name] = a.frames / statistics.median(r[0] for r in runs)
                cpu[name] = a.frames / statistics.median(r[1] for r in runs)
            print(f"{loop:10s} {phase:8s} {wall['hdqn']:7.0f} | {cpu['hdqn']:7.0f} "
                  f"{wall['dqn']:7.0f} | {cpu['dqn']:7.0f} "
                  f"{wall['dqn'] / wall['hdqn']:5.2f} | {cpu['dqn'] / cpu['hdqn']:5.2f}")


if __name__ == "__main__":
    main()
