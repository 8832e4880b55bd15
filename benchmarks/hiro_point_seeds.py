"""HIRO on the point task over seeds, with and without the off-policy correction.

    python benchmarks/hiro_point_seeds.py --seeds 0 1 2 --out runs/doc

Runs recipes/hiro_point.py (default preset) for every seed and variant whose summary.json is
not already in --out, then prints a markdown table (mean +- std over seeds) and writes
docs/img/hiro_point.png (evaluation success vs frames, mean and per-seed curves).
Run it on an otherwise idle machine: the wall times are part of the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from study_util import mean_std, metric_curve, save_figure

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = {"hiro": [], "nocorr": ["--no-correction"]}
LABELS = {"hiro": "HIRO", "nocorr": "HIRO without correction"}


def run(out: Path, variant: str, seed: int, extra: list[str]) -> dict:
    path = out / f"{variant}_s{seed}"
    if not (path / "summary.json").exists():
        subprocess.run([sys.executable, str(ROOT / "recipes" / "hiro_point.py"), "--seed", str(seed),
                        "--out", str(path), *VARIANTS[variant], *extra], check=True)
    return json.loads((path / "summary.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", type=Path, default=Path("runs/doc"))
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "img" / "hiro_point.png")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="flags passed on to the recipe")
    args = parser.parse_args()

    print("| variant | eval success (final) | frames to first success = 1.0 | frames | wall s / run |")
    print("|---|---|---|---|---|")
    curves = {}
    for variant in VARIANTS:
        sums = [run(args.out, variant, s, args.extra) for s in args.seeds]
        cs = [metric_curve(args.out / f"{variant}_s{s}", "eval/success") for s in args.seeds]
        curves[variant] = cs
        first = [next((x for x, y in zip(*c, strict=True) if y >= 1.0), float("nan")) for c in cs]
        print(f"| {LABELS[variant]} | {mean_std([s['eval/success'] for s in sums], '.2f')} | "
              f"{', '.join(f'{f:.0f}' for f in first)} | {sums[0]['frames']} | "
              f"{mean_std([s['wall_seconds'] for s in sums], '.2f')} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (variant, cs), color in zip(curves.items(), ("tab:blue", "tab:orange"), strict=False):
        for x, y in cs:
            ax.plot(x, y, color=color, alpha=0.25, lw=1)
        n = min(len(c[0]) for c in cs)
        ax.plot(cs[0][0][:n], [statistics.mean(c[1][i] for c in cs) for i in range(n)], color=color,
                lw=2, marker="o", ms=3, label=f"{LABELS[variant]} (mean of {len(cs)} seeds)")
    ax.set_xlabel("frames")
    ax.set_ylabel("evaluation success (20 episodes)")
    ax.set_title("HIRO on the point task, far target (8, 8)")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, args.plot)


if __name__ == "__main__":
    main()
