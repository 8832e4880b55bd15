"""What TorchRL's collector adds to a HIRO frame beyond the env step and the policy.

    python benchmarks/hiro_collector_overhead.py [--env AntMaze] [--frames 2000] [--profile 15]

On one env and agent (HIRO's paper settings, ``recipes/hiro_ant.py``'s builders), per frame:
  * ``manual``: the policy forward and ``env.step_and_maybe_reset`` in a plain Python loop, the
    lower bound of any collection;
  * ``collector``: the recipe's ``Collector`` iterated for the same number of frames (no updates);
  * ``collector + extend``: the same with ``HIRO.extend`` of every batch (both replay buffers, the
    high level's segments), what the training loop collects through.
Their differences are the collector's own per-step work and the buffers' share. ``--profile N``
also prints the N functions with the most own time inside the collector's iteration (cProfile),
the place to look for what that work is.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)


def manual_ms(env, policy, frames: int) -> float:
    """ms a frame of policy + ``step_and_maybe_reset`` in a plain loop."""
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        t0 = time.perf_counter()
        for _ in range(frames):
            _, td = env.step_and_maybe_reset(policy(td))
    return (time.perf_counter() - t0) / frames * 1e3


def collector_ms(recipe, cfg, agent, frames: int, extend: bool, profiler=None) -> float:
    """ms a frame of the recipe's collector (after its first batch), with ``agent.extend``."""
    collector = recipe.make_collector(dataclasses.replace(
        cfg, total_frames=frames + cfg.frames_per_batch), agent)
    batches = iter(collector)
    first = next(batches)  # the collector's start-up, not its steady state
    if extend:
        agent.extend(first)
    if profiler is not None:
        profiler.enable()
    t0 = time.perf_counter()
    for batch in batches:
        if extend:
            agent.extend(batch)
    seconds = time.perf_counter() - t0
    if profiler is not None:
        profiler.disable()
    collector.shutdown()
    return seconds / frames * 1e3


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="AntMaze")
    p.add_argument("--frames", type=int, default=2000, help="frames timed in each way")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="print the N functions with the most own time in the collector")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags passed on to recipes/hiro_ant.py's config")
    a = p.parse_args(argv)
    if a.frames < 1:
        p.error(f"--frames must be >= 1, got {a.frames}")
    recipe = load_recipe("hiro_ant")
    cfg = recipe.parse_config(["--env", a.env, *a.extra])
    torch.manual_seed(0)
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    env = recipe.env_factory(cfg, agent)()
    env.set_seed(cfg.seed)
    manual_ms(env, agent.policy, 100)  # warm-up
    result = {"manual_ms": manual_ms(env, agent.policy, a.frames)}
    result["collector_ms"] = collector_ms(recipe, cfg, agent, a.frames, extend=False)
    result["collector_extend_ms"] = collector_ms(recipe, cfg, agent, a.frames, extend=True)
    print(f"env {a.env}, recipe flags {a.extra}, torch threads={torch.get_num_threads()}, "
          f"{a.frames} frames each, frames_per_batch {cfg.frames_per_batch}")
    print(f"  manual (policy + step_and_maybe_reset)  {result['manual_ms']:6.3f} ms a frame")
    print(f"  collector                               {result['collector_ms']:6.3f} ms "
          f"(+{result['collector_ms'] - result['manual_ms']:.3f})")
    print(f"  collector + HIRO.extend                 {result['collector_extend_ms']:6.3f} ms "
          f"(+{result['collector_extend_ms'] - result['collector_ms']:.3f} for extend)")
    if a.profile:  # a run of its own: the profiler's cost stays out of the times above
        profiler = cProfile.Profile()
        collector_ms(recipe, cfg, agent, a.frames, extend=True, profiler=profiler)
        print(f"\nThe collector + extend under cProfile, the {a.profile} functions with the most own time:")
        pstats.Stats(profiler).sort_stats("tottime").print_stats(a.profile)
    return result


if __name__ == "__main__":
    main()
