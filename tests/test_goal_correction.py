"""OffPolicyGoalCorrection: HIRO's relabelling of high-level goals at sample time."""

from __future__ import annotations

import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import AdditiveGaussianModule

from torchrl_hrl.objectives.off_policy_updater import compiled_graph_count
from torchrl_hrl.transforms.goal_correction import OffPolicyGoalCorrection

OBS_DIM, GOAL_DIMS, ACT_DIM = 3, [0, 1], 2
SPEED = 0.5  # the point moves by SPEED * action on the goal dims
GOAL_LOW, GOAL_HIGH = -4.0, 4.0


class _Net(nn.Module):
    """A small deterministic low-level actor mu(s, g) in [-1, 1]^act_dim."""

    def __init__(self, seed: int, obs_dim: int = OBS_DIM, goal_dim: int = len(GOAL_DIMS), act_dim: int = ACT_DIM):
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(obs_dim + goal_dim, 16), nn.Tanh(), nn.Linear(16, act_dim), nn.Tanh())

    def forward(self, observation, goal):
        return self.net(torch.cat([observation, goal], -1))


class _Shifted(nn.Module):
    """B(s, g) = A(s, g - delta): a low level that changed so that g + delta now does what g did."""

    def __init__(self, inner: nn.Module, delta: torch.Tensor):
        super().__init__()
        self.inner = inner
        self.register_buffer("delta", delta.clone())

    def forward(self, observation, goal):
        return self.inner(observation, goal - self.delta)


def _actor(module: nn.Module) -> TensorDictModule:
    return TensorDictModule(module, in_keys=["observation", "goal"], out_keys=["action"])


class _Counting(TensorDictModuleBase):
    """Wraps an actor and records every call: its batch size, exploration mode, grad mode."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.in_keys = inner.in_keys
        self.out_keys = inner.out_keys
        self.calls = []

    def forward(self, tensordict):
        self.calls.append((tensordict.batch_size, exploration_type(), torch.is_grad_enabled()))
        return self.inner(tensordict)


def _correction(actor, **kwargs) -> OffPolicyGoalCorrection:
    kwargs.setdefault("generator", torch.Generator().manual_seed(0))
    return OffPolicyGoalCorrection(actor, GOAL_DIMS, GOAL_LOW, GOAL_HIGH, -1.0, 1.0, **kwargs)


def _rollout(actor, s0, goal, c, lengths=None) -> TensorDict:
    """High-level transitions made by running ``actor`` under ``goal`` for ``c`` steps.

    The goal is rolled forward with h(s, g, s') = s + g - s'. Rows with ``lengths[n] < c``
    end early (an episode end inside the segment): their steps past the end are zero padding
    and s_{t+c} is the last real next state. A Python loop over steps is fine for test data.
    """
    n = s0.shape[0]
    lengths = torch.full((n,), c) if lengths is None else lengths
    states, actions = [s0], []
    s, g = s0, goal
    for _ in range(c):
        with torch.no_grad():
            a = actor(TensorDict(observation=s, goal=g, batch_size=[n]))["action"]
        s_next = s.clone()
        s_next[:, GOAL_DIMS] += SPEED * a
        s_next[:, 2] += 0.1  # a non-goal dim that drifts
        g = s[:, GOAL_DIMS] + g - s_next[:, GOAL_DIMS]
        actions.append(a)
        states.append(s_next)
        s = s_next
    seg_obs = torch.stack(states[:-1], 1)
    seg_act = torch.stack(actions, 1)
    mask = torch.arange(c).expand(n, c) < lengths.unsqueeze(-1)
    seg_obs = torch.where(mask.unsqueeze(-1), seg_obs, 0.0)
    seg_act = torch.where(mask.unsqueeze(-1), seg_act, 0.0)
    s_tc = torch.stack(states, 1)[torch.arange(n), lengths]
    return TensorDict(
        observation=s0,
        goal=goal.clone(),
        next=TensorDict(observation=s_tc, batch_size=[n]),
        segment=TensorDict(observation=seg_obs, action=seg_act, mask=mask, batch_size=[n, c]),
        batch_size=[n],
    )


def _inputs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    s0 = 4 * torch.rand(n, OBS_DIM, generator=g) - 2
    goal = 6 * torch.rand(n, len(GOAL_DIMS), generator=g) - 3
    return s0, goal


def _slow_scores(actor, td, candidates, goal_dims, half_range):
    """Reference log-likelihoods with Python loops over transitions, candidates and steps."""
    n, k, _ = candidates.shape
    seg_obs, seg_act, mask = td["segment", "observation"], td["segment", "action"], td["segment", "mask"]
    s_t = td["observation"]
    out = torch.zeros(n, k)
    for b in range(n):
        for j in range(k):
            total = 0.0
            for i in range(seg_obs.shape[1]):
                if not mask[b, i]:
                    continue
                g_i = s_t[b, goal_dims] + candidates[b, j] - seg_obs[b, i, goal_dims]
                with torch.no_grad():
                    mu = actor(TensorDict(observation=seg_obs[b, i], goal=g_i, batch_size=[]))["action"]
                total += (((seg_act[b, i] - mu) / half_range) ** 2).sum().item()
            out[b, j] = -0.5 * total
    return out


# ------------------------------------------------------------------ (1) recovery
def test_keeps_the_goal_that_produced_the_actions():
    actor = _actor(_Net(1))
    s0, g_true = _inputs(64)
    td = _rollout(actor, s0, g_true, c=5)
    out = _correction(actor)(td.clone())
    assert (out["correction", "index"] == 0).all()
    assert torch.equal(out["goal"], g_true)
    assert (out["correction", "log_prob_gain"] == 0).all()


@pytest.mark.parametrize("num_candidates", [0, 8])
def test_recovers_the_true_goal_from_a_wrong_stored_one(num_candidates):
    actor = _actor(_Net(2))
    s0, g_true = _inputs(64, seed=1)
    td = _rollout(actor, s0, g_true, c=5)
    # The achieved displacement is made equal to g* so that g* is candidate 1.
    td["next", "observation"][:, GOAL_DIMS] = s0[:, GOAL_DIMS] + g_true
    td["goal"] = -g_true + 0.5
    out = _correction(actor, num_candidates=num_candidates)(td)
    assert (out["correction", "index"] == 1).all()
    torch.testing.assert_close(out["goal"], g_true)
    assert (out["correction", "log_prob_gain"] > 0).all()


def test_picks_a_candidate_closer_to_the_true_goal_than_the_displacement():
    actor = _actor(_Net(3))
    s0, g_true = _inputs(32, seed=2)
    td = _rollout(actor, s0, g_true, c=8)
    diff = g_true + torch.tensor([0.4, -0.3])
    td["next", "observation"][:, GOAL_DIMS] = s0[:, GOAL_DIMS] + diff
    td["goal"] = torch.zeros_like(g_true) + 3.5
    out = _correction(actor, num_candidates=256, sigma=0.4)(td)
    assert (out["correction", "index"] >= 2).all()  # neither the original nor the displacement
    closer = (out["goal"] - g_true).norm(dim=-1) < (diff - g_true).norm(dim=-1)
    assert closer.all()


def test_bfloat16_autocast_scores_like_float32_and_still_recovers_the_true_goal():
    """The actor's forward in bfloat16 (``autocast_dtype``): scores within bfloat16's rounding of
    float32's, the chosen candidate within that of float32's best, and a wrong stored goal is
    still replaced by the true one."""
    actor = _actor(_Net(2))
    s0, g_true = _inputs(64, seed=1)
    td = _rollout(actor, s0, g_true, c=5)
    td["next", "observation"][:, GOAL_DIMS] = s0[:, GOAL_DIMS] + g_true
    td["goal"] = -g_true + 0.5
    exact, fast = _correction(actor), _correction(actor, autocast_dtype=torch.bfloat16)
    candidates = exact.sample_candidates(td["observation"], td["goal"], td["next", "observation"])
    s32 = exact.score_candidates(td, candidates)
    s16 = fast.score_candidates(td, candidates)
    assert s16.dtype == torch.float32
    torch.testing.assert_close(s16, s32, rtol=0.05, atol=0.05)
    best16 = s32.gather(-1, s16.argmax(-1, keepdim=True)).squeeze(-1)
    assert (s32.max(-1).values - best16 <= 0.05 + 0.05 * s32.max(-1).values.abs()).all()
    out = fast(td)
    assert (out["correction", "index"] == 1).all()
    torch.testing.assert_close(out["goal"], g_true)


def test_the_compiled_correction_scores_as_the_eager_one_with_the_same_parameters():
    actor = _actor(_Net(3))
    s0, g_true = _inputs(32, seed=2)
    td = _rollout(actor, s0, g_true, c=5)
    eager, compiled = _correction(actor), _correction(actor, compile=True)
    assert compiled.compiled and compiled.low_actor is actor
    candidates = eager.sample_candidates(td["observation"], td["goal"], td["next", "observation"])
    torch.testing.assert_close(compiled.score_candidates(td, candidates),
                               eager.score_candidates(td, candidates))
    with torch.no_grad():  # a changed low level reaches the compiled scorer too
        actor.module.net[0].bias.add_(0.5)
    torch.testing.assert_close(compiled.score_candidates(td, candidates),
                               eager.score_candidates(td, candidates))
    graphs = compiled_graph_count()
    for seed in range(3):  # new batches of the same size: no recompilation
        s0, g = _inputs(32, seed=10 + seed)
        batch = _rollout(actor, s0, g, c=5)
        compiled(batch)
    assert compiled_graph_count() == graphs, "the compiled correction recompiled"


def test_autocast_dtype_reaches_the_actor_and_is_checked():
    seen = []

    class Probe(nn.Module):
        def forward(self, observation, goal):
            seen.append(torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu"))
            return torch.zeros(*goal.shape[:-1], ACT_DIM)

    s0, goal = _inputs(4)
    td = _rollout(_actor(_Net(1)), s0, goal, c=3)
    _correction(_actor(Probe()), autocast_dtype=torch.bfloat16)(td.clone())
    _correction(_actor(Probe()))(td.clone())
    assert seen == [torch.bfloat16, False]
    with pytest.raises(TypeError, match="autocast_dtype"):
        _correction(_actor(Probe()), autocast_dtype="bfloat16")


# ------------------------------------------------------------------ (2) changed low level
def test_relabels_when_the_low_level_has_changed():
    net_a = _Net(4)
    actor_a = _actor(net_a)
    delta = torch.tensor([0.7, -0.5])
    actor_b = _actor(_Shifted(net_a, delta))
    s0, g_true = _inputs(48, seed=3)
    td = _rollout(actor_a, s0, g_true, c=6)  # actions of the old low level A under g*
    td["next", "observation"][:, GOAL_DIMS] = s0[:, GOAL_DIMS] + g_true + delta
    original = td["goal"].clone()
    corr = _correction(actor_b)
    out = corr(td.clone())
    assert (out["correction", "index"] == 1).all()
    torch.testing.assert_close(out["goal"], g_true + delta)
    assert not torch.isclose(out["goal"], original).all(-1).any()
    pair = torch.stack([original, out["goal"]], 1)
    scores = corr.score_candidates(td, pair)
    assert (scores[:, 1] > scores[:, 0]).all()
    torch.testing.assert_close(out["correction", "log_prob_gain"], scores[:, 1] - scores[:, 0])


def test_perturbed_low_level_relabels_and_never_lowers_the_score():
    net_a = _Net(5)
    net_b = copy.deepcopy(net_a)
    with torch.no_grad():
        for p in net_b.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(6)))
    s0, g_true = _inputs(256, seed=4)
    td = _rollout(_actor(net_a), s0, g_true, c=10)
    corr = _correction(_actor(net_b))
    out = corr(td.clone())
    index = out["correction", "index"]
    relabeled = index != 0
    assert relabeled.float().mean() > 0.2
    assert torch.equal(out["goal"][~relabeled], g_true[~relabeled])
    assert (out["goal"][relabeled] != g_true[relabeled]).any(-1).all()
    scores = corr.score_candidates(td, torch.stack([g_true, out["goal"]], 1))
    assert (scores[:, 1] >= scores[:, 0]).all()
    assert (out["correction", "log_prob_gain"][relabeled] > 0).all()
    assert (out["goal"].abs() <= GOAL_HIGH).all()


# ------------------------------------------------------------------ (3) reference and candidates
@settings(deadline=None, derandomize=True, max_examples=12)
@given(n=st.integers(1, 4), c=st.integers(1, 5), num_candidates=st.integers(0, 3), seed=st.integers(0, 2**16))
def test_scores_and_choice_match_a_slow_reference(n, c, num_candidates, seed):
    obs_dim, goal_dims, act_dim = 4, [3, 0], 3
    gen = torch.Generator().manual_seed(seed)
    actor = _actor(_Net(seed, obs_dim=obs_dim, goal_dim=2, act_dim=act_dim))
    action_low = torch.tensor([-1.0, -2.0, -0.5])
    action_high = torch.tensor([1.0, 2.0, 1.5])
    td = TensorDict(
        observation=torch.randn(n, obs_dim, generator=gen),
        goal=torch.randn(n, 2, generator=gen),
        next=TensorDict(observation=torch.randn(n, obs_dim, generator=gen), batch_size=[n]),
        segment=TensorDict(
            observation=torch.randn(n, c, obs_dim, generator=gen),
            action=torch.randn(n, c, act_dim, generator=gen),
            mask=torch.rand(n, c, generator=gen) < 0.7,
            batch_size=[n, c],
        ),
        batch_size=[n],
    )
    # Negative indices are normalised against the observation: -1 is dim 3.
    corr = OffPolicyGoalCorrection(actor, [-1, 0], [-1.0, -2.0], [1.0, 2.0], action_low, action_high,
                                   num_candidates=num_candidates, generator=torch.Generator())
    half_range = (action_high - action_low) / 2
    candidates = torch.randn(n, 5, 2, generator=gen)
    torch.testing.assert_close(
        corr.score_candidates(td, candidates), _slow_scores(actor, td, candidates, goal_dims, half_range),
        atol=1e-5, rtol=1e-5,
    )
    # The full forward picks the argmax of the reference scores among its own candidates.
    corr.generator.manual_seed(seed)
    cands = corr.sample_candidates(td["observation"], td["goal"], td["next", "observation"])
    assert cands.shape == (n, num_candidates + 2, 2)
    corr.generator.manual_seed(seed)
    out = corr(td.clone())
    ref = _slow_scores(actor, td, cands, goal_dims, half_range)
    best = out["correction", "index"]
    torch.testing.assert_close(ref.gather(1, best[:, None]).squeeze(1), ref.max(1).values, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["goal"], cands[torch.arange(n), best])


def test_candidates_original_displacement_and_clipped_draws():
    actor = _actor(_Net(7))
    corr = _correction(actor, num_candidates=5)
    s_t = torch.zeros(3, OBS_DIM)
    goal = torch.tensor([[9.0, -9.0], [0.1, 0.2], [1.0, 1.0]])  # the first is out of the box
    s_next = torch.tensor([[10.0, 0.0, 5.0], [1.0, -1.0, 0.0], [-3.9, 3.9, 0.0]])
    cands = corr.sample_candidates(s_t, goal, s_next)
    assert cands.shape == (3, 7, 2)
    assert torch.equal(cands[:, 0], goal)  # the original is kept as is, even out of bounds
    assert torch.equal(cands[:, 1], s_next[:, GOAL_DIMS].clamp(GOAL_LOW, GOAL_HIGH))
    assert (cands[:, 1:].abs() <= GOAL_HIGH).all()
    # Default sigma: half the goal half-range, per dim.
    wide = OffPolicyGoalCorrection(actor, GOAL_DIMS, [-10.0, -2.0], [10.0, 2.0], -1.0, 1.0)
    assert torch.equal(wide.sigma, torch.tensor([5.0, 1.0]))


def test_gaussian_candidates_have_the_requested_spread_and_are_seeded():
    actor = _actor(_Net(8))
    make = lambda: OffPolicyGoalCorrection(  # noqa: E731
        actor, GOAL_DIMS, -100.0, 100.0, -1.0, 1.0, num_candidates=2000, sigma=[0.2, 1.0],
        generator=torch.Generator().manual_seed(3),
    )
    s_t = torch.zeros(2, OBS_DIM)
    s_next = torch.tensor([[1.0, 2.0, 0.0], [-3.0, 0.5, 0.0]])
    draws = make().sample_candidates(s_t, torch.zeros(2, 2), s_next)[:, 2:]
    torch.testing.assert_close(draws.mean(1), s_next[:, GOAL_DIMS], atol=0.06, rtol=0)
    torch.testing.assert_close(draws.std(1), torch.tensor([[0.2, 1.0]] * 2), atol=0.05, rtol=0)
    again = make().sample_candidates(s_t, torch.zeros(2, 2), s_next)[:, 2:]
    assert torch.equal(draws, again)


# ------------------------------------------------------------------ (4) masking
def test_padded_steps_do_not_affect_the_choice():
    net_a, net_b = _Net(9), _Net(10)  # B differs a lot: plenty of relabelling to compare
    s0, g_true = _inputs(64, seed=5)
    lengths = torch.randint(1, 7, (64,), generator=torch.Generator().manual_seed(1))
    td = _rollout(_actor(net_a), s0, g_true, c=6, lengths=lengths)
    pad = ~td["segment", "mask"]
    assert pad.any()

    def run(data):
        corr = _correction(_actor(net_b), generator=torch.Generator().manual_seed(11))
        return corr(data.clone()), corr

    base, corr = run(td)
    garbage = td.clone()
    junk = torch.randn(64, 6, OBS_DIM, generator=torch.Generator().manual_seed(2)) * 100
    garbage["segment", "observation"] = torch.where(pad.unsqueeze(-1), junk, td["segment", "observation"])
    garbage["segment", "action"] = torch.where(pad.unsqueeze(-1), 5.0, td["segment", "action"])
    nan = garbage.clone()
    nan["segment", "observation"] = torch.where(pad.unsqueeze(-1), float("nan"), td["segment", "observation"])
    for other in (garbage, nan):
        out, _ = run(other)
        assert torch.equal(out["correction", "index"], base["correction", "index"])
        assert torch.equal(out["goal"], base["goal"])
        assert torch.equal(out["correction", "log_prob_gain"], base["correction", "log_prob_gain"])
    # Control: had the padding counted, the scores would differ.
    cands = torch.stack([g_true, base["goal"]], 1)
    unmasked = garbage.clone()
    unmasked["segment", "mask"] = torch.ones_like(pad)
    assert not torch.allclose(corr.score_candidates(unmasked, cands), corr.score_candidates(garbage, cands))


def test_mask_layouts_are_equivalent():
    actor = _actor(_Net(12))
    s0, g = _inputs(8, seed=6)
    td = _rollout(actor, s0, g, c=4, lengths=torch.tensor([4, 3, 2, 1, 4, 3, 2, 1]))
    cands = torch.randn(8, 3, 2)
    corr = _correction(actor)
    ref = corr.score_candidates(td, cands)
    for mask in (td["segment", "mask"].unsqueeze(-1), td["segment", "mask"].float()):
        other = td.clone()
        other.set(("segment", "mask"), mask)
        assert torch.equal(corr.score_candidates(other, cands), ref)


# ------------------------------------------------------------------ (5) one batched forward
def test_one_deterministic_no_grad_forward_per_call():
    noisy = TensorDictSequential(
        _actor(_Net(13)),
        AdditiveGaussianModule(Bounded(-1.0, 1.0, shape=(ACT_DIM,)), sigma_init=1.0, sigma_end=1.0),
    )
    counting = _Counting(noisy)
    corr = _correction(counting)
    s0, g = _inputs(16, seed=7)
    td = _rollout(_actor(_Net(14)), s0, g, c=5)
    out = corr(td.clone())
    assert counting.calls == [(torch.Size([16, 10, 5]), ExplorationType.DETERMINISTIC, False)]
    # Deterministic scoring: the noise module is off, so a bare actor gives the same answer.
    bare = _correction(_actor(_Net(13)))(td.clone())
    assert torch.equal(out["goal"], bare["goal"])


def test_any_leading_batch_shape():
    actor = _actor(_Net(15))
    s0, g = _inputs(6, seed=8)
    td = _rollout(actor, s0, g, c=3)
    flat = _correction(actor)(td.clone())
    grid = _correction(actor)(td.clone().reshape(2, 3))
    assert grid["correction", "index"].shape == (2, 3)
    assert torch.equal(grid["goal"].reshape(6, 2), flat["goal"])


# ------------------------------------------------------------------ (6) replay buffer
def test_in_a_replay_buffer_uses_the_current_low_level():
    net_a = _Net(16)
    delta = torch.tensor([0.6, 0.6])
    shifted = _Shifted(net_a, delta)
    counting = _Counting(_actor(shifted))
    s0, g_true = _inputs(40, seed=9)
    data = _rollout(_actor(net_a), s0, g_true, c=5)
    data["next", "observation"][:, GOAL_DIMS] = s0[:, GOAL_DIMS] + g_true + delta
    data["id"] = torch.arange(40)
    counting.train()
    rb = ReplayBuffer(storage=LazyTensorStorage(100), transform=_correction(counting), batch_size=16)
    assert counting.training  # the buffer's transform.eval() did not reach the held actor
    rb.extend(data)

    sample = rb.sample()
    assert len(counting.calls) == 1 and counting.calls[0][0] == (16, 10, 5)
    assert (sample["correction", "index"] == 1).all()
    torch.testing.assert_close(sample["goal"], g_true[sample["id"]] + delta)
    stored = rb.storage.get(torch.arange(len(rb)))
    assert torch.equal(stored["goal"], g_true)  # relabelled at sample time, storage untouched
    assert "correction" not in stored.keys()

    shifted.delta.zero_()  # the low level changes back: the stored goal is right again
    sample = rb.sample()
    assert len(counting.calls) == 2
    assert (sample["correction", "index"] == 0).all()
    assert torch.equal(sample["goal"], g_true[sample["id"]])


# ------------------------------------------------------------------ (7) bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"goal_dims": []}, "goal_dims"),
        ({"goal_dims": [0, 0]}, "goal_dims"),
        ({"goal_low": [-1.0, -1.0, -1.0]}, "goal_low"),
        ({"goal_high": [[1.0, 1.0]]}, "goal_high"),
        ({"goal_low": 1.0, "goal_high": 1.0}, "goal_low must be < goal_high"),
        ({"action_low": [-1.0, -1.0], "action_high": [1.0, 1.0, 1.0]}, "same length"),
        ({"action_low": 1.0, "action_high": -1.0}, "action_low must be < action_high"),
        ({"action_high": float("inf")}, "action_high"),
        ({"num_candidates": -1}, "num_candidates"),
        ({"num_candidates": 2.0}, "num_candidates"),
        ({"num_candidates": True}, "num_candidates"),
        ({"sigma": [0.5, -0.1]}, "sigma"),
        ({"sigma": [0.5, 0.5, 0.5]}, "sigma"),
        ({"action_key": "act"}, "action_key"),
    ],
)
def test_bad_construction(kwargs, match):
    args = {"goal_dims": GOAL_DIMS, "goal_low": GOAL_LOW, "goal_high": GOAL_HIGH,
            "action_low": -1.0, "action_high": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        OffPolicyGoalCorrection(_actor(_Net(0)), **args)


def test_bad_actor_and_generator():
    reads_target = TensorDictModule(_Net(0), in_keys=["observation", "target"], out_keys=["action"])
    with pytest.raises(ValueError, match="target"):
        _correction(reads_target)
    with pytest.raises(TypeError, match="low_actor"):
        _correction(nn.Linear(2, 2))
    with pytest.raises(TypeError, match="generator"):
        _correction(_actor(_Net(0)), generator=0)


@pytest.mark.parametrize(
    "key", ["observation", "goal", ("next", "observation"), ("segment", "observation"),
            ("segment", "action"), ("segment", "mask")],
)
def test_missing_key(key):
    s0, g = _inputs(4)
    td = _rollout(_actor(_Net(0)), s0, g, c=3)
    del td[key]
    with pytest.raises(KeyError, match=str(key).replace("(", r"\(").replace(")", r"\)")):
        _correction(_actor(_Net(0)))(td)


def _replaced(td, key, value):
    bad = td.clone()
    bad.get("segment").batch_size = bad.batch_size  # so that a wrong c can be stored
    bad.set(key, value)
    return bad


@pytest.mark.parametrize(
    "key, shape, match",
    [
        (("segment", "observation"), (4, 3, OBS_DIM + 1), "segment_observation_key"),
        (("segment", "observation"), (4, 3), "segment_observation_key"),
        (("segment", "action"), (4, 3, ACT_DIM + 1), "segment_action_key"),
        (("segment", "action"), (4, 2, ACT_DIM), "segment_action_key"),
        (("segment", "mask"), (4, 2), "segment_mask_key"),
        (("next", "observation"), (4, OBS_DIM + 1), "next_observation_key"),
        ("goal", (4, 3), "goal_key"),
    ],
)
def test_bad_shapes_at_call_time(key, shape, match):
    actor = _actor(_Net(0))
    s0, g = _inputs(4)
    td = _rollout(actor, s0, g, c=3)
    with pytest.raises(ValueError, match=match):
        _correction(actor)(_replaced(td, key, torch.zeros(shape)))


def test_bounds_or_goal_dims_that_do_not_fit_the_data():
    actor = _actor(_Net(0))
    s0, g = _inputs(4)
    td = _rollout(actor, s0, g, c=3)
    per_dim = OffPolicyGoalCorrection(actor, GOAL_DIMS, GOAL_LOW, GOAL_HIGH, [-1.0] * 3, [1.0] * 3)
    with pytest.raises(ValueError, match="action_low"):
        per_dim(td.clone())
    far = OffPolicyGoalCorrection(actor, [0, 5], GOAL_LOW, GOAL_HIGH, -1.0, 1.0)
    with pytest.raises(ValueError, match="goal_dims"):
        far(td.clone())
