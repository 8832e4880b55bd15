"""HindsightTransitions: HAC's hindsight action, hindsight goal and subgoal-test transitions."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_hrl.data.hindsight import HindsightTransitions, goal_reached

torch.set_num_threads(1)


def episode(T, d=2, seed=0, tested_p=0.5, spread=1.0):
    """A level-above-0 episode whose goal and subgoal spaces are the state itself."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(T, d, generator=g) * spread
    s_next = s + 0.3 * torch.randn(T, d, generator=g)
    # Some actions near where the agent got (reached), some far (missed).
    near = torch.rand(T, 1, generator=g) < 0.5
    action = torch.where(near, s_next + 0.01 * torch.randn(T, d, generator=g),
                         torch.randn(T, d, generator=g) * 3)
    goal = torch.randn(1, d, generator=g).expand(T, d) * spread
    return TensorDict(observation=s, goal=goal, action=action,
                      tested=torch.rand(T, 1, generator=g) < tested_p,
                      next=TensorDict(observation=s_next, achieved_goal=s_next.clone(),
                                      achieved_action=s_next.clone(),
                                      batch_size=[T]), batch_size=[T])


sizes = st.integers(min_value=1, max_value=12)
seeds = st.integers(min_value=0, max_value=10_000)
thresholds = st.floats(min_value=0.0, max_value=1.5)


@given(T=sizes, seed=seeds, thr=thresholds)
def test_hindsight_goal_reward_zero_exactly_when_goal_met(T, seed, thr):
    builder = HindsightTransitions(5, thr, action_threshold=0.1, num_goals=4)
    rows = builder.hindsight_goal(episode(T, seed=seed),
                                  generator=torch.Generator().manual_seed(seed))
    met = goal_reached(rows["next", "observation"], rows["goal"], thr)
    assert torch.equal(rows["next", "reward"] == 0, met)
    assert torch.equal(rows["next", "reward"] == -1, ~met)
    assert torch.equal(rows["next", "terminated"], met)
    assert torch.equal(rows["next", "goal"], rows["goal"])


@given(T=sizes, seed=seeds, thr=thresholds)
def test_hindsight_action_reward_against_own_goal(T, seed, thr):
    ep = episode(T, seed=seed, spread=0.3)
    rows = HindsightTransitions(5, thr, action_threshold=0.1).hindsight_action(ep)
    met = goal_reached(ep["next", "observation"], ep["goal"], thr)
    assert rows.batch_size == torch.Size([T])
    assert torch.equal(rows["next", "reward"], torch.where(met, 0.0, -1.0))
    assert torch.equal(rows["next", "terminated"], met)
    assert torch.equal(rows["next", "done"], met)


@given(T=sizes, seed=seeds, thr=st.floats(min_value=0.0, max_value=0.5))
def test_hindsight_action_replaces_missed_subgoals_with_the_achieved_state(T, seed, thr):
    ep = episode(T, seed=seed)
    rows = HindsightTransitions(5, 0.1, action_threshold=thr).hindsight_action(ep)
    reached = goal_reached(ep["next", "achieved_action"], ep["action"], thr).squeeze(-1)
    assert torch.equal(rows["action"][~reached], ep["next", "achieved_action"][~reached])
    assert torch.equal(rows["action"][reached], ep["action"][reached])
    # Either way the stored action is a subgoal the level below did reach.
    assert goal_reached(ep["next", "achieved_action"], rows["action"], thr).all()


@given(T=sizes, seed=seeds, H=st.integers(min_value=1, max_value=50))
def test_subgoal_test_rows_are_tested_missed_subgoals_with_minus_H_and_no_bootstrap(T, seed, H):
    ep = episode(T, seed=seed)
    rows = HindsightTransitions(H, 0.1, action_threshold=0.05).subgoal_test(ep)
    missed = ep["tested"].squeeze(-1) & ~goal_reached(ep["next", "achieved_action"], ep["action"],
                                                      0.05).squeeze(-1)
    assert rows.batch_size[0] == int(missed.sum())
    assert torch.equal(rows["action"],
                       ep["action"][missed])  # the original subgoal, not the hindsight one
    assert (rows["next", "reward"] == -H).all()
    assert rows["next", "terminated"].all() and rows["next", "done"].all()


@given(T=sizes, seed=seeds, K=st.integers(min_value=1, max_value=6))
def test_hindsight_goals_relabel_up_to_their_attempt_and_include_the_last_state(T, seed, K):
    ep = episode(T, seed=seed)
    rows = HindsightTransitions(5, 0.0, action_threshold=0.1, num_goals=K).hindsight_goal(
        ep, generator=torch.Generator().manual_seed(seed))
    final = ep["next", "achieved_goal"][-1]
    uses_final = (rows["goal"] == final).all(-1)
    assert uses_final.sum() >= T  # the last state relabels every attempt
    # Each goal's block ends with its own attempt, where the goal is met (reward 0).
    assert (rows["next", "reward"][uses_final] == 0).any()
    assert K <= rows.batch_size[0] <= K * T


def test_level_zero_has_no_hindsight_action_and_no_subgoal_tests():
    ep = episode(6).exclude("tested", ("next", "achieved_action"))
    builder = HindsightTransitions(5, 0.2)
    assert torch.equal(builder.hindsight_action(ep)["action"], ep["action"])
    assert builder.subgoal_test(ep).batch_size == torch.Size([0])
    assert builder(ep, generator=torch.Generator().manual_seed(0)).batch_size[0] >= 6 + 6


def test_same_generator_same_rows():
    ep = episode(8)
    b = HindsightTransitions(5, 0.3, action_threshold=0.1)
    a1 = b(ep, generator=torch.Generator().manual_seed(3))
    a2 = b(ep, generator=torch.Generator().manual_seed(3))
    assert (a1 == a2).all()


def test_custom_keys():
    ep = episode(4).rename_key_("observation", "obs").rename_key_(("next", "observation"),
                                                                  ("next", "obs"))
    rows = HindsightTransitions(5, 0.3, action_threshold=0.1, observation_key="obs")(ep)
    assert "obs" in rows.keys() and ("next", "obs") in rows.keys(True)


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [
        ((0, 0.1), {}, ValueError, "horizon"),
        ((5, -0.1), {}, ValueError, "goal_threshold"),
        ((5, 0.1), {"action_threshold": [[0.1]]}, ValueError, "action_threshold"),
        ((5, 0.1), {"num_goals": 0}, ValueError, "num_goals"),
        ((5, 0.1), {"goal_key": 3}, TypeError, "goal_key"),
    ],
)
def test_bad_arguments_fail_early(args, kwargs, error, match):
    with pytest.raises(error, match=match):
        HindsightTransitions(*args, **kwargs)


def test_bad_episodes_fail_early():
    b = HindsightTransitions(5, 0.1, action_threshold=0.1)
    with pytest.raises(KeyError, match="tested"):
        b(episode(3).exclude("tested"))
    with pytest.raises(ValueError, match="one batch dim"):
        b(episode(8).reshape(2, 2, 2))
    padded = torch.stack([episode(3), episode(3, seed=1)])
    with pytest.raises(ValueError, match="prefix"):
        b(padded.set("mask", torch.tensor([[True, False, True], [True, True, True]])))


def padded_episodes(lengths, T, seed=0):
    """Episodes of the given lengths, padded to ``T`` attempts with garbage and masked."""
    eps = [episode(T, seed=seed + n) for n in range(len(lengths))]
    mask = torch.arange(T) < torch.tensor(lengths).unsqueeze(-1)
    return torch.stack(eps).set("mask", mask), [e[:n] for e, n in zip(eps, lengths, strict=True)]


@given(lengths=st.lists(st.integers(min_value=0, max_value=6), min_size=1, max_size=5), seed=seeds)
def test_batched_episodes_give_the_rows_of_each_episode(lengths, seed):
    """Padded episodes in one batch give, row for row, the transitions of each episode alone."""
    batch, alone = padded_episodes(lengths, 6, seed)
    b = HindsightTransitions(5, 0.3, action_threshold=0.2)
    for method in (b.hindsight_action, b.subgoal_test):
        expected = [method(e) for e in alone if e.batch_size[0] > 0]
        got = method(batch)
        if not expected:
            assert got.batch_size[0] == 0
            continue
        assert (got == torch.cat(expected)).all()


@given(lengths=st.lists(st.integers(min_value=0, max_value=6), min_size=1, max_size=5), seed=seeds,
       K=st.integers(min_value=1, max_value=4))
def test_batched_hindsight_goals_stay_inside_their_episode(lengths, seed, K):
    batch, alone = padded_episodes(lengths, 6, seed)
    rows = HindsightTransitions(5, 0.0, action_threshold=0.1, num_goals=K).hindsight_goal(
        batch, generator=torch.Generator().manual_seed(seed))
    held = sum(lengths)
    assert K * sum(n > 0 for n in lengths) <= rows.batch_size[0] <= K * held
    # Every relabelled goal is a state that the same episode achieved, at or after the row's
    # attempt.
    for e in alone:
        if e.batch_size[0] == 0:
            continue
        mine = (rows["observation"].unsqueeze(1) == e["observation"]).all(-1)  # [M, n]
        at = mine.int().argmax(-1)
        in_e = mine.any(-1)
        achieved = e["next", "achieved_goal"]
        later = (rows["goal"][in_e].unsqueeze(1) == achieved).all(-1)  # [m, n]
        t = torch.arange(e.batch_size[0])
        assert (later & (t >= at[in_e].unsqueeze(-1))).any(-1).all()
