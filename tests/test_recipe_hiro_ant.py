"""recipes/hiro_ant.py (the main job): smoke run of every task, resume, multi-process collection."""

from __future__ import annotations

import pytest
import torch
from recipes_util import load_recipe, resumed, run_smoke, tiny_config

recipe = load_recipe("hiro_ant")
tiny = tiny_config(recipe, warmup_frames=200, eval_episodes=1)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run of the main job, as a user runs it."""
    summary = run_smoke("hiro_ant", tmp_path / "smoke", "learning_curve.png", "trajectory.png")
    assert summary["frames"] == 1000 and summary["env"] == "AntMaze"
    for target in ("16_0", "16_16", "0_16"):
        assert 0.0 <= summary[f"eval/success_{target}"] <= 1.0
    assert summary["eval/success"] == summary["eval/success_0_16"]


@pytest.mark.parametrize("env", ["AntPush", "AntFall", "AntGather"])
def test_smoke_other_tasks(tmp_path, env):
    summary = recipe.main(tiny(tmp_path / env, env=env, total_frames=400, eval_every=400))
    assert summary["frames"] == 400
    assert ("eval/success" in summary) == (env != "AntGather")
    assert (tmp_path / env / "trajectory.png").exists()


@pytest.mark.parametrize(("space", "dims"), [("full", list(range(15))), ("xy", [0, 1])])
def test_goal_space_flag_sets_the_goals_and_the_intrinsic_reward(space, dims):
    """--goal-space xy: 2-dim goals within +-10, the low level rewarded on x-y only."""
    cfg = recipe.parse_config(["--preset", "smoke", "--goal-space", space])
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    assert agent.goal_spec.shape[-1] == len(dims)
    assert agent.goal_spec.space.high[:2].tolist() == [10.0, 10.0]
    env = recipe.env_factory(cfg, agent)()
    torch.manual_seed(0)
    td = env.rollout(3, agent.policy)
    s, s_next, goal = td["observation"], td["next", "observation"], td["goal"]
    expected = -(s[:, dims] + goal - s_next[:, dims]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(td["next", "intrinsic_reward"], expected)
    env.close()


@pytest.mark.parametrize(("flag", "dtype"), [("float32", None), ("bfloat16", torch.bfloat16)])
def test_correction_dtype_flag_reaches_the_correction(flag, dtype):
    cfg = recipe.parse_config(["--preset", "smoke", "--correction-dtype", flag])
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    assert agent.high_buffer.transform[-1].autocast_dtype is dtype


def test_resume_continues_frames_and_metrics(tmp_path):
    _, after = resumed(recipe, tiny, tmp_path / "run", 300, 600, eval_every=300,
                       checkpoint_every=300)
    assert [float(r["frames"]) for r in after] == [100.0 * i for i in range(1, 7)]  # every batch
    assert [r["frames"] for r in after if r["eval/success"] != ""] == ["300.0", "600.0"]


def first_observations(cfg, agent, frames_done=0):
    torch.manual_seed(0)  # the exploration noise of the training process
    collector = recipe.make_collector(cfg, agent, frames_done)
    try:
        return next(iter(collector))["observation"].clone()
    finally:
        collector.shutdown()


def test_collector_envs_follow_the_seed_and_the_frames_done(tmp_path):
    """The env is seeded with seed + frames done: a run repeats, a resumed run meets new starts."""
    cfg = recipe.parse_config(["--preset", "smoke", "--out", str(tmp_path)])
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    a, b = first_observations(cfg, agent), first_observations(cfg, agent)
    assert torch.equal(a, b)
    assert not torch.equal(a[0], first_observations(cfg, agent, frames_done=300)[0])


def test_multiprocess_collection(tmp_path):
    """--workers 2 runs the same loop on TorchRL's multi-process collector."""
    summary = recipe.main(tiny(tmp_path / "mp", workers=2, total_frames=400, eval_every=400))
    assert summary["frames"] == 400


def _saturate_low_actor(agent) -> None:
    """Make the low actor output its upper action bound everywhere."""
    last = [m for m in agent.low_actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(10.0)


@pytest.mark.parametrize("backend", ["workers", "ray"])
def test_trained_weights_reach_the_workers(tmp_path, backend):
    """After update_policy_weights_() the workers act with the trainer's weights, not their copy."""
    extra = []
    if backend == "ray":
        ray = pytest.importorskip("ray")  # optional extra: pip install '.[ray]'
        extra = ["--ray"]
    cfg = recipe.parse_config(["--preset", "smoke", "--workers", "2", *extra, "--out", str(tmp_path)])
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    collector = recipe.make_collector(cfg, agent)
    try:
        batches = iter(collector)
        first = next(batches)
        before = first["action"].mean().item()
        _saturate_low_actor(agent)
        collector.update_policy_weights_()
        after = next(batches)["action"].mean().item()
    finally:
        collector.shutdown()
        if backend == "ray":
            ray.shutdown()
    high = agent.action_spec.space.high.mean().item()
    assert abs(before) < 0.3 * high and after > 0.5 * high, (before, after, high)
    if backend == "ray":
        return  # the seeding of Ray's remote collectors is not checked here (batch layout)
    # Each worker's env was seeded (seed, then the seed its predecessor's set_seed returned) and
    # reset: its first frame is the seeded reset of an env built by the same factory.
    reference = recipe.env_factory(cfg, agent)()
    seed, starts = cfg.seed, []
    for _ in range(cfg.workers):
        next_seed = reference.set_seed(seed)
        starts.append(reference.reset()["observation"])
        seed = next_seed
    reference.close()
    observations = first["observation"].reshape(cfg.workers, -1, starts[0].shape[-1])
    for worker, start in enumerate(starts):
        assert torch.equal(observations[worker, 0], start), worker
