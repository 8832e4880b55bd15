"""What the recipe and benchmark tests share: import a script, build a tiny config, run a recipe,
read its metrics, and the checks every recipe passes (smoke run, same-seed runs, resume)."""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "recipes"
BENCHMARKS = ROOT / "benchmarks"


def load_script(path: Path, name: str):
    """The script at ``path`` imported as the module ``name`` (recipes/ and benchmarks/ are not
    packages)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the script runs
    spec.loader.exec_module(module)
    return module


def load_recipe(name: str):
    """``recipes/<name>.py`` as a module."""
    return load_script(RECIPES / f"{name}.py", f"recipe_{name}")


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module (with benchmarks/ importable, as when it is run, for
    the helpers the study scripts share)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    return load_script(BENCHMARKS / f"{name}.py", name)


def cli_flags(overrides: dict) -> list[str]:
    """``{"total_frames": 800, "correction": False, "cells": (8, 8)}`` ->
    ``["--total-frames", "800", "--no-correction", "--cells", "8", "8"]``."""
    args = []
    for k, v in overrides.items():
        flag = f"--{k.replace('_', '-')}"
        if isinstance(v, bool):
            args += [flag] if v else [f"--no-{flag[2:]}"]
        elif isinstance(v, tuple):
            args += [flag, *map(str, v)]
        else:
            args += [flag, str(v)]
    return args


def run_smoke(name: str, out, *files: str, timeout: int = 300) -> dict:
    """Run ``recipes/<name>.py --preset smoke --out OUT`` as a user does, in a fresh process; check
    that the run folder holds what every run writes and ``files``; return its summary.json."""
    command = [sys.executable, str(RECIPES / f"{name}.py"), "--preset", "smoke", "--out", str(out)]
    subprocess.run(command, check=True, timeout=timeout)
    for file in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", *files):
        assert (out / file).exists(), file
    return json.loads((out / "summary.json").read_text())


def rows(path) -> list[dict[str, str]]:
    """The rows of a metrics.csv."""
    with open(path) as f:
        return list(csv.DictReader(f))


def without_time(rs: list[dict[str, str]]) -> list[dict[str, str]]:
    """Rows without their ``time/`` columns (wall-clock values differ between identical runs)."""
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]


def tiny_config(recipe, **defaults):
    """``tiny(out, **overrides)``: ``recipe``'s config for ``--preset smoke --out OUT`` with
    ``defaults`` then ``overrides`` as flags (spelled by :func:`cli_flags`)."""

    def tiny(out, **overrides):
        flags = cli_flags({**defaults, **overrides})
        return recipe.parse_config(["--preset", "smoke", "--out", str(out), *flags])

    return tiny


def same_seed_runs(recipe, tiny, tmp_path, **overrides) -> tuple[dict, dict]:
    """Two runs with the same settings (folders a and b): check that their metrics.csv rows are
    equal but for the wall-clock columns, and return both summaries."""
    a = recipe.main(tiny(tmp_path / "a", **overrides))
    b = recipe.main(tiny(tmp_path / "b", **overrides))
    a_rows, b_rows = rows(tmp_path / "a" / "metrics.csv"), rows(tmp_path / "b" / "metrics.csv")
    assert without_time(a_rows) == without_time(b_rows)
    return a, b


def assert_seed_decides(recipe, tiny, tmp_path, key: str) -> None:
    """The same seed twice: the same metrics.csv rows (but for time) and ``summary[key]``; seed 1:
    another ``summary[key]``."""
    a, b = same_seed_runs(recipe, tiny, tmp_path)
    assert a[key] == b[key]
    c = recipe.main(tiny(tmp_path / "c", seed=1))
    assert c[key] != a[key]


def resumed(recipe, tiny, out, first_frames: int, total_frames: int, **overrides):
    """Run to ``first_frames``, then ``--resume`` to ``total_frames``: check that the resumed run
    reports ``total_frames`` and keeps the first run's rows as they were (new columns may appear,
    empty there); return its summary and its metrics.csv rows."""
    recipe.main(tiny(out, total_frames=first_frames, **overrides))
    first = rows(out / "metrics.csv")
    summary = recipe.main(tiny(out, total_frames=total_frames, resume=True, **overrides))
    after = rows(out / "metrics.csv")
    assert summary["frames"] == total_frames
    kept = [{k: v for k, v in r.items() if k in f} for r, f in zip(after, first, strict=False)]
    assert kept == first
    return summary, after
