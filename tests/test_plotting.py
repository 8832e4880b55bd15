"""The recipes' plots, checked on their matplotlib objects: axes, line styles, arena patches."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.colors import to_rgba
from matplotlib.patches import Rectangle

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.plotting import plot_curves, plot_topdown

FRAMES = [0.0, 1_000.0, 2_000.0]


@pytest.mark.parametrize("ylabel, name", [("evaluation success", "HIRO"),
                                          ("", "eval/success"),
                                          ("Success rate", "training")])
def test_a_success_axis_is_fixed_to_zero_one(tmp_path, ylabel, name):
    fig = plot_curves(tmp_path / "c.png", {name: (FRAMES, [0.0, 0.0, 0.0])}, ylabel=ylabel)
    assert fig.axes[0].get_ylim() == (0.0, 1.0)
    assert (tmp_path / "c.png").stat().st_size > 0


def test_another_metric_keeps_its_own_scale(tmp_path):
    fig = plot_curves(tmp_path / "c.png", {"HIRO": (FRAMES, [-900.0, -400.0, -100.0])},
                      ylabel="eval/return")
    low, high = fig.axes[0].get_ylim()
    assert low <= -900.0 and -100.0 <= high < 0.0


def test_a_success_curve_outside_zero_one_is_refused_before_writing(tmp_path):
    with pytest.raises(ValueError, match="'HIRO'.*success axis"):
        plot_curves(tmp_path / "c.png", {"HIRO": (FRAMES, [0.0, 1.5, 2.0])}, ylabel="success")
    assert not (tmp_path / "c.png").exists()


@settings(max_examples=10, deadline=None)
@given(n=st.integers(min_value=2, max_value=10))
def test_curves_differ_in_colour_style_and_marker_and_a_hidden_one_shows(tmp_path_factory, n):
    """n identical curves: every line has its own colour, no two neighbours share a line style
    or a marker, and each line is wider than the one drawn over it."""
    path = tmp_path_factory.mktemp("curves") / "c.png"
    same = (FRAMES, [0.2, 0.5, 0.5])
    fig = plot_curves(path, {f"run {k}": same for k in range(n)}, ylabel="success")
    lines = fig.axes[0].get_lines()
    assert len(lines) == n
    assert len({to_rgba(line.get_color()) for line in lines}) == n
    for below, above in zip(lines, lines[1:], strict=False):
        assert below.get_linestyle() != above.get_linestyle()
        assert below.get_marker() != above.get_marker()
        assert below.get_linewidth() > above.get_linewidth()
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == [
        f"run {k}" for k in range(n)
    ]


def arena_patches(ax) -> list[Rectangle]:
    return [p for p in ax.patches if isinstance(p, Rectangle) and p.get_label() == "arena"]


def test_the_open_arena_is_drawn_and_in_view(tmp_path):
    env = PointNavEnv()
    path = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, 1.0]])
    fig = plot_topdown(tmp_path / "t.png", positions=path, target=(8.0, 8.0), walls=env.walls,
                       bounds=(env.bounds_low, env.bounds_high), success_radius=1.0)
    ax = fig.axes[0]
    (arena,) = arena_patches(ax)
    assert arena.get_xy() == (-10.0, -10.0)
    assert (arena.get_width(), arena.get_height()) == (20.0, 20.0)
    assert not arena.get_fill()
    (x_lo, x_hi), (y_lo, y_hi) = ax.get_xlim(), ax.get_ylim()
    assert x_lo <= -10.0 and x_hi >= 10.0 and y_lo <= -10.0 and y_hi >= 10.0


def test_the_u_maze_walls_and_a_subgoal_outside_the_arena_are_drawn(tmp_path):
    env = PointNavEnv(maze="u")
    beyond = env.bounds_high[0].item() + 6.0
    subgoals = torch.tensor([[beyond, 3.0]])  # past the maze's right edge
    fig = plot_topdown(tmp_path / "t.png", positions=torch.zeros(3, 2), subgoals=subgoals,
                       walls=env.walls, bounds=(env.bounds_low, env.bounds_high))
    ax = fig.axes[0]
    walls = [p for p in ax.patches if isinstance(p, Rectangle) and p.get_fill()]
    assert len(walls) == len(env.walls) > 0
    assert {tuple(round(v, 4) for v in p.get_xy()) for p in walls} == {
        (x0, y0) for x0, y0, _, _ in env.walls.tolist()
    }
    assert len(arena_patches(ax)) == 1
    assert ax.get_xlim()[1] >= beyond


@pytest.mark.parametrize("bounds", [((1.0, 0.0), (0.0, 1.0)), ((0.0,), (1.0,))])
def test_bad_bounds_are_refused_before_writing(tmp_path, bounds):
    with pytest.raises(ValueError, match="bounds must be"):
        plot_topdown(tmp_path / "t.png", positions=torch.zeros(2, 2), bounds=bounds)
    assert not (tmp_path / "t.png").exists()
