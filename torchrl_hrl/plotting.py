"""Plots the recipes write: learning curves and top-down trajectories with subgoals."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

#: Line styles and markers cycled over the curves of one plot, beside the colours (C0, C1, ...),
#: so that curves stay apart in grey scale and where they overlap.
LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "D", "v", "P")
#: Width of the first (lowest) curve; later ones get thinner down to 1.5, so that a curve
#: drawn over an identical one leaves the first visible around it and through its gaps.
FIRST_LINE_WIDTH = 3.5


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def is_success_metric(*names: str) -> bool:
    """Whether any of ``names`` (an axis label, a curve name) speaks of a success rate."""
    return any("success" in name.lower() for name in names)


def plot_curves(path: Path, curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], *,
                xlabel: str = "frames", ylabel: str = "", title: str = ""):
    """One PNG with one line per named ``(x, y)`` curve; returns the (closed) figure.

    A success rate (``ylabel`` or a curve name containing "success") is drawn on a fixed
    ``[0, 1]`` axis, so that a constant curve reads as what it is. Several curves differ in
    colour, line style and marker, and the earlier ones are drawn wider.

    Raises:
        ValueError: if a success curve leaves ``[0, 1]`` (nothing is written).
    """
    success = is_success_metric(ylabel, *curves)
    if success:
        for name, (_, y) in curves.items():
            outside = [v for v in y if not (math.isnan(v) or 0.0 <= v <= 1.0)]
            if outside:
                raise ValueError(
                    f"curve {name!r} is drawn on a success axis [0, 1] but holds {outside[:3]}"
                )
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    n = len(curves)
    for k, (name, (x, y)) in enumerate(curves.items()):
        if n == 1:
            style = dict(color="C0", linestyle="-", marker="o", markersize=3)
        else:
            width = FIRST_LINE_WIDTH - (FIRST_LINE_WIDTH - 1.5) * k / (n - 1)
            style = dict(color=f"C{k % 10}", linestyle=LINE_STYLES[k % len(LINE_STYLES)],
                         marker=MARKERS[k % len(MARKERS)], linewidth=width,
                         markersize=2 + width)
        # clip_on=False: points at exactly 0 or 1 keep their whole marker on a [0, 1] axis.
        ax.plot(x, y, label=name, clip_on=not success, **style)
    if success:
        ax.set_ylim(0.0, 1.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if n > 1:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def plot_topdown(path: Path, *, positions: torch.Tensor, subgoals: torch.Tensor | None = None,
                 target: Sequence[float] | None = None, walls: torch.Tensor | None = None,
                 bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                 success_radius: float | None = None, title: str = "",
                 regions: Mapping[str, tuple[Sequence, str]] | None = None):
    """Top-down view: walls ``[W, 4]`` (x_lo, y_lo, x_hi, y_hi), the path ``[T, 2]``,
    the absolute subgoals ``s_t + g_t`` ``[K, 2]`` the high level set, and the target;
    returns the (closed) figure.

    ``bounds`` = ``((x_lo, y_lo), (x_hi, y_hi))`` draws the arena's edge (for
    :class:`~torchrl_hrl.envs.PointNavEnv`: ``(env.bounds_low, env.bounds_high)``), so that
    the picture shows the whole arena, not only the part the path crossed.
    ``regions`` adds labelled rectangles drawn over the walls: ``{label: (rects [R, 4], color)}``
    with rects as (x_lo, y_lo, x_hi, y_hi) (e.g. a chasm, movable blocks, apples).

    Raises:
        ValueError: if ``bounds`` is not two (x, y) corners with low < high (nothing is written).
    """
    if bounds is not None:
        low, high = (torch.as_tensor(b, dtype=torch.float32).cpu() for b in bounds)
        if low.shape != (2,) or high.shape != (2,) or not (low < high).all():
            raise ValueError(
                f"bounds must be ((x_lo, y_lo), (x_hi, y_hi)) with lo < hi, got {bounds!r}"
            )
    plt = _pyplot()
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(5, 5))
    if walls is not None:
        for k, (x0, y0, x1, y1) in enumerate(walls.tolist()):
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.6",
                                   label="wall" if k == 0 else None))
    if bounds is not None:
        (x0, y0), (x1, y1) = low.tolist(), high.tolist()
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="black",
                               linewidth=2, label="arena"))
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
    # The view holds every patch (the arena, the walls) and every point, subgoals outside the
    # arena included.
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig
