"""make_qpd: the window transform and its rebuilt copy, episode filing across collector batches,
shapes on spread and speaker-listener, updates, checkpoints, a learning smoke, seeds."""

from __future__ import annotations

import functools
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs import SerialEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.envs import make_cooperative_env
from torchrl_hrl.qpd import WindowQNetwork, make_qpd, observation_window_transforms

GROUPS = {"spread": ["agent"], "speaker_listener": ["speaker", "listener"]}
SMALL = {"hidden_size": 16, "critic_cells": 16, "steps_per_segment": 4}


def qpd_for(env, name: str, seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    qpd = make_qpd(env.full_observation_spec, env.full_action_spec, groups=GROUPS[name],
                   **{**SMALL, **kwargs})
    env.append_transform(qpd.make_transforms())
    return qpd


def collect(name: str, *, num_envs: int, frames_per_batch: int, total_frames: int, seed: int = 0,
            updates_per_batch: int = 0, **kwargs):
    """A seeded run of collect -> extend -> updates; returns the agent, batches and metrics."""
    env = make_cooperative_env(name, num_envs=num_envs, seed=seed)
    qpd = qpd_for(env, name, seed, **kwargs)
    collector = Collector(env, qpd.policy, frames_per_batch=frames_per_batch,
                          total_frames=total_frames, auto_register_policy_transforms=False)
    batches, metrics = [], []
    for batch in collector:
        qpd.extend(batch)
        batches.append(batch)
        metrics += [m for m in (qpd.update() for _ in range(updates_per_batch)) if m]
    collector.shutdown()
    return qpd, batches, metrics


@pytest.fixture(scope="module")
def spread_run():
    """Spread, 2 envs, window 4: two collector batches of 30 steps (episodes are 25 long)."""
    return collect("spread", num_envs=2, frames_per_batch=60, total_frames=120, window=4,
                   batch_size=2)


# ------------------------------------------------------------------ windows
def test_the_env_window_holds_the_last_observations_and_restarts_at_resets(spread_run):
    _, (batch, _), _ = spread_run
    window, obs = batch["agent", "observation_window"], batch["agent", "observation"]
    assert window.shape == (2, 30, 3, 4, 18)
    for t in range(30):
        start = 0 if t < 25 else 25  # the episode's first step
        expected = obs[:, [max(start, t - 3 + k) for k in range(4)]].transpose(1, 2)
        assert torch.equal(window[:, t], expected), f"step {t}"
    assert not torch.equal(obs[:, 25], obs[:, 24]), "the reset must change the observation"


def test_the_window_restarts_on_partial_resets_of_a_batched_env():
    """Two spread envs with episodes of 10 and 25 steps in one SerialEnv."""
    env = SerialEnv(2, [functools.partial(make_cooperative_env, "spread", max_cycles=c, seed=0)
                        for c in (10, 25)])
    env = env.append_transform(observation_window_transforms(["agent"], 4))
    td = env.rollout(30, break_when_any_done=False)
    window, obs = td["agent", "observation_window"], td["agent", "observation"]
    assert td["next", "done"][..., 0].nonzero().tolist() == [[0, 9], [0, 19], [0, 29], [1, 24]]
    for row, length in enumerate((10, 25)):
        for t in range(30):
            start = t // length * length
            expected = obs[row, [max(start, t - 3 + k) for k in range(4)]].transpose(0, 1)
            assert torch.equal(window[row, t], expected), f"env {row}, step {t}"


def test_rebuilt_windows_are_the_env_windows(spread_run):
    """The buffer keeps observations only; add_windows gives back what CatFrames gave."""
    qpd, (first, second), _ = spread_run
    # per env: steps 0-24 (the first batch), then 25-49 (cut by the batches)
    assert len(qpd.buffer) == 4
    episodes = qpd.add_windows(qpd.buffer[:4])
    whole = torch.cat([first, second], 1)
    for key in [("agent", "observation_window"), ("next", "agent", "observation_window")]:
        assert torch.equal(episodes[key][:2], whole[key][:, :25]), key
        assert torch.equal(episodes[key][2:], whole[key][:, 25:50]), key
    assert episodes["collector", "mask"].all()


def test_add_windows_on_a_hand_made_episode():
    spec = Composite(g=Composite(observation=Unbounded(shape=(1, 1)), shape=(1,)))
    act = Composite(g=Composite(action=OneHot(2, shape=(1, 2)), shape=(1,)))
    qpd = make_qpd(spec, act, groups=["g"], window=3, max_episode_length=4, **SMALL)
    obs = torch.arange(4.0).reshape(1, 4, 1, 1)
    episode = TensorDict({("g", "observation"): obs, ("next", "g", "observation"): obs + 1},
                         batch_size=[1, 4])
    out = qpd.add_windows(episode)
    assert out["g", "observation_window"][0, :, 0, :, 0].tolist() == [
        [0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3]]
    assert out["next", "g", "observation_window"][0, :, 0, :, 0].tolist() == [
        [0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]


def test_the_transforms_factory_pickles():
    """ParallelEnv workers build their envs from it."""
    spec = Composite(g=Composite(observation=Unbounded(shape=(1, 1)), shape=(1,)))
    act = Composite(g=Composite(action=OneHot(2, shape=(1, 2)), shape=(1,)))
    factory = pickle.loads(pickle.dumps(make_qpd(spec, act, groups=["g"], window=5).make_transforms))
    assert factory()[-1].N == 5


# ------------------------------------------------------------------ episodes
def frames(obs: torch.Tensor, done: torch.Tensor) -> TensorDict:
    """Hand-made collector output [rows, T] of a one-agent group "g"."""
    rows, t = done.shape
    group = lambda x: TensorDict(observation=x.reshape(rows, t, 1, 1), batch_size=[rows, t, 1])  # noqa: E731
    out = TensorDict(g=group(obs), batch_size=[rows, t])
    out["g", "action"] = torch.eye(2, dtype=torch.long)[torch.zeros(rows, t, 1, dtype=torch.long)]
    out["next"] = TensorDict(g=group(obs + 0.5), reward=torch.ones(rows, t, 1),
                             terminated=done.unsqueeze(-1), done=done.unsqueeze(-1),
                             batch_size=[rows, t])
    return out


def hand_made_qpd(**kwargs):
    spec = Composite(g=Composite(observation=Unbounded(shape=(1, 1)), shape=(1,)))
    act = Composite(g=Composite(action=OneHot(2, shape=(1, 2), dtype=torch.long), shape=(1,)))
    return make_qpd(spec, act, groups=["g"], window=2, **{**SMALL, **kwargs})


def test_extend_files_complete_episodes_and_keeps_cut_ones(tmp_path):
    obs, later = torch.arange(12.0).reshape(2, 6), 100 + torch.arange(6.0).reshape(2, 3)
    done = torch.zeros(2, 6, dtype=torch.bool)
    done[0, [1, 4]] = True  # row 0: steps 0-1, 2-4, then 5 is cut; row 1 never ends here
    done_later = torch.zeros(2, 3, dtype=torch.bool)
    done_later[:, 1] = True
    short = hand_made_qpd(max_episode_length=7, batch_size=2)
    short.extend(frames(obs, done))
    with pytest.raises(ValueError, match="max_episode_length=7"):  # row 1: 6 + 2 steps
        short.extend(frames(later, done_later))
    assert len(short.buffer) == 2 and len(short.pending[1]) == 6, "nothing filed on refusal"
    qpd = hand_made_qpd(max_episode_length=8, batch_size=2, anneal_frames=100)
    assert qpd.extend(frames(obs, done)) == 2
    assert sorted(qpd.pending) == [0, 1] and [len(qpd.pending[r]) for r in (0, 1)] == [1, 6]
    assert qpd.extend(frames(later, done_later)) == 2
    stored = qpd.buffer[:]
    lengths = stored["collector", "mask"].sum(-1).tolist()
    assert lengths == [2, 3, 3, 8]
    # row 0's cut episode: step 5 of the first batch, then steps 0-1 of the second
    assert stored["g", "observation"][2, :3].flatten().tolist() == [5.0, 100.0, 101.0]
    assert stored["g", "observation"][3].flatten().tolist() == [6, 7, 8, 9, 10, 11, 103, 104]
    assert (stored["g", "observation"][0, 2:] == 0).all(), "padding past the end is zeros"
    assert [len(qpd.pending[r]) for r in (0, 1)] == [1, 1]
    eps = float(qpd.explore.module[0].eps)
    assert eps == pytest.approx(1.0 - 0.95 * 18 / 100, abs=1e-5), "eps anneals by frames"
    # pending episodes survive a checkpoint
    torch.save(qpd.state_dict(), tmp_path / "qpd.pt")
    other = hand_made_qpd(max_episode_length=8, batch_size=2, anneal_frames=100)
    other.load_state_dict(torch.load(tmp_path / "qpd.pt", weights_only=True))
    assert (other.pending[1] == qpd.pending[1]).all() and len(other.buffer) == 4
    assert other.pending[1]["g"].batch_size == (1, 1)


# ------------------------------------------------------------------ agents and policy
def test_window_network_shares_parameters_and_tells_agents_apart():
    torch.manual_seed(0)
    three, five = WindowQNetwork(3, 4, 2, hidden_size=8), WindowQNetwork(5, 4, 2, hidden_size=8)
    assert sum(p.numel() for p in five.parameters()) - sum(
        p.numel() for p in three.parameters()) == 2 * 4 * 8, "only the id inputs grow"
    values = three(torch.ones(7, 3, 12, 4))
    assert values.shape == (7, 3, 2)
    assert (values[:, 0] - values[:, 1]).abs().min() > 0, "identical windows, different agents"
    with pytest.raises(ValueError, match="3 agents"):
        three(torch.ones(7, 2, 12, 4))


@pytest.mark.parametrize("name", ["spread", "speaker_listener"])
def test_shapes_and_one_update(name):
    qpd, (batch,), _ = collect(name, num_envs=2, frames_per_batch=50, total_frames=50,
                               batch_size=2)
    env = make_cooperative_env(name)
    for g in GROUPS[name]:
        n, obs = env.full_observation_spec[g, "observation"].shape
        actions = env.full_action_spec[g, "action"].shape[-1]
        assert batch[g, "observation_window"].shape == (2, 25, n, 12, obs)
        assert batch[g, "action"].shape == (2, 25, n, actions)
        assert (batch[g, "action"].sum(-1) == 1).all()
    trained = {id(p) for o in (qpd.critic_optimizer, qpd.agent_optimizer)
               for group in o.param_groups for p in group["params"]}
    assert trained == {id(p) for p in qpd.loss.parameters()}, "each network has its optimiser"
    episodes = qpd.sample()
    assert episodes.shape == (2, 25)
    for g in GROUPS[name]:
        assert episodes[g, "observation_window"].shape[-2] == 12
    before = {part: [p.detach().clone() for p in params.values(True, True)
                     if isinstance(p, torch.nn.Parameter) or part == "target"]
              for part, params in (("agents", qpd.loss.agent_network_params),
                                   ("critic", qpd.loss.critic_network_params),
                                   ("target", qpd.loss.target_critic_network_params))}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = qpd.greedy_policy(episodes.clone())
    out = qpd.update(episodes)
    assert sorted(out) == ["decomposition_error", "loss_agents", "loss_critic", "loss_critic_end",
                        "q_tot"]
    assert all(torch.isfinite(torch.tensor(v)) for v in out.values())
    assert out["decomposition_error"] < 1e-3
    after = {"agents": qpd.loss.agent_network_params, "critic": qpd.loss.critic_network_params,
             "target": qpd.loss.target_critic_network_params}
    for part, old in before.items():
        new = [p for p in after[part].values(True, True)
               if isinstance(p, torch.nn.Parameter) or part == "target"]
        changed = [not torch.equal(a, b) for a, b in zip(old, new, strict=True)]
        assert all(changed), f"{part}: {changed}"
    # the policy acts with the parameters the loss trains
    values = qpd.greedy_policy(episodes.clone())
    for g in GROUPS[name]:
        assert not torch.equal(values[g, "action_value"], greedy[g, "action_value"])


def test_deterministic_policy_is_greedy(spread_run):
    qpd, (batch, _), _ = spread_run
    data = batch.select(("agent", "observation_window"))
    greedy = qpd.greedy_policy(data.clone())
    argmax = greedy["agent", "action_value"].argmax(-1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        acted = qpd.policy(data.clone())["agent", "action"]
    assert torch.equal(acted.argmax(-1), argmax)
    with set_exploration_type(ExplorationType.RANDOM):
        explored = qpd.policy(data.clone())["agent", "action"]
    assert (explored.argmax(-1) != argmax).float().mean() > 0.5, "eps is still about 1"


def test_state_round_trip_gives_identical_greedy_actions(spread_run, tmp_path):
    qpd, (batch, _), _ = spread_run
    torch.manual_seed(1)
    for _ in range(3):
        qpd.update()
    torch.save(qpd.state_dict(), tmp_path / "qpd.pt")
    env = make_cooperative_env("spread")
    other = qpd_for(env, "spread", seed=5, window=4, batch_size=2)
    data = batch.select(("agent", "observation_window"))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert not torch.equal(other.policy(data.clone())["agent", "action_value"],
                               qpd.policy(data.clone())["agent", "action_value"])
        other.load_state_dict(torch.load(tmp_path / "qpd.pt", weights_only=True))
        for g in ("action", "action_value"):
            assert torch.equal(other.policy(data.clone())["agent", g],
                               qpd.policy(data.clone())["agent", g])
    assert other.num_updates == qpd.num_updates == 3 and len(other.buffer) == len(qpd.buffer)
    assert float(other.explore.module[0].eps) == float(qpd.explore.module[0].eps)
    torch.manual_seed(2)
    a = qpd.update()
    torch.manual_seed(2)
    assert other.update() == a, "the resumed learner continues the same run"


# ------------------------------------------------------------------ learning and seeds
def test_learning_smoke_on_spread():
    """About a thousand frames: every loss finite, the critic's TD loss falls."""
    _, _, metrics = collect("spread", num_envs=4, frames_per_batch=100, total_frames=1200,
                            updates_per_batch=5, batch_size=8, agent_lr=1e-3, critic_lr=3e-3)
    assert len(metrics) >= 50
    assert all(torch.isfinite(torch.tensor(list(m.values()))).all() for m in metrics)
    critic = [m["loss_critic"] for m in metrics]
    first, last = sum(critic[:10]) / 10, sum(critic[-10:]) / 10
    assert last < 0.3 * first, (first, last)  # measured: 4.4 -> 0.21
    assert max(m["decomposition_error"] for m in metrics) < 1e-3


def test_same_seed_same_run():
    def run(seed):
        qpd, batches, metrics = collect("spread", num_envs=2, frames_per_batch=50,
                                        total_frames=100, seed=seed, updates_per_batch=2,
                                        batch_size=2)
        return batches[-1], metrics, TensorDict.from_module(qpd.loss).clone()

    (batch_a, a, params_a), (batch_b, b, params_b) = run(0), run(0)
    assert a == b and len(a) == 4
    assert (batch_a == batch_b).all() and (params_a == params_b).all()
    _, c, _ = run(1)
    assert c != a


# ------------------------------------------------------------------ bad input
def test_bad_arguments_are_refused():
    spec = Composite(g=Composite(observation=Unbounded(shape=(2, 3)), shape=(2,)))
    act = Composite(g=Composite(action=OneHot(4, shape=(2, 4)), shape=(2,)))
    with pytest.raises(ValueError, match="groups"):
        make_qpd(spec, act, groups="g")
    with pytest.raises(ValueError, match="no entry"):
        make_qpd(spec, act, groups=["g", "other"])
    with pytest.raises(ValueError, match="repeat"):
        make_qpd(spec, act, groups=["g", "g"])
    categorical = Composite(g=Composite(action=Unbounded(shape=(2, 1)), shape=(2,)))
    with pytest.raises(ValueError, match="OneHot"):
        make_qpd(spec, categorical, groups=["g"])
    for kwargs, match in [({"window": 0}, "window"), ({"max_episode_length": 1}, "two steps"),
                          ({"tau": 0.0}, "tau"), ({"eps_end": 0.5, "eps_init": 0.2}, "eps_end"),
                          ({"agent_lr": -1.0}, "agent_lr"), ({"batch_size": 0}, "batch_size"),
                          ({"method": "simpson"}, "method"), ({"gamma": 2.0}, "gamma")]:
        with pytest.raises(ValueError, match=match):
            make_qpd(spec, act, groups=["g"], **kwargs)


def test_bad_frames_are_refused():
    qpd = hand_made_qpd(max_episode_length=4)
    good = frames(torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="lack"):
        qpd.extend(good.exclude(("next", "terminated")))
    with pytest.raises(ValueError, match=r"\[n_envs, T\]"):
        qpd.extend(good.unsqueeze(0))
    assert len(qpd.buffer) == 0 and not qpd.pending, "a refused batch must change nothing"


def test_terminal_at_episode_end_reads_done_as_terminated():
    spec = Composite(g=Composite(observation=Unbounded(shape=(2, 3)), shape=(2,)))
    act = Composite(g=Composite(action=OneHot(4, shape=(2, 4)), shape=(2,)))
    assert make_qpd(spec, act, groups=["g"]).loss.tensor_keys.terminated == "terminated"
    qpd = make_qpd(spec, act, groups=["g"], terminal_at_episode_end=True)
    assert qpd.loss.tensor_keys.terminated == "done"
    assert ("next", "done") in qpd.loss.in_keys
