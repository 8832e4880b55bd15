"""benchmarks/coma_critic_probe.py: the agents' value gap by hand, smoke runs of both tasks, refusals."""

from __future__ import annotations

import math

import pytest
import torch
from recipes_util import load_benchmark, load_recipe

probe = load_benchmark("coma_critic_probe")
recipe = load_recipe("qpd_pettingzoo")


def test_agent_gap_by_hand():
    q = torch.tensor([[1.0, 2.0], [1.5, 2.0], [1.0, 4.0]])  # three agents' values over two slots
    # pairs (0, 1): 0.5, 0; (0, 2): 0, 2; (1, 2): 0.5, 2
    assert probe.agent_gap(q) == pytest.approx((5.0 / 6.0, 2.0))


@pytest.mark.parametrize("task", ["spread", "speaker_listener"])  # one group, and a merged padded one
def test_probe_of_a_smoke_run(tmp_path, task):
    out = tmp_path / task
    recipe.main(recipe.parse_config(["--preset", "smoke", "--env", task, "--method", "coma",
                                     "--out", str(out)]))
    (row,) = probe.main([str(out), "--envs", "2"])
    assert row["env"] == task and row["steps"] == 2 * recipe.EPISODE_LENGTH[task]
    numbers = [row[k] for k in ("e_pi_q_before", "e_pi_q_after", "agent_gap_mean",
                                "agent_gap_max", "slot_spread_mean")]
    assert all(math.isfinite(x) for x in numbers)
    assert 0.0 <= row["agent_gap_mean"] <= row["agent_gap_max"]
    assert 0.0 <= row["greedy_is_critic_best"] <= 1.0 and row["slot_spread_mean"] > 0


def test_other_methods_and_bad_flags_are_refused(tmp_path):
    out = tmp_path / "vdn"
    recipe.main(recipe.parse_config(["--preset", "smoke", "--method", "vdn", "--out", str(out)]))
    with pytest.raises(SystemExit, match="COMA runs"):
        probe.main([str(out)])
    with pytest.raises(SystemExit, match="envs"):
        probe.main([str(out), "--envs", "0"])
