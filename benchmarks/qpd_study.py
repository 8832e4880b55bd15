"""QPD, COMA, QMIX, VDN and IQL on the cooperative tasks: seeds x methods x tasks at one budget.

    python benchmarks/qpd_study.py --envs spread speaker_listener --seeds 3 --frames 150000 \\
        --out runs/qpd_study
    python benchmarks/qpd_study.py --envs spread --methods qmix vdn --seeds 3 --frames 2000 \\
        --out /tmp/qpd_tiny --extra --preset smoke             # a tiny check of the plumbing

Every (task, method, seed) is one run of ``recipes/qpd_pettingzoo.py`` (its default preset,
``--total-frames F``, then ``--extra`` flags) in ``<out>/<task>/<method>/seed<k>``, ``--jobs`` at
a time in their own processes. The study is resumable: a run whose summary.json exists is not
run again, and a cut run (a checkpoint without a summary) continues with ``--resume``.

Prints and writes ``<out>/results.md`` (mean ± std over seeds of the final ``eval/return`` per
method and task), ``<out>/results.json`` (every run's final return, frames, wall seconds) and
``<out>/<task>.png`` (each method's mean evaluation curve over seeds, a band of ± one std).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from study_util import mean_std, plot_mean_curves, run_commands, save_figure

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import qpd_pettingzoo as recipe  # noqa: E402

from torchrl_hrl.plotting import _pyplot  # noqa: E402

KEY = "eval/return"


def run_folder(out: Path, task: str, method: str, seed: int) -> Path:
    return out / task / method / f"seed{seed}"


def command(folder: Path, task: str, method: str, seed: int, frames: int,
            extra: list[str]) -> list[str]:
    resume = ["--resume"] if (folder / "checkpoint.pt").exists() else []
    return [sys.executable, str(ROOT / "recipes" / "qpd_pettingzoo.py"), "--env", task,
            "--method", method, "--seed", str(seed), "--out", str(folder), *extra,
            "--total-frames", str(frames), *resume]


def plot_task(path: Path, task: str, runs: dict[str, list[Path]]) -> None:
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    plot_mean_curves(ax, runs, KEY)
    ax.set_title(f"{task}: greedy team return")
    save_figure(fig, path)


def table(results: list[dict], tasks: list[str], methods: list[str]) -> str:
    lines = ["| method | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for method in methods:
        cells = []
        for task in tasks:
            finals = [r["return"] for r in results if r["task"] == task and r["method"] == method]
            cells.append(f"{mean_std(finals, '.2f')} (n={len(finals)})" if finals else "-")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["spread", "speaker_listener"])
    p.add_argument("--methods", nargs="+", default=list(recipe.METHODS))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=150_000)
    p.add_argument("--out", default="runs/qpd_study")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one torch thread each)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags passed on to every run, e.g. --extra --num-envs 8")
    args = p.parse_args(argv)
    bad = [t for t in args.envs if t not in recipe.TASKS]
    bad += [m for m in args.methods if m not in recipe.METHODS]
    if bad:
        raise SystemExit(f"error: unknown tasks/methods {bad} (tasks {recipe.TASKS}, methods "
                         f"{recipe.METHODS})")
    for name in ("seeds", "frames", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name} must be >= 1, got {getattr(args, name)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(t, m, s) for t in args.envs for m in args.methods for s in range(args.seeds)]
    todo = []
    for task, method, seed in runs:
        folder = run_folder(out, task, method, seed)
        if not (folder / "summary.json").exists():
            todo.append((folder / "log.txt",
                         command(folder, task, method, seed, args.frames, args.extra)))
    print(f"{len(runs) - len(todo)} of {len(runs)} runs finished already; running {len(todo)}")
    run_commands(todo, args.jobs)
    results = []
    for task, method, seed in runs:
        summary = json.loads((run_folder(out, task, method, seed) / "summary.json").read_text())
        results.append({"task": task, "method": method, "seed": seed, "return": summary[KEY],
                        "frames": summary["frames"], "wall_seconds": summary["wall_seconds"]})
    text = table(results, args.envs, args.methods)
    print(f"final {KEY} at {args.frames} frames, mean ± std over seeds:\n{text}")
    (out / "results.md").write_text(f"final {KEY} at {args.frames} frames, mean ± std over "
                                    f"{args.seeds} seeds\n\n{text}\n")
    report = {"runs": results, "frames": args.frames, "seeds": args.seeds, "extra": args.extra}
    (out / "results.json").write_text(json.dumps(report, indent=1))
    for task in args.envs:
        plot_task(out / f"{task}.png", task, {m: [run_folder(out, task, m, s)
                                                 for s in range(args.seeds)]
                                             for m in args.methods})
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
