"""envs/ship_steering.py: dynamics (eqs. 4.1-4.4), squashing (eq. 4.6), tasks, reward (eq. 4.11), the env."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs.ship_steering import (
    TASKS,
    ShipSteeringEnv,
    ShipTask,
    ship_step,
    squash_turn_rate,
    wrap_angle,
)


def test_dynamics_hand_computed_steps():
    # V = 3, Delta = 0.2, T = 5: a ship heading north moves 0.6 up; one heading east moves 0.6 right.
    s = torch.tensor([[100.0, 200.0, 0.0, 0.0], [10.0, 20.0, math.pi / 2, 0.1], [0.0, 0.0, math.pi, -0.2]])
    u = torch.tensor([0.0, 0.2, 0.2])
    nxt = ship_step(s, u)
    expected = torch.tensor([
        [100.0, 200.6, 0.0, 0.0],
        [10.6, 20.0, math.pi / 2 + 0.02, 0.1 + 0.2 / 5 * (0.2 - 0.1)],
        [0.0, -0.6, wrap_angle(torch.tensor(math.pi - 0.04)).item(), -0.2 + 0.04 * 0.4],
    ])
    torch.testing.assert_close(nxt, expected, atol=1e-5, rtol=0)


def test_turn_rate_converges_to_the_command():
    s = torch.tensor([[500.0, 500.0, 0.0, 0.0]])
    u = torch.tensor([math.radians(10.0)])
    for _ in range(200):  # 40 s = 8 time constants
        s = ship_step(s, u)
    assert s[0, 3].item() == pytest.approx(math.radians(10.0), rel=1e-3)


def test_squash_eq_4_6():
    a = torch.tensor([0.0, math.log(3.0), -math.log(3.0), 50.0])
    deg = squash_turn_rate(a).rad2deg()
    torch.testing.assert_close(deg, torch.tensor([0.0, 7.5, -7.5, 15.0]), atol=1e-4, rtol=0)


@given(st.floats(-1e3, 1e3))
def test_squash_is_bounded_and_monotone(a):
    lo, hi = squash_turn_rate(torch.tensor([a, a + 1.0]))
    assert -math.radians(15) <= lo <= hi <= math.radians(15)


def test_gate_crossing():
    gate = TASKS["gate"]  # y = 600, x in [550, 650]
    xy = torch.tensor([[600.0, 599.8], [600.0, 599.8], [700.0, 599.8], [600.0, 600.5], [549.0, 599.9]])
    nxt = torch.tensor([[600.0, 600.4], [600.2, 599.9], [700.0, 600.4], [600.0, 599.9], [551.0, 600.1]])
    assert gate.success(xy, nxt).tolist() == [True, False, False, True, True]


def test_region_and_bounds():
    region = TASKS["region"]
    assert region.success(torch.zeros(2, 2), torch.tensor([[605.0, 608.0], [609.0, 606.0]])).tolist() == [True, False]
    edges = torch.tensor([[-0.1, 5.0], [5.0, 1000.1], [0.0, 1000.0]])
    assert region.out_of_bounds(edges).tolist() == [True, True, False]


def test_subtasks_match_the_thesis():
    d, h = TASKS["diagonal"], TASKS["horizontal"]
    assert (d.field_size, d.start, d.target, d.radius, d.max_steps) == (150.0, (40.0, 40.0), (140.0, 140.0), 10.0, 600)
    assert (h.field_size, h.start, h.target, h.radius, h.max_steps) == (150.0, (40.0, 75.0), (100.0, 75.0), 10.0, 600)


def test_random_start_covers_the_field():
    s = TASKS["gate"].sample_start(4000, torch.Generator().manual_seed(0))
    assert s[:, :2].min() >= 0 and s[:, :2].max() <= 1000
    assert s[:, :2].min() < 10 and s[:, :2].max() > 990
    assert s[:, 2].abs().max() <= math.pi and s[:, 3].abs().max() <= math.radians(15) + 1e-6


def test_env_specs_and_rollout():
    check_env_specs(ShipSteeringEnv(task="gate"))
    env = ShipSteeringEnv(batch_size=[5], task="region")
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td["next", "reward"].shape == (5, 10, 1)
    assert (td["next", "reward"] <= 0).all()


def _episode_return_eq_4_11(env: ShipSteeringEnv, start: list[float], actions: torch.Tensor
                            ) -> tuple[float, float, int]:
    """From ``start``, step until done: (sum of rewards, eq. 4.11 from the positions, T)."""
    td = env.reset(TensorDict(observation=torch.tensor([start]), batch_size=[1]), set_state=True)
    positions, total = [], 0.0
    for a in actions:
        td["action"] = a.reshape(1, 1)
        td = env.step(td)
        total += td["next", "reward"].item()
        positions.append(td["next", "observation"][0, :2])
        done = td["next", "done"].item()
        td = env.step_mdp(td)
        if done:
            break
    t = len(positions)
    target = torch.tensor(env.task.target)
    d2 = [((p - target) ** 2).sum().item() for p in positions]
    d2 += [d2[-1]] * (env.task.max_steps - t)  # the last position repeated (eq. 4.11)
    return total, -sum(d2), t


def test_reward_eq_4_11_with_early_termination():
    # Start 1 m south of the region's edge heading north: it enters the region after a few steps.
    env = ShipSteeringEnv(task=ShipTask(goal="region", target=(600.0, 600.0), max_steps=50))
    total, expected, t = _episode_return_eq_4_11(env, [600.0, 589.0, 0.0, 0.0], torch.zeros(50))
    assert t < 50
    assert total == pytest.approx(expected, rel=1e-5)


def test_reward_eq_4_11_truncated_and_out_of_bounds():
    env = ShipSteeringEnv(task=ShipTask(goal="gate", max_steps=30))
    # heading south from 2 m above the edge: out of bounds after 4 steps
    total, expected, t = _episode_return_eq_4_11(env, [500.0, 2.0, math.pi, 0.0], torch.zeros(30))
    assert t == 4 and total == pytest.approx(expected, rel=1e-5)
    east = [500.0, 500.0, math.pi / 2, 0.0]
    total, expected, t = _episode_return_eq_4_11(env, east, torch.zeros(30))
    assert t == 30 and total == pytest.approx(expected, rel=1e-5)


def test_reset_mask_only_resets_masked_ships():
    env = ShipSteeringEnv(batch_size=[3], task="gate")
    td = env.reset()
    td["action"] = torch.zeros(3, 1)
    td = env.step_mdp(env.step(td))
    before = td["observation"].clone()
    td["_reset"] = torch.tensor([[True], [False], [False]])
    after = env.reset(td, set_state=False)
    assert torch.equal(after["observation"][1:], before[1:])
    assert not torch.equal(after["observation"][0], before[0])
    assert after["step_count"].squeeze(-1).tolist() == [0, 1, 1]


def test_the_state_travels_in_the_tensordict():
    """Not batch-locked: any batch of ships, started where the tensordict says, stepped from it."""
    env = ShipSteeringEnv(task="region")
    starts = env.reset(TensorDict(batch_size=[7]))
    assert starts["observation"].shape == (7, 4) and (starts["step_count"] == 0).all()
    given = starts["observation"][:2].clone()
    td = env.reset(TensorDict(observation=given, batch_size=[2]), set_state=True)
    assert torch.equal(td["observation"], given) and (td["step_count"] == 0).all()
    td["action"] = torch.tensor([[0.5], [-0.5]])
    out = env.step(td)["next"]
    expected = ship_step(given, squash_turn_rate(td["action"].squeeze(-1)))
    torch.testing.assert_close(out["observation"], expected)
    assert out["step_count"].squeeze(-1).tolist() == [1, 1]
    # the ships only live in the tensordict: stepping a copy gives the same next state again
    torch.testing.assert_close(env.step(td.clone())["next", "observation"], out["observation"])


def test_per_ship_targets():
    """With target_key, each ship's reward and success measure against its own target."""
    env = ShipSteeringEnv(task="diagonal", target_key="subtarget", reward_scale=1.0)
    check_env_specs(env)
    # two ships heading north from (50, 50): one target 11 m ahead (reached), one the task's
    start = TensorDict(observation=torch.tensor([[50.0, 50.0, 0.0, 0.0]] * 2),
                       subtarget=torch.tensor([[50.0, 61.0], [140.0, 140.0]]), batch_size=[2])
    td = env.reset(start, set_state=True)
    assert torch.equal(td["subtarget"], start["subtarget"])
    td["action"] = torch.zeros(2, 1)
    td = env.step_mdp(env.step(td))
    out = env.step(td)["next"]  # the second step
    assert out["success"].squeeze(-1).tolist() == [True, False]
    # reached after two steps: the squared distance of the end position, padded by the steps left
    d2 = torch.tensor([(61.0 - 51.2) ** 2, 90.0**2 + (140.0 - 51.2) ** 2])
    expected = -d2 * torch.tensor([1.0 + env.task.max_steps - 2, 1.0])
    torch.testing.assert_close(out["reward"].squeeze(-1), expected, rtol=1e-5, atol=0)
    # without a given target, every ship's is the task's
    default = env.reset(TensorDict(batch_size=[3]))["subtarget"]
    assert (default == torch.tensor([140.0, 140.0])).all()
    with pytest.raises(ValueError, match="target_key"):
        ShipSteeringEnv(task="gate", target_key="observation")


def test_generator_draws_the_starts():
    a = ShipSteeringEnv(task="gate", generator=torch.Generator().manual_seed(3))
    b = ShipSteeringEnv(task="gate", generator=torch.Generator().manual_seed(3))
    c = ShipSteeringEnv(task="gate", generator=torch.Generator().manual_seed(4))
    batch = TensorDict(batch_size=[5])
    first = a.reset(batch.clone())["observation"]
    assert torch.equal(first, b.reset(batch.clone())["observation"])
    assert not torch.equal(first, c.reset(batch.clone())["observation"])
    a.set_seed(3)
    assert torch.equal(a.reset(batch.clone())["observation"], first)


@pytest.mark.parametrize(
    ("make", "kwargs", "error", "match"),
    [
        (ShipSteeringEnv, {"task": "lake"}, ValueError, "task must be one of"),
        (ShipTask, {"max_steps": 0}, ValueError, "max_steps"),
        (ShipTask, {"goal": "island"}, ValueError, "goal"),
        (ShipSteeringEnv, {"task": "gate", "reward_scale": 0.0}, ValueError, "reward_scale"),
        (ShipSteeringEnv, {"task": "gate", "generator": 0}, TypeError, "generator"),
    ],
)
def test_bad_arguments_raise(make, kwargs, error, match):
    with pytest.raises(error, match=match):
        make(**kwargs)
