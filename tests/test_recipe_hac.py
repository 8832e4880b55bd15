"""recipes/hac.py: smoke run, same-seed determinism, resume, batched envs, CLI errors."""

from __future__ import annotations

import json

import pytest
from recipes_util import cli_flags, load_recipe, rows, run_smoke, without_time

recipe = load_recipe("hac")


def tiny(out, **overrides):
    args = ["--preset", "smoke", "--out", str(out), "--total-frames", "200", "--eval-every", "100",
            "--eval-episodes", "2", "--checkpoint-every", "100", "--updates-per-episode", "4",
            "--frames-per-batch", "25"]
    args += cli_flags(overrides)
    return recipe.parse_config(args)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    run_smoke("hac", out)
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "policy.pt",
                 "success.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 800 and summary["episodes"] > 0
    assert 0.0 <= summary["eval/success"] <= 1.0
    assert summary["wall_seconds"] > 0
    header = rows(out / "metrics.csv")[0]
    assert {"train/success", "train/episodes", "eval/success", "time/wall_seconds",
            "train/level0/loss_value"} <= set(header)


def test_same_seed_same_metrics(tmp_path):
    a = recipe.main(tiny(tmp_path / "a"))
    b = recipe.main(tiny(tmp_path / "b"))
    ra, rb = rows(tmp_path / "a" / "metrics.csv"), rows(tmp_path / "b" / "metrics.csv")
    assert without_time(ra) == without_time(rb)
    assert a["frames"] == b["frames"] == 200 and a["episodes"] == b["episodes"]
    recipe.main(tiny(tmp_path / "c", seed=1))
    assert without_time(rows(tmp_path / "c" / "metrics.csv")) != without_time(ra)


def test_three_levels_on_mountaincar_runs(tmp_path):
    summary = recipe.main(tiny(tmp_path / "mc", env="mountaincar", levels=3, horizon=4,
                               total_frames=100,
                               eval_every=100, eval_episodes=1))
    assert summary["levels"] == 3 and summary["frames"] == 100
    # An episode lasts at most H**k = 64 steps: at least one ended in 100 steps.
    assert summary["episodes"] >= 1


def test_batched_envs_collect_the_same_budget(tmp_path):
    summary = recipe.main(tiny(tmp_path / "batched", num_envs=4, total_frames=400))
    # 100 steps per env, and an episode lasts at most H**k = 100 steps: each env finished one.
    assert summary["frames"] == 400 and summary["episodes"] >= 4


def test_resume_continues_the_run(tmp_path):
    full = tmp_path / "full"
    recipe.main(tiny(full))
    out = tmp_path / "run"
    first = recipe.main(tiny(out, total_frames=100))
    summary = recipe.main(tiny(out, resume=True))
    assert summary["frames"] == 200 and summary["episodes"] >= first["episodes"]
    resumed, uninterrupted = rows(out / "metrics.csv"), rows(full / "metrics.csv")
    assert [r["frames"] for r in resumed] == [r["frames"] for r in uninterrupted]  # no row twice
    # Up to the checkpoint the learner is the same (model, buffers, RNGs): so are its rows.
    assert without_time(resumed)[:4] == without_time(uninterrupted)[:4]


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_bad_cli_values_are_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])
    with pytest.raises(SystemExit, match="--levels"):
        recipe.parse_config(["--levels", "9"])
    with pytest.raises(SystemExit, match="--num-envs"):
        recipe.parse_config(["--num-envs", "0"])
    with pytest.raises(SystemExit, match="--total-frames"):
        recipe.parse_config(["--total-frames", "-5"])
    assert recipe.parse_config(["--preset=smoke"]) == recipe.parse_config(["--preset", "smoke"])
