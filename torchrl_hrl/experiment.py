"""What every recipe writes: run folder, config.json, metrics.csv, checkpoints, summary.json.

Kept in one place so that each recipe stays a readable training loop (DESIGN.md,
principles 5-7).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch


def run_dir(recipe: str, out: str | None) -> Path:
    """``out`` or ``runs/<recipe>/<timestamp>``, created."""
    path = Path(out) if out else Path("runs") / recipe / time.strftime("%Y%m%d-%H%M%S")
    path.mkdir(parents=True, exist_ok=True)
    return path


def parse_preset_config(config_cls: type, presets: Mapping[str, Mapping[str, Any]], argv: list[str],
                        default: str = "default"):
    """A recipe's config from its CLI: ``--preset`` picks the defaults, any other flag overrides them.

    Examples:
        >>> from dataclasses import dataclass
        >>> @dataclass
        ... class Config:
        ...     preset: str = "default"
        ...     frames: int = 100
        >>> parse_preset_config(Config, {"default": {}, "smoke": {"frames": 10}}, ["--preset", "smoke"])
        Config(preset='smoke', frames=10)
        >>> parse_preset_config(Config, {"default": {}, "smoke": {"frames": 10}}, ["--preset", "smoke", "--frames", "5"])
        Config(preset='smoke', frames=5)
    """
    import tyro

    preset = argv[argv.index("--preset") + 1] if "--preset" in argv[:-1] else default
    if preset not in presets:
        raise SystemExit(f"--preset must be one of {sorted(presets)}, got {preset!r}")
    base = dataclasses.replace(config_cls(), preset=preset, **presets[preset])
    return tyro.cli(config_cls, default=base, args=argv)


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def write_config(path: Path, config: Any) -> None:
    write_json(path / "config.json", dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config))


class MetricsWriter:
    """Appends rows of scalars to ``metrics.csv`` (columns grow as new names appear).

    Also forwards each row to a TorchRL logger (``"tensorboard"``, ``"wandb"``, ...) when one is
    named. On resume, rows logged after the checkpoint's frame are dropped so the file
    continues exactly where the checkpoint left it.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> w = MetricsWriter(d)
        >>> w.log({"eval/success": 0.5}, frames=100)
        >>> w.log({"train/loss": 1.0}, frames=200)
        >>> (d / "metrics.csv").read_text().splitlines()[0]
        'frames,eval/success,train/loss'
    """

    def __init__(self, directory: Path, *, logger: str | None = None, exp_name: str = "run",
                 resume_frames: int | None = None):
        self.path = Path(directory) / "metrics.csv"
        self.rows: list[dict[str, float]] = []
        if resume_frames is not None and self.path.exists():
            with self.path.open() as f:
                self.rows = [
                    {k: float(v) for k, v in r.items() if v != ""}
                    for r in csv.DictReader(f)
                    if float(r["frames"]) <= resume_frames
                ]
            self._rewrite()
        self.logger = None
        if logger and logger != "csv":
            from torchrl.record.loggers import get_logger

            self.logger = get_logger(logger, logger_name=str(directory), experiment_name=exp_name)

    def _columns(self) -> list[str]:
        cols = ["frames"]
        for r in self.rows:
            cols += [k for k in r if k not in cols]
        return cols

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._columns())
            w.writeheader()
            w.writerows(self.rows)
        os.replace(tmp, self.path)

    def log(self, metrics: Mapping[str, float], frames: int) -> None:
        row = {"frames": float(frames), **{k: float(v) for k, v in metrics.items()}}
        new_cols = any(k not in self._columns() for k in row)
        self.rows.append(row)
        if new_cols or not self.path.exists():
            self._rewrite()
        else:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._columns()).writerow(row)
        if self.logger is not None:
            for k, v in metrics.items():
                self.logger.log_scalar(k, float(v), step=frames)

    def series(self, name: str) -> tuple[list[float], list[float]]:
        """``(frames, values)`` of one metric."""
        pts = [(r["frames"], r[name]) for r in self.rows if name in r]
        return [p[0] for p in pts], [p[1] for p in pts]


def save_checkpoint(path: Path, state: Mapping[str, Any]) -> None:
    """``torch.save`` to a temporary file, then rename: a crash never leaves half a checkpoint."""
    tmp = Path(str(path) + ".tmp")
    torch.save(dict(state), tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``."""
    if not Path(path).exists():
        raise FileNotFoundError(f"no checkpoint at {path}: nothing to resume")
    return torch.load(path, weights_only=True)


def rng_state() -> dict[str, torch.Tensor]:
    return {"torch": torch.get_rng_state()}


def set_rng_state(state: Mapping[str, torch.Tensor]) -> None:
    torch.set_rng_state(state["torch"])
