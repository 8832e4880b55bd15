"""GoalRefresh: a fresh high-level goal every c steps, the carried one in between."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Unbounded
from torchrl.envs import Compose, StepCounter, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_hrl.envs import PointNavEnv
from torchrl_hrl.modules import GoalRefresh, make_goal_exploration

GOAL_SPEC = Bounded(-3.0, 3.0, shape=(2,))


class _StandInGoalTransition(Transform):
    """Test-local stand-in for the library's goal transition: ("next","goal") = s + g - s'.

    Kept here so these tests do not depend on the GoalTransition written elsewhere.
    """

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        goal = tensordict.get("goal") + tensordict.get("observation") - next_tensordict.get("observation")
        next_tensordict.set("goal", goal)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get("observation")
        tensordict_reset.set("goal", torch.zeros_like(obs))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        obs = observation_spec["observation"]
        observation_spec["goal"] = Unbounded(shape=obs.shape, device=obs.device, dtype=obs.dtype)
        return observation_spec


class _TowardsTarget(nn.Module):
    """High level: the displacement to the target, clipped to the goal box."""

    def forward(self, observation, target):
        return (target - observation).clamp(-3.0, 3.0)


class _FollowGoal(nn.Module):
    """Low level: move along the goal at full speed (max_speed = 0.5)."""

    def forward(self, observation, goal):
        return (goal / 0.5).clamp(-1.0, 1.0)


def _high(noise_sigma: float | None = None):
    actor = TensorDictModule(_TowardsTarget(), in_keys=["observation", "target"], out_keys=["goal"])
    if noise_sigma is None:
        return actor
    return make_goal_exploration(actor, GOAL_SPEC, sigma=noise_sigma)


def _batch(step_count, goal=None, n=None):
    step_count = torch.as_tensor(step_count, dtype=torch.long).reshape(-1, 1)
    n = step_count.shape[0]
    data = {
        "observation": torch.arange(2 * n, dtype=torch.float32).reshape(n, 2) / 10,
        "target": torch.full((n, 2), 2.0),
        "step_count": step_count,
    }
    if goal is not None:
        data["goal"] = goal
    return TensorDict(data, batch_size=[n])


# ------------------------------------------------------------------ refresh rule
@settings(deadline=None, derandomize=True, max_examples=25)
@given(c=st.integers(1, 6), counts=st.lists(st.integers(0, 40), min_size=1, max_size=12))
def test_refreshes_exactly_on_multiples_of_c(c, counts):
    n = len(counts)
    old = torch.full((n, 2), 7.5)  # outside the goal box: can never be a fresh goal
    td = _batch(counts, goal=old.clone())
    expected_new = _TowardsTarget()(td["observation"], td["target"])
    out = GoalRefresh(_high(), c)(td)
    refresh = torch.tensor([k % c == 0 for k in counts]).unsqueeze(-1)
    assert out["goal_refreshed"].dtype == torch.bool
    assert out["goal_refreshed"].shape == (n, 1)
    assert torch.equal(out["goal_refreshed"], refresh)
    assert torch.equal(out["goal"], torch.where(refresh, expected_new, old))


def test_missing_goal_refreshes_everything():
    td = _batch([1, 2, 3])
    out = GoalRefresh(_high(), 4)(td)
    assert out["goal_refreshed"].all()
    assert torch.equal(out["goal"], _TowardsTarget()(td["observation"], td["target"]))


def test_does_not_clobber_other_entries():
    class _Scribbler(nn.Module):
        def forward(self, observation):
            return observation * 0 + 1.0, observation * 0 - 9.0

    # The high policy also writes "scratch" and overwrites "observation" in its own input.
    high = TensorDictModule(_Scribbler(), in_keys=["observation"], out_keys=["goal", "observation"])
    high_scratch = TensorDictModule(lambda observation: observation, in_keys=["observation"], out_keys=["scratch"])
    td = _batch([0, 1], goal=torch.zeros(2, 2))
    obs = td["observation"].clone()
    out = GoalRefresh(TensorDictSequential(high_scratch, high), 2)(td)
    assert torch.equal(out["observation"], obs)
    assert "scratch" not in out.keys()
    assert torch.equal(out["goal"], torch.tensor([[1.0, 1.0], [0.0, 0.0]]))


def test_keys_and_nested_keys():
    high = TensorDictModule(_TowardsTarget(), in_keys=["observation", "target"], out_keys=[("high", "goal")])
    mod = GoalRefresh(high, 3, goal_key=("high", "goal"), step_count_key=("t", "count"),
                      refresh_key=("high", "fresh"))
    assert mod.in_keys == ["observation", "target", ("t", "count"), ("high", "goal")]
    assert mod.out_keys == [("high", "goal"), ("high", "fresh")]
    td = TensorDict(observation=torch.zeros(2, 2), target=torch.ones(2, 2),
                    t=TensorDict(count=torch.tensor([[3], [4]]), batch_size=[2]), batch_size=[2])
    td["high", "goal"] = torch.full((2, 2), -1.0)
    out = mod(td)
    assert torch.equal(out["high", "fresh"].squeeze(-1), torch.tensor([True, False]))
    assert torch.equal(out["high", "goal"], torch.tensor([[1.0, 1.0], [-1.0, -1.0]]))


# ------------------------------------------------------------------ exploration
def test_deterministic_mode_has_no_noise_random_mode_has_bounded_noise():
    torch.manual_seed(0)
    mod = GoalRefresh(_high(noise_sigma=1.0), 2)
    n = 256
    counts = torch.arange(n) % 2  # even rows refresh, odd rows keep
    old = torch.full((n, 2), 0.25)
    td = _batch(counts, goal=old.clone())
    # Clean goals well inside the box, so that the projection rarely clips the noise.
    td["target"] = td["observation"] + torch.linspace(-1.0, 1.0, 2 * n).reshape(n, 2)
    clean = _TowardsTarget()(td["observation"], td["target"])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = mod(td.clone())["goal"]
    with set_exploration_type(ExplorationType.RANDOM):
        rnd = mod(td.clone())["goal"]
    fresh = counts == 0
    assert torch.equal(det[fresh], clean[fresh])
    assert torch.equal(det[~fresh], old[~fresh])
    # Noise only on refreshed rows, and projected into the goal box.
    assert torch.equal(rnd[~fresh], old[~fresh])
    assert (rnd[fresh] != clean[fresh]).float().mean() > 0.9
    assert (rnd.abs() <= 3.0).all()
    assert 0.5 < (rnd[fresh] - clean[fresh]).std() < 1.5


def test_make_goal_exploration_per_dim_sigma():
    torch.manual_seed(0)
    actor = TensorDictModule(lambda target: target * 0.0, in_keys=["target"], out_keys=["goal"])
    noisy = make_goal_exploration(actor, Bounded(-100.0, 100.0, shape=(2,)), sigma=[0.1, 10.0])
    with set_exploration_type(ExplorationType.RANDOM):
        goal = noisy(TensorDict(target=torch.zeros(4000, 2), batch_size=[4000]))["goal"]
    std = goal.std(0)
    assert 0.09 < std[0] < 0.11 and 9.0 < std[1] < 11.0


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), [1.0, 2.0, 3.0]])
def test_make_goal_exploration_bad_sigma(sigma):
    with pytest.raises(ValueError, match="sigma"):
        make_goal_exploration(_high(), GOAL_SPEC, sigma=sigma)


def test_make_goal_exploration_bad_key():
    with pytest.raises(ValueError, match="goal_key"):
        make_goal_exploration(_high(), GOAL_SPEC, sigma=1.0, goal_key="subgoal")


# ------------------------------------------------------------------ in a collector
def test_hierarchical_policy_in_collector():
    c, max_steps, n_env, t = 3, 10, 4, 25  # 25 steps per env cross an episode boundary
    env = TransformedEnv(
        PointNavEnv(batch_size=[n_env], max_steps=max_steps, target=(6.0, -4.0)),
        Compose(StepCounter(), _StandInGoalTransition()),
    )
    check_env_specs(env)
    low = TensorDictModule(_FollowGoal(), in_keys=["observation", "goal"], out_keys=["action"])
    policy = TensorDictSequential(GoalRefresh(_high(noise_sigma=0.5), c), low)
    torch.manual_seed(0)
    env.set_seed(0)
    collector = Collector(env, policy, frames_per_batch=n_env * t, total_frames=n_env * t,
                          auto_register_policy_transforms=False)
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (n_env, t)

    step = data["step_count"].squeeze(-1)
    refreshed = data["goal_refreshed"].squeeze(-1)
    assert step.max() == max_steps - 1 and (step == 0).sum() >= 2 * n_env  # two episodes seen
    assert torch.equal(refreshed, step % c == 0)

    # The absolute goal s + g is carried unchanged between refreshes ...
    absolute = data["observation"] + data["goal"]
    carried = ~refreshed[:, 1:]
    assert carried.any()
    torch.testing.assert_close(absolute[:, 1:][carried], absolute[:, :-1][carried], atol=1e-5, rtol=0)
    # ... and ("next", "goal") is the goal transition of the stand-in.
    torch.testing.assert_close(
        data["next", "goal"], data["observation"] + data["goal"] - data["next", "observation"]
    )
    # A refresh writes a new (noisy, in-bounds) goal rather than the carried one.
    later = refreshed[:, 1:] & (step[:, 1:] > 0)
    assert (absolute[:, 1:][later] - absolute[:, :-1][later]).abs().max() > 1e-3
    assert (data["goal"][refreshed].abs() <= 3.0).all()


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("c", [0, -2, 1.5, True, "3"])
def test_bad_c(c):
    with pytest.raises(ValueError, match="c must be a positive int"):
        GoalRefresh(_high(), c)


def test_goal_key_not_written_by_high_policy():
    with pytest.raises(ValueError, match="subgoal") as err:
        GoalRefresh(_high(), 2, goal_key="subgoal")
    assert "out_keys" in str(err.value) and "goal" in str(err.value)


def test_bad_high_policy_and_keys():
    with pytest.raises(TypeError, match="high_policy"):
        GoalRefresh(nn.Linear(2, 2), 2)
    with pytest.raises(ValueError, match="must differ"):
        GoalRefresh(_high(), 2, refresh_key="goal")
    with pytest.raises(TypeError, match="step_count_key"):
        GoalRefresh(_high(), 2, step_count_key=3)


def test_runtime_errors():
    mod = GoalRefresh(_high(), 2)
    td = _batch([0, 1])
    del td["step_count"]
    with pytest.raises(KeyError, match="step_count"):
        mod(td)
    td = _batch([0, 1])
    del td["target"]
    with pytest.raises(KeyError, match="target"):
        mod(td)
    with pytest.raises(ValueError, match="shape"):
        mod(_batch([0, 1], goal=torch.zeros(2, 3)))
