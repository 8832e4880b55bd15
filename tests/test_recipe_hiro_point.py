"""recipes/hiro_point.py: smoke run, same-seed determinism, resume."""

from __future__ import annotations

import json

import pytest
import torch
from recipes_util import cli_flags, load_recipe, rows, run_smoke, without_time

recipe = load_recipe("hiro_point")


def tiny(out, **overrides):
    args = ["--preset", "smoke", "--out", str(out), "--total-frames", "1600", "--warmup-frames", "400",
            "--eval-every", "800", "--checkpoint-every", "800"]
    args += cli_flags(overrides)
    return recipe.parse_config(args)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    run_smoke("hiro_point", out)
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "learning_curve.png",
                 "trajectory.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2400
    assert 0.0 <= summary["eval/success"] <= 1.0
    assert summary["wall_seconds"] > 0
    assert "eval/success" in rows(out / "metrics.csv")[0]


def test_same_seed_same_metrics(tmp_path):
    a = recipe.main(tiny(tmp_path / "a"))
    b = recipe.main(tiny(tmp_path / "b"))
    ra, rb = rows(tmp_path / "a" / "metrics.csv"), rows(tmp_path / "b" / "metrics.csv")
    assert without_time(ra) == without_time(rb)
    assert a["eval/return"] == b["eval/return"]
    c = recipe.main(tiny(tmp_path / "c", seed=1))
    assert c["eval/return"] != a["eval/return"]


def test_resume_continues_frames_and_metrics(tmp_path):
    out = tmp_path / "run"
    recipe.main(tiny(out, total_frames=800))
    first = rows(out / "metrics.csv")
    summary = recipe.main(tiny(out, total_frames=1600, resume=True))
    after = rows(out / "metrics.csv")
    assert summary["frames"] == 1600
    # The rows before the resume are kept as they were (new columns may appear, empty there).
    assert [{k: v for k, v in r.items() if k in f} for r, f in zip(after, first, strict=False)] == first
    assert [float(r["frames"]) for r in after] == [400.0, 800.0, 1200.0, 1600.0]  # a row per batch
    assert [r["frames"] for r in after if r["eval/success"] != ""] == ["800.0", "1600.0"]


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_unknown_preset_is_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])


def test_checkpoint_holds_the_stored_frames_not_the_buffer_capacity(tmp_path):
    out = tmp_path / "run"
    recipe.main(tiny(out, total_frames=800))
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    low = ckpt["agent"]["low_buffer"]
    assert low["rows"] == 800 and low["stored"]["observation"].shape == (800, 2)
    # Not the 200k-row buffers' preallocated capacity (about 100 MB here).
    assert (out / "checkpoint.pt").stat().st_size < 2_000_000
    # policy.pt: the acting modules alone, loadable into a freshly built agent's policy.
    cfg = recipe.with_task_defaults(tiny(out))
    agent = recipe.build_agent(cfg, recipe.make_env(cfg, cfg.num_envs))
    agent.policy.load_state_dict(torch.load(out / "policy.pt", weights_only=True)["policy"])


def test_device_flag_is_a_config_field():
    assert recipe.parse_config(["--device", "cpu"]).device == "cpu"
    with pytest.raises(SystemExit, match="--device"):
        recipe.parse_config(["--device", "tpu9"])
