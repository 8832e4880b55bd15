"""StochasticDecisionEnv: specs, transition probabilities, rewards, termination, seeding, the optimum."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs.stochastic_decision import (
    LEFT,
    RIGHT,
    StochasticDecisionEnv,
    optimal_expected_reward,
)


@pytest.mark.parametrize("batch_size", [(), (3,), (2, 2)])
@pytest.mark.parametrize("categorical", [False, True])
def test_specs(batch_size, categorical):
    check_env_specs(StochasticDecisionEnv(batch_size=batch_size, categorical_action_encoding=categorical))


def act(env, a: int):
    n = env.batch_size.numel()
    action = torch.nn.functional.one_hot(torch.full((n,), a), 2).reshape(*env.batch_size, 2)
    return env.step(TensorDict(action=action, batch_size=env.batch_size))["next"]


def state_of(obs):
    return obs.argmax(-1) + 1  # state numbers s1..s6


def test_starts_in_s2_with_one_hot_observation():
    td = StochasticDecisionEnv(batch_size=[4]).reset()
    assert (state_of(td["observation"]) == 2).all()
    assert (td["observation"].sum(-1) == 1).all()
    assert not td["visited"].any() and not td["done"].any()


def test_left_is_deterministic_and_ends_with_small_reward():
    env = StochasticDecisionEnv(batch_size=[1000])
    env.reset()
    out = act(env, LEFT)
    assert (state_of(out["observation"]) == 1).all()
    assert torch.allclose(out["reward"], torch.full((1000, 1), 0.01))
    assert out["terminated"].all() and out["done"].all() and not out["truncated"].any()


def test_right_succeeds_with_probability_half():
    env = StochasticDecisionEnv(batch_size=[20_000])
    env.set_seed(3)
    env.reset()
    out = act(env, RIGHT)
    moved = (state_of(out["observation"]) == 3).float()
    assert ((state_of(out["observation"]) == 3) | (state_of(out["observation"]) == 1)).all()
    assert abs(moved.mean().item() - 0.5) < 0.015  # 4.2 standard errors
    # Failed moves went left to s1: terminal with the small reward.
    assert torch.equal(out["terminated"].squeeze(-1), moved == 0)


def walk_to_s6(env):
    """Press right until every chain has been at s6 (chains that fell into s1 are reset)."""
    td = env.reset()
    for _ in range(500):
        td = env.step(TensorDict(action=torch.eye(2)[[RIGHT] * env.batch_size.numel()], batch_size=env.batch_size))
        if td["next", "visited"].all():
            break
        td = env.reset(TensorDict(_reset=td["next", "done"], batch_size=env.batch_size))
    return td


def test_reward_one_after_visiting_s6_and_s6_is_sticky_on_success():
    env = StochasticDecisionEnv(batch_size=[8])
    walk_to_s6(env)
    assert env._visited.all()
    # From wherever the chains are now (s5 or s6), go left to s1: reward 1 at the end only.
    rewards = []
    for _ in range(5):
        out = act(env, LEFT)
        rewards.append(out["reward"])
    total = torch.stack(rewards).sum(0)
    assert torch.allclose(total, torch.ones(8, 1))
    # A chain at s6 pressing right stays at s6 or moves to s5.
    env2 = StochasticDecisionEnv(batch_size=[2000])
    walk_to_s6(env2)
    at6 = env2._state == 5
    out = act(env2, RIGHT)
    s = state_of(out["observation"])[at6]
    assert set(s.tolist()) <= {5, 6} and (s == 6).any() and (s == 5).any()


@settings(max_examples=30)
@given(actions=st.lists(st.integers(0, 1), min_size=1, max_size=40), seed=st.integers(0, 2**16))
def test_dynamics_and_reward_invariants(actions, seed):
    """Every step moves one state (or stays at s6), rewards come only on reaching s1, as 1 or 0.01."""
    env = StochasticDecisionEnv(batch_size=[16])
    env.set_seed(seed)
    td = env.reset()
    prev = state_of(td["observation"])
    visited = torch.zeros(16, dtype=torch.bool)
    ended = torch.zeros(16, dtype=torch.bool)
    for a in actions:
        out = act(env, a)
        s = state_of(out["observation"])
        r = out["reward"].squeeze(-1)
        live = ~ended
        step = s - prev
        if a == LEFT:
            assert (step[live] == -1).all()
        else:
            assert (((step == 1) | (step == -1) | ((prev == 6) & (s == 6)))[live]).all()
        visited |= s == 6
        arrived = live & (s == 1)
        expected = torch.where(arrived, torch.where(visited, 1.0, 0.01), 0.0)
        assert torch.allclose(r, expected)
        assert torch.equal(out["terminated"].squeeze(-1), s == 1)
        assert torch.equal(out["visited"].squeeze(-1), visited)
        ended |= s == 1
        prev = s


def test_same_seed_same_trajectory():
    def run(seed):
        env = StochasticDecisionEnv(batch_size=[32])
        env.set_seed(seed)
        env.reset()
        return torch.stack([act(env, RIGHT)["observation"] for _ in range(10)])

    assert torch.equal(run(1), run(1))
    assert not torch.equal(run(1), run(2))


def test_truncation_and_partial_reset():
    env = StochasticDecisionEnv(batch_size=[2], max_steps=2)
    env.reset()
    # Chain 0 keeps pressing right from s2: if it survives two steps it is truncated.
    out = act(env, RIGHT)
    out = act(env, RIGHT)
    assert torch.equal(out["done"], out["terminated"] | out["truncated"])
    env.reset(TensorDict(_reset=torch.tensor([[True], [False]]), batch_size=[2]))
    assert env._steps.tolist()[0] == 0 and env._steps.tolist()[1] == 2


def test_optimum_is_0_208_analytically_and_by_value_iteration():
    # Gambler's ruin with p = 1/2: reach s6 before s1 from s2 with probability (2 - 1) / (6 - 1).
    p_visit = 1 / 5
    analytic = p_visit * 1.0 + (1 - p_visit) * 0.01
    assert analytic == pytest.approx(0.208)
    assert optimal_expected_reward() == pytest.approx(analytic, abs=1e-9)
    # The "about 0.21".
    assert round(optimal_expected_reward(), 2) == 0.21
    # A horizon only lowers it; 4 steps cannot reach s6 and come back.
    assert optimal_expected_reward(max_steps=4) == pytest.approx(0.01)
    assert optimal_expected_reward(max_steps=20) < optimal_expected_reward(max_steps=200) <= analytic + 1e-9


def test_optimum_matches_monte_carlo_of_the_optimal_policy():
    env = StochasticDecisionEnv(batch_size=[20_000])
    env.set_seed(0)
    td = env.reset()
    total = torch.zeros(20_000)
    for _ in range(400):
        a = torch.where(td["visited"].squeeze(-1), LEFT, RIGHT)
        td = env.step(TensorDict(action=torch.eye(2)[a], batch_size=[20_000]))
        total += td["next", "reward"].squeeze(-1)
        td = td["next"]
        if td["done"].all():
            break
    assert td["done"].all()
    assert total.mean().item() == pytest.approx(0.208, abs=4 * 0.4 / 20_000**0.5)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="num_states"):
        StochasticDecisionEnv(num_states=2)
    with pytest.raises(ValueError, match="start"):
        StochasticDecisionEnv(start=1)
    with pytest.raises(ValueError, match="p_right"):
        StochasticDecisionEnv(p_right=0.0)
    with pytest.raises(ValueError, match="max_steps"):
        StochasticDecisionEnv(max_steps=0)
