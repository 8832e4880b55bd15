"""HIRO's training throughput on an Ant task against the bound made of its parts.

    python benchmarks/hiro_throughput.py [--env AntMaze] [--frames 3000] [--compile]
    python benchmarks/hiro_throughput.py --extra --correction-dtype bfloat16   # any recipe flag

In one process, on the same env and agent (HIRO's paper settings):
  * the parts, each timed on its own: one env step (with HIRO's transforms), one policy
    forward, one low-level update (sample + TD3 step; one per frame), one high-level update
    with the goal correction (sample + correction + TD3 step; one per c frames);
  * the bound: frames/s if a frame cost exactly the sum of its parts;
  * the recipe's loop (torchrl_hrl.training.train with the recipe's step) on the same agent, frames/s;
  * the ratio loop / bound (the target is >= 0.85);
  * the same updates and samples timed again inside the timed loop (per call), where they run
    interleaved with the env and the collector instead of in a tight loop on warm caches, and
    the loop's time not spent in them ("rest", per frame).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.training import LoopState, Run, train

ROOT = Path(__file__).resolve().parent.parent


sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)


def per_call(fn, n: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


@contextlib.contextmanager
def timed_calls(methods: dict[str, tuple[object, str]]):
    """Times every call of ``obj.name`` for each ``label: (obj, name)`` while inside; yields
    ``{label: [seconds, calls]}`` (the methods are restored on the way out)."""
    totals = defaultdict(lambda: [0.0, 0])

    def timed(label, fn):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[label][0] += time.perf_counter() - t0
                totals[label][1] += 1
        return call

    for label, (obj, name) in methods.items():
        setattr(obj, name, timed(label, getattr(obj, name)))
    try:
        yield totals
    finally:
        for obj, name in methods.values():
            delattr(obj, name)  # the instance attribute goes; the class's method shows again


def recipe_loop_fps(recipe, cfg, agent, frames: int, out: Path) -> float:
    """frames/s of the recipe's own training loop on ``agent`` for ``frames`` frames (no warm-up,
    evaluation or checkpoint), its run folder ``out``."""
    run_cfg = dataclasses.replace(cfg, out=str(out), total_frames=frames, warmup_frames=0,
                                  eval_every=10**12, checkpoint_every=10**12)
    run = Run.start("hiro_throughput", run_cfg)
    collector = recipe.make_collector(run_cfg, agent, device=cfg.device)
    t0 = time.perf_counter()
    step = agent.training_step(warmup_frames=0, low_updates_per_frame=cfg.low_updates_per_frame,
                               high_updates_per_segment=cfg.high_updates_per_segment)
    train(collector, agent, step, run=run, state=LoopState(),
          total_frames=frames, eval_every=run_cfg.eval_every,
          checkpoint_every=run_cfg.checkpoint_every, desc="loop")
    return frames / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="AntMaze")
    p.add_argument("--frames", type=int, default=3000, help="frames of the timed training loop")
    p.add_argument("--warmup-frames", type=int, default=500,
                   help="untimed loop frames first (with --compile: until dynamo has compiled every variant)")
    p.add_argument("--compile", action="store_true")
    p.add_argument("--rollout-frames", type=int, default=2_000,
                   help="frames collected into both buffers before anything is timed")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags passed on to recipes/hiro_ant.py's config, e.g. --extra --c 5")
    a = p.parse_args(argv)
    recipe = load_recipe("hiro_ant")
    cfg = recipe.parse_config(["--env", a.env, *(["--compile"] if a.compile else []), *a.extra])
    if torch.device(cfg.device).type != "cpu":
        p.error("the parts are timed on the CPU; on a GPU, time the loop with "
                "benchmarks/hiro_vs_td3.py --device cuda")
    torch.manual_seed(0)
    info = recipe.task(cfg)
    agent = recipe.build_agent(cfg, info)

    # Fill both buffers with real frames so every part runs on real data.
    env = recipe.env_factory(cfg, agent)()
    with torch.no_grad():
        frames = env.rollout(a.rollout_frames, agent.policy, break_when_any_done=False)
    agent.extend(frames)

    td = env.reset()
    with torch.no_grad():
        td = agent.policy(td)

    def env_step():
        nonlocal td
        _, td = env.step_and_maybe_reset(td)

    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        t_policy = per_call(lambda: agent.policy(td), 300)
    t_env = per_call(env_step, 300)
    n_up = 100
    t_low = per_call(lambda: agent.low_updater.step(agent.low_buffer.sample()), n_up, warmup=20)
    t_high = per_call(lambda: agent.high_updater.step(agent.high_buffer.sample()), n_up, warmup=20)
    t_corr = per_call(lambda: agent.high_buffer.sample(), n_up)
    per_frame = t_env + t_policy + t_low * cfg.low_updates_per_frame + t_high / cfg.c
    bound = 1.0 / per_frame

    with tempfile.TemporaryDirectory() as tmp:
        if a.warmup_frames:
            recipe_loop_fps(recipe, cfg, agent, a.warmup_frames, Path(tmp) / "warmup")
        parts = {"low_update": (agent.low_updater, "step"), "low_sample": (agent.low_buffer, "sample"),
                 "high_update": (agent.high_updater, "step"),
                 "high_sample": (agent.high_buffer, "sample")}
        with timed_calls(parts) as in_loop:
            t0 = time.perf_counter()
            loop_fps = recipe_loop_fps(recipe, cfg, agent, a.frames, Path(tmp) / "timed")
            loop_seconds = time.perf_counter() - t0
        in_loop_ms = {k: sec / max(n, 1) * 1e3 for k, (sec, n) in in_loop.items()}
        rest_ms = (loop_seconds - sum(sec for sec, _ in in_loop.values())) / a.frames * 1e3

    print(f"env {a.env}, compile={a.compile}, recipe flags {a.extra}, "
          f"torch threads={torch.get_num_threads()}")
    print(f"  env step            {t_env * 1e3:7.2f} ms")
    print(f"  policy forward      {t_policy * 1e3:7.2f} ms")
    print(f"  low update          {t_low * 1e3:7.2f} ms  (x {cfg.low_updates_per_frame:g} per frame)")
    print(f"  high update         {t_high * 1e3:7.2f} ms  (of which sample + correction {t_corr * 1e3:.2f} ms; / c = {cfg.c})")
    print(f"  bound               {bound:7.1f} frames/s")
    print(f"  recipe loop         {loop_fps:7.1f} frames/s")
    print(f"  ratio loop / bound  {loop_fps / bound:7.3f}")
    print("  inside the timed loop, per call: " + ", ".join(
        f"{k.replace('_', ' ')} {v:.2f} ms" for k, v in sorted(in_loop_ms.items()))
        + f"; the rest {rest_ms:.2f} ms a frame")
    return {**{f"in_loop_{k}_ms": v for k, v in in_loop_ms.items()}, "in_loop_rest_ms": rest_ms,
            "env_ms": t_env * 1e3, "policy_ms": t_policy * 1e3, "low_update_ms": t_low * 1e3,
            "high_update_ms": t_high * 1e3, "correction_ms": t_corr * 1e3, "bound": bound,
            "loop": loop_fps, "ratio": loop_fps / bound}


if __name__ == "__main__":
    main()
