"""HAC: the bounded loss, the batched rollout (against the paper's recursion) and a fast learning
test on the point task. HACLevelEpisodes' transform contract runs in tests/test_contracts.py."""

from __future__ import annotations

import pytest
import torch
from contracts import nest_env
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives.utils import ValueEstimators

from torchrl_hrl.data.hindsight import goal_reached
from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.hac import HACLevelEpisodes, make_hac
from torchrl_hrl.modules.networks import make_actor
from torchrl_hrl.objectives.hac import HACLoss, make_hac_critic

torch.set_num_threads(1)


def loss_for(H=5, gamma=0.98):
    actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(1,)), 4,
                       num_cells=(16,))
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=H, num_cells=(16,))
    loss = HACLoss(actor, critic, horizon=H)
    loss.make_value_estimator(gamma=gamma)
    return loss


def batch(n, reward, terminated, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        observation=scale * torch.randn(n, 2, generator=g),
        goal=scale * torch.randn(n, 2, generator=g),
        action=torch.rand(n, 1, generator=g) * 2 - 1,
        next=TensorDict(observation=scale * torch.randn(n, 2, generator=g),
                        goal=scale * torch.randn(n, 2, generator=g),
                        reward=reward, done=terminated.clone(), terminated=terminated,
                        batch_size=[n]),
        batch_size=[n])


@given(H=st.integers(1, 100), scale=st.floats(1e-3, 1e6), seed=st.integers(0, 10_000))
def test_critic_output_within_minus_H_and_zero_for_any_input(H, scale, seed):
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=H, num_cells=(8,))
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(observation=scale * torch.randn(16, 2, generator=g),
                    goal=scale * torch.randn(16, 2, generator=g),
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
    actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(1,)), 4,
                       num_cells=(8,))
    critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=3, num_cells=(8,))
    with pytest.raises(ValueError, match="horizon"):
        HACLoss(actor, critic, horizon=0)
    with pytest.raises(ValueError, match="loss_function"):
        HACLoss(actor, critic, horizon=3, loss_function="huber")
    with pytest.raises(NotImplementedError, match="TD0"):
        HACLoss(actor, critic, horizon=3).make_value_estimator(ValueEstimators.GAE)
    with pytest.raises(ValueError, match="horizon"):
        make_hac_critic(["observation"], 2, horizon=-1)


# ---------------------------------------------------------------- the agent on the point task
POINT = dict(end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=0.7, subgoal_threshold=0.4,
             subgoal_low=-5.0, subgoal_high=5.0, end_goal_key="target")


def point_agent(num_levels=2, H=4, seed=0, num_envs=4, **kw):
    """An agent and its env: ``num_envs`` points, targets within 3 of the start, ``H**k`` steps."""
    torch.manual_seed(seed)
    base = PointNavEnv(batch_size=[num_envs], max_steps=H ** num_levels, target_low=(-3.0, -3.0),
                       target_high=(3.0, 3.0))
    args = dict(POINT, num_levels=num_levels, horizon=H, num_cells=(32, 32), batch_size=32,
                seed=seed)
    args.update(kw)
    agent = make_hac(base.observation_spec, base.full_action_spec, **args)
    env = TransformedEnv(base, agent.make_transform())
    env.set_seed(seed)
    return agent, env


def collect(agent, env, frames, frames_per_batch=None, updates_per_episode=0):
    """Collect ``frames`` env steps, storing (and updating) after each batch; returns the frames."""
    collector = Collector(env, agent.policy, frames_per_batch=frames_per_batch or frames,
                          total_frames=frames,
                          auto_register_policy_transforms=False)
    batches = []
    for frames_ in collector:
        ended = agent.extend(frames_)["success"].numel()
        agent.update(updates_per_episode * ended)
        batches.append(frames_)
    collector.shutdown()
    return torch.cat(batches, dim=-1)


def reference_episode(agent, start, end_goal, H, max_speed=0.5, arena=10.0):
    """HAC's rollout as the paper writes it (Algorithm 2, recursive), deterministic, on a point.

    Returns the visited states and, per level, its episodes as ``(goal, [(s, a, s'), ...])``.
    """
    k, t = agent.num_levels, agent.transform
    states, episodes = [start], {i: [] for i in range(k)}

    def reached(level, s, goal):
        return bool(goal_reached(t.project(level, s), goal, t.threshold(level)).all())

    def run_level(i, s, goals):
        attempts = []
        for _ in range(H):
            with torch.no_grad():
                a = agent.levels[i].actor.module(s, goals[0])
            if i > 0:
                s_next = run_level(i - 1, s, [a, *goals])
            else:
                s_next = (s + max_speed * a.clamp(-1, 1)).clamp(-arena, arena)
                states.append(s_next)
            attempts.append((s, a, s_next))
            s = s_next
            if len(states) - 1 >= H ** k or any(reached(i + j, s, g) for j, g in enumerate(goals)):
                break
        episodes[i].append((goals[0], attempts))
        return s

    run_level(k - 1, start, [end_goal])
    return torch.stack(states), episodes


@pytest.mark.parametrize("k,H", [(1, 5), (2, 4), (3, 3)])
def test_batched_rollout_is_the_papers_recursion(k, H):
    """Without exploration, every env of the batch visits the states the recursion visits, and the
    level episodes that end in the frames are the recursion's, attempt for attempt."""
    agent, env = point_agent(num_levels=k, H=H, num_envs=5)
    torch.manual_seed(1)
    for lv in agent.levels:  # weights large enough that subgoals are reached and missed
        for p in lv.actor.parameters():
            p.data.normal_(0.0, 0.5)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        first = env.reset()
        frames = env.rollout(H ** k, agent.policy, tensordict=first.clone(), auto_reset=False,
                             break_when_any_done=False)
    close = dict(rtol=1e-4, atol=1e-4)  # one row at a time vs a batch: matmuls round differently
    lengths = []
    for b in range(5):
        states, episodes = reference_episode(agent, first["observation"][b], first["target"][b], H)
        T = states.shape[0] - 1
        lengths.append(T)
        mine = frames[b]
        # The env's episode ends with HAC's.
        assert int(mine["next", "done"].squeeze(-1).nonzero()[0]) == T - 1
        visited = torch.cat([mine["observation"][:1], mine["next", "observation"][:T]])
        torch.testing.assert_close(visited, states, **close)
        for i in range(k):
            built = agent.level_episodes(i, mine[:T])
            assert built.batch_size[0] == len(episodes[i])
            for n, (goal, attempts) in enumerate(episodes[i]):
                held = built[n][built[n]["mask"]]
                assert held.batch_size[0] == len(attempts) <= H
                torch.testing.assert_close(held["goal"], goal.expand(len(attempts), -1), **close)
                for name, j in (("observation", 0), ("action", 1)):
                    torch.testing.assert_close(held[name], torch.stack([a[j] for a in attempts]),
                                               **close)
                torch.testing.assert_close(held["next", "observation"],
                                           torch.stack([a[2] for a in attempts]),
                                           **close)
    # Some episodes stopped early on reached goals, not all at H**k steps.
    assert len(set(lengths)) > 1 or k == 1


@pytest.mark.parametrize("k", [1, 2, 3])
def test_exploring_rollout_keeps_within_H_attempts_per_level(k):
    H = 3
    agent, env = point_agent(num_levels=k, H=H)
    frames = collect(agent, env, 4 * 60)
    nxt = frames["next"]
    attempts, ended = nxt["hac", "attempts"], nxt["hac", "ended"]
    assert ((attempts >= 1) & (attempts <= H)).all()
    top = ended[..., -1]
    assert top.any() and (nxt["hac", "steps"][top] <= H ** k).all()
    subgoals = frames["hac", "goal"][..., : k - 1, :]
    assert ((subgoals >= -5) & (subgoals <= 5)).all()
    assert all(len(lv.buffer) > 0 for lv in agent.levels[: k])


def test_episode_stops_as_soon_as_the_end_goal_is_reached():
    torch.manual_seed(0)
    base = PointNavEnv(max_steps=64, target=(0.0, 0.0))
    agent = make_hac(base.observation_spec, base.action_spec, num_levels=3, horizon=4,
                     **{**POINT, "end_threshold": 1.0, "subgoal_threshold": 0.1}, num_cells=(8,))
    env = TransformedEnv(base, agent.make_transform())
    # From within 0.1 of the target, any move of at most 0.5 per axis keeps the end goal met.
    out = agent.evaluate(env)
    assert out["steps"].tolist() == [1] and out["success"].tolist() == [True]


def test_subgoal_testing_stores_penalty_transitions_and_hindsight_actions():
    agent, env = point_agent(num_levels=2, H=4, subgoal_test_prob=1.0)
    collect(agent, env, 4 * 64)
    data = agent.levels[1].buffer[:]
    penalty = data["next", "reward"].squeeze(-1) == -4
    assert penalty.any()  # untrained level 0 misses most tested subgoals
    assert data["next", "terminated"][penalty].all()
    # Level 0's rewards are the subgoal-reaching -1 / 0 only.
    assert set(agent.levels[0].buffer[:]["next", "reward"].unique().tolist()) <= {-1.0, 0.0}


def test_tested_subgoals_make_the_levels_below_act_without_noise():
    agent, env = point_agent(num_levels=2, H=4, subgoal_test_prob=1.0, random_action_prob=1.0)
    frames = collect(agent, env, 4 * 32)
    with torch.no_grad():
        greedy = agent.levels[0].actor.module(frames["observation"],
                                              frames["hac", "goal"][..., 0, :])
    # Every subgoal is tested: level 0 never explores (with random_action_prob 1 it always would).
    torch.testing.assert_close(frames["action"], greedy)
    assert frames["hac", "tested"][..., 1].all()


def test_evaluation_is_deterministic_and_stores_nothing():
    agent, env = point_agent(num_levels=2, H=4, num_envs=6)
    runs = []
    for _ in range(2):
        env.set_seed(5)
        runs.append(agent.evaluate(env))
    assert torch.equal(runs[0]["steps"], runs[1]["steps"])
    assert torch.equal(runs[0]["success"], runs[1]["success"])
    assert ((runs[0]["steps"] >= 1) & (runs[0]["steps"] <= 16)).all()
    assert all(len(lv.buffer) == 0 for lv in agent.levels)


def test_state_dict_round_trip():
    agent, env = point_agent()
    collect(agent, env, 64, updates_per_episode=2)
    other, _ = point_agent(seed=1)
    other.load_state_dict(agent.state_dict())
    assert other.episodes == agent.episodes > 0
    assert len(other.levels[0].buffer) == len(agent.levels[0].buffer)
    obs, goal = torch.zeros(3, 2), torch.ones(3, 2)
    assert torch.equal(other.policy.act(1, obs, goal), agent.policy.act(1, obs, goal))
    assert torch.equal(other.generator.get_state(), agent.generator.get_state())


def test_custom_keys():
    """The goal, the levels' state and the env keys are NestedKeys of the user's choice."""
    torch.manual_seed(0)
    base = nest_env(PointNavEnv(batch_size=[2], max_steps=16), ["observation", "target"],
                    prefix="agent")
    agent = make_hac(base.observation_spec, base.full_action_spec, num_levels=2, horizon=4,
                     **{**POINT, "end_goal_key": ("agent", "target")},
                     observation_key=("agent", "observation"),
                     goal_key=("wanted", "state"), state_key=("hierarchy", "levels"))
    env = TransformedEnv(base, agent.make_transform())
    frames = collect(agent, env, 32)
    assert frames["hierarchy", "levels", "wanted", "state"].shape == (2, 16, 2, 2)  # [B, T, k, G]
    rows = agent.levels[0].buffer[:]
    assert {("agent", "observation"), ("wanted", "state"), ("next", "agent", "observation")} <= set(
        rows.keys(True, True))


def test_make_hac_rejects_bad_arguments():
    env = PointNavEnv(max_steps=16)
    specs = (env.observation_spec, env.action_spec)
    base = dict(end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=0.5, subgoal_threshold=0.5,
                subgoal_low=-1.0, subgoal_high=1.0, end_goal_key="target")
    with pytest.raises(ValueError, match="num_levels"):
        make_hac(*specs, num_levels=0, **base)
    with pytest.raises(ValueError, match="subgoal_dims"):
        make_hac(*specs, **{**base, "subgoal_dims": [0, 5]})
    with pytest.raises(ValueError, match="exactly one of end_goal"):
        make_hac(*specs, **base, end_goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="subgoal_low must be < subgoal_high"):
        make_hac(*specs, **{**base, "subgoal_low": 1.0})
    with pytest.raises(ValueError, match="end_threshold"):
        make_hac(*specs, **{**base, "end_threshold": [0.1, 0.1, 0.1]})
    with pytest.raises(ValueError, match="subgoal_test_prob"):
        make_hac(*specs, **base, subgoal_test_prob=1.5)
    with pytest.raises(ValueError, match="end_goal_key"):
        make_hac(*specs, **{**base, "end_goal_key": "nope"})
    with pytest.raises(TypeError, match="observation_spec"):
        make_hac(env.observation_spec["observation"], env.action_spec, **base)
    with pytest.raises(ValueError, match="goal_key"):
        make_hac(*specs, **base, goal_key="observation")
    with pytest.raises(TypeError, match="state_key"):
        make_hac(*specs, **base, state_key=("hac", 2))


def test_transform_rejects_bad_arguments():
    base = dict(num_levels=2, horizon=3, end_goal_dims=[0, 1], subgoal_dims=[0, 1],
                end_threshold=0.5, subgoal_threshold=0.5)
    with pytest.raises(ValueError, match="exactly one of end_goal"):
        HACLevelEpisodes(**base)
    with pytest.raises(ValueError, match=">= 0"):
        HACLevelEpisodes(**{**base, "subgoal_threshold": -0.1}, end_goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="horizon"):
        HACLevelEpisodes(**{**base, "horizon": 0}, end_goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="end_goal_dims"):
        env = TransformedEnv(PointNavEnv(), HACLevelEpisodes(**{**base, "end_goal_dims": [0, 7]},
                                                             end_goal=[0.0, 0.0]))
        env.observation_spec  # noqa: B018 (building the specs is the check)
    with pytest.raises(ValueError, match="'cut' is not in the env's done spec"):
        env = TransformedEnv(PointNavEnv(), HACLevelEpisodes(**base, end_goal=[0.0, 0.0],
                                                             truncated_key="cut"))
        env.full_done_spec  # noqa: B018


def test_two_level_hac_learns_the_point_task_on_a_tiny_budget():
    """Targets within 3 of the start, H = 5 (25 steps); 40 training episodes of 20 updates per
    level."""
    agent, env = point_agent(num_levels=2, H=5, num_envs=1, num_cells=(64, 64), batch_size=128)
    collector = Collector(env, agent.policy, frames_per_batch=5, total_frames=-1,
                          auto_register_policy_transforms=False)
    for frames in collector:
        agent.update(20 * agent.extend(frames)["success"].numel())
        if agent.episodes >= 40:
            break
    collector.shutdown()
    eval_env = TransformedEnv(PointNavEnv(batch_size=[20], max_steps=25, target_low=(-3.0, -3.0),
                                          target_high=(3.0, 3.0)), agent.make_transform())
    eval_env.set_seed(99_000)
    rate = agent.evaluate(eval_env)["success"].float().mean().item()
    assert rate >= 0.6, f"eval success {rate:.2f} after 40 episodes"
