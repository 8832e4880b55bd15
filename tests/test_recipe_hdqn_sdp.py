"""recipes/hdqn_sdp.py: smoke run, same-seed determinism, resume, bad input, TensorBoard path."""

from __future__ import annotations

import pytest
from recipes_util import load_recipe, rows, run_smoke, same_seed_runs, tiny_config, without_time

recipe = load_recipe("hdqn_sdp")
tiny = tiny_config(recipe, num_seeds=1, total_frames=800, warmup_frames=200, eval_every=400,
                   eval_episodes=50)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("hdqn_sdp", out, "reward_curve.png", "hdqn/seed0/metrics.csv",
                            "hdqn/seed0/checkpoint.pt", "hdqn/seed0/policy.pt",
                            "dqn/seed1/metrics.csv")
    assert summary["seeds"] == [0, 1]
    assert summary["optimum"] == pytest.approx(0.208)
    for name in ("hdqn", "dqn"):
        assert 0.0 <= summary[f"train/{name}_episode_reward_mean"] <= 1.0
        assert summary[f"time/{name}_wall_seconds"] > 0
    assert "eval/hdqn_episode_reward_mean" in rows(out / "metrics.csv")[0]
    per_batch = rows(out / "hdqn" / "seed0" / "metrics.csv")
    assert "train/eps_meta" in per_batch[0]
    assert len(per_batch) == 4_000 // 16  # a row per collector batch
    assert sum(1 for r in per_batch if r["eval/episode_reward"]) == 4  # every 1000 frames


def test_same_seed_same_metrics(tmp_path):
    a, b = same_seed_runs(recipe, tiny, tmp_path)
    for sub in ("hdqn/seed0/metrics.csv", "dqn/seed0/metrics.csv"):
        a_rows, b_rows = rows(tmp_path / "a" / sub), rows(tmp_path / "b" / sub)
        assert without_time(a_rows) == without_time(b_rows), sub
    assert a["train/hdqn_episode_reward_mean"] == b["train/hdqn_episode_reward_mean"]
    recipe.main(tiny(tmp_path / "c", seed=1, agents="hdqn"))
    assert (without_time(rows(tmp_path / "c" / "hdqn/seed1/metrics.csv"))
            != without_time(rows(tmp_path / "a" / "hdqn/seed0/metrics.csv")))


def test_resume_skips_finished_runs_and_continues_longer_ones(tmp_path):
    out = tmp_path / "run"
    first = recipe.main(tiny(out, agents="hdqn"))
    again = recipe.main(tiny(out, agents="hdqn", resume=True))
    assert again["train/hdqn_episode_reward_mean"] == first["train/hdqn_episode_reward_mean"]
    assert again["time/hdqn_wall_seconds"] == first["time/hdqn_wall_seconds"]  # not retrained
    longer = recipe.main(tiny(out, agents="hdqn", resume=True, total_frames=1_200))
    assert longer["frames"] == 1_200
    frames = [float(r["frames"]) for r in rows(out / "hdqn" / "seed0" / "metrics.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == 1_200  # continued, no duplicated rows


def test_resume_without_checkpoint_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


@pytest.mark.parametrize(("args", "message"), [
    (["--preset", "huge"], "--preset must be one of"),
    (["--agents", "ppo"], "--agents"),
    (["--frames-per-batch", "20"], "--frames-per-batch must be a multiple"),
    (["--device", "not_a_device"], "--device"),
])
def test_bad_flags_are_refused_in_one_line(args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(args)


def test_device_flag_is_a_config_field():
    assert recipe.parse_config(["--device", "cpu"]).device == "cpu"


def test_tensorboard_events_go_to_each_run_folder(tmp_path):
    out = tmp_path / "tb"
    recipe.main(tiny(out, agents="hdqn", logger="tensorboard", total_frames=400))
    run = out / "hdqn" / "seed0"
    assert list((run / "tensorboard").rglob("events.out.tfevents.*"))
    assert not (run / "hdqn").exists()  # the old doubled path hdqn/seed0/hdqn/seed0
