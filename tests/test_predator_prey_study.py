"""benchmarks/predator_prey_study.py on smoke runs: every run, its finals, the curves, resuming."""

from __future__ import annotations

import json

import pytest
from recipes_util import load_benchmark

study = load_benchmark("predator_prey_study")


def test_the_study_runs_every_method_and_seed_and_reports_them(tmp_path):
    out = tmp_path / "study"
    cut = out / "iddpg" / "seed0"  # a run cut before its first checkpoint: it starts over
    cut.mkdir(parents=True)
    (cut / "metrics.csv").write_text("frames\n60\n")
    argv = ["--seeds", "1", "--frames", "240", "--out", str(out), "--final-episodes", "3",
            "--extra", "--preset", "smoke"]
    report = study.main(argv)
    assert [(r["method"], r["seed"], r["frames"]) for r in report["runs"]] == [
        ("igasil", 0, 240), ("iddpg", 0, 240)]
    for run in report["runs"]:
        assert 0.0 <= run["eval/share_11"] <= 1.0 and run["eval/captures"] >= 0.0
        # the finals are a fresh evaluation of the saved policy, of --final-episodes episodes
        final = json.loads((out / run["method"] / "seed0" / "evaluation.json").read_text())
        assert final["episodes"] == 3 and final["eval/return"] == run["eval/return"]
    assert json.loads((out / "results.json").read_text())["runs"] == report["runs"]
    table = (out / "results.md").read_text().splitlines()
    assert table[2].startswith("| method | seeds |") and len(table) == 6
    assert (out / "curves.png").stat().st_size > 0
    # A finished study runs nothing again: the same finals come back, nothing re-evaluated.
    summary, final = out / "igasil" / "seed0" / "summary.json", out / "igasil" / "seed0" / "evaluation.json"
    stamps = summary.stat().st_mtime_ns, final.stat().st_mtime_ns
    assert study.main(argv)["runs"] == report["runs"]
    assert (summary.stat().st_mtime_ns, final.stat().st_mtime_ns) == stamps
    # --report-only starts none of the missing seeds and reports the finished ones.
    partial = study.main(["--report-only", "--seeds", "2", *argv[2:]])
    assert partial["runs"] == report["runs"] and not (out / "igasil" / "seed1").exists()
    assert "2 of 4 runs finished" in (out / "results.md").read_text()
    # A method with no finished run keeps its row, with nothing in it.
    study.main(["--report-only", "--methods", "igasil", "maddpg", *argv[:-3]])
    text = (out / "results.md").read_text()
    assert "| maddpg | 0 | - | - | - |" in text and "1 of 2 runs finished" in text


@pytest.mark.parametrize("argv", [["--methods", "qmix"], ["--seeds", "0"], ["--frames", "0"],
                                  ["--final-episodes", "0"]])
def test_bad_flags_are_refused_before_anything_runs(tmp_path, argv):
    with pytest.raises(SystemExit, match="error"):
        study.main([*argv, "--out", str(tmp_path / "study")])
    assert not (tmp_path / "study").exists()


greedy = load_benchmark("predator_prey_greedy")


def test_greedy_stats_of_a_smoke_run_count_every_move(tmp_path):
    recipe = study.recipe
    run = tmp_path / "run"
    recipe.main(recipe.parse_config(["--preset", "smoke", "--env", "predator_prey", "--method",
                                     "iddpg", "--out", str(run)]))
    out = greedy.main([str(run), "--episodes", "2"])[str(run)]
    assert sum(out["moves"].values()) == 2 * 60 * 2  # two predators, 60 steps, 2 episodes
    assert out["shaped_reward_per_step"] <= 11.0 and out["captures_per_episode"] >= 0.0
    with pytest.raises(SystemExit):
        greedy.main([str(tmp_path / "nowhere")])


probe = load_benchmark("igasil_discriminator_probe")


def test_discriminator_probe_reads_every_move_of_every_agent(tmp_path):
    recipe = study.recipe
    run = tmp_path / "run"
    # ranked by the shaped reward, so that the smoke run's buffers hold episodes (no capture in it)
    recipe.main(recipe.parse_config(["--preset", "smoke", "--env", "predator_prey", "--rank-by", "reward",
                                     "--out", str(run)]))
    out = probe.main([str(run), "--samples", "64"])
    assert sorted(out) == ["agent 0", "agent 1"]
    for row in out.values():
        assert len(row["mean_logit_per_move"]) == 5
        assert abs(sum(row["argmax_share_per_move"]) - 1.0) < 1e-6
        assert sum(row["replay_moves"]) == sum(row["good_moves"]) == 64
        assert row["logit_spread_over_moves"] >= 0.0
    iddpg = tmp_path / "iddpg"
    recipe.main(recipe.parse_config(["--preset", "smoke", "--env", "predator_prey", "--method", "iddpg",
                                     "--out", str(iddpg)]))
    with pytest.raises(SystemExit, match="only igasil has discriminators"):
        probe.main([str(iddpg)])
    empty = tmp_path / "empty"  # the default capture ranking: nothing captured, nothing trained
    recipe.main(recipe.parse_config(["--preset", "smoke", "--env", "predator_prey", "--out", str(empty)]))
    with pytest.raises(SystemExit, match="buffers are empty"):
        probe.main([str(empty)])
