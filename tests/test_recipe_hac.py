"""recipes/hac.py: smoke run, same-seed determinism, resume."""

from __future__ import annotations

import json

import pytest
from recipes_util import cli_flags, load_recipe, rows, run_smoke, without_time

recipe = load_recipe("hac")


def tiny(out, **overrides):
    args = ["--preset", "smoke", "--out", str(out), "--episodes", "4", "--eval-every", "2", "--eval-episodes", "2",
            "--checkpoint-every", "2", "--updates-per-episode", "4"]
    args += cli_flags(overrides)
    return recipe.parse_config(args)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    run_smoke("hac", out)
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "success.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 12 and summary["frames"] > 0
    assert 0.0 <= summary["eval/success"] <= 1.0
    assert summary["wall_seconds"] > 0
    header = rows(out / "metrics.csv")[0]
    assert {"train/success", "train/episodes", "eval/success", "time/wall_seconds"} <= set(header)


def test_same_seed_same_metrics(tmp_path):
    a = recipe.main(tiny(tmp_path / "a"))
    b = recipe.main(tiny(tmp_path / "b"))
    assert without_time(rows(tmp_path / "a" / "metrics.csv")) == without_time(rows(tmp_path / "b" / "metrics.csv"))
    assert a["frames"] == b["frames"]
    recipe.main(tiny(tmp_path / "c", seed=1))
    assert without_time(rows(tmp_path / "c" / "metrics.csv")) != without_time(rows(tmp_path / "a" / "metrics.csv"))


def test_three_levels_on_mountaincar_runs(tmp_path):
    summary = recipe.main(tiny(tmp_path / "mc", env="mountaincar", levels=3, horizon=4, episodes=2, eval_every=2,
                               eval_episodes=1))
    assert summary["levels"] == 3 and 1 <= summary["frames"] <= 2 * 4 ** 3


def test_resume_continues_the_same_run(tmp_path):
    full = tmp_path / "full"
    recipe.main(tiny(full))
    out = tmp_path / "run"
    recipe.main(tiny(out, episodes=2))
    summary = recipe.main(tiny(out, episodes=4, resume=True))
    assert summary["episodes"] == 4
    assert without_time(rows(out / "metrics.csv")) == without_time(rows(full / "metrics.csv"))


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_bad_cli_values_are_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])
    with pytest.raises(SystemExit, match="--levels"):
        recipe.parse_config(["--levels", "9"])
