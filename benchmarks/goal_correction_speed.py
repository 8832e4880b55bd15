"""HIRO's off-policy goal correction on its own: ms per sampled batch, eager, compiled, bfloat16.

    python benchmarks/goal_correction_speed.py                     # AntMaze, paper settings
    python benchmarks/goal_correction_speed.py --modes float32 compiled --reps 5

On the recipe's agent (``recipes/hiro_ant.py``'s builders, HIRO's settings), a high-level
buffer is filled with ``--frames`` frames of the exploring policy; then the correction
(``OffPolicyGoalCorrection``: 10 candidates per transition, one batched forward of the low
actor over ``batch x 10 x c`` rows) is applied to ``--batches`` fixed batches of stored segments
in each mode:
  * ``float32``: the correction as the recipe builds it by default;
  * ``compiled``: the same with ``compile=True`` (what ``--compile`` builds), same parameters;
  * ``bfloat16``: ``autocast_dtype=torch.bfloat16`` (``--correction-dtype bfloat16``).
The modes take turns ``--reps`` times, so that a machine whose speed drifts (a loaded one, a
CPU changing its clock) weighs on every mode alike; each mode's median over its turns is
reported, with how often its chosen candidate is float32's (the same candidates: the random
draws are re-seeded before every call).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)

MODES = ("float32", "compiled", "bfloat16")


#: Each mode's recipe flags.
FLAGS = {"float32": {}, "compiled": {"compile": True}, "bfloat16": {"correction_dtype": "bfloat16"}}


def correction_in(recipe, cfg, info, mode: str):
    """The correction of an agent built in ``mode`` from seed 0 (the same low actor weights as
    every other mode's)."""
    torch.manual_seed(0)
    return recipe.build_agent(dataclasses.replace(cfg, **FLAGS[mode]), info).high_buffer.transform[-1]


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="AntMaze")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--frames", type=int, default=3_000, help="frames collected into the buffer")
    p.add_argument("--batches", type=int, default=10, help="stored batches corrected per turn")
    p.add_argument("--reps", type=int, default=3, help="turns of every mode")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags passed on to recipes/hiro_ant.py's config")
    a = p.parse_args(argv)
    for name in ("frames", "batches", "reps"):
        if getattr(a, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(a, name)}")
    recipe = load_recipe("hiro_ant")
    cfg = recipe.parse_config(["--env", a.env, *a.extra])
    info = recipe.task(cfg)
    torch.manual_seed(0)
    agent = recipe.build_agent(cfg, info)
    if not cfg.correction:
        raise SystemExit("error: the agent has no goal correction (--no-correction)")
    collector = recipe.make_collector(dataclasses.replace(cfg, total_frames=a.frames), agent)
    for batch in collector:
        agent.extend(batch)
    collector.shutdown()
    storage = agent.high_buffer.storage
    if len(storage) == 0:
        raise SystemExit(f"error: {a.frames} frames completed no high-level segment; collect more")
    gen = torch.Generator().manual_seed(1)
    batches = [storage[torch.randint(len(storage), (cfg.batch_size,), generator=gen)]
               for _ in range(a.batches)]
    # The collection trains nothing: every mode's actor still has seed 0's weights (checked).
    modes = {m: correction_in(recipe, cfg, info, m) for m in a.modes}
    for mode, correction in modes.items():
        for x, y in zip(correction.low_actor.parameters(), agent.low_actor.parameters(), strict=True):
            if not torch.equal(x, y):
                raise RuntimeError(f"{mode}: the low actor differs from the buffer agent's")

    def apply(correction, i: int):
        torch.manual_seed(100 + i)  # the same candidates in every mode
        return correction(batches[i].clone())["goal"]

    reference = [apply(agent.high_buffer.transform[-1], i) for i in range(a.batches)]
    agree = {}
    for mode, correction in modes.items():  # first calls: compilation, warm caches
        same = [(apply(correction, i) == reference[i]).all(-1) for i in range(a.batches)]
        agree[mode] = torch.cat(same).float().mean().item()
    turns = {mode: [] for mode in modes}
    for _ in range(a.reps):
        for mode, correction in modes.items():
            t0 = time.perf_counter()
            for i in range(a.batches):
                apply(correction, i)
            turns[mode].append((time.perf_counter() - t0) / a.batches * 1e3)
    rows = cfg.batch_size * agent.high_buffer.transform[-1].num_scored * cfg.c
    print(f"env {a.env}, batch {cfg.batch_size} x {agent.high_buffer.transform[-1].num_scored} "
          f"candidates x c = {cfg.c}: {rows} actor rows a call, torch threads "
          f"{torch.get_num_threads()}, {a.reps} turns of {a.batches} batches")
    print("| mode | ms per batch (median of turns) | every turn | same choice as float32 |")
    print("|---|---|---|---|")
    out = {}
    for mode, ms in turns.items():
        out[mode] = {"ms": statistics.median(ms), "agreement": agree[mode]}
        print(f"| {mode} | {out[mode]['ms']:.1f} | {', '.join(f'{t:.1f}' for t in ms)} | "
              f"{agree[mode]:.3f} |")
    return out


if __name__ == "__main__":
    main()
