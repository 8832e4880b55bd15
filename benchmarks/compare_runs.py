"""Compare finished recipe runs: one curve per run from metrics.csv, and a table of final values.

    python benchmarks/compare_runs.py "default s0=runs/gasil_study/hopper_gasil_s0" \
        "centered s0=runs/gasil_study_center/hopper_gasil_s0" --out docs/img/gasil_hopper_variants.png

Each argument is ``LABEL=RUN_DIR`` (split at its last ``=``, so a label may read "K=50"). Prints,
per run, the last value of ``--key``, the mean of its last 5 values and the run's wall time
(summary.json), and draws ``--key`` against frames with the recipes' ``plot_curves``.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from study_util import metric_curve

from torchrl_hrl.plotting import plot_curves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    parser.add_argument("--key", default="eval/return")
    parser.add_argument("--out", type=Path, required=True, help="the plot (png)")
    parser.add_argument("--title", default="")
    args = parser.parse_args()
    curves = {}
    print(f"| run | final {args.key} | mean of the last 5 | wall s |")
    print("|---|---|---|---|")
    for spec in args.runs:
        label, sep, path = spec.rpartition("=")  # the last "=": labels may hold one ("K=50")
        if not sep:
            raise SystemExit(f"expected LABEL=RUN_DIR, got {spec!r}")
        run = Path(path)
        x, y = metric_curve(run, args.key)
        if not y:
            raise SystemExit(f"{run}: no {args.key!r} values in metrics.csv")
        summary = run / "summary.json"
        wall = json.loads(summary.read_text())["wall_seconds"] if summary.exists() else float("nan")
        print(f"| {label} | {y[-1]:,.1f} | {statistics.mean(y[-5:]):,.1f} | {wall:,.0f} |")
        curves[label] = (x, y)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(args.out, curves, ylabel=args.key, title=args.title)
    print(f"plot: {args.out}")


if __name__ == "__main__":
    main()
