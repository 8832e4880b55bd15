"""recipes/hdqn_sdp.py: smoke run, same-seed determinism, resume, bad presets."""

from __future__ import annotations

import json

import pytest
from recipes_util import cli_flags, load_recipe, rows, run_smoke, without_time

recipe = load_recipe("hdqn_sdp")


def tiny(out, **overrides):
    args = ["--preset", "smoke", "--out", str(out), "--num-seeds", "1", "--total-frames", "800",
            "--warmup-frames", "200", "--log-every", "400", "--eval-episodes", "50"]
    args += cli_flags(overrides)
    return recipe.parse_config(args)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    run_smoke("hdqn_sdp", out)
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "reward_curve.png",
                 "hdqn/seed0/metrics.csv", "dqn/seed1/metrics.csv"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seeds"] == [0, 1]
    assert summary["optimum"] == pytest.approx(0.208)
    for name in ("hdqn", "dqn"):
        assert 0.0 <= summary[f"train/{name}_episode_reward_mean"] <= 1.0
        assert summary[f"time/{name}_wall_seconds"] > 0
    assert "eval/hdqn_episode_reward_mean" in rows(out / "metrics.csv")[0]
    assert "train/eps_meta" in rows(out / "hdqn" / "seed0" / "metrics.csv")[0]


def test_same_seed_same_metrics(tmp_path):
    a = recipe.main(tiny(tmp_path / "a"))
    b = recipe.main(tiny(tmp_path / "b"))
    for sub in ("metrics.csv", "hdqn/seed0/metrics.csv", "dqn/seed0/metrics.csv"):
        assert without_time(rows(tmp_path / "a" / sub)) == without_time(rows(tmp_path / "b" / sub)), sub
    assert a["train/hdqn_episode_reward_mean"] == b["train/hdqn_episode_reward_mean"]
    recipe.main(tiny(tmp_path / "c", seed=1))
    assert without_time(rows(tmp_path / "c" / "hdqn/seed1/metrics.csv")) != without_time(rows(tmp_path / "a" / "hdqn/seed0/metrics.csv"))


def test_resume_skips_finished_runs(tmp_path):
    out = tmp_path / "run"
    first = recipe.main(tiny(out, agents="hdqn"))
    again = recipe.main(tiny(out, agents="hdqn", resume=True))
    assert again["train/hdqn_episode_reward_mean"] == first["train/hdqn_episode_reward_mean"]
    assert again["time/hdqn_wall_seconds"] == first["time/hdqn_wall_seconds"]  # not retrained


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_bad_preset_and_agent_are_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])
    with pytest.raises(SystemExit, match="--agents"):
        recipe.parse_config(["--agents", "ppo"])
