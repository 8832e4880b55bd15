"""recipes/gasil_mujoco.py: smoke run, PPO -> demos -> GAIL, same-seed determinism, resume."""

from __future__ import annotations

import pytest
import torch
from recipes_util import assert_seed_decides, load_recipe, resumed, rows, run_smoke, tiny_config

recipe = load_recipe("gasil_mujoco")
tiny = tiny_config(recipe, total_frames=1024, frames_per_batch=512, num_envs=2,
                   max_episode_steps=100, eval_every=512, checkpoint_every=512, obs_norm_steps=50,
                   disc_updates=2, epochs=1)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run (PPO + GASIL on delayed HalfCheetah), as a user runs it."""
    out = tmp_path / "smoke"
    summary = run_smoke("gasil_mujoco", out, "demos.pt", "learning_curve.png")
    assert summary["frames"] == 3072 and summary["method"] == "gasil"
    assert summary["wall_seconds"] > 0 and "eval/return" in summary
    cols = rows(out / "metrics.csv")[-1]
    for name in ("train/d_loss", "train/imitation_reward", "train/buffer_best_return", "eval/return",
                 "time/frames_per_second"):
        assert name in cols, name


def test_ppo_demos_then_gail(tmp_path):
    ppo = recipe.main(tiny(tmp_path / "ppo", method="ppo", env="hopper"))
    assert ppo["method"] == "ppo"
    demos = torch.load(tmp_path / "ppo" / "demos.pt", weights_only=True)
    assert demos["observation"].shape[0] == demos["action"].shape[0] > 0 and demos["env"] == "hopper"
    gail = recipe.main(tiny(tmp_path / "gail", method="gail", env="hopper", demos=tmp_path / "ppo" / "demos.pt"))
    assert gail["method"] == "gail" and gail["frames"] == 1024
    last = rows(tmp_path / "gail" / "metrics.csv")[-1]
    assert float(last["train/imitation_reward"]) > 0  # -log D_p
    assert not (tmp_path / "gail" / "demos.pt").exists()
    with pytest.raises(SystemExit, match="--demos"):
        recipe.main(tiny(tmp_path / "nodemos", method="gail"))
    with pytest.raises(SystemExit, match="recorded on"):
        recipe.main(tiny(tmp_path / "wrongenv", method="gail", env="halfcheetah", demos=tmp_path / "ppo" / "demos.pt"))


def test_same_seed_same_metrics(tmp_path):
    assert_seed_decides(recipe, tiny, tmp_path, "eval/return")


def test_resume_continues_frames_and_metrics(tmp_path):
    _, after = resumed(recipe, tiny, tmp_path / "run", 512, 1024)
    assert [float(r["frames"]) for r in after] == [512.0, 1024.0]


def test_unknown_preset_is_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])


def test_centered_imitation_reward_has_zero_batch_mean(tmp_path):
    """--center-imitation: the logged imitation reward's batch mean is 0; uncentered -log D_p is > 0."""
    means = {}
    for center in (False, True):
        out = tmp_path / f"center_{center}"
        recipe.main(tiny(out, env="hopper", center_imitation=center))
        means[center] = [float(r["train/imitation_reward"]) for r in rows(out / "metrics.csv")
                         if r.get("train/imitation_reward") not in (None, "")]
    assert means[False] and all(m > 0.1 for m in means[False][1:])  # the first batch may precede the buffer
    assert all(abs(m) < 1e-5 for m in means[True])


def test_imitation_starts_after_the_warm_up_frames(tmp_path):
    """--imitation-start-frames: PPO on the env reward (imitation reward 0) until then, the buffer filling."""
    out = tmp_path / "warm"
    recipe.main(tiny(out, env="hopper", total_frames=1536, imitation_start_frames=1024))
    rs = rows(out / "metrics.csv")
    assert [float(r["frames"]) for r in rs] == [512, 1024, 1536]
    assert all(float(r["train/imitation_reward"]) == 0.0 for r in rs[:2])
    assert float(rs[2]["train/imitation_reward"]) > 0.1  # -log D_p > 0 once switched on
    assert all(float(r["train/buffer_best_return"]) > 0 for r in rs[1:])  # the buffer fills meanwhile


@pytest.mark.parametrize("overrides", [dict(method="gail", imitation_start_frames=512),
                                       dict(imitation_start_frames=-1)])
def test_bad_imitation_start_is_rejected(tmp_path, overrides):
    with pytest.raises(SystemExit, match="--imitation-start-frames"):
        recipe.main(tiny(tmp_path / "bad", **overrides))
    assert not (tmp_path / "bad").exists()  # refused before the run folder is made


def test_alpha_final_anneals_the_imitation_weight(tmp_path):
    """--alpha-final: alpha falls linearly from --alpha to it over --total-frames; logged per batch."""
    out = tmp_path / "anneal"
    recipe.main(tiny(out, env="hopper", total_frames=1536, alpha=0.5, alpha_final=0.0))
    alphas = [float(r["train/alpha"]) for r in rows(out / "metrics.csv")]
    assert alphas == pytest.approx([0.5 * 2 / 3, 0.5 / 3, 0.0])  # after 512, 1024, 1536 of 1536 frames


def test_alpha_final_is_refused_outside_gasil(tmp_path):
    with pytest.raises(SystemExit, match="--alpha-final"):
        recipe.main(tiny(tmp_path / "bad", method="ppo", alpha_final=0.0))
    assert not (tmp_path / "bad").exists()


def test_checkpoint_holds_the_normaliser_that_a_resume_reuses(tmp_path):
    """The resumed run scales observations as the first did (not by statistics of its own)."""
    out = tmp_path / "run"
    recipe.main(tiny(out, method="ppo", env="hopper", total_frames=512))
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    norm = ckpt["agent"]["norm"]
    assert norm["loc"].shape == norm["scale"].shape == (11,)  # Hopper's observation
    policy = torch.load(out / "policy.pt", weights_only=True)["policy"]
    assert any(k.endswith("log_std") for k in policy)  # the actor alone, without the recipe
    # Other normaliser settings on resume: fresh statistics would differ from the saved ones.
    recipe.main(tiny(out, method="ppo", env="hopper", total_frames=1024, obs_norm_steps=60,
                     resume=True))
    demos = torch.load(out / "demos.pt", weights_only=True)
    assert torch.equal(demos["norm"]["loc"], norm["loc"])
    assert torch.equal(demos["norm"]["scale"], norm["scale"])


def test_device_places_the_agent(tmp_path):
    cfg = tiny(tmp_path / "dev", device="cpu")
    env = recipe.make_env(cfg, num_envs=2)
    agent = recipe.make_agent(cfg, env, None, torch.device(cfg.device))
    assert agent.ppo.device == torch.device("cpu")
    assert agent.imitation.discriminator.device == torch.device("cpu")
    assert agent.imitation.demonstrations.device == torch.device("cpu")
    with pytest.raises(SystemExit, match="--device"):
        tiny(tmp_path / "bad", device="gpu0")
