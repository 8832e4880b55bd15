"""Multi-agent DDPG (IDDPG / MADDPG), the straight-through one-hot actor, and IGASIL's self-imitation."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer
from torchrl_hrl.envs.matrix_game import CLIMBING, BatchedMatrixGameEnv
from torchrl_hrl.igasil import SelfImitationSettings, linear_ramp, make_igasil
from torchrl_hrl.modules.straight_through import StraightThroughOneHot
from torchrl_hrl.multiagent_ddpg import make_multiagent_ddpg

N, OBS, ACT = 2, 3, 4


def specs(n=N, obs=OBS, act=ACT):
    return (Composite(agent=Composite(observation=Unbounded((n, obs)), shape=(n,))),
            Composite(agent=Composite(action=OneHot(act, shape=(n, act)), shape=(n,))))


def transitions(b, n=N, obs=OBS, act=ACT, reward=None, done=True):
    reward = torch.randn(b, n, 1) if reward is None else reward
    flag = torch.full((b, n, 1), done)
    action = torch.nn.functional.one_hot(torch.randint(act, (b, n)), act).float()
    return TensorDict({
        "agent": TensorDict(observation=torch.randn(b, n, obs), action=action, batch_size=[b, n]),
        "next": TensorDict({"agent": TensorDict(observation=torch.randn(b, n, obs), reward=reward,
                                                done=flag, terminated=flag.clone(),
                                                batch_size=[b, n]),
                            "done": flag[:, :1].clone()}, batch_size=[b]),
    }, batch_size=[b])


# ------------------------------------------------------------------ the straight-through actor
def test_straight_through_sample_is_one_hot_with_the_softmax_gradient_direction():
    torch.manual_seed(0)
    logits = torch.zeros(4000, 3, requires_grad=True)
    dist = StraightThroughOneHot(logits=logits)
    a = dist.rsample()
    assert torch.equal(a.sum(-1), torch.ones(4000)) and set(a.detach().unique().tolist()) == {0.0, 1.0}
    (a[:, 0]).sum().backward()  # more of action 0: its logit goes up, the others down
    g = logits.grad.mean(0)
    assert g[0] > 0 and g[1] < 0 and g[2] < 0
    assert dist.mode.dtype == logits.dtype


# ------------------------------------------------------------------ multi-agent DDPG
def test_policy_samples_one_hot_and_deterministic_is_argmax():
    ddpg = make_multiagent_ddpg(*specs(), group="agent", batch_size=8)
    td = TensorDict({("agent", "observation"): torch.randn(6, N, OBS)}, [6])
    out = ddpg.policy(td.clone())
    assert out["agent", "action"].shape == (6, N, ACT)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = ddpg.policy(td.clone())
    assert torch.equal(greedy["agent", "action"].argmax(-1), greedy["agent", "logits"].argmax(-1))


def _actor_grads(ddpg, batch):
    ddpg.loss.zero_grad()
    ddpg.loss(batch)["loss_actor"].backward()
    return [p.grad.clone() for p in ddpg.loss.actor_network_params.values(True, True)]


@pytest.mark.parametrize("centralised", [False, True])
def test_agent_one_actor_gradient_depends_on_agent_zero_data_only_with_centralised_critics(centralised):
    torch.manual_seed(0)
    ddpg = make_multiagent_ddpg(*specs(), group="agent", batch_size=8,
                                centralised_critic=centralised, logit_penalty=0.0)
    batch = transitions(16)
    other = batch.clone()
    other["agent", "observation"][:, 0] += 5.0  # agent 0's observations change
    torch.manual_seed(1)
    g1 = _actor_grads(ddpg, batch)
    torch.manual_seed(1)
    g2 = _actor_grads(ddpg, other)
    agent1_same = all(torch.equal(a[1], b[1]) for a, b in zip(g1, g2, strict=True))
    agent0_same = all(torch.equal(a[0], b[0]) for a, b in zip(g1, g2, strict=True))
    assert not agent0_same
    assert agent1_same != centralised  # MADDPG's critic of agent 1 reads agent 0's observation


def test_logit_penalty_adds_its_term_to_the_actor_loss():
    torch.manual_seed(0)
    with_penalty = make_multiagent_ddpg(*specs(), group="agent", logit_penalty=0.5)
    without = make_multiagent_ddpg(*specs(), group="agent", logit_penalty=0.0)
    without.loss.load_state_dict(with_penalty.loss.state_dict())
    batch = transitions(8)
    torch.manual_seed(3)
    a = with_penalty.loss(batch.clone())["loss_actor"]
    torch.manual_seed(3)
    b = without.loss(batch.clone())["loss_actor"]
    logits = with_penalty.policy.module[0](batch.clone())["agent", "logits"]
    assert torch.allclose(a - b, 0.5 * logits.pow(2).mean(), atol=1e-6)


def test_ddpg_extend_update_and_state_round_trip():
    ddpg = make_multiagent_ddpg(*specs(), group="agent", batch_size=8)
    assert ddpg.update() == {}
    ddpg.extend(transitions(10))
    assert set(ddpg.update()) == {"loss_actor", "loss_value"}
    other = make_multiagent_ddpg(*specs(), group="agent", batch_size=8)
    other.load_state_dict(ddpg.state_dict())
    assert len(other.buffer) == 10
    assert other.buffer.storage[torch.arange(10)]["agent"].batch_size == (10, N)
    td = TensorDict({("agent", "observation"): torch.randn(3, N, OBS)}, [3])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(ddpg.policy(td.clone())["agent", "action"],
                           other.policy(td.clone())["agent", "action"])


@pytest.mark.parametrize("bad, match", [
    (dict(group="nobody"), "no entry"),
    (dict(group=""), "non-empty"),
])
def test_bad_group_is_refused(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make_multiagent_ddpg(*specs(), **bad)


def test_non_one_hot_actions_are_refused():
    obs, _ = specs()
    act = Composite(agent=Composite(action=Unbounded((N, ACT)), shape=(N,)))
    with pytest.raises(ValueError, match="OneHot"):
        make_multiagent_ddpg(obs, act, group="agent")


# ------------------------------------------------------------------ the good-trajectory buffer
def _episode_frames(returns_per_step):
    """[T] frames of one agent group with per-step team rewards, done at the last step."""
    T = len(returns_per_step)
    r = torch.tensor(returns_per_step, dtype=torch.float32)[:, None, None].expand(T, N, 1).clone()
    frames = transitions(T, reward=r, done=False)
    frames["next", "done"][-1] = True
    frames["agent", "observation"][:, :, 0] = torch.arange(T, dtype=torch.float32)[:, None]
    return frames


def test_subtrajectories_compete_by_their_partial_return():
    buf = TopKTrajectoryBuffer(1, 6, keys=[("agent", "observation")],
                               reward_key=("agent", "reward"), agent_index=0,
                               subtrajectory_length=2)
    buf.extend(_episode_frames([-5, -5, 3, 4, -9, 0]))  # pieces: -10, 7, -9
    assert buf.returns() == [7.0]
    assert sorted(buf.sample(50)["agent", "observation"][:, 0, 0].unique().tolist()) == [2.0, 3.0]


@settings(max_examples=25, deadline=None)
@given(times=st.integers(0, 5), ret=st.floats(-20, 20, allow_nan=False))
def test_decaying_n_times_at_once_equals_n_single_decays(times, ret):
    a = TopKTrajectoryBuffer(2, 1, keys=[("agent", "observation")],
                             reward_key=("agent", "reward"), agent_index=0, return_decay=0.9)
    b = TopKTrajectoryBuffer(2, 1, keys=[("agent", "observation")],
                             reward_key=("agent", "reward"), agent_index=0, return_decay=0.9)
    for buf in (a, b):
        buf.extend(_episode_frames([ret]))
    a.decay_returns(times)
    for _ in range(times):
        b.decay_returns()
    assert a.returns() == pytest.approx(b.returns(), rel=1e-5, abs=1e-6)


# ------------------------------------------------------------------ IGASIL
def test_linear_ramp():
    assert [linear_ramp(0.8, 1.0, 10, f) for f in (0, 5, 10, 20)] == pytest.approx([0.8, 0.9, 1.0, 1.0])
    assert linear_ramp(0.0, 2.0, 0, 0) == 2.0


def test_good_pairs_take_agent_i_column_from_agent_i_buffer_with_discounted_weights():
    ddpg = make_multiagent_ddpg(*specs(), group="agent", batch_size=4)
    agent = make_igasil(ddpg, max_episode_length=3,
                        settings=SelfImitationSettings(capacity=1, step_discount=0.5,
                                                      curriculum_frames=10**6))
    frames = _episode_frames([1.0, 1.0, 1.0])
    frames["next", "agent", "reward"][:, 1] = -1.0  # agent 1 did badly here...
    agent.extend(frames)
    frames2 = _episode_frames([0.0, 0.0, 0.0])
    frames2["agent", "observation"][:, 1, 1] = 99.0  # ...and better in this episode
    agent.extend(frames2)
    pairs = agent.good_pairs(300)
    assert pairs.batch_size == (300, N)
    assert (pairs["observation"][:, 1, 1] == 99.0).all()  # agent 1's pairs: its own best episode
    assert not (pairs["observation"][:, 0, 1] == 99.0).any()
    t = pairs["observation"][:, 0, 0]
    assert torch.allclose(pairs["weight"][:, 0, 0], 0.5 ** (2 - t), atol=1e-3)  # ramp barely began


def test_priority_decay_once_per_batch_that_inserts_episodes():
    agent = make_igasil(make_multiagent_ddpg(*specs(), group="agent"), max_episode_length=1,
                        settings=SelfImitationSettings(priority_decay=0.1))
    agent.extend(_episode_frames([10.0]))
    agent.extend(_episode_frames([1.0]))
    assert agent.buffers[0].returns() == pytest.approx([8.1, 0.9])


def test_discriminator_learns_to_tell_good_pairs_from_replay_and_the_reward_follows():
    torch.manual_seed(0)
    ddpg = make_multiagent_ddpg(*specs(obs=1, act=3), group="agent", batch_size=64)
    agent = make_igasil(ddpg, max_episode_length=1, settings=SelfImitationSettings(
        discriminator_lr=1e-2, imitation_ramp_frames=0, imitation_coef=1.0))
    good = _good_matrix_frames(action=0, reward=11.0)
    agent.extend(good)
    replay = _good_matrix_frames(action=2, reward=5.0, b=64)
    for _ in range(200):
        m = agent.train_discriminator(replay)
    assert m["d_good"] > 0.85 and m["d_replay"] < 0.15
    shaped = agent.shaped(torch.cat([good, replay]).clone())
    r = shaped["next", "agent", "reward"][:, 0, 0]
    assert (r[: len(good)] > 11.0 + 1.0).all() and (r[len(good):] < 5.0 - 1.0).all()


def test_centered_imitation_reward_keeps_its_differences_without_the_offset():
    """center=True: per agent, the imitation part of the shaped reward averages 0 over the
    sample and differs between pairs exactly as the uncentered one does."""
    torch.manual_seed(0)
    agents = []
    for center in (False, True):
        torch.manual_seed(0)
        ddpg = make_multiagent_ddpg(*specs(obs=1, act=3), group="agent", batch_size=64)
        agent = make_igasil(ddpg, max_episode_length=1, settings=SelfImitationSettings(
            discriminator_lr=1e-2, imitation_ramp_frames=0, imitation_coef=2.0, center=center))
        agent.extend(_good_matrix_frames(action=0, reward=11.0))
        replay = _good_matrix_frames(action=2, reward=5.0, b=64)
        for _ in range(50):
            agent.train_discriminator(replay)
        agents.append(agent)
    batch = torch.cat([_good_matrix_frames(0, 5.0), _good_matrix_frames(2, 5.0, b=24)])
    plain, centered = (a.shaped(batch.clone())["next", "agent", "reward"] - 5.0 for a in agents)
    assert centered.mean(0).abs().max() < 1e-5  # [N, 1]: no offset for either agent
    assert plain.mean(0).abs().min() > 0.5  # the offset the uncentered form has
    torch.testing.assert_close(centered, plain - plain.mean(0, keepdim=True), atol=1e-5, rtol=0)


def _good_matrix_frames(action, reward, b=8):
    frames = transitions(b, obs=1, act=3, reward=torch.full((b, N, 1), reward))
    frames["agent", "observation"] = torch.ones(b, N, 1)
    frames["agent", "action"] = torch.nn.functional.one_hot(torch.full((b, N), action), 3).float()
    return frames


def test_igasil_state_round_trip_keeps_buffers_and_counters():
    agent = make_igasil(make_multiagent_ddpg(*specs(), group="agent", batch_size=4),
                        max_episode_length=3)
    agent.extend(_episode_frames([1.0, 2.0, 3.0]))
    agent.update()
    other = make_igasil(make_multiagent_ddpg(*specs(), group="agent", batch_size=4),
                        max_episode_length=3)
    other.load_state_dict(agent.state_dict())
    assert other.frames == 3 and other.buffers[1].returns() == agent.buffers[1].returns()


def test_igasil_refuses_centralised_critics_and_bad_settings():
    with pytest.raises(ValueError, match="independent"):
        make_igasil(make_multiagent_ddpg(*specs(), group="agent", centralised_critic=True),
                    max_episode_length=1)
    with pytest.raises(ValueError, match="label_smoothing"):
        SelfImitationSettings(label_smoothing=1.5)
    with pytest.raises(ValueError, match="reward_form"):
        SelfImitationSettings(reward_form="nope")


def _climb(method: str, seed: int, iterations: int = 120) -> tuple[int, int]:
    torch.manual_seed(seed)
    env = BatchedMatrixGameEnv(CLIMBING, batch_size=[32])
    env.set_seed(seed)
    ddpg = make_multiagent_ddpg(env.full_observation_spec, env.full_action_spec, group="agent",
                                batch_size=256, buffer_size=20_000)
    agent = ddpg if method == "iddpg" else make_igasil(
        ddpg, max_episode_length=1, settings=SelfImitationSettings(
            imitation_coef=2.0, imitation_ramp_frames=500, curriculum_frames=1000))
    collector = Collector(env, agent.policy, frames_per_batch=32, total_frames=32 * iterations,
                          auto_register_policy_transforms=False)
    for batch in collector:
        agent.extend(batch)
        for _ in range(4):
            agent.update()
    collector.shutdown()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = agent.policy(TensorDict({("agent", "observation"): torch.ones(1, 2, 1)}, [1]))
    a, b = td["agent", "action"].argmax(-1)[0].tolist()
    return a, b


def test_igasil_climbs_to_the_optimum_where_independent_ddpg_settles_lower():
    # seed 0: IGASIL's greedy joint action is (a, a) = 11; IDDPG's the safe (c, c) = 5.
    assert _climb("igasil", 0) == (0, 0)
    assert _climb("iddpg", 0) == (2, 2)
