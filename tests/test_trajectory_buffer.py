"""TopKTrajectoryBuffer: exactly the K best returns under any insertion order, pending tails, decay, sampling."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer

torch.set_num_threads(1)


def episodes_frames(returns, lengths, first_id=0) -> TensorDict:
    """Concatenated episodes ``[T]``: observation = episode id, the return paid at the last step."""
    obs, act, rew, done = [], [], [], []
    for i, (ret, n) in enumerate(zip(returns, lengths, strict=True)):
        obs += [float(first_id + i)] * n
        act += [float(j) for j in range(n)]
        rew += [0.0] * (n - 1) + [float(ret)]
        done += [False] * (n - 1) + [True]
    T = len(obs)
    return TensorDict(observation=torch.tensor(obs).unsqueeze(-1), action=torch.tensor(act).unsqueeze(-1),
                      next=TensorDict(reward=torch.tensor(rew).unsqueeze(-1),
                                      done=torch.tensor(done).unsqueeze(-1), batch_size=[T]),
                      batch_size=[T])


returns_st = st.lists(st.integers(-50, 50).map(float), min_size=1, max_size=25)


@settings(max_examples=25)
@given(data=st.data(), returns=returns_st, k=st.integers(1, 6))
def test_keeps_exactly_the_k_best_returns_under_any_order(data, returns, k):
    order = data.draw(st.permutations(range(len(returns))))
    lengths = data.draw(st.lists(st.integers(1, 4), min_size=len(returns), max_size=len(returns)))
    chunks = data.draw(st.integers(1, len(returns)))  # episodes per extend call
    buf = TopKTrajectoryBuffer(k, max_episode_length=4)
    rs = [returns[i] for i in order]
    ls = [lengths[i] for i in order]
    for s in range(0, len(rs), chunks):
        buf.extend(episodes_frames(rs[s:s + chunks], ls[s:s + chunks], first_id=s))
    assert buf.returns() == sorted(returns, reverse=True)[:k]
    assert len(buf) == min(k, len(returns))
    # The stored returns match the stored episodes' rewards (what the writer ranked is what is kept).
    eps = buf.episodes()
    assert sorted(eps["episode_return"].tolist(), reverse=True) == buf.returns()


def test_sample_draws_only_valid_steps_of_kept_episodes():
    buf = TopKTrajectoryBuffer(2, max_episode_length=5, generator=torch.Generator().manual_seed(0))
    buf.extend(episodes_frames([1.0, 10.0, 5.0, -3.0], [2, 3, 5, 4]))
    assert buf.returns() == [10.0, 5.0]
    s = buf.sample(500)
    assert s.shape == (500,) and set(s.keys()) == {"observation", "action"}
    assert set(s["observation"].unique().tolist()) == {1.0, 2.0}  # episodes 1 and 2
    # Padding never leaks: episode 1 has 3 steps (actions 0, 1, 2).
    assert s["action"][s["observation"] == 1.0].max().item() == 2.0
    assert buf.num_steps() == 8


def test_episodes_cut_by_collector_batches_are_completed():
    """[N, T] collector output: each env row keeps its unfinished tail until a later batch ends it."""
    frames = episodes_frames([1.0, 2.0, 30.0], [3, 4, 5])  # 12 steps
    first = torch.stack([frames[:5], frames[7:12]])  # row 0: ep0 (3 steps) + 2 steps of ep1; row 1: ep2
    second = torch.stack([frames[5:7], frames[7:9]])  # row 0: ep1's last 2 steps; row 1: an unfinished tail
    buf = TopKTrajectoryBuffer(5, max_episode_length=8)
    buf.extend(first)
    assert sorted(buf.returns()) == [1.0, 30.0]
    buf.extend(second)
    assert sorted(buf.returns()) == [1.0, 2.0, 30.0]  # ep1 completed from its two pieces
    ep1 = buf.episodes()[buf.episodes()["episode_return"] == 2.0][0]
    assert ep1["length"].item() == 4 and ep1["steps", "action"][:4, 0].tolist() == [0.0, 1.0, 2.0, 3.0]


def test_return_decay_lets_newer_episodes_displace_old_ones():
    buf = TopKTrajectoryBuffer(1, max_episode_length=3, return_decay=0.5)
    buf.extend(episodes_frames([10.0], [2]))
    buf.extend(episodes_frames([8.0], [2], first_id=1))
    assert buf.returns() == [10.0]  # not displaced without decay
    buf.decay_returns()
    assert buf.returns() == [5.0]
    buf.extend(episodes_frames([8.0], [2], first_id=2))
    assert buf.returns() == [8.0]
    assert buf.sample(10)["observation"].unique().tolist() == [2.0]
    neg = TopKTrajectoryBuffer(2, max_episode_length=3, return_decay=0.5)
    neg.extend(episodes_frames([-4.0, 2.0], [1, 1]))
    neg.decay_returns()
    assert neg.returns() == [1.0, -6.0]  # every return decreases, whatever its sign


def test_update_is_extend_then_decay():
    buf = TopKTrajectoryBuffer(2, max_episode_length=3, return_decay=0.5)
    buf.update(episodes_frames([10.0, 4.0], [2, 1]))
    assert buf.returns() == [5.0, 2.0]
    buf.update(episodes_frames([3.0], [1], first_id=2))  # beats the decayed 2, then decays itself
    assert buf.returns() == [2.5, 1.5]
    assert set(buf.sample(50)["observation"].unique().tolist()) == {0.0, 2.0}


def test_decayed_ranks_survive_a_checkpoint():
    buf = TopKTrajectoryBuffer(1, max_episode_length=3, return_decay=0.5)
    buf.update(episodes_frames([10.0], [2]))
    other = TopKTrajectoryBuffer(1, max_episode_length=3, return_decay=0.5)
    other.load_state_dict(buf.state_dict())
    other.extend(episodes_frames([6.0], [2], first_id=1))  # beats the decayed 5, not the 10
    assert other.returns() == [6.0]


def test_no_decay_by_default():
    buf = TopKTrajectoryBuffer(2, max_episode_length=3)
    buf.extend(episodes_frames([3.0, 4.0], [1, 2]))
    buf.decay_returns()
    assert buf.returns() == [4.0, 3.0]


def test_state_dict_round_trip():
    buf = TopKTrajectoryBuffer(2, max_episode_length=4)
    buf.extend(episodes_frames([1.0, 7.0, 3.0], [2, 2, 3])[:-1])  # the last episode is left pending
    other = TopKTrajectoryBuffer(2, max_episode_length=4)
    other.load_state_dict(buf.state_dict())
    assert other.returns() == buf.returns() == [7.0, 1.0]
    assert set(other.sample(50)["observation"].unique().tolist()) == {0.0, 1.0}
    tail = episodes_frames([3.0], [3])[-1:]
    other.extend(tail)
    assert other.returns() == [7.0, 3.0]


def test_min_return_keeps_only_episodes_that_earned_more():
    """A sparse reward: the episodes that earned 0 never enter; the first that earned something
    does, and a later better one beats it."""
    buf = TopKTrajectoryBuffer(2, max_episode_length=2, min_return=0.0)
    buf.extend(episodes_frames([0.0, 0.0, -3.0], [2, 2, 2]))
    assert len(buf) == 0 and buf.episodes_seen == 3
    buf.extend(episodes_frames([0.0, 5.0, 0.0, 11.0, 7.0], [2, 1, 2, 1, 1], first_id=3))
    assert buf.returns() == [11.0, 7.0]
    other = TopKTrajectoryBuffer(2, max_episode_length=2, min_return=0.0)
    other.load_state_dict(buf.state_dict())
    other.extend(episodes_frames([0.0, 9.0], [1, 1], first_id=8))
    assert other.returns() == [11.0, 9.0]


def test_per_agent_rank_entry_without_the_unit_dim():
    """A PettingZoo info of shape [T, n_agents] ranks like a [T, n_agents, 1] reward."""
    payoff = torch.tensor([[0.0, 0.0], [11.0, 11.0], [0.0, 0.0], [5.0, 5.0]])
    done = torch.tensor([False, True, False, True]).unsqueeze(-1)
    frames = TensorDict({("agents", "observation"): torch.arange(8.0).view(4, 2, 1),
                         ("next", "agents", "info", "payoff"): payoff, ("next", "done"): done}, [4])
    buf = TopKTrajectoryBuffer(1, 4, keys=[("agents", "observation")],
                               reward_key=("agents", "info", "payoff"), agent_index=0)
    buf.extend(frames)
    assert buf.returns() == [11.0]


def test_bad_arguments_fail_clearly():
    with pytest.raises(ValueError, match="capacity"):
        TopKTrajectoryBuffer(0, 10)
    with pytest.raises(ValueError, match="return_decay"):
        TopKTrajectoryBuffer(2, 10, return_decay=0.0)
    with pytest.raises(TypeError, match="keys"):
        TopKTrajectoryBuffer(2, 10, keys=[3])
    with pytest.raises(ValueError, match="min_return"):
        TopKTrajectoryBuffer(2, 10, min_return=float("nan"))
    buf = TopKTrajectoryBuffer(2, max_episode_length=2)
    with pytest.raises(ValueError, match="max_episode_length"):
        buf.extend(episodes_frames([1.0], [3]))
    with pytest.raises(KeyError, match="lack"):
        buf.extend(TensorDict(observation=torch.zeros(3, 1), batch_size=[3]))
    with pytest.raises(RuntimeError, match="empty"):
        TopKTrajectoryBuffer(2, 3).sample(4)
