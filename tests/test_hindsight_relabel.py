"""Hindsight relabeling: the sparse goal reward, batched trajectory relabeling and the
HERReplayBuffer glue (torchrl_hrl/data/hindsight_relabel.py)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_hrl.data.hindsight_relabel import (
    STRATEGIES,
    GoalReachedReward,
    HindsightRelabel,
    flatten_trajectories,
    hindsight_goal_indices,
    make_her_replay_buffer,
    mark_trajectory_ends,
)

torch.set_num_threads(1)


def episode_bounds(ends: list[bool]) -> list[tuple[int, int]]:
    """Reference (start, end) of the episode of each step, by a plain loop."""
    T = len(ends)
    out, start = [], 0
    for t in range(T):
        end = next(j for j in range(t, T) if ends[j] or j == T - 1)
        out.append((start, end))
        if ends[t]:
            start = t + 1
    return out


ends_lists = st.lists(st.lists(st.booleans(), min_size=1, max_size=12), min_size=1, max_size=4).map(
    lambda rows: [r + [False] * (max(map(len, rows)) - len(r)) for r in rows]
)


# -- the sparse goal reward ---------------------------------------------------------------

@given(achieved=st.lists(st.floats(-5, 5), min_size=2, max_size=2),
       goal=st.lists(st.floats(-5, 5), min_size=2, max_size=2),
       radius=st.floats(0.05, 3.0))
def test_reward_is_zero_exactly_when_goal_is_reached(achieved, goal, radius):
    fn = GoalReachedReward(radius, goal_key="target")
    td = TensorDict(target=torch.tensor([goal]), next=TensorDict(observation=torch.tensor([achieved]),
                                                                 batch_size=[1]), batch_size=[1])
    reward = fn(td).item()
    # float32 distance against the radius, PointNavEnv's own "success" comparison.
    within = ((torch.tensor(achieved) - torch.tensor(goal)).norm() < radius).item()
    assert reward in (0.0, -1.0)
    assert (reward == 0.0) == within
    assert fn.reached(td).item() == (reward == 0.0)


def test_reward_arguments_are_checked():
    with pytest.raises(ValueError, match="success_radius"):
        GoalReachedReward(0.0)
    with pytest.raises(TypeError, match="goal_key"):
        GoalReachedReward(1.0, goal_key=3)
    fn = GoalReachedReward(1.0)
    bad = TensorDict(goal=torch.zeros(2, 3), next=TensorDict(observation=torch.zeros(2, 2), batch_size=[2]),
                     batch_size=[2])
    with pytest.raises(ValueError, match="same shape"):
        fn(bad)


# -- goal indices over [B, T] trajectories ---------------------------------------------------

@given(rows=ends_lists, strategy=st.sampled_from(STRATEGIES), seed=st.integers(0, 2**16))
def test_goal_indices_stay_in_the_episode(rows, strategy, seed):
    ends = torch.tensor(rows)
    idx = hindsight_goal_indices(ends, strategy, generator=torch.Generator().manual_seed(seed))
    assert idx.shape == ends.shape and idx.dtype == torch.long
    for b, row in enumerate(rows):
        for t, (start, end) in enumerate(episode_bounds(row)):
            j = idx[b, t].item()
            assert start <= j <= end  # "episode": the same episode
            if strategy == "future":
                assert j >= t  # a later step (or t itself, whose achieved goal is s_{t+1})
            if strategy == "final":
                assert j == end


def test_future_and_episode_cover_their_range():
    ends = torch.tensor([[False, False, True, False, False, False]]).expand(2000, 6)
    fut = hindsight_goal_indices(ends, "future", generator=torch.Generator().manual_seed(0))
    epi = hindsight_goal_indices(ends, "episode", generator=torch.Generator().manual_seed(0))
    assert set(fut[:, 0].tolist()) == {0, 1, 2} and set(fut[:, 4].tolist()) == {4, 5}
    assert set(epi[:, 4].tolist()) == {3, 4, 5} and set(epi[:, 1].tolist()) == {0, 1, 2}


def test_goal_indices_arguments_are_checked():
    with pytest.raises(ValueError, match="strategy must be one of"):
        hindsight_goal_indices(torch.zeros(2, 3, dtype=torch.bool), "random")
    with pytest.raises(ValueError, match="bool tensor"):
        hindsight_goal_indices(torch.zeros(2, 3), "final")


# -- HindsightRelabel -------------------------------------------------------------------------

def coded_frames(n_envs: int, T: int, done_at: dict[int, list[int]] | None = None) -> TensorDict:
    """Frames whose achieved goal encodes (env, step): ("next", "observation") = (100 * env, t)."""
    env = torch.arange(n_envs, dtype=torch.float32).reshape(-1, 1).expand(n_envs, T)
    t = torch.arange(T, dtype=torch.float32).expand(n_envs, T)
    done = torch.zeros(n_envs, T, 1, dtype=torch.bool)
    for e, steps in (done_at or {}).items():
        done[e, steps] = True
    achieved = torch.stack([100 * env, t], -1)
    return TensorDict(
        observation=torch.stack([100 * env, t - 1], -1), target=torch.full((n_envs, T, 2), 1e3),
        action=torch.zeros(n_envs, T, 2), step=t.clone(), env=env.clone(),
        next=TensorDict(observation=achieved, target=torch.full((n_envs, T, 2), 1e3),
                        reward=torch.full((n_envs, T, 1), -7.0), done=done, terminated=torch.zeros_like(done),
                        batch_size=[n_envs, T]),
        batch_size=[n_envs, T])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_relabel_sets_goal_next_goal_reward_and_keeps_input(strategy):
    frames = coded_frames(3, 7, {0: [2], 2: [3, 6]})
    before = frames.clone()
    fn = GoalReachedReward(0.5, goal_key="target")
    out = HindsightRelabel(strategy=strategy, goal_key="target", reward_fn=fn, index_key="src")(frames)
    assert (frames == before).all()
    src = out["src"]
    expected = frames["next", "observation"].gather(1, src.unsqueeze(-1).expand(3, 7, 2))
    assert torch.equal(out["target"], expected)
    assert torch.equal(out["next", "target"], expected)
    assert torch.equal(out["next", "reward"], fn(out))
    # The goal is reached exactly where the transition's own next state is the source.
    assert torch.equal(out["next", "reward"].squeeze(-1) == 0, src == torch.arange(7))
    if strategy == "final":
        assert src.tolist() == [[2, 2, 2, 6, 6, 6, 6], [6] * 7, [3, 3, 3, 3, 6, 6, 6]]


def test_relabel_arguments_are_checked():
    with pytest.raises(ValueError, match="strategy must be one of"):
        HindsightRelabel(strategy="later")
    with pytest.raises(TypeError, match="reward_fn"):
        HindsightRelabel(reward_fn=3)
    with pytest.raises(TypeError, match="end_key"):
        HindsightRelabel(end_key=("next", 1))
    frames = coded_frames(2, 3)
    with pytest.raises(ValueError, match="time dimension"):
        HindsightRelabel(goal_key="target")(frames[:, 0][0])
    frames["target"] = torch.zeros(2, 3, 3)
    with pytest.raises(ValueError, match="shape of the goal"):
        HindsightRelabel(goal_key="target")(frames)


def test_relabel_works_as_a_trajectory_buffer_transform():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=4,
                      transform=HindsightRelabel(strategy="final", goal_key="target"))
    rb.extend(coded_frames(3, 5))
    sample = rb.sample()
    assert sample.shape == (4, 5)
    assert torch.equal(sample["target"], sample["next", "observation"][:, -1:].expand(4, 5, 2))


# -- the HERReplayBuffer glue ------------------------------------------------------------------

def test_trajectory_ends_mark_done_and_the_window_cut():
    frames = mark_trajectory_ends(coded_frames(2, 4, {0: [1]}))
    assert frames["next", "trajectory_end"].squeeze(-1).tolist() == [[False, True, False, True],
                                                                     [False, False, False, True]]
    flat = flatten_trajectories(coded_frames(2, 4))
    assert flat.shape == (8,)
    assert flat["env"].tolist() == [0, 0, 0, 0, 1, 1, 1, 1] and flat["step"].tolist() == [0, 1, 2, 3] * 2
    with pytest.raises(ValueError, match="time dimension"):
        flatten_trajectories(coded_frames(2, 4)[0, 0])


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_her_buffer_goals_come_from_the_same_episode(strategy):
    fn = GoalReachedReward(0.5, goal_key="target")
    rb = make_her_replay_buffer(fn, capacity=1000, batch_size=512, strategy=strategy, her_ratio=1.0,
                                goal_key="target")
    # Two collector batches: env 0 ends an episode at step 2; the windows are cut at step 5.
    rb.extend(flatten_trajectories(coded_frames(3, 6, {0: [2]})))
    second = coded_frames(3, 6, {1: [0, 3]})
    second["env"] += 3
    second["next", "observation"][..., 0] += 300
    rb.extend(flatten_trajectories(second))
    torch.manual_seed(0)
    sample = rb.sample()
    env, t = sample["env"], sample["step"]
    src_env, src_t = sample["target"][:, 0] / 100, sample["target"][:, 1]
    assert torch.equal(src_env, env)  # never another env's (or another batch's) trajectory
    assert torch.equal(sample["next", "target"], sample["target"])
    bounds = {e: episode_bounds(ends) for e, ends in
              {0: [0, 0, 1, 0, 0, 0], 1: [0] * 6, 2: [0] * 6, 3: [0] * 6, 4: [1, 0, 0, 1, 0, 0],
               5: [0] * 6}.items()}
    for e, s, j in zip(env.long().tolist(), t.long().tolist(), src_t.long().tolist(), strict=True):
        start, end = bounds[e][s]
        assert start <= j <= end
        if strategy == "future":
            assert j >= s
        if strategy == "final":
            assert j == end
    # The relabeled reward is 0 exactly when the goal is the transition's own next state.
    assert torch.equal(sample["next", "reward"].squeeze(-1) == 0, src_t == t)
    assert torch.equal(sample["next", "reward"], fn(sample))


@given(her_ratio=st.sampled_from([0.0, 0.25, 0.5, 1.0]), seed=st.integers(0, 1000))
def test_her_ratio_leaves_the_rest_untouched(her_ratio, seed):
    rb = make_her_replay_buffer(GoalReachedReward(0.5, goal_key="target"), capacity=100, batch_size=16,
                                her_ratio=her_ratio, goal_key="target")
    rb.extend(flatten_trajectories(coded_frames(2, 5)))
    torch.manual_seed(seed)
    sample = rb.sample()
    original = (sample["target"] == 1e3).all(-1)
    n_her = int(16 * her_ratio)
    assert not original[:n_her].any() and original[n_her:].all()
    assert (sample["next", "reward"][n_her:] == -7.0).all()  # the stored reward, not recomputed


def test_her_buffer_arguments_are_checked():
    fn = GoalReachedReward(0.5)
    with pytest.raises(ValueError, match="her_ratio"):
        make_her_replay_buffer(fn, capacity=10, batch_size=2, her_ratio=1.5)
    with pytest.raises(ValueError, match="strategy"):
        make_her_replay_buffer(fn, capacity=10, batch_size=2, strategy="later")
    with pytest.raises(ValueError, match="capacity"):
        make_her_replay_buffer(fn, capacity=0, batch_size=2)
    with pytest.raises(TypeError, match="goal_key"):
        make_her_replay_buffer(fn, capacity=10, batch_size=2, goal_key=None)


def test_reward_agrees_with_the_point_env_success():
    from torchrl_hrl.envs import PointNavEnv

    torch.manual_seed(0)
    env = PointNavEnv(batch_size=[16], arena=2.0, target_low=(-2, -2), target_high=(2, 2), success_radius=0.7,
                      max_steps=20)
    frames = env.rollout(20, break_when_any_done=False)
    reward = GoalReachedReward(env.success_radius, goal_key="target")(frames)
    assert frames["next", "success"].any() and not frames["next", "success"].all()
    assert torch.equal(reward == 0, frames["next", "success"])
