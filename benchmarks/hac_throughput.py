"""HAC's throughput in env steps per second: collection alone, and collection with the updates.

    python benchmarks/hac_throughput.py [--env mountaincar] [--levels 3] [--steps 3000] [--num-envs
    1 4 16]

On the recipe's env and agent (recipes/hac.py, default settings), with the agent untrained and
exploring as in training (noise, random actions, subgoal tests):

  * collection: a TorchRL Collector steps ``--num-envs`` envs as one batch for ``--steps`` env steps
    and every level episode that ended is turned into transitions and stored (``HAC.extend``); no
    update. One line per ``--num-envs``.
  * training: the same with the recipe's updates (``--updates-per-episode`` per level for each HAC
    episode that ended), for ``--train-steps`` env steps with one env, after ``--warmup-steps``
    steps that fill the buffers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)


def build(recipe, cfg, num_envs: int):
    torch.manual_seed(0)
    env = recipe.make_base_env(cfg, num_envs)
    agent = recipe.make_agent(cfg, env, torch.device(cfg.device))
    env.append_transform(agent.make_transform())
    env.set_seed(0)
    return env, agent


def collect(env, agent, steps: int, frames_per_batch: int, updates_per_episode: int = 0):
    """``(wall seconds, CPU seconds, HAC episodes)`` to collect ``steps`` env steps and store their
    transitions (CPU seconds of this process: on a machine shared with other jobs they are the
    steadier measure)."""
    collector = Collector(env, agent.policy, frames_per_batch=frames_per_batch, total_frames=steps,
                          auto_register_policy_transforms=False)
    episodes = 0
    start, cpu = time.perf_counter(), time.process_time()
    for batch in collector:
        ended = agent.extend(batch)["success"].numel()
        episodes += ended
        agent.update(updates_per_episode * ended)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    collector.shutdown()
    return seconds, cpu, episodes


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="mountaincar", choices=["mountaincar", "point"])
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--steps", type=int, default=3000,
                   help="env steps of each collection measurement")
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--frames-per-batch", type=int, default=50,
                   help="per env (times --num-envs in all)")
    p.add_argument("--train-steps", type=int, default=2000,
                   help="env steps of the training measurement (0: skip)")
    p.add_argument("--warmup-steps", type=int, default=1000)
    p.add_argument("--updates-per-episode", type=int, default=40)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    recipe = load_recipe("hac")
    cfg = recipe.parse_config(["--env", a.env, "--levels", str(a.levels)])
    print(f"HAC {a.env}, {a.levels} levels, H = {recipe.horizon(cfg)}, torch threads {a.threads}")
    for n in a.num_envs:
        env, agent = build(recipe, cfg, n)
        steps = max(a.steps // (n * a.frames_per_batch), 1) * n * a.frames_per_batch
        seconds, cpu, episodes = collect(env, agent, steps, n * a.frames_per_batch)
        if not env.is_closed:
            env.close()
        print(f"collection, {n:3d} env(s): {steps / seconds:7.0f} env steps/s wall, "
              f"{steps / cpu:7.0f} per CPU second  ({steps} steps, {episodes} HAC episodes, "
              f"{seconds:.1f} s)")
    if a.train_steps:
        env, agent = build(recipe, cfg, 1)
        collect(env, agent, a.warmup_steps, a.frames_per_batch)
        seconds, cpu, episodes = collect(env, agent, a.train_steps, a.frames_per_batch,
                                         a.updates_per_episode)
        if not env.is_closed:
            env.close()
        print(f"training,     1 env   : {a.train_steps / seconds:7.0f} env steps/s wall, "
              f"{a.train_steps / cpu:7.0f} per CPU second  ({a.train_steps} steps, {episodes} HAC "
              f"episodes with {a.updates_per_episode} updates per level each, {seconds:.1f} s)")


if __name__ == "__main__":
    main()
