"""HAC: the bounded loss, the k-level rollout and a fast learning test on the point task."""

from __future__ import annotations

import time

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives.utils import ValueEstimators

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hac import make_hac
from torchrl_hrl.modules.networks import make_actor
from torchrl_hrl.objectives.hac import HACLoss, make_hac_critic

torch.set_num_threads(1)


def loss_for(H=5, gamma=0.98):
    actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=(16,))
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=H, num_cells=(16,))
    loss = HACLoss(actor, critic, horizon=H)
    loss.make_value_estimator(gamma=gamma)
    return loss


def batch(n, reward, terminated, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=scale * torch.randn(n, 2, generator=g), goal=scale * torch.randn(n, 2, generator=g),
        action=torch.rand(n, 1, generator=g) * 2 - 1,
        next=TensorDict(observation=scale * torch.randn(n, 2, generator=g), goal=scale * torch.randn(n, 2, generator=g),
                        reward=reward, done=terminated.clone(), terminated=terminated, batch_size=[n]),
        batch_size=[n])


@given(H=st.integers(1, 100), scale=st.floats(1e-3, 1e6), seed=st.integers(0, 10_000))
def test_critic_output_within_minus_H_and_zero_for_any_input(H, scale, seed):
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=H, num_cells=(8,))
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(observation=scale * torch.randn(16, 2, generator=g), goal=scale * torch.randn(16, 2, generator=g),
                    action=scale * torch.randn(16, 1, generator=g), batch_size=[16])
    q = critic(td)["state_action_value"]
    assert ((q >= -H) & (q <= 0)).all()


@given(reward=st.lists(st.floats(-1e4, 1e4), min_size=1, max_size=16), H=st.integers(1, 50),
       gamma=st.floats(0.0, 1.0), seed=st.integers(0, 1000))
def test_td_target_within_bounds_for_any_reward(reward, H, gamma, seed):
    n = len(reward)
    r = torch.tensor(reward, dtype=torch.float32).unsqueeze(-1)
    term = torch.rand(n, 1, generator=torch.Generator().manual_seed(seed)) < 0.5
    out = loss_for(H, gamma)(batch(n, r, term, seed=seed))
    assert ((out["target_value"] >= -H) & (out["target_value"] <= 0)).all()


def test_terminated_rows_do_not_bootstrap_and_others_do():
    H, gamma = 5, 0.9
    loss = loss_for(H, gamma)
    r = torch.tensor([[0.0], [-5.0], [-1.0], [-1.0]])
    term = torch.tensor([[True], [True], [False], [False]])
    b = batch(4, r, term)
    out = loss(b)
    assert torch.equal(out["target_value"][:2], torch.tensor([0.0, -5.0]))
    # Non-terminated: r + gamma * Q_target(s', pi(s')), with Q_target in [-H, 0].
    with torch.no_grad():
        nxt = b["next"].select("observation", "goal").clone()
        loss.actor_network(nxt)
        with loss.target_value_network_params.to_module(loss.value_network):
            q_next = loss.value_network(nxt)["state_action_value"].squeeze(-1)
    expected = (-1.0 + gamma * q_next[2:]).clamp(-H, 0)
    torch.testing.assert_close(out["target_value"][2:], expected)


def test_loss_gradients_reach_actor_and_critic():
    out = loss_for()(batch(8, -torch.ones(8, 1), torch.zeros(8, 1, dtype=torch.bool)))
    assert out["loss_value"].requires_grad and out["loss_actor"].requires_grad


def test_loss_rejects_bad_arguments():
    actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=(8,))
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=3, num_cells=(8,))
    with pytest.raises(ValueError, match="horizon"):
        HACLoss(actor, critic, horizon=0)
    with pytest.raises(ValueError, match="loss_function"):
        HACLoss(actor, critic, horizon=3, loss_function="huber")
    with pytest.raises(NotImplementedError, match="TD0"):
        HACLoss(actor, critic, horizon=3).make_value_estimator(ValueEstimators.GAE)
    with pytest.raises(ValueError, match="horizon"):
        make_hac_critic(["observation"], 2, horizon=-1)


def point_agent(num_levels=2, H=4, seed=0, **kw):
    torch.manual_seed(seed)
    env = PointNavEnv(max_steps=H ** num_levels, target_low=(-3.0, -3.0), target_high=(3.0, 3.0))
    args = dict(num_levels=num_levels, horizon=H, end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=0.7,
                subgoal_threshold=0.4, subgoal_low=-5.0, subgoal_high=5.0, end_goal_key="target",
                num_cells=(32, 32), batch_size=32, seed=seed)
    args.update(kw)
    return make_hac(env, **args), env


@pytest.mark.parametrize("k", [1, 2, 3])
def test_rollout_respects_the_budget_of_H_per_level(k):
    agent, env = point_agent(num_levels=k, H=3)
    for _ in range(3):
        ep = agent.run_episode(record=True)
        assert 1 <= ep["steps"] <= 3 ** k
        assert ep["trajectory"].shape == (ep["steps"] + 1, 2)
        for i, sg in ep["subgoals"].items():
            assert sg.shape[0] <= 3 ** (k - i)  # level i proposes at most H per attempt of the level above
            assert ((sg >= -5) & (sg <= 5)).all()
    assert agent.episodes == 3 and all(len(lv.buffer) > 0 for lv in agent.levels)


def test_episode_stops_as_soon_as_the_end_goal_is_reached():
    torch.manual_seed(0)
    env = PointNavEnv(max_steps=64, target=(0.0, 0.0))
    agent = make_hac(env, num_levels=3, horizon=4, end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=1.0,
                     subgoal_threshold=0.1, subgoal_low=-5.0, subgoal_high=5.0, end_goal_key="target",
                     num_cells=(8,), action_noise=0.0, random_action_prob=0.0)
    # From within 0.1 of the target, any move of at most 0.5 per axis keeps the end goal met.
    assert agent.run_episode()["steps"] == 1


def test_subgoal_testing_stores_penalty_transitions_and_hindsight_actions():
    agent, _ = point_agent(num_levels=2, H=4, subgoal_test_prob=1.0)
    for _ in range(4):
        agent.run_episode()
    data = agent.levels[1].buffer[:]
    penalty = data["next", "reward"].squeeze(-1) == -4
    assert penalty.any()  # untrained level 0 misses most tested subgoals
    assert data["next", "terminated"][penalty].all()
    # Level 0's rewards are the subgoal-reaching -1 / 0 only.
    assert set(agent.levels[0].buffer[:]["next", "reward"].unique().tolist()) <= {-1.0, 0.0}


def test_without_exploration_the_policy_is_deterministic():
    agent, env = point_agent(num_levels=2, H=4)
    runs = []
    for _ in range(2):
        env.set_seed(5)
        runs.append(agent.run_episode(explore=False, store=False, record=True)["trajectory"])
    assert torch.equal(runs[0], runs[1])
    assert all(len(lv.buffer) == 0 for lv in agent.levels)


def test_state_dict_round_trip():
    agent, _ = point_agent()
    agent.run_episode()
    agent.update(2)
    other, _ = point_agent(seed=1)
    other.load_state_dict(agent.state_dict())
    assert other.episodes == 1 and len(other.levels[0].buffer) == len(agent.levels[0].buffer)
    s = torch.zeros(2)
    g = torch.ones(2)
    assert torch.equal(other.act(1, s, g, explore=False), agent.act(1, s, g, explore=False))


def test_make_hac_rejects_bad_arguments():
    env = PointNavEnv(max_steps=16)
    base = dict(end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=0.5, subgoal_threshold=0.5,
                subgoal_low=-1.0, subgoal_high=1.0, end_goal_key="target")
    with pytest.raises(ValueError, match="num_levels"):
        make_hac(env, num_levels=0, **base)
    with pytest.raises(ValueError, match="subgoal_dims"):
        make_hac(env, **{**base, "subgoal_dims": [0, 5]})
    with pytest.raises(ValueError, match="exactly one of end_goal"):
        make_hac(env, **base, end_goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="subgoal_low must be < subgoal_high"):
        make_hac(env, **{**base, "subgoal_low": 1.0})
    with pytest.raises(ValueError, match="end_threshold"):
        make_hac(env, **{**base, "end_threshold": [0.1, 0.1, 0.1]})
    with pytest.raises(ValueError, match="subgoal_test_prob"):
        make_hac(env, **base, subgoal_test_prob=1.5)
    with pytest.raises(ValueError, match="unbatched"):
        make_hac(PointNavEnv(batch_size=[2], max_steps=16), **base)
    with pytest.raises(ValueError, match="end_goal_key"):
        make_hac(env, **{**base, "end_goal_key": "nope"})


def test_two_level_hac_learns_the_point_task_on_a_tiny_budget():
    """Targets within 3 of the start, H = 5 (25 steps); 40 training episodes of 20 updates per level."""
    agent, env = point_agent(num_levels=2, H=5, num_cells=(64, 64), batch_size=128)
    start = time.perf_counter()
    for e in range(40):
        env.set_seed(1000 + e)
        agent.run_episode()
        agent.update(20)
    success = []
    for j in range(20):
        env.set_seed(99_000 + j)
        success.append(agent.run_episode(explore=False, store=False)["success"])
    rate = sum(success) / len(success)
    assert rate >= 0.6, f"eval success {rate:.2f} after 40 episodes ({time.perf_counter() - start:.0f} s)"
