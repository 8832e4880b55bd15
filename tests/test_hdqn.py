"""h-DQN pieces: the GoalReached predicate, the OptionTracker, option transitions, HDQNLoss,
exploration, the agent's training path through a Collector, learning."""

from __future__ import annotations

import pytest
import torch
from contracts import (
    CarriedStateContract,
    EnvOnlyContract,
    nest_env,
    nested_under,
    parametrize_layouts,
    with_transform,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.utils import unravel_key
from torchrl.collectors import Collector
from torchrl.data import Categorical, OneHot
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type, step_mdp
from torchrl.testing.mocking_classes import MultiKeyCountingEnv

from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
from torchrl_hrl.hdqn import HDQNAgent, hdqn_transforms, make_flat_dqn, make_hdqn
from torchrl_hrl.modules import GoalAdaptiveEGreedy, MetaControllerStep, make_meta_controller
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitions
from torchrl_hrl.transforms.goal_reached import GoalReached, OptionTracker

torch.set_num_threads(1)


def pytest_generate_tests(metafunc):
    parametrize_layouts(metafunc)


def sdp(n=4, **kw):
    return TransformedEnv(StochasticDecisionEnv(batch_size=[n], **kw), hdqn_transforms())


def hdqn(env, **kw):
    return make_hdqn(env.full_observation_spec, env.action_spec, **kw)


def collector(env, agent, frames_per_batch, total_frames, seed=0):
    c = Collector(env, agent.policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
                  auto_register_policy_transforms=False)
    c.set_seed(seed)
    c.reset()
    return c


# ------------------------------------------------------------------ GoalReached
def test_goal_reached_specs_batched_and_serial():
    check_env_specs(sdp(3))
    check_env_specs(SerialEnv(2, lambda: TransformedEnv(StochasticDecisionEnv(), GoalReached())))
    env = sdp(2)
    assert env.reward_key == "reward"
    assert "goal" in env.full_state_spec.keys()
    assert "goal_reached" in env.full_observation_spec.keys()


@settings(max_examples=50)
@given(state=st.integers(0, 5), goal=st.integers(0, 6))
def test_intrinsic_reward_is_one_exactly_when_the_goal_is_reached(state, goal):
    """Equality predicate on one-hot states; goal 6 stands for the zero 'no goal' vector."""
    obs = torch.eye(6)[state]
    g = torch.eye(6)[goal] if goal < 6 else torch.zeros(6)
    data = TensorDict(goal=g[None], next=TensorDict(observation=obs[None], batch_size=[1]),
                      batch_size=[1])
    out = GoalReached()(data)
    reached = state == goal
    assert out["next", "goal_reached"].tolist() == [[reached]]
    assert out["next", "intrinsic_reward"].tolist() == [[1.0 if reached else 0.0]]


@settings(max_examples=30)
@given(actions=st.lists(st.integers(0, 1), min_size=1, max_size=15),
       goals=st.lists(st.integers(0, 5), min_size=4, max_size=4), seed=st.integers(0, 1000))
def test_in_env_reward_matches_the_next_state(actions, goals, seed):
    env = sdp(4)
    env.set_seed(seed)
    td = env.reset()
    g = torch.eye(6)[goals]
    for a in actions:
        td["goal"], td["goal_refreshed"] = g, torch.ones(4, 1, dtype=torch.bool)
        td["action"] = torch.eye(2)[[a] * 4]
        td, td_next = env.step_and_maybe_reset(td)
        hit = td["next", "observation"].argmax(-1) == torch.tensor(goals)
        assert torch.equal(td["next", "goal_reached"].squeeze(-1), hit)
        assert torch.equal(td["next", "intrinsic_reward"].squeeze(-1), hit.float())
        assert torch.equal(td["next", "goal"], g)  # carried over
        td = td_next


def test_goal_reached_callable_predicate_reward_scale_and_reset():
    t = GoalReached(lambda obs, goal: obs.sum(-1) > goal.sum(-1), reward=2.5)
    data = TensorDict(goal=torch.ones(2, 3), next=TensorDict(
        observation=torch.tensor([[2.0, 2, 2], [0, 0, 0]]), batch_size=[2]), batch_size=[2])
    assert t(data)["next", "intrinsic_reward"].squeeze(-1).tolist() == [2.5, 0.0]
    env = sdp(2)
    td = env.reset()
    assert not td["goal_reached"].any() and (td["goal"] == 0).all()
    assert (td["intrinsic_reward"] == 0).all()


def test_goal_reached_bad_input():
    with pytest.raises(TypeError, match="predicate"):
        GoalReached(predicate=3)
    with pytest.raises(ValueError, match="must differ"):
        GoalReached(reward_key="goal")
    with pytest.raises(ValueError, match="atol"):
        GoalReached(atol=-1.0)
    with pytest.raises(ValueError, match="reward or done keys"):
        _ = TransformedEnv(StochasticDecisionEnv(),
                           GoalReached(reached_key="done")).observation_spec
    with pytest.raises(ValueError, match="predicate returned shape"):
        bad = GoalReached(lambda obs, goal: torch.ones(5, dtype=torch.bool))
        bad(TensorDict(goal=torch.ones(2, 3), batch_size=[2],
                       next=TensorDict(observation=torch.ones(2, 3), batch_size=[2])))


# ------------------------------------------------------------------ OptionTracker
GROUP = "nested_2"  # MultiKeyCountingEnv's group of two agents, batch [*B, 2]


class TestOptionTracker(CarriedStateContract, EnvOnlyContract):
    """The shared transform contracts, with the keys of each layout (per-agent options on the
    counting env: its root done flags are broadcast to the agents)."""

    def key(self, layout, key):
        if layout == "flat":
            return unravel_key(key)
        return nested_under(key, "nested" if layout == "nested" else GROUP)

    def state_keys_of(self, layout):
        return [self.key(layout, "goal"), self.key(layout, "goal_refreshed")]

    @property
    def state_keys(self):
        return {layout: self.state_keys_of(layout) for layout in self.layouts}

    @property
    def carried_keys(self):
        return {layout: [self.key(layout, k) for k in ("option_start_observation", "option_return")]
                for layout in self.layouts}

    def make_env(self, layout, batch_size=()):
        if layout == "grouped":
            env = MultiKeyCountingEnv(batch_size=batch_size)
        else:
            env = StochasticDecisionEnv(batch_size=batch_size, start=3, max_steps=10)
            env = nest_env(env, ["observation"]) if layout == "nested" else env
        k = lambda name: self.key(layout, name)  # noqa: E731
        return with_transform(env, GoalReached(
            observation_key=k("observation"), goal_key=k("goal"),
            reward_key=k("intrinsic_reward"), reached_key=k("goal_reached")))

    def policy(self, env, layout):
        """On the chains: "left" from s3, and a new goal at the second step only, so that the option
        in progress starts in s2 and earns the 0.01 of s1 (both differ from their reset values)."""
        if layout == "grouped":
            return super().policy(env, layout)
        calls = []

        def policy(td):
            lead = td.batch_size
            td.set("action", torch.tensor([1.0, 0.0]).expand(*lead, 2).clone())
            td.set(self.key(layout, "goal"), torch.zeros(*lead, 6))
            td.set(self.key(layout, "goal_refreshed"), torch.full((*lead, 1), len(calls) == 1))
            calls.append(None)
            return td

        return policy

    def make_transform(self, layout, **overrides):
        k = lambda name: self.key(layout, name)  # noqa: E731
        kwargs = {"observation_key": k("observation"), "refresh_key": k("goal_refreshed"),
                  "reached_key": k("goal_reached"), "start_key": k("option_start_observation"),
                  "return_key": k("option_return"), "option_terminated_key": k("option_terminated"),
                  "option_done_key": k("option_done")}
        if layout == "grouped":
            kwargs["reward_key"] = (GROUP, "reward")
        return OptionTracker(**{**kwargs, **overrides})

    def outputs(self, layout):
        return [unravel_key(("next", self.key(layout, k)))
                for k in ("option_start_observation", "option_return", "option_done")]

    def malformed_keys(self):
        return {"observation_key": 3, "start_key": ("option", 1), "refresh_key": ""}

    def missing_key(self, layout):
        return {"observation_key": "no_such_observation"}


def test_option_tracker_needs_goal_reached_first_and_distinct_keys():
    with pytest.raises(ValueError, match="GoalReached before OptionTracker"):
        _ = TransformedEnv(StochasticDecisionEnv(), OptionTracker()).observation_spec
    with pytest.raises(ValueError, match="must differ"):
        OptionTracker(start_key="option_return")
    with pytest.raises(ValueError, match="reward_key"):
        _ = TransformedEnv(StochasticDecisionEnv(),
                           hdqn_transforms(reward_key="bonus")).observation_spec
    env = sdp(2)
    td = env.reset()
    td["goal"] = torch.eye(6)[[0, 1]]
    td["action"] = torch.eye(2)[[0, 0]]
    with pytest.raises(KeyError, match="goal_refreshed"):
        env.step(td.exclude("goal_refreshed"))


def reference_options(frames):
    """A plain per-chain loop over raw step data ([B, T] dicts): the expected option transitions."""
    out = []
    for chain in frames:
        cur = None
        for f in chain:
            if f["refresh"] or cur is None:  # a reset starts an option at the reset observation
                cur = {"obs": f["obs"] if f["refresh"] or cur is None else cur["obs"], "sum": 0.0}
            cur["sum"] += f["reward"]
            if f["reached"] or f["done"]:
                out.append((cur["obs"], f["goal"], f["next_obs"], round(cur["sum"], 5), f["done"]))
                cur = None
    return sorted(out)


@settings(max_examples=25)
@given(data=st.data())
def test_option_transitions_match_a_reference_loop(data):
    """Random goals, refreshes and actions on the chains, collected in batches of a few steps:
    the option transitions (also those a batch cuts in two) are those of a plain loop."""
    b, steps, per_batch = 3, data.draw(st.integers(1, 12)), data.draw(st.integers(1, 4))
    env = sdp(b)
    env.set_seed(data.draw(st.integers(0, 100)))
    td = env.reset()
    frames, raw = [], [[] for _ in range(b)]
    pending = torch.ones(b, dtype=torch.bool)  # a new goal after a reset or a reached goal
    for _ in range(steps):
        def draw(n, hi):
            return torch.tensor(data.draw(st.lists(st.integers(0, hi), min_size=n, max_size=n)))

        refresh = pending | draw(b, 1).bool()
        td["goal"] = torch.where(refresh.unsqueeze(-1), torch.eye(6)[draw(b, 5)], td["goal"])
        td["goal_refreshed"] = refresh.unsqueeze(-1)
        td["action"] = torch.eye(2)[draw(b, 1)]
        td, td_next = env.step_and_maybe_reset(td)
        frames.append(td.clone())
        nxt = td["next"]
        for i in range(b):
            raw[i].append({"obs": int(td["observation"][i].argmax()),
                           "goal": int(td["goal"][i].argmax()), "refresh": bool(refresh[i]),
                           "next_obs": int(nxt["observation"][i].argmax()),
                           "reward": float(nxt["reward"][i]),
                           "reached": bool(nxt["goal_reached"][i]), "done": bool(nxt["done"][i])})
        pending = (nxt["goal_reached"] | nxt["done"]).squeeze(-1)
        td = td_next
    got = []
    for start in range(0, steps, per_batch):  # the frames as a collector's [B, T] batches
        batch = torch.stack(frames[start:start + per_batch], dim=1)
        opts = OptionTransitions()(batch)
        got += [(int(opts["observation"][k].argmax()), int(opts["goal"][k].argmax()),
                 int(opts["next", "observation"][k].argmax()),
                 round(float(opts["next", "reward"][k]), 5), bool(opts["next", "done"][k]))
                for k in range(opts.batch_size[0])]
    assert sorted(got) == reference_options(raw)


def test_controller_episode_ends_at_goal_or_termination():
    env = sdp(2, start=3)  # s3: "left" reaches s2, then s1
    td = env.reset()
    td["goal"], td["goal_refreshed"] = torch.eye(6)[[1, 5]], torch.ones(2, 1, dtype=torch.bool)
    td["action"] = torch.eye(2)[[0, 0]]
    first = env.step(td)["next"]
    assert first["option_terminated"].squeeze(-1).tolist() == [True, False]  # goal s2 reached
    assert first["option_done"].squeeze(-1).tolist() == [True, False]
    second = env.step(step_mdp(env.step(td), exclude_action=False))["next"]
    assert second["terminated"].all()
    assert second["option_terminated"].all() and second["option_done"].all()


# ------------------------------------------------------------------ HDQNLoss
def test_hdqn_loss_uses_intrinsic_reward_and_option_termination():
    agent = hdqn(sdp(2))
    ctrl = agent.loss.controller_loss
    assert ctrl.tensor_keys.reward == "intrinsic_reward"
    assert ctrl.tensor_keys.terminated == "option_terminated"
    assert agent.loss.meta_loss.tensor_keys.action == "goal"
    assert agent.loss.meta_loss.tensor_keys.reward == "reward"
    with pytest.raises(KeyError, match="controller"):
        agent.loss(TensorDict())


def test_hdqn_loss_keys_are_configurable():
    agent = hdqn(sdp(2))
    loss = agent.loss
    loss.set_keys(controller="steps", meta_controller=("levels", "meta"), reward="option_reward")
    assert loss.meta_loss.tensor_keys.reward == "option_reward"
    with pytest.raises(ValueError, match="not_a_key"):
        loss.set_keys(not_a_key="x")
    eye, no = torch.eye(6), torch.zeros(2, 1, dtype=torch.bool)
    step = TensorDict(observation=eye[:2], goal=eye[2:4], action=torch.eye(2), batch_size=[2],
                      next=TensorDict(observation=eye[1:3], goal=eye[2:4],
                                      intrinsic_reward=torch.ones(2, 1), option_terminated=no,
                                      option_done=no, batch_size=[2]))
    assert sorted(loss(TensorDict(steps=step)).keys()) == ["loss_controller"]
    with pytest.raises(KeyError, match="'steps'"):
        loss(TensorDict(controller=step))
    with pytest.raises(ValueError, match="must differ"):
        HDQNLoss(loss.meta_loss.value_network, loss.controller_loss.value_network,
                 controller_key="x", meta_controller_key="x")


def test_meta_target_is_sum_of_option_rewards_plus_one_discount():
    agent = hdqn(sdp(2), meta_gamma=0.5)
    loss = agent.loss.meta_loss
    eye = torch.eye(6)
    td = TensorDict(observation=eye[[1]], goal=eye[[5]], next=TensorDict(
        observation=eye[[5]], reward=torch.tensor([[0.3]]), terminated=torch.tensor([[False]]),
        done=torch.tensor([[False]]), batch_size=[1]), batch_size=[1])
    target = loss.value_estimator.value_estimate(
        td.clone(), target_params=loss.target_value_network_params)
    with loss.target_value_network_params.to_module(loss.value_network):
        q_next = loss.value_network(td["next"].clone())["action_value"].max(-1).values
    assert torch.allclose(target.squeeze(-1), 0.3 + 0.5 * q_next)


def test_bad_arguments_raise():
    env = sdp(2)
    agent = hdqn(env)
    nets = (agent.loss.meta_loss.value_network, agent.loss.controller_loss.value_network)
    with pytest.raises(ValueError, match="goal_key"):
        HDQNLoss(*nets, goal_key="g")
    with pytest.raises(ValueError, match="gamma"):
        HDQNLoss(*nets, gamma=2.0)
    with pytest.raises(TypeError, match="meta_policy"):
        MetaControllerStep(3)
    with pytest.raises(ValueError, match="success_threshold"):
        GoalAdaptiveEGreedy(OneHot(2), 6, success_threshold=2.0)
    with pytest.raises(ValueError, match="observation_key"):
        hdqn(env, observation_key="pixels")
    with pytest.raises(ValueError, match="hdqn_transforms"):
        hdqn(StochasticDecisionEnv(batch_size=[2]))
    with pytest.raises(TypeError, match="OneHot"):
        make_hdqn(env.full_observation_spec, Categorical(2, shape=(2,)))
    with pytest.raises(TypeError, match="Composite"):
        make_flat_dqn(env.full_observation_spec["observation"], env.action_spec)
    with pytest.raises(ValueError, match="batch_size"):
        hdqn(env, batch_size=0)


# ------------------------------------------------------------------ exploration, policy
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
    agent = hdqn(env)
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


def test_per_agent_goals_are_chosen_and_explored_per_agent():
    """A group's goals (batch [B, n_agents]): a root episode start refreshes every agent of that
    env, a reached goal only its agent; epsilon is drawn per agent from its own goal."""
    b, n, s = 2, 3, 4
    goal, obs = ("agents", "goal"), ("agents", "observation")
    meta = make_meta_controller([obs], s, s, goal_key=goal, num_cells=(8,))
    step = MetaControllerStep(meta, goal_key=goal, reached_key=("agents", "goal_reached"),
                              refresh_key=("agents", "goal_refreshed"))
    old = torch.eye(s)[torch.zeros(b, n, dtype=torch.long)]
    reached = torch.tensor([[True, False, False], [False] * 3]).unsqueeze(-1)
    td = TensorDict(is_init=torch.tensor([[False], [True]]), batch_size=[b], agents=TensorDict(
        observation=torch.randn(b, n, s), goal=old, goal_reached=reached,
        action=torch.eye(2)[torch.zeros(b, n, dtype=torch.long)], batch_size=[b, n]))
    td = step(td)
    refreshed = td["agents", "goal_refreshed"].squeeze(-1)
    assert refreshed.tolist() == [[True, False, False], [True, True, True]]
    assert torch.equal(td[goal][~refreshed], old[~refreshed])
    explore = GoalAdaptiveEGreedy(OneHot(2), s, eps_init=1.0, eps_end=0.0, goal_key=goal,
                                  action_key=("agents", "action"), success_rate_alpha=1.0)
    explore.record(torch.eye(s)[[0]], torch.tensor([True]))  # goal 0 mastered: epsilon 0
    td[goal] = torch.eye(s)[torch.tensor([[0, 1, 0], [1, 1, 0]])]
    greedy = td["agents", "action"].clone()
    torch.manual_seed(0)
    out = explore(td)["agents", "action"]
    mastered = td[goal].argmax(-1) == 0
    assert out.shape == (b, n, 2) and torch.equal(out[mastered], greedy[mastered])


# ------------------------------------------------------------------ the training path
def filled_agent(frames=320, seed=0, **kw):
    torch.manual_seed(seed)
    env = sdp(16)
    agent = hdqn(env, batch_size=32, meta_batch_size=16, **kw)
    for batch in collector(env, agent, 160, frames, seed):
        agent.extend(batch)
    return agent


def test_update_is_one_hdqn_loss_step_on_both_levels():
    agent = filled_agent()
    assert isinstance(agent, HDQNAgent) and isinstance(agent.loss, HDQNLoss)
    optimised = {id(p) for group in agent.optimizer.param_groups for p in group["params"]}
    assert optimised == {id(p) for p in agent.loss.parameters()}  # one Adam over both levels
    levels = {"controller": agent.loss.controller_loss, "meta": agent.loss.meta_loss}
    before = {n: (lv.value_network_params.clone(), lv.target_value_network_params.clone())
              for n, lv in levels.items()}
    losses = agent.update()
    assert sorted(losses) == ["loss_controller", "loss_meta_controller"]
    for name, level in levels.items():
        params, target = before[name]
        assert (level.value_network_params != params).any(), f"{name} was not trained"
        assert (level.target_value_network_params != target).any(), f"{name} target did not move"


def test_non_finite_loss_stops_before_the_step():
    agent = filled_agent()
    rows = torch.arange(len(agent.meta_buffer))
    stored = agent.meta_buffer.storage.get(rows)
    stored["next", "reward"] = torch.full_like(stored["next", "reward"], float("nan"))
    agent.meta_buffer.storage.set(rows, stored)
    before = [p.clone() for p in agent.loss.parameters()]
    with pytest.raises(FloatingPointError, match="non-finite"):
        agent.update()
    assert all(torch.equal(a, b) for a, b in zip(before, agent.loss.parameters(), strict=True))


def train_by_hand(frames, seed, steps_per_batch):
    """h-DQN fed by a Collector, or (steps_per_batch=0) by a plain step_and_maybe_reset loop."""
    torch.manual_seed(seed)
    env = sdp(8)
    agent = hdqn(env, batch_size=16, meta_batch_size=8, meta_anneal_frames=400,
                 controller_anneal_frames=400)
    if steps_per_batch:
        rng = torch.get_rng_state()
        batches = iter(collector(env, agent, 8 * steps_per_batch, frames, seed))
        torch.set_rng_state(rng)  # building the collector ran the policy once
    else:
        env.set_seed(seed)
        td = env.reset()
    for _ in range(frames // 8 // max(steps_per_batch, 1)):
        if steps_per_batch:
            batch = next(batches)
        else:
            batch, td = env.step_and_maybe_reset(agent.policy(td))
        agent.extend(batch)
        agent.exploration_step(batch.numel())
        for _ in range(batch.numel() // 8):
            agent.update()
    return agent


def test_collector_path_equals_a_step_loop():
    """One env step per batch: the collector gives the very agent a hand-written loop gives."""
    a = train_by_hand(480, seed=2, steps_per_batch=1)
    b = train_by_hand(480, seed=2, steps_per_batch=0)
    assert len(a.meta_buffer) == len(b.meta_buffer) > 0
    for x, y in zip(a.loss.parameters(), b.loss.parameters(), strict=True):
        assert torch.equal(x, y)


def test_state_dict_round_trip_continues_the_same_run():
    agent = filled_agent()
    agent.update()
    state = agent.state_dict()
    fresh = filled_agent(frames=160, seed=5)
    fresh.load_state_dict(state)
    assert len(fresh.controller_buffer) == len(agent.controller_buffer)
    assert len(fresh.meta_buffer) == len(agent.meta_buffer)
    torch.manual_seed(7)
    want = agent.update()
    torch.manual_seed(7)
    assert fresh.update() == want


# ------------------------------------------------------------------ learning
def train(make, frames, seed, num_envs=16, **kw):
    torch.manual_seed(seed)
    if make is make_hdqn:
        env = sdp(num_envs)
    else:
        env = TransformedEnv(StochasticDecisionEnv(batch_size=[num_envs]))
    agent = make(env.full_observation_spec, env.action_spec, batch_size=64, **kw)
    done = 0
    for batch in collector(env, agent, num_envs, frames, seed):
        done += batch.numel()
        agent.extend(batch)
        agent.exploration_step(batch.numel())
        if done >= 500:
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
    """After 8k frames the greedy h-DQN goes to s6 before s1: the optimum 0.208, not the 0.01 of
    going left.

    At this tiny budget the greedy policy is bimodal over seeds; the multi-seed measurement is the
    recipe's default run (docs/hdqn.md). This test pins one seed that learns, so that a regression
    that stops h-DQN from learning at all fails it.
    """
    agent = train(make_hdqn, 8_000, seed=1, meta_anneal_frames=6_000,
                  controller_anneal_frames=6_000)
    reward = greedy_reward(agent)
    assert reward > 0.15, reward


def test_same_seed_same_agent():
    a = train(make_hdqn, 1_200, seed=3, meta_anneal_frames=1_000, controller_anneal_frames=1_000)
    b = train(make_hdqn, 1_200, seed=3, meta_anneal_frames=1_000, controller_anneal_frames=1_000)
    for x, y in zip(a.loss.parameters(), b.loss.parameters(), strict=True):
        assert torch.equal(x, y)
    c = train(make_flat_dqn, 1_200, seed=3, anneal_frames=1_000)
    d = train(make_flat_dqn, 1_200, seed=3, anneal_frames=1_000)
    for x, y in zip(c.loss.parameters(), d.loss.parameters(), strict=True):
        assert torch.equal(x, y)
