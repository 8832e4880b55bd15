"""Ship-steering learners' throughput: episodes per second of training, this tree against another.

    python benchmarks/hpg_throughput.py                              # this tree
    python benchmarks/hpg_throughput.py --baseline-ref 3af3ca3       # and a commit's tree, same run
    python benchmarks/hpg_throughput.py --episodes 200 --rounds 1    # a quick look

Each (task, learner) runs ``--rounds`` training rounds of ``--episodes`` episodes from seed 0 with
the recipe's default settings (recipes/hpg_ship_steering.py) and reports episodes and ship steps
per second (wall time, one thread). With ``--baseline-ref`` the same measurement runs first on the
files of that commit (``git archive``, in a temporary folder; the learners before they stepped
ShipSteeringEnv are built through their old constructors), learner by learner just before this
tree's, so both rows come from one run under the same machine load. ``--rollout`` adds how the
flat learner's collection alone compares between ``rollout_episodes`` (the learners' loop,
finished ships dropped) and ``env.rollout(..., break_when_all_done=True)`` (finished ships kept
in the batch).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
TASKS = ("gate", "region")
LEARNERS = ("flat", "hierarchical")
#: recipes/hpg_ship_steering.py's defaults that differ from the learners' own.
HIERARCHICAL = dict(top_tilings=8, q_lr=0.5, low_lr=3.0, learn_std=False)


def build(task: str, learner: str, generator: torch.Generator):
    """The recipe's default learner, through whichever API the imported tree has."""
    from torchrl_hrl import hpg
    from torchrl_hrl.envs.ship_steering import TASKS as SHIP_TASKS

    distances = 5 if task == "region" else 1
    if hasattr(hpg, "make_flat_ship_learner"):
        if learner == "flat":
            return hpg.make_flat_ship_learner(task, generator=generator)
        return hpg.make_hierarchical_ship_learner(
            task, num_distances=distances, generator=generator, **HIERARCHICAL
        )
    if learner == "flat":  # the constructors before the learners stepped the env
        return hpg.FlatShipLearner(SHIP_TASKS[task], generator=generator)
    return hpg.HierarchicalShipLearner(
        SHIP_TASKS[task], num_distances=distances, generator=generator, **HIERARCHICAL
    )


def measure(tasks, learners, episodes: int, rounds: int) -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for task in tasks:
        for learner in learners:
            agent = build(task, learner, torch.Generator().manual_seed(0))
            steps, start = 0.0, time.perf_counter()
            for _ in range(rounds):
                steps += agent.run(episodes)["steps"]
            wall = time.perf_counter() - start
            rows.append(
                {
                    "task": task,
                    "learner": learner,
                    "episodes_per_s": episodes * rounds / wall,
                    "steps_per_s": steps / wall,
                    "wall_s": wall,
                }
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


@contextlib.contextmanager
def archived_tree(ref: str):
    """The files of commit ``ref`` in a temporary folder, importable as ``torchrl_hrl``."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        # the package-dir mapping: envs/ is torchrl_hrl.envs
        (Path(tmp) / "torchrl_hrl" / "envs").symlink_to(Path(tmp) / "envs")
        yield tmp


def measure_in(tree: str, task: str, learner: str, args) -> dict:
    """:func:`measure` of one learner, ``torchrl_hrl`` imported from ``tree`` (a subprocess)."""
    # this script, importing the other tree: the same measurement on both
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--json",
        "--episodes",
        str(args.episodes),
        "--rounds",
        str(args.rounds),
        "--tasks",
        task,
        "--learners",
        learner,
    ]
    env = {**os.environ, "PYTHONPATH": tree, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=tree).stdout
    return json.loads(out.strip().splitlines()[-1])[0]


def compare_rollouts(episodes: int, max_steps: int) -> list[dict]:
    """The flat learner's collection alone: ``rollout_episodes`` against ``env.rollout``."""
    from tensordict import TensorDict

    from torchrl_hrl.hpg import rollout_episodes

    torch.set_num_threads(1)
    rows = []
    for name in ("rollout_episodes", "env.rollout(break_when_all_done=True)"):
        flat = build("gate", "flat", torch.Generator().manual_seed(0))
        env, policy = flat.env, flat.policy
        start = time.perf_counter()
        with torch.no_grad():
            td = env.reset(TensorDict(batch_size=[episodes]))
            if name == "rollout_episodes":
                t = rollout_episodes(env, policy, td, max_steps=max_steps).shape[1]
            else:
                t = env.rollout(
                    max_steps,
                    policy,
                    tensordict=td,
                    auto_reset=False,
                    break_when_any_done=False,
                    break_when_all_done=True,
                ).shape[1]
        wall = time.perf_counter() - start
        rows.append(
            {
                "collection": name,
                "episodes": episodes,
                "steps": t,
                "ms_per_step": 1e3 * wall / t,
                "episodes_per_s": episodes / wall,
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--episodes", type=int, default=1000, help="episodes per round (the recipe's window)"
    )
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    parser.add_argument("--baseline-ref", help="a git commit whose learners to measure first")
    parser.add_argument(
        "--rollout", action="store_true", help="also compare the two ways to collect"
    )
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.episodes < 1 or args.rounds < 1:
        raise SystemExit("error: --episodes and --rounds must be >= 1")
    if args.json:
        print(json.dumps(measure(args.tasks, args.learners, args.episodes, args.rounds)))
        return
    # one learner at a time, the other tree just before this one: both see the same machine load
    before, after = [], []
    with contextlib.ExitStack() as stack:
        tree = stack.enter_context(archived_tree(args.baseline_ref)) if args.baseline_ref else None
        for task in args.tasks:
            for learner in args.learners:
                if tree is not None:
                    before.append(measure_in(tree, task, learner, args))
                after += measure([task], [learner], args.episodes, args.rounds)
    print(f"{args.rounds} round(s) of {args.episodes} episodes, seed 0, recipe defaults, 1 thread")
    print("| run | tree | episodes/s | ship steps/s | wall s |\n|---|---|---|---|---|")
    for label, rows in ((args.baseline_ref, before), ("this tree", after)):
        for r in rows:
            print(
                f"| {r['task']}/{r['learner']} | {label} | {r['episodes_per_s']:.1f} | "
                f"{r['steps_per_s']:,.0f} | {r['wall_s']:.1f} |"
            )
    if args.rollout:
        rows = compare_rollouts(args.episodes, 6000)
        print(
            "\n| flat gate collection, untrained policy | episodes | steps | ms/step | episodes/s |"
        )
        print("|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['collection']} | {r['episodes']} | {r['steps']} | {r['ms_per_step']:.2f} | "
                f"{r['episodes_per_s']:.1f} |"
            )


if __name__ == "__main__":
    main()
