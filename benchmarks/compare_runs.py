"""Compare finished recipe runs: one curve per run from metrics.csv, and a table of final values.

    python benchmarks/compare_runs.py "default s0=runs/gasil_study/hopper_gasil_s0" \
        "centered s0=runs/gasil_study_center/hopper_gasil_s0" --out docs/img/gasil_hopper_variants.png

Each argument is ``LABEL=RUN_DIR`` (split at its last ``=``, so a label may read "K=50"). Prints,
per run, the last value of ``--key``, the mean of its last 5 values and the run's wall time
(summary.json), and draws ``--key`` against frames with the recipes' ``plot_curves``.

``--ratio-to LABEL`` adds, at every frame count where both were evaluated, each other run's value
as a fraction of that run's, and with ``--at-least X`` how many of those fractions reach ``X``:

    python benchmarks/compare_runs.py "v5=runs/ant_walk/v5_seed0" "project=runs/ant_walk/project_seed0" \
        --key eval/distance_per_second --ratio-to v5 --at-least 0.5 --out walk.png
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
    parser.add_argument("--ratio-to", metavar="LABEL", help="print the other runs as fractions of this one")
    parser.add_argument("--at-least", type=float, help="with --ratio-to: count the fractions >= this")
    args = parser.parse_args()
    if args.at_least is not None and args.ratio_to is None:
        raise SystemExit("--at-least needs --ratio-to")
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
    if args.ratio_to is not None:
        print_ratios(curves, args.ratio_to, args.at_least)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(args.out, curves, ylabel=args.key, title=args.title)
    print(f"plot: {args.out}")


def print_ratios(curves: dict, reference: str, at_least: float | None) -> None:
    """Each run's value over the reference run's, at the frames both evaluated."""
    if reference not in curves:
        raise SystemExit(f"--ratio-to {reference!r} is none of the runs' labels: {list(curves)}")
    ref = dict(zip(*curves[reference], strict=True))
    others = {label: dict(zip(*xy, strict=True)) for label, xy in curves.items() if label != reference}
    frames = sorted(set(ref).intersection(*others.values()))
    print(f"\n| frames | {' | '.join(f'{label} / {reference}' for label in others)} |")
    print("|---|" + "---|" * len(others))
    for f in frames:
        cells = [f"{run[f] / ref[f]:.2f}" if ref[f] else "n/a" for run in others.values()]
        print(f"| {f:,.0f} | {' | '.join(cells)} |")
    if at_least is not None:
        for label, run in others.items():
            hits = sum(1 for f in frames if ref[f] and run[f] / ref[f] >= at_least)
            print(f"{label}: >= {at_least:g} of {reference} at {hits} of {len(frames)} common evaluations")


if __name__ == "__main__":
    main()
