"""What the recipe and benchmark tests share: import a script, run a recipe, read its metrics."""

from __future__ import annotations

import csv
import importlib.util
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
    """``benchmarks/<name>.py`` as a module."""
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


def run_smoke(name: str, out, *extra: str, timeout: int = 300) -> None:
    """Run ``recipes/<name>.py --preset smoke --out OUT`` as a user does, in a fresh process."""
    subprocess.run([sys.executable, str(RECIPES / f"{name}.py"), "--preset", "smoke", "--out", str(out), *extra],
                   check=True, timeout=timeout)


def rows(path) -> list[dict[str, str]]:
    """The rows of a metrics.csv."""
    with open(path) as f:
        return list(csv.DictReader(f))


def without_time(rs: list[dict[str, str]]) -> list[dict[str, str]]:
    """Rows without their ``time/`` columns (wall-clock values differ between identical runs)."""
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]
