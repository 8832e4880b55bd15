"""recipes/goal_relabel.py: smoke run, same-seed determinism, resume, and relabeling's effect."""

from __future__ import annotations

import os
import signal

import pytest
import torch
from recipes_util import load_recipe, rows, run_smoke, same_seed_runs, tiny_config, without_time

torch.set_num_threads(1)
recipe = load_recipe("goal_relabel")
# A 5x5 arena with 25-step episodes: 200 frames per collector batch.
tiny = tiny_config(recipe, arena=5, max_steps=25, total_frames=400, warmup_frames=200,
                   eval_every=200, eval_episodes=10)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("goal_relabel", out, "success_vs_frames.png")
    for method in ("td3_her", "gcsl", "td3"):
        assert summary[f"{method}/frames"] == 1200
        assert 0.0 <= summary[f"eval/{method}_success"] <= 1.0
        assert summary[f"{method}/wall_seconds"] > 0
    assert summary["frames"] == 3 * 1200 and summary["device"] == "cpu"
    metrics = rows(out / "metrics.csv")
    expected = {"eval/td3_her_success", "eval/gcsl_success", "eval/td3_success", "time/wall_seconds",
                "train/td3_her_loss_qvalue", "train/gcsl_loss_bc", "train/td3_frames"}
    assert expected <= set(metrics[0])
    # a row per collector batch of 400 frames, the frames counted over the methods
    assert len(metrics) == 3 * 3
    assert [float(r["frames"]) for r in metrics] == [400.0 * (i + 1) for i in range(9)]
    assert (out / "policy.pt").exists()


def test_same_seed_same_metrics(tmp_path):
    a, b = same_seed_runs(recipe, tiny, tmp_path)
    for m in ("td3_her", "gcsl", "td3"):
        assert a[f"eval/{m}_final_distance"] == b[f"eval/{m}_final_distance"]
    c = recipe.main(tiny(tmp_path / "c", seed=1, methods="gcsl"))
    assert c["eval/gcsl_final_distance"] != a["eval/gcsl_final_distance"]


def test_resume_skips_the_completed_methods(tmp_path):
    out = tmp_path / "run"
    first = recipe.main(tiny(out, methods="gcsl"))
    before = rows(out / "metrics.csv")
    summary = recipe.main(tiny(out, methods=("gcsl", "td3"), resume=True))
    after = rows(out / "metrics.csv")
    assert summary["eval/gcsl_final_distance"] == first["eval/gcsl_final_distance"]
    assert "eval/td3_success" in summary
    gcsl_after = [{k: v for k, v in r.items() if v and "gcsl" in k} for r in after if r.get("eval/gcsl_success")]
    gcsl_before = [{k: v for k, v in r.items() if v and "gcsl" in k} for r in before]
    assert gcsl_after == gcsl_before
    assert len(after) == len(before) + 2


def test_ctrl_c_then_resume_reruns_the_interrupted_method(tmp_path, monkeypatch):
    """SIGINT during the second method: --resume keeps the first method's rows, reruns the second
    from its start and ends with the uninterrupted run's rows, none twice."""
    recipe.main(tiny(tmp_path / "full", methods=("gcsl", "td3")))
    evaluate, calls = recipe.evaluate, []

    def interrupted(actor, cfg):
        calls.append(1)
        if len(calls) == 3:  # gcsl evaluates at 200 and 400 frames, td3 first at 200 of its own
            os.kill(os.getpid(), signal.SIGINT)
        return evaluate(actor, cfg)

    monkeypatch.setattr(recipe, "evaluate", interrupted)
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        recipe.main(tiny(out, methods=("gcsl", "td3")))
    assert [float(r["frames"]) for r in rows(out / "metrics.csv")] == [200.0, 400.0, 600.0]
    monkeypatch.setattr(recipe, "evaluate", evaluate)
    recipe.main(tiny(out, methods=("gcsl", "td3"), resume=True))
    full = without_time(rows(tmp_path / "full" / "metrics.csv"))
    assert without_time(rows(out / "metrics.csv")) == full


@pytest.mark.parametrize(("args", "message"), [(["--preset", "huge"], "--preset must be one of"),
                                               (["--num-envs", "0"], "--num-envs must be >= 1"),
                                               (["--device", "tpu9"], "--device")])
def test_bad_flags_are_rejected(args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(args)


def test_bad_runs_are_rejected(tmp_path):
    with pytest.raises(SystemExit, match="multiple of num_envs"):
        recipe.main(tiny(tmp_path, total_frames=900))
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_td3_with_her_learns_on_a_tiny_budget(tmp_path):
    """TD3+HER, 4 000 frames on the 5x5 arena: deterministic success at the episode's last step
    >= 0.5 (measured 1.0 with seed 0 at 4 000 frames, 0.02 at 2 000)."""
    cfg = tiny(tmp_path, methods="td3_her", total_frames=4000, warmup_frames=1000, eval_every=4000,
               eval_episodes=50, num_cells=(64, 64), batch_size=128)
    assert recipe.main(cfg)["eval/td3_her_success"] >= 0.5


@pytest.mark.slow
def test_relabeling_beats_no_relabeling_on_the_default_task(tmp_path):
    """The default task (10x10 arena, 50 steps, radius 0.5) at 9 600 frames: both relabeling
    methods >= 0.8 while TD3 without relabeling stays <= 0.2 (measured 1.0 / 1.0 / 0.0, seed 0)."""
    cfg = recipe.parse_config(["--out", str(tmp_path), "--total-frames", "9600"])
    summary = recipe.main(cfg)
    assert summary["eval/td3_her_success"] >= 0.8
    assert summary["eval/gcsl_success"] >= 0.8
    assert summary["eval/td3_success"] <= 0.2
