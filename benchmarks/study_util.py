"""What the multi-run study scripts share: running recipe commands in parallel, mean ± std."""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from torchrl_hrl.plotting import LINE_STYLES

ROOT = Path(__file__).resolve().parents[1]


def import_recipe(name: str):
    """``recipes/<name>.py`` as a module (recipes/ is not a package)."""
    if str(ROOT / "recipes") not in sys.path:
        sys.path.insert(0, str(ROOT / "recipes"))
    return importlib.import_module(name)


def final_evaluation(folder: Path, episodes: int) -> dict:
    """``episodes`` greedy episodes of a finished run's saved policy (``recipes/evaluate.py RUN
    --episodes N``), computed once: kept in the run's evaluation.json and read back from there."""
    saved = folder / "evaluation.json"
    if saved.exists():
        done = json.loads(saved.read_text())
        if done.get("episodes") == episodes:
            return done
    return import_recipe("evaluate").main([str(folder), "--episodes", str(episodes)])


def add_final_episodes_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--final-episodes", type=int, default=100,
                   help="greedy episodes of each run's final evaluation (default 100)")


def check_final_episodes(args: argparse.Namespace) -> None:
    if args.final_episodes < 1:
        raise SystemExit(f"error: --final-episodes must be >= 1, got {args.final_episodes}")


def run_commands(todo: list[tuple[Path, list[str]]], jobs: int) -> None:
    """Run ``(log, command)`` pairs, ``jobs`` at a time with one thread each; output appended to ``log``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    todo, running, failed = list(todo), [], []
    while todo or running:
        while todo and len(running) < max(jobs, 1):
            log, cmd = todo.pop(0)
            log.parent.mkdir(parents=True, exist_ok=True)
            print(f"start: {' '.join(cmd[1:])}", flush=True)
            with log.open("a") as f:
                running.append((subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env), log))
        time.sleep(2)
        for proc, log in list(running):
            if proc.poll() is not None:
                running.remove((proc, log))
                print(f"{'done' if proc.returncode == 0 else 'FAILED'} (log {log})", flush=True)
                if proc.returncode:
                    failed.append(str(log))
    if failed:
        raise SystemExit(f"{len(failed)} run(s) failed, see {', '.join(failed)}")


def add_study_flags(p: argparse.ArgumentParser, *, seeds: int, frames: int, out: str,
                    extra_example: str) -> None:
    """The flags every seeds-x-methods study takes: --seeds --frames --out --jobs --extra."""
    p.add_argument("--seeds", type=int, default=seeds)
    p.add_argument("--frames", type=int, default=frames)
    p.add_argument("--out", default=out)
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one torch thread each)")
    p.add_argument("--report-only", action="store_true",
                   help="build the table and plots from the runs that finished; start none")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help=f"flags passed on to every run, e.g. --extra {extra_example}")


def check_study_flags(args: argparse.Namespace) -> None:
    for name in ("seeds", "frames", "jobs"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name} must be >= 1, got {getattr(args, name)}")


def clear_unresumable(path: Path) -> None:
    """Remove a run folder without a checkpoint (a run cut before its first one): the recipes
    refuse to write over its metrics.csv, and there is nothing in it to resume."""
    if path.is_dir() and not (path / "checkpoint.pt").exists():
        shutil.rmtree(path)


def finished(folder: Path) -> bool:
    """Whether the run in ``folder`` ran to its end (the recipes write summary.json last)."""
    return (folder / "summary.json").exists()


def run_missing(runs: list[tuple[Path, list[str]]], jobs: int, *,
                report_only: bool = False) -> set[Path]:
    """Runs each ``(folder, command)`` whose run has not finished (its log in the folder),
    ``jobs`` at a time; finished runs are kept as they are, and an unfinished one without a
    checkpoint starts over. With ``report_only`` nothing starts (the unfinished runs may be
    running elsewhere). Returns the folders of the finished runs."""
    todo = [(folder / "log.txt", cmd) for folder, cmd in runs if not finished(folder)]
    if report_only:
        print(f"{len(runs) - len(todo)} of {len(runs)} runs finished; --report-only: "
              f"reporting those, starting none")
    else:
        for log, _ in todo:
            clear_unresumable(log.parent)
        print(f"{len(runs) - len(todo)} of {len(runs)} runs finished already; running {len(todo)}")
        run_commands(todo, jobs)
    return {folder for folder, _ in runs if finished(folder)}


def runs_head(head: str, done: int, total: int) -> str:
    """A table's heading, saying so when only ``done`` of its ``total`` runs are in it."""
    return head if done == total else f"{head}; {done} of {total} runs finished, only those here"


def mean_std(xs: list[float], fmt: str = ".3f") -> str:
    """``"m ± s"`` (sample std; 0 for one value)."""
    return f"{statistics.mean(xs):{fmt}} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:{fmt}}"


def save_figure(fig, path: Path) -> None:
    """Lay out, write (creating the folder) and close a matplotlib figure, and say where it went."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"plot: {path}")


def metric_curve(run: Path, key: str, x_key: str = "frames") -> tuple[list[float], list[float]]:
    """``(x, y)`` of the rows of ``run/metrics.csv`` that logged ``key``."""
    with (run / "metrics.csv").open() as f:
        logged = [r for r in csv.DictReader(f) if r.get(key)]
    return [float(r[x_key]) for r in logged], [float(r[key]) for r in logged]


def mean_curve(runs: list[Path], key: str) -> tuple[list[float], list[float], list[float]]:
    """Frames at which every run logged ``key``, the mean over runs there and the std."""
    curves = [dict(zip(*metric_curve(run, key), strict=True)) for run in runs]
    frames = sorted(set.intersection(*(set(c) for c in curves)))
    values = [[c[f] for c in curves] for f in frames]
    return (frames, [statistics.mean(v) for v in values],
            [statistics.stdev(v) if len(v) > 1 else 0.0 for v in values])


def plot_mean_curves(ax, runs: dict[str, list[Path]], key: str) -> None:
    """One line per method (the mean of ``key`` over its finished runs) in a band of ± one std;
    a method with no finished run draws nothing (its colour stays its own)."""
    for k, (method, folders) in enumerate(runs.items()):
        folders = [f for f in folders if finished(f)]
        if not folders:
            continue
        frames, mean, std = mean_curve(folders, key)
        ax.plot(frames, mean, label=f"{method} ({len(folders)} seeds)", color=f"C{k}",
                linestyle=LINE_STYLES[k % len(LINE_STYLES)], marker="o", markersize=3)
        ax.fill_between(frames, [m - s for m, s in zip(mean, std, strict=True)],
                        [m + s for m, s in zip(mean, std, strict=True)], color=f"C{k}",
                        alpha=0.15)
    ax.set_xlabel("frames")
    ax.set_ylabel(f"{key} (mean ± std over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
