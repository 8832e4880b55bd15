"""h-DQN pieces: the GoalReached predicate, option transitions, the two DQN losses, exploration, learning."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import OneHot
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type, step_mdp

from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
from torchrl_hrl.hdqn import make_flat_dqn, make_hdqn
from torchrl_hrl.modules import GoalAdaptiveEGreedy, MetaControllerStep
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitionBuilder
from torchrl_hrl.transforms.goal_reached import GoalReached

torch.set_num_threads(1)


def sdp(n=4, **kw):
    return TransformedEnv(StochasticDecisionEnv(batch_size=[n], **kw), Compose(InitTracker(), GoalReached()))


# ------------------------------------------------------------------ GoalReached
def test_goal_reached_specs_batched_and_serial():
    check_env_specs(sdp(3))
    check_env_specs(SerialEnv(2, lambda: TransformedEnv(StochasticDecisionEnv(), GoalReached())))
    env = sdp(2)
    assert env.reward_key == "reward"
    assert "goal" in env.full_state_spec.keys() and "goal_reached" in env.full_observation_spec.keys()


@settings(max_examples=50)
@given(state=st.integers(0, 5), goal=st.integers(0, 6))
def test_intrinsic_reward_is_one_exactly_when_the_goal_is_reached(state, goal):
    """Equality predicate on one-hot states; goal 6 stands for the zero 'no goal' vector."""
    obs = torch.eye(6)[state]
    g = torch.eye(6)[goal] if goal < 6 else torch.zeros(6)
    data = TensorDict(goal=g[None], next=TensorDict(observation=obs[None], batch_size=[1]), batch_size=[1])
    out = GoalReached()(data)
    reached = state == goal
    assert out["next", "goal_reached"].tolist() == [[reached]]
    assert out["next", "intrinsic_reward"].tolist() == [[1.0 if reached else 0.0]]


@settings(max_examples=30)
@given(actions=st.lists(st.integers(0, 1), min_size=1, max_size=15), goals=st.lists(st.integers(0, 5), min_size=4,
       max_size=4), seed=st.integers(0, 1000))
def test_in_env_reward_matches_the_next_state(actions, goals, seed):
    env = sdp(4)
    env.set_seed(seed)
    td = env.reset()
    g = torch.eye(6)[goals]
    for a in actions:
        td["goal"] = g
        td["action"] = torch.eye(2)[[a] * 4]
        td, td_next = env.step_and_maybe_reset(td)
        hit = td["next", "observation"].argmax(-1) == torch.tensor(goals)
        assert torch.equal(td["next", "goal_reached"].squeeze(-1), hit)
        assert torch.equal(td["next", "intrinsic_reward"].squeeze(-1), hit.float())
        assert torch.equal(td["next", "goal"], g)  # carried over
        td = td_next


def test_goal_reached_callable_predicate_reward_scale_and_reset():
    t = GoalReached(lambda obs, goal: obs.sum(-1) > goal.sum(-1), reward=2.5)
    data = TensorDict(goal=torch.ones(2, 3), next=TensorDict(observation=torch.tensor([[2.0, 2, 2], [0, 0, 0]]),
                      batch_size=[2]), batch_size=[2])
    assert t(data)["next", "intrinsic_reward"].squeeze(-1).tolist() == [2.5, 0.0]
    env = sdp(2)
    td = env.reset()
    assert not td["goal_reached"].any() and (td["goal"] == 0).all() and (td["intrinsic_reward"] == 0).all()


def test_goal_reached_bad_input():
    with pytest.raises(TypeError, match="predicate"):
        GoalReached(predicate=3)
    with pytest.raises(ValueError, match="must differ"):
        GoalReached(reward_key="goal")
    with pytest.raises(ValueError, match="atol"):
        GoalReached(atol=-1.0)
    with pytest.raises(ValueError, match="reward or done keys"):
        _ = TransformedEnv(StochasticDecisionEnv(), GoalReached(reached_key="done")).observation_spec
    with pytest.raises(ValueError, match="predicate returned shape"):
        bad = GoalReached(lambda obs, goal: torch.ones(5, dtype=torch.bool))
        bad(TensorDict(goal=torch.ones(2, 3), next=TensorDict(observation=torch.ones(2, 3), batch_size=[2]),
                       batch_size=[2]))


# ------------------------------------------------------------------ OptionTransitionBuilder
def reference_options(frames):
    """A plain per-env loop over the frames ([B, T] lists of dicts): the expected meta transitions."""
    out = []
    for env_frames in frames:
        cur = None
        for f in env_frames:
            if f["refresh"]:
                cur = {"obs": f["obs"], "goal": f["goal"], "sum": 0.0}
            if cur is None:
                continue
            cur["sum"] += f["reward"]
            if f["reached"] or f["done"]:
                out.append((cur["obs"], cur["goal"], f["next_obs"], round(cur["sum"], 6), f["done"]))
                cur = None
    return sorted(out)


@settings(max_examples=40)
@given(data=st.data())
def test_option_transitions_match_a_reference_loop(data):
    b, t = 3, data.draw(st.integers(1, 12))
    builder = OptionTransitionBuilder()
    frames = [[] for _ in range(b)]
    got = []
    refresh_next = [True] * b  # a new goal at the start and after every option end
    for _ in range(t):
        rows = []
        for i in range(b):
            reached, done = data.draw(st.booleans()), data.draw(st.booleans())
            f = {"obs": data.draw(st.integers(0, 9)), "goal": data.draw(st.integers(0, 9)),
                 "next_obs": data.draw(st.integers(0, 9)), "reward": data.draw(st.sampled_from([0.0, 0.01, 1.0])),
                 "reached": reached, "done": done, "refresh": refresh_next[i] or data.draw(st.booleans())}
            refresh_next[i] = reached or done
            frames[i].append(f)
            rows.append(f)
        col = lambda k, dt=torch.float32, rows=rows: torch.tensor([[r[k]] for r in rows], dtype=dt)  # noqa: E731
        td = TensorDict(observation=col("obs"), goal=col("goal"), goal_refreshed=col("refresh", torch.bool),
                        next=TensorDict(observation=col("next_obs"), reward=col("reward"),
                                        goal_reached=col("reached", torch.bool), done=col("done", torch.bool),
                                        terminated=col("done", torch.bool), batch_size=[b]), batch_size=[b])
        opts = builder.step(td)
        for k in range(opts.batch_size[0]):
            got.append((int(opts["observation"][k]), int(opts["goal"][k]), int(opts["next", "observation"][k]),
                        round(float(opts["next", "reward"][k]), 6), bool(opts["next", "done"][k])))
    assert sorted(got) == reference_options(frames)


def test_controller_transitions_end_at_goal_or_termination():
    builder = OptionTransitionBuilder()
    flag = lambda *v: torch.tensor(v).unsqueeze(-1)  # noqa: E731
    td = TensorDict(next=TensorDict(goal_reached=flag(True, False, False), terminated=flag(False, True, False),
                                    done=flag(False, True, True), batch_size=[3]), batch_size=[3])
    builder.controller_transitions(td)
    assert td["next", "option_terminated"].squeeze(-1).tolist() == [True, True, False]
    assert td["next", "option_done"].squeeze(-1).tolist() == [True, True, True]


# ------------------------------------------------------------------ losses, exploration, policy
def test_hdqn_loss_uses_intrinsic_reward_and_option_termination():
    agent = make_hdqn(sdp(2))
    ctrl = agent.loss.controller_loss
    assert ctrl.tensor_keys.reward == "intrinsic_reward"
    assert ctrl.tensor_keys.terminated == "option_terminated"
    assert agent.loss.meta_loss.tensor_keys.action == "goal"
    assert agent.loss.meta_loss.tensor_keys.reward == "reward"
    with pytest.raises(KeyError, match="controller"):
        agent.loss(TensorDict())


def test_meta_target_is_sum_of_option_rewards_plus_one_discount():
    agent = make_hdqn(sdp(2), meta_gamma=0.5)
    loss = agent.loss.meta_loss
    eye = torch.eye(6)
    td = TensorDict(observation=eye[[1]], goal=eye[[5]], next=TensorDict(
        observation=eye[[5]], reward=torch.tensor([[0.3]]), terminated=torch.tensor([[False]]),
        done=torch.tensor([[False]]), batch_size=[1]), batch_size=[1])
    target = loss.value_estimator.value_estimate(td.clone(), target_params=loss.target_value_network_params)
    with loss.target_value_network_params.to_module(loss.value_network):
        q_next = loss.value_network(td["next"].clone())["action_value"].max(-1).values
    assert torch.allclose(target.squeeze(-1), 0.3 + 0.5 * q_next)


def test_bad_arguments_raise():
    env = sdp(2)
    agent = make_hdqn(env)
    with pytest.raises(ValueError, match="goal_key"):
        HDQNLoss(agent.loss.meta_loss.value_network, agent.loss.controller_loss.value_network, goal_key="g")
    with pytest.raises(ValueError, match="gamma"):
        HDQNLoss(agent.loss.meta_loss.value_network, agent.loss.controller_loss.value_network, gamma=2.0)
    with pytest.raises(TypeError, match="meta_policy"):
        MetaControllerStep(3)
    with pytest.raises(ValueError, match="success_threshold"):
        GoalAdaptiveEGreedy(OneHot(2), 6, success_threshold=2.0)
    with pytest.raises(ValueError, match="observation_key"):
        make_hdqn(env, observation_key="pixels")


def test_adaptive_epsilon_drops_to_eps_end_for_mastered_goals():
    explore = GoalAdaptiveEGreedy(OneHot(2), 3, eps_init=1.0, eps_end=0.1, success_rate_alpha=0.5)
    for _ in range(10):
        explore.record(torch.eye(3)[[0, 1]], torch.tensor([True, False]))
    assert explore.success_rate[0] > 0.9 and explore.success_rate[1] == 0
    assert torch.allclose(explore.epsilon(torch.eye(3)[[0, 1, 2]]), torch.tensor([0.1, 1.0, 1.0]))
    explore.step(10_000)
    assert torch.allclose(explore.epsilon(torch.eye(3)[[1]]), torch.tensor([0.1]))


def test_meta_controller_picks_goals_only_at_option_starts():
    env = sdp(64)
    agent = make_hdqn(env)
    td = env.reset()
    prev_goal = None
    for _ in range(30):
        td = agent.policy(td)
        refresh = td["goal_refreshed"].squeeze(-1)
        if prev_goal is not None:
            must = td["is_init"].squeeze(-1) | td["goal_reached"].squeeze(-1)
            assert torch.equal(refresh, must)
            assert torch.equal(td["goal"][~refresh], prev_goal[~refresh])
        assert (td["goal"].sum(-1) == 1).all()  # one-hot goals
        td, td_next = env.step_and_maybe_reset(td)
        prev_goal = td_next["goal"].clone()
        td = td_next


# ------------------------------------------------------------------ learning
def train(make, frames, seed, num_envs=16, **kw):
    torch.manual_seed(seed)
    env = sdp(num_envs)
    env.set_seed(seed)
    agent = make(env, batch_size=64, **kw)
    td = env.reset()
    for f in range(0, frames, num_envs):
        td, td_next = env.step_and_maybe_reset(agent.policy(td))
        agent.extend(td)
        td = td_next
        agent.exploration_step(num_envs)
        if f >= 500:
            agent.update()
    return agent


@torch.no_grad()
def greedy_reward(agent, episodes=1000, seed=123):
    env = sdp(episodes, max_steps=200)
    env.set_seed(seed)
    td = env.reset()
    total = torch.zeros(episodes)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(200):
            td = env.step(agent.policy(td))
            total += td["next", "reward"].squeeze(-1)
            if td["next", "done"].all():
                break
            td = step_mdp(td)
    return total.mean().item()


def test_hdqn_learns_to_visit_s6_on_a_small_budget():
    """After 8k frames the greedy h-DQN goes to s6 before s1: the optimum 0.208, not the 0.01 of going left.

    At this tiny budget the greedy policy is bimodal over seeds (measured: seed 1 reaches 0.208,
    seeds 0 and 2 still go straight left); the multi-seed measurement is the recipe's default run
    (docs/hdqn.md). This test pins one seed that learns, so that a regression that stops h-DQN
    from learning at all fails it.
    """
    agent = train(make_hdqn, 8_000, seed=1, meta_anneal_frames=6_000, controller_anneal_frames=6_000)
    reward = greedy_reward(agent)
    assert reward > 0.15, reward


def test_same_seed_same_agent():
    a = train(make_hdqn, 1_200, seed=3, meta_anneal_frames=1_000, controller_anneal_frames=1_000)
    b = train(make_hdqn, 1_200, seed=3, meta_anneal_frames=1_000, controller_anneal_frames=1_000)
    for x, y in zip(a.loss.parameters(), b.loss.parameters(), strict=True):
        assert torch.equal(x, y)
    c = train(make_flat_dqn, 1_200, seed=3, anneal_frames=1_000)
    d = train(make_flat_dqn, 1_200, seed=3, anneal_frames=1_000)
    for x, y in zip(c.level.loss.parameters(), d.level.loss.parameters(), strict=True):
        assert torch.equal(x, y)
