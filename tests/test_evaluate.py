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

def smoke_run(tmp_path_factory, name: str, flags: list[str], *, label: str | None = None,
              folder: str = "run"):
    """Run recipe ``name`` with ``flags`` into a fresh folder; its module, folder and summary."""
    recipe = load_recipe(name)
    out = tmp_path_factory.mktemp(label or name) / folder
    return recipe, out, recipe.main(recipe.parse_config([*flags, "--out", str(out)]))


ANT_FLAGS = ["--total-frames", "200", "--warmup-frames", "100", "--frames-per-batch", "100",
             "--eval-every", "200", "--checkpoint-every", "200", "--eval-episodes", "1",
             "--max-episode-steps", "20"]


@pytest.fixture(scope="module")
def point_run(tmp_path_factory):
    return smoke_run(tmp_path_factory, "hiro_point", ["--preset", "smoke"])[1]


@pytest.fixture(scope="module")
def ant_run(tmp_path_factory):
    return smoke_run(tmp_path_factory, "hiro_ant", ["--preset", "smoke", *ANT_FLAGS])[1]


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


# one evaluation, at the end; short episodes, for MuJoCo's slow software rendering in the video test
GASIL_FLAGS = ["--preset", "smoke", "--eval-every", "3072", "--max-episode-steps", "40"]


@pytest.fixture(scope="module")
def gasil_run(tmp_path_factory):
    return smoke_run(tmp_path_factory, "gasil_mujoco", GASIL_FLAGS)[:2]


def test_gasil_policy_carries_its_normaliser_and_acts_like_the_trained_one(gasil_run):
    from torchrl.envs import GymEnv

    recipe, run = gasil_run
    cfg = recipe.parse_config(GASIL_FLAGS)
    saved = torch.load(run / "checkpoint.pt", weights_only=True)["agent"]
    env = recipe.make_env(cfg, saved["norm"])
    agent = recipe.make_agent(cfg, env, None, torch.device("cpu"))
    recipe.Checkpointed(agent, env).load_state_dict(saved)
    # A bare task env behind the saved pre-processing sees what the recipe's env sees.
    bare = policy_env(run / "policy.pt", GymEnv(recipe.ENVS[cfg.env]))
    bare.set_seed(5)
    env.set_seed(5)
    td = env.reset()
    assert torch.equal(bare.reset()["observation"], td["observation"])
    policy = load_policy(run / "policy.pt", bare)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        want = agent.ppo.actor(td.clone())["action"]
    assert torch.equal(policy(td.clone())["action"], want)
    # Without the pre-processing the policy would read raw float64 observations.
    with pytest.raises(ValueError, match=r"observation_spec\['observation'\] differs.*policy_env"):
        load_policy(run / "policy.pt", GymEnv(recipe.ENVS[cfg.env]))


def test_gasil_evaluation_equals_the_runs_final_one(gasil_run):
    _, run = gasil_run
    out = evaluate.main([str(run)])
    row = [r for r in rows(run / "metrics.csv") if r.get("eval/return", "") != ""][-1]
    assert {k: v for k, v in out.items() if k.startswith("eval/")} == {
        k: float(v) for k, v in row.items() if k.startswith("eval/")}
    assert json.loads((run / "evaluation.json").read_text())["recipe"] == "gasil_mujoco"


@pytest.fixture(scope="module")
def hac_run(tmp_path_factory):
    return smoke_run(tmp_path_factory, "hac", ["--preset", "smoke"])[:2]


def test_hac_policy_carries_its_levels_and_acts_like_the_trained_one(hac_run):
    recipe, run = hac_run
    cfg = recipe.parse_config(["--preset", "smoke"])
    agent = recipe.make_agent(cfg, recipe.make_base_env(cfg, 1), torch.device("cpu"))
    agent.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["agent"])
    # the bare point task: policy_env adds the observation scaling and HACLevelEpisodes
    env = policy_env(run / "policy.pt", recipe.make_base_env(cfg, 3).base_env)
    policy = load_policy(run / "policy.pt", env)
    env.set_seed(1)
    rollout = env.rollout(12, policy)
    assert rollout["action"].shape == (3, 12, 2) and (rollout["observation"].abs() <= 1).all()
    td = rollout[:, 7]  # mid-episode: the levels' goals and attempts come from the env
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        want = agent.policy(td.clone())
    got = policy(td.clone())
    assert torch.equal(got["action"], want["action"])
    assert torch.equal(got["hac", "goal"], want["hac", "goal"])
    with pytest.raises(ValueError, match=r"holds no .*'hac'.*policy_env"):
        load_policy(run / "policy.pt", recipe.make_base_env(cfg, 3))


def test_hac_evaluation_equals_the_runs_final_one(hac_run):
    _, run = hac_run
    out = evaluate.main([str(run)])
    row = [r for r in rows(run / "metrics.csv") if r.get("eval/success", "") != ""][-1]
    assert {k: v for k, v in out.items() if k.startswith("eval/")} == {
        k: float(v) for k, v in row.items() if k.startswith("eval/")}
    assert out["episodes"] == 3


HDQN_FLAGS = ["--preset", "smoke", "--num-seeds", "1", "--total-frames", "2000"]


@pytest.fixture(scope="module")
def hdqn_study(tmp_path_factory):
    return smoke_run(tmp_path_factory, "hdqn_sdp", HDQN_FLAGS, folder="study")[:2]


@pytest.mark.parametrize("name", ["hdqn", "dqn"])
def test_hdqn_policies_act_like_the_trained_ones(hdqn_study, name):
    recipe, out = hdqn_study
    run = out / name / "seed0"
    cfg = recipe.parse_config(HDQN_FLAGS)
    agent = recipe.make_agent(name, recipe.make_env(name, 1), cfg)
    agent.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["agent"])
    # the bare chains: policy_env adds what the policy reads (h-DQN: the option tracking)
    env = policy_env(run / "policy.pt", recipe.StochasticDecisionEnv(batch_size=[6]))
    policy = load_policy(run / "policy.pt", env)
    env.set_seed(3)
    rollout = env.rollout(8, policy, break_when_any_done=False)
    for t in (0, 5):  # an episode start and a step inside an option
        td = rollout[:, t].exclude("next")
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            want = agent.policy(td.clone())
        got = policy(td.clone())
        assert torch.equal(got["action"], want["action"])
        if name == "hdqn":
            assert torch.equal(got["goal"], want["goal"])


def test_hdqn_evaluation_equals_each_runs_final_one(hdqn_study):
    _, out = hdqn_study
    for name in ("hdqn", "dqn"):
        run = out / name / "seed0"
        got = {k: v for k, v in evaluate.main([str(run)]).items() if k.startswith("eval/")}
        row = [r for r in rows(run / "metrics.csv") if r.get("eval/episode_reward", "") != ""][-1]
        assert got == {k: float(v) for k, v in row.items() if k.startswith("eval/")}
    with pytest.raises(SystemExit, match="no policy.pt"):  # the study's top folder
        evaluate.main([str(out)])


@pytest.fixture(scope="module", params=["flat", "hierarchical"])
def hpg_run(request, tmp_path_factory):
    flags = ["--preset", "smoke", "--tasks", "gate", "--learners", request.param]
    _, out, _ = smoke_run(tmp_path_factory, "hpg_ship_steering", flags,
                          label=f"hpg_{request.param}")
    trained = torch.load(out / "checkpoint.pt", weights_only=True)["agent"]["current"]["agent"]
    return request.param, out, trained


def test_hpg_policy_acts_like_the_trained_learner(hpg_run):
    from tensordict import TensorDict

    from torchrl_hrl.envs import ShipSteeringEnv, ShipTask

    learner, run, trained = hpg_run
    if learner == "flat":
        task = ShipTask(goal="gate", max_steps=300)  # the smoke preset's flat episodes
        ships = ShipSteeringEnv(task=task, generator=torch.Generator().manual_seed(0))
        env = policy_env(run / "policy.pt", ships)
        policy = load_policy(run / "policy.pt", env)
        td = env.reset(TensorDict(batch_size=[6]))
        got = policy(td.clone())
        # the trained weights over the tile coding policy_env added, acting greedily
        want = (trained["policy"]["weight"][td["features"]]).sum(-1, keepdim=True)
        assert torch.equal(got["action"], want)
        return
    modules = load_policy(run / "policy.pt")
    for name, value in modules.state_dict().items():
        group, key = name.split(".", 1)
        assert torch.equal(value, trained["q" if group == "q" else "policies"][key])
    with pytest.raises(ValueError, match="does not act step by step in an env"):
        load_policy(run / "policy.pt", ShipSteeringEnv(task="gate"))


def test_hpg_evaluation_equals_the_runs_final_one(hpg_run):
    learner, run, _ = hpg_run
    out = evaluate.main([str(run)])
    key = f"eval/gate/{learner}/success"
    row = [r for r in rows(run / "metrics.csv") if r.get(key, "") != ""][-1]
    assert {k: v for k, v in out.items() if k.startswith("eval/")} == {
        k: float(v) for k, v in row.items() if k.startswith("eval/")}


def test_gasil_video_is_mujocos_rendering(gasil_run, tmp_path):
    _, run = gasil_run
    out = evaluate.main([str(run), "--video", str(tmp_path / "cheetah.gif"), "--video-every", "10"])
    frames = iio.imread(tmp_path / "cheetah.gif", index=None)
    # a 40-step episode rendered at steps 0, 10, ..., 40 (a GIF merges frames that look the same)
    assert out["video_frames"] == 5 and 2 <= frames.shape[0] <= 5 and frames.shape[-1] == 3
    assert frames[0].std() > 0 and not (frames[0] == frames[-1]).all()  # a picture, and it moves


def test_hac_video_draws_the_point_task(hac_run, tmp_path):
    _, run = hac_run
    out = evaluate.main([str(run), "--video", str(tmp_path / "hac.gif"), "--video-every", "25"])
    assert out["video_frames"] == 5  # a 100-step (10 x 10) episode at steps 0, 25, ..., 100
    assert iio.imread(tmp_path / "hac.gif", index=None).shape[0] == 5


@pytest.mark.parametrize("flags", [["--method", "igasil"], ["--method", "iql"],
                                   ["--method", "maddpg", "--env", "predator_prey"]])
def test_igasil_pettingzoo_evaluation_equals_the_runs_final_one(tmp_path, flags):
    recipe = load_recipe("igasil_pettingzoo")
    run = tmp_path / "run"
    summary = recipe.main(recipe.parse_config(["--preset", "smoke", "--out", str(run), *flags]))
    got = evaluate.main([str(run)])
    for key, value in summary.items():
        if key.startswith("eval/"):
            assert got[key] == value, key
    video = tmp_path / "hunt.gif"
    if "predator_prey" in flags:  # the hunt drawn top-down: steps 0, 20, 40, 60
        out = evaluate.main([str(run), "--video", str(video), "--video-every", "20"])
        assert out["video_frames"] == 4 and iio.imread(video, index=None).shape[0] == 4
    else:
        with pytest.raises(SystemExit, match="one stateless step: nothing to watch"):
            evaluate.main([str(run), "--video", str(video)])


def test_predator_prey_picture_refuses_other_shapes(tmp_path):
    from torchrl_hrl.envs.predator_prey import plot_episode

    with pytest.raises(ValueError, match=r"\[t \+ 1, 2, 19\]"):
        plot_episode(tmp_path / "x.png", torch.zeros(5, 19))
    assert not (tmp_path / "x.png").exists()


def test_ig_credit_policy_reloads_and_evaluates(tmp_path):
    recipe = load_recipe("ig_credit")
    run = tmp_path / "run"
    summary = recipe.main(recipe.parse_config(["--preset", "smoke", "--out", str(run),
                                               "--method", "ig_credit"]))
    got = evaluate.main([str(run)])
    expected = {k for k in summary if k.startswith("eval/") and k != "eval/episodes"}
    assert expected <= set(got)
    assert 0.0 <= got["eval/success"] <= 1.0


@pytest.fixture(scope="module", params=[
    *[("spread", m) for m in ("qpd", "coma", "qmix", "vdn", "iql")],
    # two groups: merged into one padded group, or a learner each
    ("speaker_listener", "qmix"), ("speaker_listener", "iql"),
], ids="-".join)
def qpd_run(request, tmp_path_factory):
    task, method = request.param
    flags = ["--preset", "smoke", "--env", task, "--method", method]
    recipe, out, summary = smoke_run(tmp_path_factory, "qpd_pettingzoo", flags,
                                     label=f"qpd_pettingzoo_{task}_{method}")
    return recipe, recipe.parse_config(flags), out, summary


def test_qpd_pettingzoo_evaluation_equals_the_runs_final_one(qpd_run):
    _, _, run, summary = qpd_run
    got = evaluate.main([str(run)])
    expected = {k: v for k, v in summary.items() if k.startswith("eval/")}
    assert expected and {k: v for k, v in got.items() if k.startswith("eval/")} == expected
    assert got["recipe"] == "qpd_pettingzoo"


def test_qpd_pettingzoo_policies_act_like_the_trained_ones(qpd_run):
    from torchrl_hrl.envs.cooperative import make_cooperative_env

    recipe, cfg, run, _ = qpd_run
    agent = recipe.make_agent(cfg, recipe.make_env(cfg, num_envs=1), torch.device("cpu"))
    agent.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=True)["agent"])
    # the bare task env: policy_env adds what the policy reads (QPD: the observation windows)
    env = policy_env(run / "policy.pt", make_cooperative_env(cfg.env, seed=3))
    policy = load_policy(run / "policy.pt", env)
    torch.manual_seed(0)
    rollout = env.rollout(8)  # random actions: observations the greedy policy would not reach
    for t in (0, 4, 7):
        td = rollout[t].exclude("next")
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            want = agent.policy(td.clone())
        got = policy(td.clone())
        for group in recipe.agent_groups(env):
            assert torch.equal(got[group, "action"], want[group, "action"]), (t, group)
    assert env.rollout(3, policy)["next", "reward"].shape == (3, 1)
