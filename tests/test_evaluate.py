"""recipes/evaluate.py and the policy.pt the recipes write: load, evaluate and watch a smoke run."""

from __future__ import annotations

import json
import subprocess
import sys

import imageio.v3 as iio
import pytest
import torch
from recipes_util import RECIPES, load_recipe, rows
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.experiment import save_checkpoint
from torchrl_hrl.saved_policy import load_policy, policy_env

evaluate = load_recipe("evaluate")
hiro_point = load_recipe("hiro_point")
hiro_ant = load_recipe("hiro_ant")

ANT_FLAGS = ["--total-frames", "200", "--warmup-frames", "100", "--frames-per-batch", "100",
             "--eval-every", "200", "--checkpoint-every", "200", "--eval-episodes", "1",
             "--max-episode-steps", "20"]


@pytest.fixture(scope="module")
def point_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hiro_point") / "run"
    hiro_point.main(hiro_point.parse_config(["--preset", "smoke", "--out", str(out)]))
    return out


@pytest.fixture(scope="module")
def ant_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hiro_ant") / "run"
    hiro_ant.main(hiro_ant.parse_config(["--preset", "smoke", "--out", str(out), *ANT_FLAGS]))
    return out


def last_eval_row(run) -> dict[str, float]:
    row = [r for r in rows(run / "metrics.csv") if r.get("eval/success", "") != ""][-1]
    return {k: float(v) for k, v in row.items() if k.startswith("eval/") and v != ""}


def trained_point_agent(run):
    """The agent as training left it, from its checkpoint."""
    cfg = hiro_point.with_task_defaults(hiro_point.parse_config(["--preset", "smoke", "--out", str(run)]))
    agent = hiro_point.build_agent(cfg, hiro_point.make_env(cfg, cfg.num_envs))
    agent.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["agent"])
    return agent, cfg


def test_point_policy_loads_in_three_lines_and_acts_like_the_trained_one(point_run):
    env = policy_env(point_run / "policy.pt", hiro_point.PointNavEnv(batch_size=[4]))
    policy = load_policy(point_run / "policy.pt", env)
    rollout = env.rollout(12, policy)
    assert rollout["action"].shape == (4, 12, 2)
    agent, _ = trained_point_agent(point_run)
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        want = agent.policy(td.clone())
    got = policy(td.clone())
    assert torch.equal(got["action"], want["action"]) and torch.equal(got["goal"], want["goal"])


def test_point_evaluation_equals_the_recipes_own(point_run):
    out = evaluate.main([str(point_run)])
    written = json.loads((point_run / "evaluation.json").read_text())
    metrics = {k: v for k, v in written.items() if k.startswith("eval/")}
    assert metrics == {k: v for k, v in out.items() if k.startswith("eval/")}
    # the run's final evaluation (same seed, same episodes), as metrics.csv holds it
    assert metrics == pytest.approx(last_eval_row(point_run), rel=0, abs=0)
    # and a direct evaluation of the trained agent rebuilt from the checkpoint
    agent, cfg = trained_point_agent(point_run)
    direct, _ = hiro_point.evaluate(agent, cfg)
    assert metrics == direct
    assert written["episodes"] == 5 and written["recipe"] == "hiro_point"


def test_point_episodes_and_seed_flags(point_run):
    out = evaluate.main([str(point_run), "--episodes", "3", "--seed", "7"])
    assert out["episodes"] == 3 and out["seed"] == 7
    cfg = hiro_point.with_task_defaults(hiro_point.parse_config(
        ["--preset", "smoke", "--eval-episodes", "3", "--seed", "7"]))
    agent, _ = trained_point_agent(point_run)
    direct, _ = hiro_point.evaluate(agent, cfg)
    assert {k: v for k, v in out.items() if k.startswith("eval/")} == direct


def test_point_video_has_a_frame_per_drawn_step(point_run, tmp_path):
    video = tmp_path / "rollout.mp4"
    out = evaluate.main([str(point_run), "--video", str(video), "--video-every", "10"])
    written = tmp_path / ("rollout.mp4" if evaluate.importlib.util.find_spec("imageio_ffmpeg")
                          else "rollout.gif")
    assert out["video"] == str(written) and written.stat().st_size > 0
    # a 50-step episode drawn at steps 0, 10, ..., 50
    assert out["video_frames"] == 6
    assert iio.imread(written, index=None).shape[0] == 6


def test_ant_policy_evaluation_and_top_down_video(ant_run, tmp_path):
    env = policy_env(ant_run / "policy.pt", hiro_ant.base_env_factory(
        hiro_ant.parse_config(["--preset", "smoke", *ANT_FLAGS]))())
    policy = load_policy(ant_run / "policy.pt", env)
    assert env.rollout(3, policy)["action"].shape == (3, 8)
    video = tmp_path / "ant.gif"
    out = evaluate.main([str(ant_run), "--video", str(video), "--video-every", "10"])
    metrics = {k: v for k, v in out.items() if k.startswith("eval/")}
    summary = json.loads((ant_run / "summary.json").read_text())
    assert metrics == {k: v for k, v in summary.items() if k.startswith("eval/")}
    assert out["video_frames"] == 3 and iio.imread(video, index=None).shape[0] == 3  # steps 0, 10, 20


def test_folders_without_a_saved_policy_are_refused(tmp_path, point_run):
    with pytest.raises(SystemExit, match="no config.json, policy.pt"):
        evaluate.main([str(tmp_path)])
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "config.json").write_text((point_run / "config.json").read_text())
    save_checkpoint(legacy / "policy.pt", {"policy": {}})
    with pytest.raises(SystemExit, match="not a saved torchrl_hrl policy"):
        evaluate.main([str(legacy)])
    with pytest.raises(SystemExit, match="--video must end in .mp4 or .gif"):
        evaluate.main([str(point_run), "--video", str(tmp_path / "x.avi")])
    with pytest.raises(SystemExit, match="--episodes must be >= 1"):
        evaluate.main([str(point_run), "--episodes", "0"])
    assert not (legacy / "evaluation.json").exists()


def test_a_bad_folder_exits_1_with_one_line(tmp_path):
    done = subprocess.run([sys.executable, str(RECIPES / "evaluate.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [f"error: {tmp_path} is not a run folder with a saved "
                                                "policy: no config.json, policy.pt"]


def test_goal_relabel_policy_and_evaluation(tmp_path):
    recipe = load_recipe("goal_relabel")
    run = tmp_path / "run"
    recipe.main(recipe.parse_config(["--preset", "smoke", "--out", str(run), "--methods", "td3"]))
    env = recipe.make_env(recipe.parse_config(["--preset", "smoke"]), 3)
    policy = load_policy(run / "policy.pt", env)
    assert env.rollout(5, policy)["action"].shape == (3, 5, 2)
    out = evaluate.main([str(run)])
    row = [r for r in rows(run / "metrics.csv") if r.get("eval/td3_success", "") != ""][-1]
    assert {k: v for k, v in out.items() if k.startswith("eval/")} == {
        k: float(v) for k, v in row.items() if k.startswith("eval/td3_")}
    with pytest.raises(SystemExit, match="--video: evaluate.py draws episodes of"):
        evaluate.main([str(run), "--video", str(tmp_path / "v.gif")])
