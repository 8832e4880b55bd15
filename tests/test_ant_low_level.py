"""benchmarks/ant_low_level.py: the ring of reachable subgoals, a smoke run, repeatable evaluation."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from recipes_util import load_benchmark, rows

low_level = load_benchmark("ant_low_level")


@settings(max_examples=25, deadline=None)
@given(r_min=st.floats(0.1, 2.0), extra=st.floats(0.0, 2.0), dims=st.sampled_from([2, 15]),
       seed=st.integers(0, 2**16))
def test_ring_goals_lie_in_the_ring_with_the_other_dims_zero(r_min, extra, dims, seed):
    ring = low_level.RingGoal(dims, (r_min, r_min + extra), torch.Generator().manual_seed(seed))
    goal = ring(torch.zeros(64, 30))
    assert goal.shape == (64, dims)
    length = goal[:, :2].norm(dim=-1)
    assert (length >= r_min - 1e-4).all() and (length <= r_min + extra + 1e-4).all()
    assert (goal[:, 2:] == 0).all()


def test_ring_goals_cover_every_direction():
    goal = low_level.RingGoal(2, (0.5, 1.0), torch.Generator().manual_seed(0))(torch.zeros(4000, 30))
    angle = torch.atan2(goal[:, 1], goal[:, 0])
    counts = torch.histc(angle, bins=8, min=-torch.pi, max=torch.pi)
    assert counts.min() > 0.8 * 4000 / 8


@pytest.mark.parametrize("space", ["xy", "full"])
def test_smoke_run_logs_and_evaluates_repeatably(tmp_path, space):
    out = tmp_path / space
    cfg = low_level.parse_config(["--preset", "smoke", "--goal-space", space, "--out", str(out)])
    summary = low_level.main(cfg)
    assert summary["frames"] == 400
    for name in ("metrics.csv", "checkpoint.pt", "policy.pt", "summary.json", "success.png"):
        assert (out / name).stat().st_size > 0, name
    log = rows(out / "metrics.csv")
    assert [float(r["frames"]) for r in log] == [100.0, 200.0, 300.0, 400.0]
    assert log[-1]["train/low_loss_qvalue"] != ""  # updates after the 200 warm-up frames
    assert 0.0 <= summary["eval/success"] <= 1.0
    agent = low_level.build_agent(cfg)
    env = low_level.make_env(cfg, agent)
    assert low_level.evaluate(agent, env, cfg) == low_level.evaluate(agent, env, cfg)


@pytest.mark.parametrize("flags", [["--goal-min", "1.0", "--goal-max", "0.5"],
                                   ["--success-radius", "0"], ["--max-episode-steps", "15"]])
def test_bad_settings_are_refused(flags):
    with pytest.raises(SystemExit, match="error: "):
        low_level.parse_config(["--preset", "smoke", *flags])
