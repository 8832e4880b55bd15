"""benchmarks/hiro_ant_trajectory.py: a smoke run's checkpoint evaluated again gives the run's
own last evaluation, and the picture is written."""

from __future__ import annotations

import pytest
from recipes_util import load_benchmark, load_recipe, rows

trajectory = load_benchmark("hiro_ant_trajectory")
hiro_ant = load_recipe("hiro_ant")

FLAGS = ["--preset", "smoke", "--total-frames", "200", "--warmup-frames", "100",
         "--frames-per-batch", "100", "--eval-every", "200", "--checkpoint-every", "200",
         "--eval-episodes", "1", "--max-episode-steps", "20"]


def test_the_checkpoint_evaluates_as_the_run_did(tmp_path):
    run = tmp_path / "run"
    hiro_ant.main(hiro_ant.parse_config([*FLAGS, "--out", str(run)]))
    logged = [r for r in rows(run / "metrics.csv") if r.get("eval/success", "") != ""][-1]
    out = trajectory.main([str(run), "--out", str(tmp_path / "t.png")])
    assert out["frames"] == 200
    assert (tmp_path / "t.png").stat().st_size > 0
    for key, value in out.items():
        if key.startswith("eval/"):
            assert value == pytest.approx(float(logged[key]), rel=1e-5), key
    # one target alone: the same episodes there, and nothing of the other targets
    one = trajectory.main([str(run), "--out", str(tmp_path / "one.png"), "--target", "16", "0"])
    assert one["eval/success"] == one["eval/success_16_0"] == out["eval/success_16_0"]
    assert one["eval/final_distance_16_0"] == pytest.approx(out["eval/final_distance_16_0"])
    assert "eval/success_0_16" not in one and (tmp_path / "one.png").stat().st_size > 0


def test_a_folder_without_a_run_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="not a hiro_ant run folder"):
        trajectory.main([str(tmp_path), "--out", str(tmp_path / "t.png")])
