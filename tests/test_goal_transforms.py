"""GoalTransition (HIRO's h(s, g, s') = s + g - s') and IntrinsicReward (-||s + g - s'||)."""

from __future__ import annotations

import math
from functools import partial

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import (
    Bounded,
    Categorical,
    LazyTensorStorage,
    ReplayBuffer,
    SamplerWithoutReplacement,
    Unbounded,
)
from torchrl.envs import (
    Compose,
    EnvBase,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TensorDictPrimer,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs, step_mdp

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.transforms import GoalTransition, IntrinsicReward

EPS32 = torch.finfo(torch.float32).eps
# Spawned workers re-import torch and torchrl (~7 s per ParallelEnv on 2 cores); forked ones
# start in ~0.1 s. The envs are pure torch on CPU, so forking is safe here.
MP = "fork"


# ---------------------------------------------------------------- helpers
def _transform(kind: str):
    if kind == "goal":
        return GoalTransition([0, 1])
    if kind == "intrinsic":
        # Without GoalTransition something must provide the goal: a policy, or (here, for a
        # policy-free spec check) TorchRL's primer holding a fixed goal.
        return Compose(
            TensorDictPrimer(goal=Unbounded(shape=(2,)), expand_specs=True), IntrinsicReward([0, 1])
        )
    if kind == "compose":
        return Compose(StepCounter(), GoalTransition([0, 1]), IntrinsicReward([0, 1]))
    raise ValueError(kind)


def _transformed_point_env(kind: str, **env_kwargs) -> TransformedEnv:
    return TransformedEnv(PointNavEnv(**env_kwargs), _transform(kind))


def _make_env(layout: str, kind: str) -> EnvBase:
    if layout == "single":
        return _transformed_point_env(kind)
    if layout == "batched":
        return _transformed_point_env(kind, batch_size=[3])
    if layout == "serial_inside":
        return SerialEnv(2, partial(_transformed_point_env, kind))
    if layout == "parallel_inside":
        return ParallelEnv(2, partial(_transformed_point_env, kind), mp_start_method=MP)
    if layout == "serial_outside":
        return TransformedEnv(SerialEnv(2, PointNavEnv), _transform(kind))
    if layout == "parallel_outside":
        return TransformedEnv(ParallelEnv(2, PointNavEnv, mp_start_method=MP), _transform(kind))
    raise ValueError(layout)


def _goal_writing_policy(seed: int = 0):
    """A policy that writes a fresh random goal and action at every step."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        shape = td["observation"].shape
        td["goal"] = 4 * torch.rand(shape, generator=gen) - 2
        td["action"] = 2 * torch.rand(shape, generator=gen) - 1
        return td

    return policy


class _RefreshEveryC(nn.Module):
    """A stand-in for HIRO's high level: a new random goal when step_count % c == 0, else pass it on."""

    def __init__(self, c: int, seed: int = 0):
        super().__init__()
        self.c = c
        self.gen = torch.Generator().manual_seed(seed)

    def forward(self, step_count, goal, observation):
        refresh = step_count % self.c == 0
        new_goal = 4 * torch.rand(goal.shape, generator=self.gen) - 2
        action = 2 * torch.rand(observation.shape, generator=self.gen) - 1
        return torch.where(refresh, new_goal, goal), action


def _refresh_policy(c: int, seed: int = 0) -> TensorDictModule:
    return TensorDictModule(
        _RefreshEveryC(c, seed),
        in_keys=["step_count", "goal", "observation"],
        out_keys=["goal", "action"],
    )


def _h(data):
    return data["observation"] + data["goal"] - data["next", "observation"]


def _one_step_tolerance(s, g, s_next):
    # Derivation: a = fl(s + g), g' = fl(a - s'), b = fl(s' + g'). With the standard model
    # fl(x op y) = (x op y)(1 + d), |d| <= u = eps / 2, |b - a| <= u (2|a| + |s'|) + O(u^2),
    # so one float32 eps times |s| + |g| + |s'| bounds it (with a hair for the O(u^2) term).
    return EPS32 * (s.abs() + g.abs() + s_next.abs()) * (1 + 4 * EPS32)


# ---------------------------------------------------------------- specs
@pytest.mark.parametrize("kind", ["goal", "intrinsic", "compose"])
@pytest.mark.parametrize(
    "layout",
    ["single", "batched", "serial_inside", "parallel_inside", "serial_outside", "parallel_outside"],
)
def test_check_env_specs_and_goal_reaches_the_transform(layout, kind):
    env = _make_env(layout, kind)
    try:
        check_env_specs(env, seed=0)
        # The spec check runs without a policy; with one, the goal it writes before the step
        # must be the one the transforms use, also inside ParallelEnv workers.
        data = env.rollout(4, _goal_writing_policy(), break_when_any_done=False)
    finally:
        env.close()
    expected_reward = -torch.linalg.vector_norm(_h(data), dim=-1, keepdim=True)
    if kind in ("goal", "compose"):
        assert torch.equal(data["next", "goal"], _h(data))
    if kind in ("intrinsic", "compose"):
        torch.testing.assert_close(data["next", "intrinsic_reward"], expected_reward)
        assert (data["next", "intrinsic_reward"] < 0).all()
    # The task reward is untouched: still the (negative) distance to the target.
    target_distance = (data["next", "observation"] - data["next", "target"]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(data["next", "reward"], -target_distance)


def test_goal_is_declared_as_state_and_observation_and_the_reward_stays_unique():
    env = TransformedEnv(
        PointNavEnv(batch_size=[3]),
        Compose(
            StepCounter(),
            GoalTransition([0, 1], goal_spec=Bounded(-10.0, 10.0, shape=(2,))),
            IntrinsicReward([0, 1]),
        ),
    )
    check_env_specs(env, seed=0)
    assert "goal" in env.full_state_spec.keys()
    assert "goal" in env.full_observation_spec.keys()
    for spec in (env.full_state_spec["goal"], env.full_observation_spec["goal"]):
        assert isinstance(spec, Bounded)
        assert spec.shape == torch.Size([3, 2])
    assert env.full_observation_spec["intrinsic_reward"].shape == torch.Size([3, 1])
    assert isinstance(env.full_observation_spec["intrinsic_reward"], Unbounded)
    assert env.reward_keys == ["reward"]
    assert env.action_keys == ["action"]
    # rand_action samples only the action, so random rollouts carry the goal through h.
    assert set(env.rand_action(env.reset()).keys()) >= {"goal", "action"}


def test_intrinsic_reward_declares_the_goal_only_if_nobody_did():
    env = TransformedEnv(PointNavEnv(batch_size=[2]), IntrinsicReward([1]))
    assert env.full_state_spec["goal"].shape == torch.Size([2, 1])
    assert "goal" not in env.full_observation_spec.keys()
    bounded = Bounded(-3.0, 3.0, shape=(1,))
    env = TransformedEnv(
        PointNavEnv(batch_size=[2]),
        Compose(GoalTransition([1], goal_spec=bounded), IntrinsicReward([1])),
    )
    assert isinstance(env.full_state_spec["goal"], Bounded)  # GoalTransition's spec is kept


def _intrinsic_only_env():
    return TransformedEnv(PointNavEnv(), IntrinsicReward([0, 1]))


def test_intrinsic_reward_alone_in_parallel_workers_reads_the_policy_goal():
    # No GoalTransition and no primer: only IntrinsicReward's state-spec entry gets the
    # policy's goal to the workers.
    env = ParallelEnv(2, _intrinsic_only_env, mp_start_method=MP)
    try:
        assert "goal" in env.full_state_spec.keys()
        data = env.rollout(3, _goal_writing_policy(), auto_reset=True, break_when_any_done=False)
    finally:
        env.close()
    expected = -torch.linalg.vector_norm(_h(data), dim=-1, keepdim=True)
    torch.testing.assert_close(data["next", "intrinsic_reward"], expected)


def test_partial_reset_inside_parallel_workers():
    env = ParallelEnv(2, partial(_transformed_point_env, "compose"), mp_start_method=MP)
    try:
        td = env.reset()
        td["goal"] = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
        td["action"] = torch.full((2, 2), 0.5)
        td = step_mdp(env.step(td))
        before = td["goal"].clone()
        td["_reset"] = torch.tensor([[True], [False]])
        out = env.reset(td)
    finally:
        env.close()
    assert torch.equal(out["goal"][0], torch.zeros(2))
    assert torch.equal(out["goal"][1], before[1])
    assert out["step_count"].squeeze(-1).tolist() == [0, 1]


class _GoalTransitionWithoutStateSpec(GoalTransition):
    """The alternative design: the goal in the observation spec only."""

    def transform_input_spec(self, input_spec):
        return input_spec


def _no_state_spec_env():
    return TransformedEnv(PointNavEnv(), _GoalTransitionWithoutStateSpec([0, 1]))


def test_without_the_state_spec_parallel_workers_never_see_the_policy_goal():
    """Why the goal is a state entry: ParallelEnv sends only action and state keys to its workers."""
    policy = _goal_writing_policy()
    env = ParallelEnv(2, _no_state_spec_env, mp_start_method=MP)
    try:
        data = env.rollout(3, policy, break_when_any_done=False)
    finally:
        env.close()
    # The workers transitioned their own stale goal instead of the one the policy wrote.
    assert not torch.allclose(data["next", "goal"], _h(data))


# ---------------------------------------------------------------- values
def test_hand_computed_step():
    env = TransformedEnv(
        PointNavEnv(start_noise=0.0, target=(5.0, 5.0)),
        Compose(GoalTransition([0, 1]), IntrinsicReward([0, 1], scale=2.0)),
    )
    td = env.reset()
    assert torch.equal(td["goal"], torch.zeros(2))
    assert torch.equal(td["intrinsic_reward"], torch.zeros(1))
    td["goal"] = torch.tensor([2.0, -1.0])
    td["action"] = torch.tensor([1.0, 0.5])  # max_speed 0.5: s' = (0.5, 0.25)
    td = env.step(td)
    assert torch.equal(td["next", "observation"], torch.tensor([0.5, 0.25]))
    # s + g - s' = (0 + 2 - 0.5, 0 - 1 - 0.25), exact in binary floating point.
    assert torch.equal(td["next", "goal"], torch.tensor([1.5, -1.25]))
    torch.testing.assert_close(td["next", "intrinsic_reward"], torch.tensor([-2.0 * math.sqrt(3.8125)]))
    torch.testing.assert_close(
        td["next", "reward"], torch.tensor([-math.hypot(5.0 - 0.5, 5.0 - 0.25)])
    )


def test_goal_on_a_subset_of_dims_with_a_negative_index():
    env = TransformedEnv(
        PointNavEnv(start_noise=0.0),
        Compose(GoalTransition([-1]), IntrinsicReward([-1], scale=0.5)),
    )
    td = env.reset()
    assert td["goal"].shape == torch.Size([1])
    td["goal"] = torch.tensor([3.0])
    td["action"] = torch.tensor([1.0, 1.0])  # x moves too, but only y is a goal dim
    td = env.step(td)
    assert torch.equal(td["next", "goal"], torch.tensor([2.5]))
    assert torch.equal(td["next", "intrinsic_reward"], torch.tensor([-1.25]))
    assert env.transform[0].goal_dims == [1]


def test_rollout_with_goal_refresh_every_c_steps_keeps_s_plus_g_between_refreshes():
    c, steps = 4, 12
    env = TransformedEnv(
        PointNavEnv(batch_size=[3]),
        Compose(StepCounter(), GoalTransition([0, 1]), IntrinsicReward([0, 1])),
    )
    data = env.rollout(steps, _refresh_policy(c), break_when_any_done=False)
    assert data.shape == torch.Size([3, steps])
    # h, with the very same arithmetic: bitwise equal.
    assert torch.equal(data["next", "goal"], _h(data))
    # The intrinsic reward is minus the norm of the next goal, to the bit.
    assert torch.equal(
        data["next", "intrinsic_reward"],
        -torch.linalg.vector_norm(data["next", "goal"], dim=-1, keepdim=True),
    )
    s, g = data["observation"], data["goal"]
    target = s + g
    step_count = data["step_count"].squeeze(-1)
    carried = (step_count % c != 0)[:, 1:]
    assert carried.sum() == 3 * (steps - steps // c)
    # Between refreshes s + g is the same absolute target, up to one rounding per step.
    drift = (target[:, 1:] - target[:, :-1]).abs()
    tol = _one_step_tolerance(s[:, :-1], g[:, :-1], s[:, 1:])
    assert (drift[carried] <= tol[carried]).all()
    # At refreshes the policy moved the target (the test would not see a broken refresh otherwise).
    assert (drift[~carried] > 1e-3).any()


def test_auto_reset_zeroes_the_goal_and_restarts_h():
    env = TransformedEnv(PointNavEnv(batch_size=[2], max_steps=3), GoalTransition([0, 1]))
    calls = []

    def policy(td):
        if not calls:  # a high level that decides once, at the very first step
            td["goal"] = torch.tensor([[1.0, 2.0], [-3.0, 1.5]])
        calls.append(None)
        td["action"] = torch.full_like(td["observation"], 0.5)
        return td

    data = env.rollout(6, policy, break_when_any_done=False)
    assert data["next", "done"][:, 2].all() and not data["next", "done"][:, :2].any()
    assert torch.equal(data["next", "goal"], _h(data))
    assert (data["goal"][:, 1:3] != 0).all()  # carried over within the first episode
    assert torch.equal(data["goal"][:, 3], torch.zeros(2, 2))  # zeroed by the reset


def test_partial_reset_zeroes_only_the_reset_envs_goal():
    env = TransformedEnv(
        PointNavEnv(batch_size=[3]), Compose(GoalTransition([0, 1]), IntrinsicReward([0, 1]))
    )
    td = env.reset()
    td["goal"] = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    td["action"] = torch.full((3, 2), 0.5)
    td = step_mdp(env.step(td))
    before = td["goal"].clone()
    assert (before != 0).all()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    assert torch.equal(out["goal"][1], torch.zeros(2))
    assert torch.equal(out["goal"][[0, 2]], before[[0, 2]])

    # The transform itself honours the mask (not only the env's merge of the reset data).
    transform = env.transform[0]
    state = TensorDict(goal=before, _reset=torch.tensor([[True], [False], [False]]), batch_size=[3])
    reset = transform._reset(state, TensorDict(observation=torch.zeros(3, 2), batch_size=[3]))
    assert torch.equal(reset["goal"][0], torch.zeros(2))
    assert torch.equal(reset["goal"][1:], before[1:])
    # No mask: a full reset; no previous goal: zeros.
    full = transform._reset(
        TensorDict(goal=before, batch_size=[3]), TensorDict(observation=torch.zeros(3, 2), batch_size=[3])
    )
    assert torch.equal(full["goal"], torch.zeros(3, 2))


def test_nested_keys():
    env = TransformedEnv(
        PointNavEnv(batch_size=[2], start_noise=0.0),
        Compose(
            GoalTransition([0, 1], goal_key=("high", "goal")),
            IntrinsicReward([0, 1], goal_key=("high", "goal"), out_key=("low", "reward")),
        ),
    )
    check_env_specs(env, seed=0)
    td = env.reset()
    td["high", "goal"] = torch.tensor([[0.5, 0.0], [1.0, 1.0]])
    td["action"] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    td = env.step(td)
    assert torch.equal(td["next", "high", "goal"], torch.tensor([[0.0, 0.0], [1.0, 1.0]]))
    torch.testing.assert_close(td["next", "low", "reward"], torch.tensor([[0.0], [-math.sqrt(2.0)]]))
    assert env.reward_keys == ["reward"]


# ---------------------------------------------------------------- properties
@st.composite
def _transitions(draw, elements):
    obs_dim = draw(st.integers(1, 6))
    dims = draw(st.lists(st.integers(0, obs_dim - 1), min_size=1, max_size=obs_dim, unique=True))
    negative = draw(st.lists(st.booleans(), min_size=len(dims), max_size=len(dims)))
    dims = [d - obs_dim if n else d for d, n in zip(dims, negative, strict=True)]
    batch = tuple(draw(st.lists(st.integers(1, 3), max_size=2)))
    s = draw(hnp.arrays(np.float32, (*batch, obs_dim), elements=elements))
    s_next = draw(hnp.arrays(np.float32, (*batch, obs_dim), elements=elements))
    g = draw(hnp.arrays(np.float32, (*batch, len(dims)), elements=elements))
    return dims, torch.from_numpy(s), torch.from_numpy(g), torch.from_numpy(s_next)


def _transition_td(s, g, s_next):
    batch = s.shape[:-1]
    return TensorDict(
        observation=s, goal=g, next=TensorDict(observation=s_next, batch_size=batch), batch_size=batch
    )


_FLOATS = st.floats(-1e6, 1e6, width=32, allow_subnormal=False)


@given(_transitions(_FLOATS))
def test_property_h_preserves_s_plus_g(case):
    dims, s, g, s_next = case
    out = GoalTransition(dims)(_transition_td(s, g, s_next))
    g_next = out["next", "goal"]
    assert g_next.shape == g.shape and g_next.dtype == torch.float32
    sd, sd_next = s[..., dims], s_next[..., dims]
    assert torch.equal(g_next, sd + g - sd_next)
    # s' + g' == s + g up to the rounding of the two float32 operations.
    assert ((sd_next + g_next) - (sd + g)).abs().le(_one_step_tolerance(sd, g, sd_next)).all()


# Dyadic rationals k / 16 with |k| <= 2**14: sums and differences of a few are exact in
# float32, so "s' = s + g" can be built exactly and compared without rounding.
_DYADIC = st.integers(-(2**14), 2**14).map(lambda k: k / 16)


@given(
    _transitions(_DYADIC),
    st.data(),
    st.floats(1e-3, 1e3),
)
def test_property_intrinsic_reward_is_zero_iff_the_goal_is_reached(case, data, scale):
    dims, s, g, s_next = case
    offset = torch.tensor(
        data.draw(hnp.arrays(np.float32, g.shape, elements=st.integers(-8, 8).map(lambda k: k / 16))),
    )
    s_next = s_next.clone()
    s_next[..., dims] = s[..., dims] + g + offset  # exact: dyadic with few bits
    reward = IntrinsicReward(dims, scale=scale)(_transition_td(s, g, s_next))["next", "intrinsic_reward"]
    assert reward.shape == (*s.shape[:-1], 1)
    reached = (offset == 0).all(-1, keepdim=True)
    assert torch.equal(reward == 0, reached)
    assert (reward[~reached] < 0).all()
    assert not torch.signbit(reward[reached]).any()  # +0.0, not -0.0


# ---------------------------------------------------------------- offline use
def test_forward_on_replay_buffer_samples_matches_the_env_step():
    env = TransformedEnv(
        PointNavEnv(batch_size=[3]),
        Compose(StepCounter(), GoalTransition([0, 1]), IntrinsicReward([0, 1], scale=3.0)),
    )
    data = env.rollout(10, _refresh_policy(4, seed=1), break_when_any_done=False).reshape(-1)
    stored = data.exclude(("next", "goal"), ("next", "intrinsic_reward"))
    rb = ReplayBuffer(
        storage=LazyTensorStorage(100),
        sampler=SamplerWithoutReplacement(),
        transform=Compose(GoalTransition([0, 1]), IntrinsicReward([0, 1], scale=3.0)),
        batch_size=16,
    )
    rb.extend(stored)
    assert ("next", "goal") not in rb.storage[:].keys(True)
    sample, info = rb.sample(return_info=True)
    index = torch.as_tensor(info["index"])
    assert torch.equal(sample["next", "goal"], data["next", "goal"][index])
    assert torch.equal(sample["next", "intrinsic_reward"], data["next", "intrinsic_reward"][index])


def test_forward_needs_a_goal_and_next():
    td = _transition_td(torch.zeros(2, 3), torch.zeros(2, 2), torch.ones(2, 3))
    with pytest.raises(KeyError, match="goal"):
        GoalTransition([0, 1])(td.exclude("goal"))
    with pytest.raises(KeyError, match="next"):
        IntrinsicReward([0, 1])(td.exclude("next"))
    with pytest.raises(ValueError, match="goal_dims"):
        GoalTransition([3])(td)  # the observation size is only known from the data here


def test_missing_goal_at_step_raises_a_clear_key_error():
    env = TransformedEnv(PointNavEnv(), IntrinsicReward([0, 1]))
    with pytest.raises(KeyError, match="policy that writes 'goal'"):
        env.rollout(2)
    env = TransformedEnv(PointNavEnv(), GoalTransition([0, 1]))
    td = env.reset().exclude("goal")
    td["action"] = torch.zeros(2)
    with pytest.raises(KeyError, match="policy"):
        env.step(td)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: GoalTransition([]), "goal_dims"),
        (lambda: GoalTransition([0, 0]), "goal_dims"),
        (lambda: GoalTransition(0), "goal_dims"),
        (lambda: GoalTransition([0.5]), "goal_dims"),
        (lambda: GoalTransition([True]), "goal_dims"),
        (lambda: IntrinsicReward([]), "goal_dims"),
        (lambda: IntrinsicReward([1, 1]), "goal_dims"),
        (lambda: IntrinsicReward([0], scale=0.0), "scale"),
        (lambda: IntrinsicReward([0], scale=-1.0), "scale"),
        (lambda: IntrinsicReward([0], scale=float("nan")), "scale"),
        (lambda: IntrinsicReward([0], scale=float("inf")), "scale"),
        (lambda: IntrinsicReward([0], scale="1"), "scale"),
        (lambda: GoalTransition([0, 1], goal_spec=Unbounded(shape=(3,))), "goal_spec"),
        (lambda: GoalTransition([0, 1], goal_spec=Categorical(4, shape=(2,))), "goal_spec"),
        (lambda: GoalTransition([0], goal_key="observation"), "goal_key"),
        (lambda: IntrinsicReward([0], out_key="goal"), "out_key"),
    ],
)
def test_bad_arguments_raise_value_error_at_construction(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: GoalTransition([0], goal_key=3), "goal_key"),
        (lambda: GoalTransition([0], observation_key=("a", 1)), "observation_key"),
        (lambda: GoalTransition([0], goal_key=()), "goal_key"),
        (lambda: IntrinsicReward([0], out_key=""), "out_key"),
        (lambda: GoalTransition([0], goal_spec=(2,)), "goal_spec"),
    ],
)
def test_non_keys_and_non_specs_raise_type_error(make, match):
    with pytest.raises(TypeError, match=match):
        make()


@pytest.mark.parametrize(
    ("transform", "match"),
    [
        (lambda: GoalTransition([2]), r"goal_dims \[2\] out of range.*0\.\.1"),
        (lambda: GoalTransition([0, -2]), "must not repeat"),
        (lambda: IntrinsicReward([-3]), "goal_dims"),
        (lambda: GoalTransition([0], observation_key="position"), "observation_key"),
        (lambda: IntrinsicReward([0], out_key="reward"), "out_key"),
        (lambda: GoalTransition([0, 1], goal_spec=Unbounded(shape=(4, 2))), "goal_spec"),
    ],
)
def test_bad_arguments_raise_value_error_at_attachment(transform, match):
    env = TransformedEnv(PointNavEnv(batch_size=[3]), transform())
    with pytest.raises(ValueError, match=match):
        env.reset()
