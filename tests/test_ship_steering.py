"""envs/ship_steering.py: dynamics (eqs. 4.1-4.4), squashing (eq. 4.6), tasks, reward (eq. 4.11), the env."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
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
    env = ShipSteeringEnv(batch_size=[5], task="region")
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td["next", "reward"].shape == (5, 10, 1)
    assert (td["next", "reward"] <= 0).all()


def _episode_return_eq_4_11(env: ShipSteeringEnv, actions: torch.Tensor) -> tuple[float, float, int]:
    """Step until done; return (sum of rewards, eq. 4.11 recomputed from the positions, T)."""
    td = env.reset()
    positions, total = [], 0.0
    for a in actions:
        td["action"] = a.reshape(1, 1)
        td = env.step(td)
        total += td["next", "reward"].item()
        positions.append(td["next", "observation"][0, :2])
        done = td["next", "done"].item()
        td = td["next"]
        if done:
            break
    t = len(positions)
    target = torch.tensor(env.task.target)
    d2 = [((p - target) ** 2).sum().item() for p in positions]
    d2 += [d2[-1]] * (env.task.max_steps - t)  # the last position repeated (eq. 4.11)
    return total, -sum(d2), t


def test_reward_eq_4_11_with_early_termination():
    # Start 1 m south of the region's edge heading north: it enters the region after a few steps.
    task = ShipTask(goal="region", target=(600.0, 600.0), start=(600.0, 589.0), max_steps=50)
    env = ShipSteeringEnv(batch_size=[1], task=task)
    env._reset = _fixed_course(env, 0.0)
    total, expected, t = _episode_return_eq_4_11(env, torch.zeros(50))
    assert t < 50
    assert total == pytest.approx(expected, rel=1e-5)


def test_reward_eq_4_11_truncated_and_out_of_bounds():
    task = ShipTask(goal="gate", start=(500.0, 2.0), max_steps=30)
    env = ShipSteeringEnv(batch_size=[1], task=task)
    env._reset = _fixed_course(env, math.pi)  # heading south: out of bounds after 4 steps
    total, expected, t = _episode_return_eq_4_11(env, torch.zeros(30))
    assert t == 4 and total == pytest.approx(expected, rel=1e-5)
    env = ShipSteeringEnv(batch_size=[1], task=ShipTask(goal="gate", start=(500.0, 500.0), max_steps=30))
    env._reset = _fixed_course(env, math.pi / 2)
    total, expected, t = _episode_return_eq_4_11(env, torch.zeros(30))
    assert t == 30 and total == pytest.approx(expected, rel=1e-5)


def _fixed_course(env: ShipSteeringEnv, theta: float):
    reset = env._reset

    def _reset(tensordict=None, **kwargs):
        out = reset(tensordict, **kwargs)
        env._state[..., 2] = theta
        env._state[..., 3] = 0.0
        out["observation"] = env._state.clone()
        return out

    return _reset


def test_reset_mask_only_resets_masked_ships():
    env = ShipSteeringEnv(batch_size=[3], task="gate")
    td = env.reset()
    td["action"] = torch.zeros(3, 1)
    td = env.step(td)["next"]
    before = env._state.clone()
    td["_reset"] = torch.tensor([[True], [False], [False]])
    env.reset(td)
    assert torch.equal(env._state[1:], before[1:]) and not torch.equal(env._state[0], before[0])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="task must be one of"):
        ShipSteeringEnv(task="lake")
    with pytest.raises(ValueError, match="max_steps"):
        ShipTask(max_steps=0)
    with pytest.raises(ValueError, match="goal"):
        ShipTask(goal="island")
    with pytest.raises(ValueError, match="reward_scale"):
        ShipSteeringEnv(task="gate", reward_scale=0.0)
