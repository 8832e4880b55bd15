"""Episodes to solve the delayed choice: PPO on the IG credit reward vs PPO on the delayed reward.

    python benchmarks/ig_choice_study.py --seeds 0 1 2 3 4 --jobs 2 --out runs/ig_choice_study
    python benchmarks/ig_choice_study.py --report-only --out runs/ig_choice_study

Runs recipes/ig_credit.py (default preset: 50-step episodes, 8 envs, a batch of 8 episodes per
PPO update) for every seed and method whose summary.json is not yet in --out, then prints a
markdown table (episodes to solve, i.e. the training episodes collected when the sampling
policy's mean agreement with the cue first reached 0.9, over seeds; an unsolved run counts as
its budget and is marked) and writes docs/img/ig_choice_study.png (evaluation agreement vs
training episodes, per seed and mean). Each method has its own budget of episodes
(``--ig-episodes`` / ``--ppo-episodes``): a run can only be scored up to its budget.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from study_util import mean_std, metric_curve, run_commands, save_figure

ROOT = Path(__file__).resolve().parent.parent
LABELS = {"ig_credit": "PPO + IG credit", "ppo": "PPO, delayed reward"}
EPISODE_LENGTH = 50


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/ig_choice_study"))
    parser.add_argument("--ig-episodes", type=int, default=400)
    parser.add_argument("--ppo-episodes", type=int, default=2000)
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "img" / "ig_choice_study.png")
    args = parser.parse_args()
    budget = {"ig_credit": args.ig_episodes, "ppo": args.ppo_episodes}
    todo = []
    for method in LABELS:
        for seed in args.seeds:
            run = args.out / f"{method}_s{seed}"
            if args.report_only or (run / "summary.json").exists():
                continue
            cmd = [sys.executable, str(ROOT / "recipes" / "ig_credit.py"), "--method", method,
                   "--seed", str(seed), "--total-frames", str(budget[method] * EPISODE_LENGTH),
                   "--checkpoint-every", str(10**9), "--out", str(run)]
            todo.append((args.out / f"{method}_s{seed}.log", cmd))
    run_commands(todo, args.jobs)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    print("| method | seeds | episodes to solve (mean ± std) | per seed | wall s per run |")
    print("|---|---|---|---|---|")
    means = {}
    for (method, label), color in zip(LABELS.items(), ("C0", "C1"), strict=True):
        solved, walls, per_seed, curves = [], [], [], []
        for seed in args.seeds:
            run = args.out / f"{method}_s{seed}"
            summary = json.loads((run / "summary.json").read_text())
            eps = summary["episodes_to_solve"]
            solved.append(eps if eps is not None else budget[method])
            per_seed.append(str(eps) if eps is not None else f">{budget[method]}")
            walls.append(summary["wall_seconds"])
            x, y = metric_curve(run, "eval/success", x_key="eval/episodes")
            ax.plot(x, y, color=color, alpha=0.3, lw=0.8)
            curves.append((x, y))
        means[method] = statistics.mean(solved)
        n = min(len(c[0]) for c in curves)
        mean_curve = [statistics.mean(c[1][i] for c in curves) for i in range(n)]
        ax.plot(curves[0][0][:n], mean_curve, color=color, lw=2, label=label)
        print(f"| {label} | {len(args.seeds)} | {mean_std(solved, '.0f')} | {', '.join(per_seed)} "
              f"| {mean_std(walls, '.0f')} |")
    print(f"ratio (PPO / IG credit, mean episodes; unsolved counted at the budget): "
          f"{means['ppo'] / means['ig_credit']:.1f}x")
    ax.axhline(0.9, color="gray", ls="--", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("eval agreement with the cue (sampling policy)")
    ax.set_title(f"delayed choice, {EPISODE_LENGTH}-step delay, seeds {args.seeds}")
    ax.legend()
    ax.grid(alpha=0.3)
    save_figure(fig, args.plot)


if __name__ == "__main__":
    main()
