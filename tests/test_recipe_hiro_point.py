"""recipes/hiro_point.py: smoke run, same-seed determinism, resume."""

from __future__ import annotations

import pytest
import torch
from recipes_util import assert_seed_decides, load_recipe, resumed, rows, run_smoke, tiny_config

recipe = load_recipe("hiro_point")
tiny = tiny_config(recipe, total_frames=1600, warmup_frames=400, eval_every=800,
                   checkpoint_every=800)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("hiro_point", out, "learning_curve.png", "trajectory.png")
    assert summary["frames"] == 2400
    assert 0.0 <= summary["eval/success"] <= 1.0
    assert summary["wall_seconds"] > 0
    assert "eval/success" in rows(out / "metrics.csv")[0]


def test_same_seed_same_metrics(tmp_path):
    assert_seed_decides(recipe, tiny, tmp_path, "eval/return")


def test_resume_continues_frames_and_metrics(tmp_path):
    _, after = resumed(recipe, tiny, tmp_path / "run", 800, 1600)
    assert [float(r["frames"]) for r in after] == [400.0, 800.0, 1200.0, 1600.0]  # a row per batch
    assert [r["frames"] for r in after if r["eval/success"] != ""] == ["800.0", "1600.0"]


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


@pytest.mark.parametrize(("args", "message"), [(["--preset", "huge"], "--preset must be one of"),
                                               (["--device", "tpu9"], "--device")])
def test_bad_flags_are_refused(args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(args)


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
