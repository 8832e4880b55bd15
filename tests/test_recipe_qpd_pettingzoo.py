"""recipes/qpd_pettingzoo.py: smoke runs of every method, merged groups, determinism, resume,
bad input."""

from __future__ import annotations

import math

import pytest
from recipes_util import assert_seed_decides, load_recipe, resumed, rows, run_smoke, tiny_config

recipe = load_recipe("qpd_pettingzoo")
tiny = tiny_config(recipe)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it (QMIX on spread)."""
    out = tmp_path / "smoke"
    summary = run_smoke("qpd_pettingzoo", out, "policy.pt", "learning_curve.png")
    assert summary["frames"] == 200
    # 25 steps of 3 agents, each paid at most 0 (negative distances and collisions)
    assert -1e4 < summary["eval/return"] < 0
    per_batch = rows(out / "metrics.csv")
    assert len(per_batch) == 200 // 50
    assert per_batch[-1]["train/loss"] and math.isfinite(float(per_batch[-1]["train/loss"]))


@pytest.mark.parametrize("method", ["coma", "vdn", "iql", "qpd"])
def test_every_method_trains_on_spread(tmp_path, method):
    summary = recipe.main(tiny(tmp_path / method, method=method))
    assert summary["frames"] == 200 and summary["eval/return"] < 0
    last = rows(tmp_path / method / "metrics.csv")[-1]
    losses = [k for k in last if k.startswith("train/") and "loss" in k and last[k]]
    assert losses, f"{method} logged no loss"


@pytest.mark.parametrize("method", ["qmix", "coma", "iql", "qpd"])
def test_two_groups_of_different_sizes(tmp_path, method):
    """speaker_listener: QMIX and COMA merge the groups, IQL keeps a learner per group."""
    summary = recipe.main(tiny(tmp_path / method, method=method, env="speaker_listener"))
    assert summary["frames"] == 200 and summary["eval/return"] < 0
    if method == "iql":
        assert "train/speaker_loss" in rows(tmp_path / method / "metrics.csv")[-1]


def test_qpd_draws_one_episodes_credit(tmp_path):
    recipe.main(tiny(tmp_path / "qpd", method="qpd"))
    assert (tmp_path / "qpd" / "credit.png").stat().st_size > 0


@pytest.mark.parametrize("method", ["qmix", "coma"])
def test_same_seed_same_metrics_and_another_seed_differs(tmp_path, method):
    assert_seed_decides(recipe, tiny_config(recipe, method=method), tmp_path, "eval/return")


def test_resume_continues_without_duplicated_rows(tmp_path):
    _, after = resumed(recipe, tiny, tmp_path / "run", 100, 200)
    frames = [float(r["frames"]) for r in after]
    assert frames == sorted(set(frames)) and frames[-1] == 200


@pytest.mark.parametrize(("args", "message"), [
    (["--num-envs", "0"], "--num-envs must be >= 1"),
    (["--frames-per-batch", "51"], "multiple of --num-envs"),
    (["--updates-per-batch", "0"], "--updates-per-batch must be >= 1"),
    (["--max-cycles", "-1"], "--max-cycles must be >= 0"),
    (["--qpd-horizon", "-1"], "--qpd-horizon must be >= 0"),
    (["--eval-episodes", "0"], "--eval-episodes must be >= 1"),
])
def test_bad_arguments_exit_with_one_line(tmp_path, args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(["--preset", "smoke", "--out", str(tmp_path / "x"), *args])
    assert not (tmp_path / "x").exists()


def test_unknown_method_or_task_is_refused(tmp_path, capsys):
    for flag, value in (("--method", "qtran"), ("--env", "tag")):
        with pytest.raises(SystemExit):
            recipe.parse_config(["--preset", "smoke", flag, value])
        assert value in capsys.readouterr().err


def test_qpd_flags_reach_the_loss():
    cfg = recipe.parse_config(["--preset", "smoke", "--method", "qpd", "--qpd-horizon", "3",
                               "--qpd-terminal-at-end", "--qpd-critic-interactions"])
    env = recipe.make_env(cfg)
    loss = recipe.make_agent(cfg, env, "cpu").loss
    assert loss.horizon == 3 and loss.tensor_keys.terminated == "done"
    assert all(a > 0 for a in loss.critic_network.module.interactions)
    env.close()
