"""Ship steering over seeds: flat REINFORCE against the hierarchical learner, gate and region task.

    python benchmarks/hpg_ship_seeds.py --seeds 0 1 2 --out runs/doc/hpg           # default preset
    python benchmarks/hpg_ship_seeds.py --seeds 0 --out runs/doc/hpg_paper -- --preset paper

Runs recipes/hpg_ship_steering.py once per (learner, seed) whose summary.json is not already in
--out, ``--jobs`` at a time (one thread each), then prints a markdown table (success in the last
1000 training episodes and greedy evaluation, mean +- std over seeds, per-seed values, the mean
wall time of a run) and writes docs/img/hpg_ship_steering_success.png (training success per 1000
episodes, mean over seeds, per task). Flags after ``--`` go to the recipe.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from study_util import mean_std, metric_curve, run_commands, save_figure

ROOT = Path(__file__).resolve().parent.parent

LEARNERS = ("flat", "hierarchical")
TASKS = ("gate", "region")
COLORS = {"flat": "tab:blue", "hierarchical": "tab:orange"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/doc/hpg"))
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "img" / "hpg_ship_steering_success.png")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="after --: flags passed on to the recipe")
    args = parser.parse_args()
    extra = args.extra[1:] if args.extra[:1] == ["--"] else args.extra
    path = {(lr, s): args.out / f"{lr}_s{s}" for lr in args.learners for s in args.seeds}
    todo = [(p.with_suffix(".log"), [sys.executable, str(ROOT / "recipes" / "hpg_ship_steering.py"), "--learners",
                                     lr, "--seed", str(s), "--out", str(p), *extra])
            for (lr, s), p in path.items() if not (p / "summary.json").exists()]
    run_commands(todo, args.jobs)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    print("| run | seeds | training success, last 1000 episodes | per seed | greedy eval | per seed | wall s |")
    print("|---|---|---|---|---|---|---|")
    fig, axes = plt.subplots(1, len(TASKS), figsize=(10, 4), sharey=True)
    for task, ax in zip(TASKS, axes, strict=True):
        for lr in args.learners:
            sums = [json.loads((path[lr, s] / "summary.json").read_text()) for s in args.seeds]
            final = [x[f"{task}/{lr}/final_success"] for x in sums]
            greedy = [x[f"{task}/{lr}/eval_success"] for x in sums]
            wall = [x[f"{task}/{lr}/wall_seconds"] for x in sums]
            print(f"| {task}, {lr} | {', '.join(map(str, args.seeds))} | {mean_std(final)} | "
                  f"{', '.join(f'{v:.3f}' for v in final)} | {mean_std(greedy)} | "
                  f"{', '.join(f'{v:.3f}' for v in greedy)} | {statistics.mean(wall):.0f} |")
            key, x_key = f"train/{task}/{lr}/success", f"train/{task}/{lr}/episodes"
            curves = [metric_curve(path[lr, s], key, x_key) for s in args.seeds]
            for x, y in curves:
                ax.plot(x, y, color=COLORS[lr], alpha=0.25, lw=1)
            n = min(len(x) for x, _ in curves)
            ax.plot(curves[0][0][:n], [statistics.mean(y[i] for _, y in curves) for i in range(n)],
                    color=COLORS[lr], lw=2, label=f"{lr} (mean of {len(curves)} seeds)")
        ax.set_title(f"{task} task")
        ax.set_xlabel("episodes")
        ax.grid(alpha=0.3)
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("successes per 1000 training episodes")
    axes[0].legend(loc="lower right")
    save_figure(fig, args.plot)


if __name__ == "__main__":
    main()
