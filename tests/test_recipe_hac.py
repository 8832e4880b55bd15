"""recipes/hac.py: smoke run, same-seed determinism, resume, batched envs, CLI errors."""

from __future__ import annotations

import pytest
from recipes_util import load_recipe, rows, run_smoke, same_seed_runs, tiny_config, without_time

recipe = load_recipe("hac")
tiny = tiny_config(recipe, total_frames=200, eval_every=100, eval_episodes=2, checkpoint_every=100,
                   updates_per_episode=4, frames_per_batch=25)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("hac", out, "policy.pt", "success.png")
    assert summary["frames"] == 800 and summary["episodes"] > 0
    assert 0.0 <= summary["eval/success"] <= 1.0
    assert summary["wall_seconds"] > 0
    header = rows(out / "metrics.csv")[0]
    assert {"train/success", "train/episodes", "eval/success", "time/wall_seconds",
            "train/level0/loss_value"} <= set(header)


def test_same_seed_same_metrics(tmp_path):
    a, b = same_seed_runs(recipe, tiny, tmp_path)
    assert a["frames"] == b["frames"] == 200 and a["episodes"] == b["episodes"]
    recipe.main(tiny(tmp_path / "c", seed=1))
    c_rows, a_rows = rows(tmp_path / "c" / "metrics.csv"), rows(tmp_path / "a" / "metrics.csv")
    assert without_time(c_rows) != without_time(a_rows)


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


@pytest.mark.parametrize(("args", "message"), [(["--preset", "huge"], "--preset must be one of"),
                                               (["--levels", "9"], "--levels"),
                                               (["--num-envs", "0"], "--num-envs"),
                                               (["--total-frames", "-5"], "--total-frames")])
def test_bad_cli_values_are_rejected(args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(args)


def test_preset_with_equals_sign_applies_the_preset():
    assert recipe.parse_config(["--preset=smoke"]) == recipe.parse_config(["--preset", "smoke"])
