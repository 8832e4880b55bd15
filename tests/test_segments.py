"""Tests for SegmentBuilder: HIRO high-level transitions from low-level frames."""

from __future__ import annotations

import io

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from torchrl_hrl.data import SegmentBuilder

# ----------------------------------------------------------------------------- stream generation


def make_stream(ep_lens, n_time, c, offsets=None, seed=0):
    """A consistent collector stream, batch [E, T].

    Env ``e`` runs episodes whose lengths cycle through ``ep_lens[e]``; its first episode starts at step
    ``offsets[e]`` (> 0 means the stream begins mid-episode). The goal is refreshed at steps that are
    multiples of ``c``; an episode ends with done at its last step (terminated for even episodes,
    truncated for odd ones). Every frame gets a unique id ``1000 * e + t`` that its values encode, and
    rewards are small integers so that sums are exact.
    """
    n_env = len(ep_lens)
    offsets = offsets or [0] * n_env
    step = torch.zeros(n_env, n_time, dtype=torch.long)
    done = torch.zeros(n_env, n_time, dtype=torch.bool)
    term = torch.zeros(n_env, n_time, dtype=torch.bool)
    for e in range(n_env):
        episode, s = 0, offsets[e]
        for t in range(n_time):
            length = ep_lens[e][episode % len(ep_lens[e])]
            step[e, t] = s
            if s == length - 1:
                done[e, t] = True
                term[e, t] = episode % 2 == 0
                episode, s = episode + 1, 0
            else:
                s += 1
    ids = (1000 * torch.arange(n_env).unsqueeze(-1) + torch.arange(n_time)).double()
    gen = torch.Generator().manual_seed(seed)
    reward = torch.randint(-5, 6, (n_env, n_time, 1), generator=gen).double()
    return TensorDict(
        {
            "observation": torch.stack([ids, -ids], -1),
            "goal": (ids + 0.25).unsqueeze(-1),
            "action": torch.stack([ids + 0.75, 2 * ids], -1),
            "goal_refreshed": (step % c == 0).unsqueeze(-1),
            ("next", "observation"): torch.stack([ids + 0.5, -ids - 0.5], -1),
            ("next", "reward"): reward,
            ("next", "done"): done.unsqueeze(-1),
            ("next", "terminated"): term.unsqueeze(-1),
            ("next", "truncated"): (done & ~term).unsqueeze(-1),
        },
        batch_size=[n_env, n_time],
    )


def reference_segments(frames, c):
    """Slow, loop-based reference: (completed segments, carried frame ids, dropped frame ids)."""
    n_env, n_time = frames.batch_size
    refresh = frames["goal_refreshed"].squeeze(-1).tolist()
    done = frames["next", "done"].squeeze(-1).tolist()
    emitted, carried, dropped = [], [], []
    for e in range(n_env):
        current = None
        for t in range(n_time):
            if refresh[e][t]:
                assert current is None, "generated stream is inconsistent"
                current = [t]
            elif current is not None:
                current.append(t)
            else:
                dropped.append(1000 * e + t)  # before the first refresh of the stream
                continue
            if done[e][t] or len(current) == c:
                emitted.append((e, current))
                current = None
        if current is not None:
            carried.extend(1000 * e + t for t in current)
    return emitted, carried, dropped


def run_in_chunks(builder, frames, cuts):
    """Feed frames cut at the given time points; return all outputs concatenated, sorted by first frame id."""
    bounds = [0, *cuts, frames.batch_size[-1]]
    outs = [builder(frames[..., a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    out = torch.cat(outs, 0)
    return out[torch.argsort(out["observation"][:, 0])]


def carried_ids(builder):
    carry = builder.state_dict()["carry"]
    return [] if carry is None else carry["observation"][:, 0].long().tolist()


# ----------------------------------------------------------------------------- hand-made example


def hand_frames(idx, refresh, done, terminated):
    idx = torch.as_tensor(idx, dtype=torch.float32)
    obs = torch.stack([idx, 10 * idx], -1)
    flag = lambda v: torch.tensor(v, dtype=torch.bool).unsqueeze(-1)  # noqa: E731
    return TensorDict(
        {
            "observation": obs,
            "goal": (idx + 100).unsqueeze(-1),
            "action": (-idx).unsqueeze(-1),
            "goal_refreshed": flag(refresh),
            ("next", "observation"): obs + 0.5,
            ("next", "reward"): (idx + 1).unsqueeze(-1),
            ("next", "done"): flag(done),
            ("next", "terminated"): flag(terminated),
            ("next", "truncated"): flag(done) & ~flag(terminated),
        },
        batch_size=[len(idx)],
    )


def test_hand_made_c3_episode_end_inside_segment_and_carry():
    # Episode A: frames 0-4 (terminates at 4, inside its second segment); episode B: frames 5-10.
    builder = SegmentBuilder(3, reward_scale=0.5)
    first = hand_frames(
        range(9),
        refresh=[1, 0, 0, 1, 0, 1, 0, 0, 1],
        done=[0, 0, 0, 0, 1, 0, 0, 0, 0],
        terminated=[0, 0, 0, 0, 1, 0, 0, 0, 0],
    )
    out = builder(first)
    assert out.batch_size == torch.Size([3])
    assert out["observation"][:, 0].tolist() == [0.0, 3.0, 5.0]
    assert out["goal"].squeeze(-1).tolist() == [100.0, 103.0, 105.0]
    assert out["next", "observation"][:, 0].tolist() == [2.5, 4.5, 7.5]
    assert out["next", "observation"][:, 1].tolist() == [20.5, 40.5, 70.5]
    # rewards are frame + 1: (1+2+3), (4+5), (6+7+8), times 0.5
    assert out["next", "reward"].squeeze(-1).tolist() == [3.0, 4.5, 10.5]
    assert out["next", "done"].squeeze(-1).tolist() == [False, True, False]
    assert out["next", "terminated"].squeeze(-1).tolist() == [False, True, False]
    assert out["next", "truncated"].squeeze(-1).tolist() == [False, False, False]
    assert out["segment", "length"].tolist() == [3, 2, 3]
    assert out["segment", "length"].dtype == torch.int64
    assert out["segment", "mask"].tolist() == [
        [True, True, True],
        [True, True, False],
        [True, True, True],
    ]
    assert out["segment", "observation"].shape == (3, 3, 2)
    assert out["segment", "observation"][..., 0].tolist() == [[0, 1, 2], [3, 4, 0], [5, 6, 7]]
    assert out["segment", "observation"][1, 2].tolist() == [0.0, 0.0]  # zero padding
    assert out["segment", "action"].squeeze(-1).tolist() == [[0, -1, -2], [-3, -4, 0], [-5, -6, -7]]
    # frame 8 opened a segment the batch cut: it waits for the next call
    assert carried_ids(builder) == [8]

    second = hand_frames([9, 10, 11], refresh=[0, 0, 1], done=[0, 1, 0], terminated=[0, 0, 0])
    out = builder(second)
    assert out.batch_size == torch.Size([1])
    assert out["observation"][:, 0].tolist() == [8.0]
    assert out["next", "observation"][:, 0].tolist() == [10.5]
    assert out["next", "reward"].squeeze(-1).tolist() == [0.5 * (9 + 10 + 11)]
    assert out["next", "done"].item() and out["next", "truncated"].item()
    assert not out["next", "terminated"].item()
    assert out["segment", "observation"][0, :, 0].tolist() == [8, 9, 10]
    assert carried_ids(builder) == [11]


def test_unfinished_orphan_is_dropped_not_carried():
    """A stream that begins mid-segment and ends before the next refresh leaves nothing to carry:
    env 0 emits its one-frame episode, env 1's lone frame (step 1 of a segment) is dropped."""
    frames = make_stream([[1], [3]], 1, 2, offsets=[0, 1])
    builder = SegmentBuilder(2)
    out = builder(frames)
    assert out["observation"][:, 0].tolist() == [0.0]
    assert carried_ids(builder) == []


# ----------------------------------------------------------------------------- property tests


@st.composite
def streams(draw):
    c = draw(st.integers(1, 6))
    n_env = draw(st.integers(1, 4))
    n_time = draw(st.integers(1, 60))
    ep_lens = [draw(st.lists(st.integers(1, 25), min_size=1, max_size=4)) for _ in range(n_env)]
    offsets = [draw(st.one_of(st.just(0), st.integers(0, lens[0] - 1))) for lens in ep_lens]
    cuts = (
        sorted(draw(st.sets(st.integers(1, n_time - 1), min_size=1, max_size=6)))
        if n_time > 1
        else []
    )
    seed = draw(st.integers(0, 2**16))
    return make_stream(ep_lens, n_time, c, offsets, seed), c, cuts


@settings(deadline=None, derandomize=True, max_examples=150)
@given(streams())
def test_property_matches_reference_and_is_cut_invariant(case):
    frames, c, cuts = case
    emitted, carried, dropped = reference_segments(frames, c)

    whole = SegmentBuilder(c)
    out = run_in_chunks(whole, frames, [])

    # (b) against the slow reference
    assert out.batch_size[0] == len(emitted)
    n_env, n_time = frames.batch_size
    flat = frames.reshape(-1)
    for i, (e, ts) in enumerate(emitted):
        rows = [e * n_time + t for t in ts]
        first, last = rows[0], rows[-1]
        assert out["observation"][i].tolist() == flat["observation"][first].tolist()
        assert out["goal"][i].tolist() == flat["goal"][first].tolist()
        assert out["next", "observation"][i].tolist() == flat["next", "observation"][last].tolist()
        assert out["next", "reward"][i].item() == flat["next", "reward"][rows].sum().item()
        for key in ("done", "terminated", "truncated"):
            assert out["next", key][i].item() == flat["next", key][last].item()
        assert out["segment", "length"][i].item() == len(ts)
        assert out["segment", "mask"][i].tolist() == [j < len(ts) for j in range(c)]
        seg_obs = out["segment", "observation"][i]
        assert seg_obs[: len(ts)].tolist() == flat["observation"][rows].tolist()
        assert (seg_obs[len(ts) :] == 0).all()
        assert out["segment", "action"][i, : len(ts)].tolist() == flat["action"][rows].tolist()

    # (a) emitted + carried + dropped frames cover every frame exactly once
    emitted_ids = out["segment", "observation"][..., 0][out["segment", "mask"]].long().tolist()
    assert sorted(carried_ids(whole)) == sorted(carried)
    covered = emitted_ids + carried_ids(whole) + dropped
    all_ids = frames["observation"][..., 0].reshape(-1).long().tolist()
    assert sorted(covered) == sorted(all_ids)

    # (c) the same frames cut into several batches give the same segments and the same carry
    cut = SegmentBuilder(c)
    out_cut = run_in_chunks(cut, frames, cuts)
    assert out_cut.batch_size == out.batch_size
    assert set(out_cut.keys(True, True)) == set(out.keys(True, True))
    for key in out.keys(True, True):
        assert torch.equal(out_cut[key], out[key]), key
    assert carried_ids(cut) == carried_ids(whole)
    assert torch.equal(whole.state_dict()["expect_refresh"], cut.state_dict()["expect_refresh"])


@settings(deadline=None, derandomize=True, max_examples=40)
@given(streams())
def test_property_one_frame_per_call(case):
    # T = 1 in every call (frames_per_batch smaller than c) is the extreme cut.
    frames, c, _ = case
    out = run_in_chunks(SegmentBuilder(c), frames, [])
    out_steps = run_in_chunks(SegmentBuilder(c), frames, list(range(1, frames.batch_size[-1])))
    for key in out.keys(True, True):
        assert torch.equal(out_steps[key], out[key]), key


# ----------------------------------------------------------------------------- shapes and keys


def test_time_only_input_matches_single_env_batch():
    frames = make_stream([[5, 2]], 17, c=3)
    out_1d = SegmentBuilder(3)(frames[0])
    out_2d = SegmentBuilder(3)(frames)
    assert frames[0].batch_size == torch.Size([17])
    assert out_1d.batch_size[0] > 0
    assert (out_1d == out_2d).all()


def test_multi_dim_env_batch_is_flattened_env_major():
    frames = make_stream([[4], [7, 1], [3, 3], [9]], 13, c=3, offsets=[0, 2, 1, 0], seed=3)
    frames4 = frames.reshape(2, 2, 13)
    flat_builder, nd_builder = SegmentBuilder(3), SegmentBuilder(3)
    for a, b in [(0, 5), (5, 6), (6, 13)]:
        out_flat = flat_builder(frames[:, a:b])
        out_nd = nd_builder(frames4[..., a:b])
        assert (out_flat == out_nd).all()
    assert carried_ids(flat_builder) == carried_ids(nd_builder) != []
    # ordered by (env, time): first-frame ids increase within one call
    whole = SegmentBuilder(3)(frames4)
    ids = whole["observation"][:, 0]
    assert (ids[1:] > ids[:-1]).all()


def test_nested_and_renamed_keys():
    frames = make_stream([[4, 5], [6]], 11, c=2)
    frames.set(("ctx", "target"), frames["observation"] * 3)
    frames.set(("next", "ctx", "target"), frames["next", "observation"] * 3)
    frames.rename_key_("goal", ("hi", "goal"))
    frames.rename_key_("goal_refreshed", ("hi", "refreshed"))
    frames.rename_key_(("next", "reward"), ("next", "env", "reward"))
    builder = SegmentBuilder(
        2,
        hi_keys=["observation", ("ctx", "target")],
        goal_key=("hi", "goal"),
        refresh_key=("hi", "refreshed"),
        reward_key=("next", "env", "reward"),
        segment_keys=["observation", "action", ("ctx", "target")],
        segment_prefix="hl",
    )
    out = builder(frames)
    reference = SegmentBuilder(2)(make_stream([[4, 5], [6]], 11, c=2))
    assert torch.equal(out["ctx", "target"], reference["observation"] * 3)
    assert torch.equal(out["next", "ctx", "target"], reference["next", "observation"] * 3)
    assert torch.equal(out["hi", "goal"], reference["goal"])
    assert torch.equal(out["next", "env", "reward"], reference["next", "reward"])
    assert torch.equal(out["hl", "ctx", "target"], reference["segment", "observation"] * 3)
    assert torch.equal(out["hl", "mask"], reference["segment", "mask"])
    assert torch.equal(out["hl", "length"], reference["segment", "length"])


def test_missing_truncated_is_done_and_not_terminated():
    frames = make_stream([[3, 4, 2]], 12, c=2)
    expected = SegmentBuilder(2)(frames)
    del frames["next", "truncated"]
    out = SegmentBuilder(2)(frames)
    assert torch.equal(out["next", "truncated"], expected["next", "truncated"])
    assert out["next", "truncated"].any()


def test_reward_scale():
    frames = make_stream([[7]], 10, c=3, seed=5)
    base = SegmentBuilder(3)(frames)
    scaled = SegmentBuilder(3, reward_scale=0.1)(frames)
    torch.testing.assert_close(scaled["next", "reward"], 0.1 * base["next", "reward"])


def test_empty_time_dim_returns_empty_and_keeps_carry():
    frames = make_stream([[5], [5]], 4, c=3)
    builder = SegmentBuilder(3)
    builder(frames)
    before = carried_ids(builder)
    out = builder(frames[:, :0])
    assert out.batch_size == torch.Size([0])
    assert out["segment", "observation"].shape == (0, 3, 2)
    assert carried_ids(builder) == before


def test_stream_starting_mid_segment_drops_leading_frames():
    # after reset() the collector is mid-segment: frames before the next refresh are not a transition
    frames = make_stream([[10]], 10, c=3, offsets=[1])  # steps 1..9 (done at 9), then step 0
    builder = SegmentBuilder(3)
    out = builder(frames)
    # refreshes at steps 3, 6, 9 (frames 2, 5, 8) and 0 (frame 9); frames 0 and 1 precede any refresh
    assert out["observation"][:, 0].tolist() == [2.0, 5.0, 8.0]
    assert out["segment", "length"].tolist() == [3, 3, 1]
    assert out["next", "done"].squeeze(-1).tolist() == [False, False, True]
    assert carried_ids(builder) == [9]


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("c", [0, -2, 1.5, True, "3"])
def test_bad_c(c):
    with pytest.raises(ValueError, match="c must be a positive int"):
        SegmentBuilder(c)


def test_bad_constructor_keys():
    with pytest.raises(TypeError, match="goal_key"):
        SegmentBuilder(2, goal_key=3)
    with pytest.raises(ValueError, match="hi_keys must not repeat"):
        SegmentBuilder(2, hi_keys=["observation", "observation"])
    with pytest.raises(ValueError, match="reward_scale"):
        SegmentBuilder(2, reward_scale=float("nan"))


def test_missing_keys_are_listed():
    frames = make_stream([[5]], 6, c=2)
    del frames["goal"]
    del frames["next", "observation"]
    with pytest.raises(KeyError) as info:
        SegmentBuilder(2)(frames)
    message = info.value.args[0]
    assert "['goal', ('next', 'observation')]" in message
    with pytest.raises(TypeError, match="TensorDict"):
        SegmentBuilder(2)({"observation": torch.zeros(3)})


def test_segment_longer_than_c_raises():
    frames = make_stream([[20]], 8, c=4)  # refreshes every 4 steps, builder told c=3
    with pytest.raises(ValueError, match="GoalRefresh period must equal c"):
        SegmentBuilder(3)(frames)


def test_segment_longer_than_c_across_a_cut_raises():
    frames = make_stream([[20]], 8, c=4)
    builder = SegmentBuilder(3)
    builder(frames[:, :3])  # a complete 3-step segment: the next frame must be a refresh
    with pytest.raises(ValueError, match="GoalRefresh period must equal c"):
        builder(frames[:, 3:])


def test_long_orphan_raises():
    # a stream entering mid-segment with >= c frames before a refresh: a refresh was missed
    frames = make_stream([[20]], 8, c=4, offsets=[1])
    with pytest.raises(ValueError, match="GoalRefresh period"):
        SegmentBuilder(2)(frames)


def test_no_refresh_after_episode_end_raises():
    frames = hand_frames(range(4), refresh=[1, 0, 0, 1], done=[0, 1, 0, 0], terminated=[0, 1, 0, 0])
    with pytest.raises(ValueError, match="must be refreshed"):
        SegmentBuilder(3)(frames)
    builder = SegmentBuilder(3)
    builder(frames[:2])
    with pytest.raises(ValueError, match="must be refreshed"):
        builder(frames[2:])


def test_failed_call_leaves_state_untouched():
    frames = make_stream([[20]], 8, c=4)
    builder = SegmentBuilder(4)
    builder(frames[:, :2])
    state = builder.state_dict()
    with pytest.raises(ValueError):
        builder(
            frames[:, 2:]
            .exclude("goal_refreshed")
            .set("goal_refreshed", torch.zeros(1, 6, 1, dtype=torch.bool))
        )
    assert torch.equal(builder.state_dict()["carry"]["observation"], state["carry"]["observation"])
    assert (builder(frames[:, 2:]) == SegmentBuilder(4)(frames)).all()


def test_flag_with_wrong_shape_raises():
    frames = make_stream([[5]], 6, c=2)
    frames.set(("next", "done"), frames["next", "done"].expand(1, 6, 2).clone())
    with pytest.raises(ValueError, match="one flag per frame"):
        SegmentBuilder(2)(frames)


def test_env_shape_change_with_carry_raises():
    builder = SegmentBuilder(3)
    builder(make_stream([[5], [5]], 4, c=3))
    assert carried_ids(builder)
    with pytest.raises(ValueError, match="env batch shape changed"):
        builder(make_stream([[5], [5], [5]], 4, c=3))
    builder.reset()
    assert builder.state_dict()["carry"] is None
    assert builder(make_stream([[5], [5], [5]], 3, c=3)).batch_size == torch.Size([3])


def test_env_shape_change_without_carry_is_allowed():
    builder = SegmentBuilder(3)
    builder(make_stream([[3], [3]], 3, c=3))
    assert builder.state_dict()["carry"] is None
    assert builder(make_stream([[3]], 3, c=3)).batch_size == torch.Size([1])


# ----------------------------------------------------------------------------- state


def test_state_dict_round_trip_continues_identically():
    frames = make_stream([[7, 3], [4], [11, 2]], 30, c=3, offsets=[0, 1, 5], seed=11)
    original = SegmentBuilder(3)
    original(frames[:, :8])
    assert carried_ids(original)

    buffer = io.BytesIO()
    torch.save({"builder": original.state_dict()}, buffer)
    buffer.seek(0)
    restored = SegmentBuilder(3)
    restored.load_state_dict(torch.load(buffer, weights_only=True)["builder"])
    assert carried_ids(restored) == carried_ids(original)

    state = original.state_dict()
    continued = []
    for a, b in [(8, 9), (9, 20), (20, 29)]:
        continued.append(original(frames[:, a:b]))
        assert (restored(frames[:, a:b]) == continued[-1]).all()
    assert carried_ids(restored) == carried_ids(original) != []

    # a TensorDict carry is accepted too
    state["carry"] = TensorDict.from_dict(state["carry"], batch_size=[len(state["carry_env"])])
    again = SegmentBuilder(3)
    again.load_state_dict(state)
    out = again(frames[:, 8:29])
    expected = torch.cat(continued)
    expected = expected[torch.argsort(expected["observation"][:, 0])]
    assert (out[torch.argsort(out["observation"][:, 0])] == expected).all()

    with pytest.raises(ValueError, match="c=3"):
        SegmentBuilder(4).load_state_dict(original.state_dict())


def test_reset_drops_carry():
    frames = make_stream([[9]], 12, c=3)
    builder = SegmentBuilder(3)
    builder(frames[:, :4])
    assert carried_ids(builder) == [3]
    builder.reset()
    assert builder.state_dict()["carry"] is None
    out = builder(frames[:, 4:])
    # frames 4, 5 belong to the dropped segment; the next ones start at the refresh at frame 6
    assert out["observation"][:, 0].tolist() == [6.0, 9.0]
