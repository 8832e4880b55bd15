"""Smoke tests of benchmarks/ant_walk_td3.py: both envs train, write their files and resume."""

from __future__ import annotations

import doctest
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from recipes_util import load_benchmark, rows

ant_walk = load_benchmark("ant_walk_td3")


def run(out: Path, *flags: str) -> dict:
    """The smoke preset: 200 random frames, then an update per frame; eval, checkpoint every 200."""
    return ant_walk.main(ant_walk.parse_config(["--preset", "smoke", "--out", str(out), *flags]))


def test_docstring_examples():
    assert doctest.testmod(ant_walk).failed == 0


def test_forward_reward_is_ant_v5s_definition_on_the_project_ant():
    env = ant_walk.ForwardAntEnv(max_episode_steps=5)
    env.reset(seed=0)
    x0 = float(env.data.qpos[0])
    # Half the ±30 range on every actuator: ctrl cost 0.5 * 8 * 0.5 ** 2 = 1.
    _, reward, terminated, _, info = env.step(np.full(8, 15.0))
    x_velocity = (float(env.data.qpos[0]) - x0) / env.dt
    assert info["x_velocity"] == pytest.approx(x_velocity)
    assert reward == pytest.approx(x_velocity + 1.0 - 1.0)
    assert not terminated
    env.set_state(qpos=np.r_[0.0, 0.0, 1.5])  # torso above the healthy range
    assert env.step(np.zeros(8))[2]


def test_project_ant_trains_and_resumes_without_duplicated_rows(tmp_path):
    out = tmp_path / "project"
    first = run(out, "--env", "project", "--total-frames", "300")
    assert first["frames"] == 300
    for name in ("config.json", "metrics.csv", "checkpoint.pt", "policy.pt", "summary.json",
                 "distance_per_second.png"):
        assert (out / name).stat().st_size > 0, name
    evals = [r for r in rows(out / "metrics.csv") if r["eval/return"]]
    assert [float(r["frames"]) for r in evals] == [200.0, 300.0]
    for key in ("eval/return", "eval/x_distance", "eval/distance_per_second"):
        assert np.isfinite(float(evals[-1][key])), key
    # The checkpoint holds the stored frames, not the buffer's 10,000-frame capacity.
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["agent"]["buffer"]["rows"] == 300

    # A row logged after the checkpoint, as if the process had been killed before the next one.
    with (out / "metrics.csv").open("a") as f:
        f.write("350.0" + "," * (len(evals[0]) - 1) + "\n")
    second = run(out, "--env", "project", "--total-frames", "500", "--resume")
    assert second["frames"] == 500
    all_rows = rows(out / "metrics.csv")
    assert [float(r["frames"]) for r in all_rows] == [100.0, 200.0, 300.0, 400.0, 500.0]
    assert np.isfinite(float(all_rows[-1]["train/loss_qvalue"]))  # updates after the warm-up
    assert any(r["train/episode_return"] for r in all_rows)  # 50-step episodes end in batches
    assert json.loads((out / "summary.json").read_text())["frames"] == 500
    assert torch.load(out / "checkpoint.pt", weights_only=True)["agent"]["buffer"]["rows"] == 500


def test_ant_v5_trains_and_writes_its_files(tmp_path):
    out = tmp_path / "v5"
    summary = run(out, "--env", "v5")
    assert summary["dt"] == pytest.approx(0.05)
    assert summary["frames"] == 400
    assert (out / "distance_per_second.png").stat().st_size > 0
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["agent"]["buffer"]["stored"]["observation"].shape == (400, 105)


@pytest.mark.parametrize("flags, message", [
    (["--total-frames", "450"], "--total-frames must be a multiple of --frames-per-batch"),
    (["--num-cells", "0"], "--num-cells must be positive layer sizes"),
    (["--sigma-fraction", "-1"], "--sigma-fraction must be >= 0"),
])
def test_bad_flags_fail_with_one_line(flags, message):
    with pytest.raises(SystemExit, match=message):
        ant_walk.parse_config(["--preset", "smoke", *flags])


def test_resume_refuses_other_run_flags(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    cfg = ant_walk.parse_config(["--preset", "smoke", "--out", str(out)])
    (out / "config.json").write_text(json.dumps(ant_walk.dataclasses.asdict(cfg)))
    (out / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(SystemExit, match="--env 'project' -> 'v5'"):
        run(out, "--env", "v5", "--resume")
    with pytest.raises(SystemExit, match="empty"):  # same flags: the damaged checkpoint is next
        run(out, "--resume")
    assert (out / "checkpoint.pt").read_bytes() == b""
