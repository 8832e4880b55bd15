"""recipes/igasil_pettingzoo.py: smoke runs of every method and task, determinism, resume, bad input."""

from __future__ import annotations

import pytest
from recipes_util import load_recipe, rows, run_smoke, same_seed_runs, tiny_config, without_time

from torchrl_hrl.saved_policy import load_policy

recipe = load_recipe("igasil_pettingzoo")
tiny = tiny_config(recipe)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("igasil_pettingzoo", out, "policy.pt", "learning_curve.png")
    assert summary["frames"] == 320
    assert summary["eval/payoff"] in {11.0, -30.0, 0.0, 7.0, 6.0, 5.0}
    per_batch = rows(out / "metrics.csv")
    assert len(per_batch) == 320 // 8
    assert "train/loss_discriminator" in per_batch[-1] and per_batch[-1]["train/loss_discriminator"]


@pytest.mark.parametrize("method", ["iddpg", "maddpg", "iql"])
def test_every_method_trains_and_saves_a_loadable_policy(tmp_path, method):
    summary = recipe.main(tiny(tmp_path / method, method=method, env="penalty", k=-50))
    assert summary["eval/payoff"] in {10.0, 0.0, -50.0, 2.0}
    policy = load_policy(tmp_path / method / "policy.pt")
    assert policy is not None


@pytest.mark.parametrize("method", ["igasil", "iddpg"])
def test_predator_prey_runs_whole_episodes(tmp_path, method):
    summary = recipe.main(recipe.parse_config(
        ["--preset", "smoke", "--env", "predator_prey", "--method", method,
         "--out", str(tmp_path / method)]))
    assert summary["frames"] == 240
    assert 0.0 <= summary["eval/share_11"] <= 1.0
    # trained on the shaped reward, evaluated on the capture payoffs alone (integers)
    cfg = recipe.parse_config(["--env", "predator_prey"])
    assert (cfg.distance_shaping, cfg.updates_per_batch, cfg.lr) == (0.1, 10, 1e-3)
    assert (cfg.rank_by, cfg.reward_form) == ("capture_payoff", "neg_log_one_minus_expert_prob")
    assert float(summary["eval/return"]).is_integer()


def test_pettingzoo_backend_matches_the_torch_twin_config(tmp_path):
    summary = recipe.main(tiny(tmp_path / "pz", backend="pettingzoo", num_envs=1,
                               frames_per_batch=8, total_frames=64, eval_every=32,
                               checkpoint_every=32))
    assert summary["frames"] == 64


def test_same_seed_same_metrics_and_another_seed_differs(tmp_path):
    same_seed_runs(recipe, tiny, tmp_path)
    recipe.main(tiny(tmp_path / "c", seed=1))
    assert (without_time(rows(tmp_path / "c" / "metrics.csv"))
            != without_time(rows(tmp_path / "a" / "metrics.csv")))


def test_resume_continues_without_duplicated_rows(tmp_path):
    out = tmp_path / "run"
    recipe.main(tiny(out))
    longer = recipe.main(tiny(out, resume=True, total_frames=480))
    assert longer["frames"] == 480
    frames = [float(r["frames"]) for r in rows(out / "metrics.csv")]
    assert frames == sorted(set(frames)) and frames[-1] == 480


@pytest.mark.parametrize(("args", "message"), [
    (["--num-envs", "0"], "--num-envs must be >= 1"),
    (["--frames-per-batch", "12"], "multiple of --num-envs"),
    (["--updates-per-batch", "0"], "--updates-per-batch must be >= 1"),
    (["--rank-by", "capture_payoff"], "predator-prey's, not climbing's"),
])
def test_bad_arguments_exit_with_one_line(tmp_path, args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(["--preset", "smoke", "--out", str(tmp_path / "x"), *args])


def test_igasil_options_run_episodes_of_several_steps(tmp_path):
    """The survival-bonus form clipped, sub-trajectories of 2 steps, 4-step repeated games."""
    summary = recipe.main(tiny(tmp_path / "opts", reward_form="neg_log_one_minus_expert_prob",
                               imitation_clip=5.0, subtrajectory_length=2, episode_length=4))
    assert summary["frames"] == 320
    last = rows(tmp_path / "opts" / "metrics.csv")[-1]
    assert float(last["train/good_return"]) <= 4 * 11.0 / 2 + 1e-6  # pieces of 2 steps, at most 11 each


def test_predator_prey_can_rank_good_episodes_by_capture_payoffs(tmp_path):
    """--rank-by capture_payoff: the good-trajectory buffers rank by the payoffs alone and keep
    only episodes that earned a capture; until then IGASIL is DDPG on the shaped reward."""
    cfg = recipe.parse_config(["--preset", "smoke", "--env", "predator_prey", "--rank-by",
                               "capture_payoff", "--center-imitation", "--out", str(tmp_path / "rank")])
    env = recipe.make_env(cfg)
    agent = recipe.make_agent(cfg, env, "cpu")
    assert agent.settings.rank_key == ("predator", "info", "capture_payoff")
    assert agent.settings.center and agent.reward.center
    assert {b.min_return for b in agent.buffers} == {0.0}
    summary = recipe.main(cfg)
    last = rows(tmp_path / "rank" / "metrics.csv")[-1]
    # random predators capture nothing in 240 frames: no good episode, no discriminator step
    assert last["train/loss_actor"] and not last.get("train/loss_discriminator")
    assert summary["frames"] == 240
