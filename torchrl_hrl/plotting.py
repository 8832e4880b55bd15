"""Plots the recipes write: learning curves and top-down trajectories with subgoals."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(path: Path, curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], *,
                xlabel: str = "frames", ylabel: str = "", title: str = "") -> None:
    """One PNG with one line per named ``(x, y)`` curve."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, (x, y) in curves.items():
        ax.plot(x, y, marker="o", markersize=3, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if len(curves) > 1:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_topdown(path: Path, *, positions: torch.Tensor, subgoals: torch.Tensor | None = None,
                 target: Sequence[float] | None = None, walls: torch.Tensor | None = None,
                 success_radius: float | None = None, title: str = "",
                 regions: Mapping[str, tuple[Sequence, str]] | None = None) -> None:
    """Top-down view: walls ``[W, 4]`` (x_lo, y_lo, x_hi, y_hi), the path ``[T, 2]``,
    the absolute subgoals ``s_t + g_t`` ``[K, 2]`` the high level set, and the target.

    ``regions`` adds labelled rectangles drawn over the walls: ``{label: (rects [R, 4], color)}``
    with rects as (x_lo, y_lo, x_hi, y_hi) (e.g. a chasm, movable blocks, apples)."""
    plt = _pyplot()
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(5, 5))
    if walls is not None:
        for x0, y0, x1, y1 in walls.tolist():
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.6"))
    for label, (rects, color) in (regions or {}).items():
        for k, (x0, y0, x1, y1) in enumerate(torch.as_tensor(rects, dtype=torch.float32).tolist()):
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=color, alpha=0.75,
                                   label=label if k == 0 else None))
    pos = positions.detach().cpu()
    ax.plot(pos[:, 0], pos[:, 1], "-", color="tab:blue", lw=1.5, label="path")
    ax.plot(pos[0, 0], pos[0, 1], "o", color="tab:blue", label="start")
    if subgoals is not None and len(subgoals):
        sg = subgoals.detach().cpu()
        ax.plot(sg[:, 0], sg[:, 1], "x", color="tab:orange", ms=8, label="subgoals")
    if target is not None:
        ax.plot(target[0], target[1], "*", color="tab:red", ms=14, label="target")
        if success_radius:
            ax.add_patch(Circle(tuple(target), success_radius, fill=False, color="tab:red", ls="--"))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
