"""Predator-prey on mpe2: PettingZoo and TorchRL APIs, the capture rules, fleeing prey, seeding."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import api_test, parallel_api_test
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs.predator_prey import CLIMBING, FLEE_RADIUS, env, parallel_env, raw_env

A, B, C = 0, 1, 2
PREY_AT = np.array([[-0.5, 0.0], [0.5, 0.0], [0.0, 0.7]])  # far apart: touching one is unambiguous
CORNERS = np.array([[-0.95, -0.95], [0.95, 0.95]])
NOOP = {"predator_0": 0, "predator_1": 0}

pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested")


def place(world, predators, prey=PREY_AT):
    """Put predators and prey where given, at rest."""
    for body, pos in zip(world.agents + world.prey, [*predators, *prey], strict=True):
        body.state.p_pos = np.array(pos, dtype=np.float64)
        body.state.p_vel = np.zeros(2)


def staged(predators, prey=PREY_AT, **kwargs):
    """A reset parallel env (seed 0) with predators and prey placed by hand."""
    par = parallel_env(**kwargs)
    par.reset(seed=0)
    place(par.unwrapped.world, predators, prey)
    return par, par.unwrapped.world


def wrapped(seed=0, **kwargs):
    return PettingZooWrapper(parallel_env(**kwargs), categorical_actions=False, seed=seed)


def test_pettingzoo_api():
    parallel_api_test(parallel_env(), num_cycles=70)
    api_test(env(), num_cycles=70)


def test_torchrl_wrapper_specs_and_rollout():
    tenv = wrapped()
    assert tenv.group_map == {"predator": ["predator_0", "predator_1"]}
    check_env_specs(tenv)
    td = tenv.rollout(200, break_when_any_done=True)
    assert td.batch_size == torch.Size([60])
    assert td["next", "done"][-1].all() and not td["next", "done"][:-1].any()
    assert td["next", "truncated"][-1].all() and not td["next", "terminated"].any()
    group = td["next", "predator"]
    assert group.batch_size == torch.Size([60, 2])
    assert group["observation"].shape == (60, 2, 19)
    torch.testing.assert_close(group["reward"][:, 0], group["reward"][:, 1])
    assert set(group["info"].keys()) == {"joint_capture", "capture_payoff", "captures"}
    assert group["info", "captures"].shape == (60, 2, 3, 3)


@pytest.mark.parametrize("kwargs", [{"return_state": True}, {"categorical_actions": True}])
def test_torchrl_wrapper_options(kwargs):
    check_env_specs(PettingZooWrapper(parallel_env(), seed=0, **kwargs))


def test_continuous_actions():
    tenv = PettingZooWrapper(parallel_env(continuous_actions=True), seed=0)
    check_env_specs(tenv)
    assert tenv.full_action_spec["predator", "action"].shape == (2, 5)


def test_max_cycles_sets_the_episode_length():
    td = wrapped(max_cycles=7).rollout(50, break_when_any_done=True)
    assert td.batch_size == torch.Size([7])


@pytest.mark.parametrize(("i", "j"), [(i, j) for i in range(3) for j in range(3)])
def test_simultaneous_holds_pay_the_climbing_cell(i, j):
    par, world = staged([PREY_AT[i], PREY_AT[j]])
    _, rewards, *_ = par.step(NOOP)
    assert rewards == {"predator_0": CLIMBING[i, j], "predator_1": CLIMBING[i, j]}
    expected = np.zeros((3, 3), dtype=int)
    expected[i, j] = 1
    np.testing.assert_array_equal(par.unwrapped.captures, expected)
    np.testing.assert_array_equal(world.held, [-1, -1])
    for k in {i, j}:  # the captured prey respawned, away from both predators
        assert not np.allclose(world.prey[k].state.p_pos, PREY_AT[k])
        gaps = np.linalg.norm(world.predator_positions() - world.prey[k].state.p_pos, axis=-1)
        assert (gaps >= 0.075 + world.prey[k].size).all()
    for k in {A, B, C} - {i, j}:
        np.testing.assert_array_equal(world.prey[k].state.p_pos, PREY_AT[k])


def test_a_partner_joining_a_hold_gets_paid():
    par, world = staged([PREY_AT[A], CORNERS[1]])
    _, rewards, *_ = par.step({"predator_0": 0, "predator_1": 1})
    assert rewards["predator_0"] == 0.0
    np.testing.assert_array_equal(world.held, [A, -1])
    obs = par.step({"predator_0": 2, "predator_1": 0})[0]["predator_0"]
    # the holder stands still, the held prey too; its observation says what it holds and how long
    np.testing.assert_array_equal(world.agents[0].state.p_pos, PREY_AT[A])
    np.testing.assert_array_equal(world.prey[A].state.p_pos, PREY_AT[A])
    np.testing.assert_allclose(obs[:2], 0.0)
    np.testing.assert_allclose(obs[12:15], [1.0, 0.0, 0.0])  # prey held
    np.testing.assert_allclose(obs[15:18], [1.0, 0.0, 0.0])  # its own hold
    assert obs[18] == pytest.approx(2 / 8)
    world.agents[1].state.p_pos = PREY_AT[A] + np.array([0.05, 0.0])
    _, rewards, *_ = par.step(NOOP)
    assert rewards == {"predator_0": 11.0, "predator_1": 11.0}
    assert par.unwrapped.captures[A, A] == 1


@pytest.mark.parametrize("hold_steps", [1, 8])
def test_a_lone_hold_ends_after_hold_steps_with_payoff_zero(hold_steps):
    par, world = staged([PREY_AT[C], CORNERS[1]], hold_steps=hold_steps)
    for _ in range(hold_steps - 1):
        _, rewards, *_ = par.step(NOOP)
        assert world.held[0] == C and set(rewards.values()) == {0.0}
        np.testing.assert_array_equal(world.prey[C].state.p_pos, PREY_AT[C])
    _, rewards, *_ = par.step(NOOP)
    assert set(rewards.values()) == {0.0}
    np.testing.assert_array_equal(world.held, [-1, -1])
    assert not np.allclose(world.prey[C].state.p_pos, PREY_AT[C])  # respawned
    assert par.unwrapped.captures.sum() == 0


def test_a_holder_cannot_take_a_second_prey():
    near_b = PREY_AT[B] + np.array([0.1, 0.0])  # touching b only
    par, world = staged([PREY_AT[B], CORNERS[1]], prey=[PREY_AT[A], PREY_AT[B], near_b])
    par.step(NOOP)
    np.testing.assert_array_equal(world.held, [B, -1])  # nearest of the two touched
    par.step(NOOP)
    np.testing.assert_array_equal(world.held, [B, -1])


def test_infos_reach_the_torchrl_tensordict():
    par = parallel_env()
    tenv = PettingZooWrapper(par, categorical_actions=False, seed=0)
    td = tenv.reset()
    assert (td["predator", "info", "captures"] == 0).all()
    place(par.unwrapped.world, [PREY_AT[A], PREY_AT[B]])
    action = torch.zeros(2, 5, dtype=torch.int64)
    action[:, 0] = 1  # no-op, one-hot
    group = tenv.step(td.set(("predator", "action"), action))["next", "predator"]
    assert (group["reward"] == -30.0).all()
    assert (group["info", "capture_payoff"] == -30.0).all()
    assert (group["info", "joint_capture"] == 1.0).all()
    expected = torch.zeros(2, 3, 3)
    expected[:, A, B] = 1.0
    torch.testing.assert_close(group["info", "captures"], expected)


def toward(delta):
    """The discrete move along the larger axis of ``delta``."""
    if abs(delta[0]) > abs(delta[1]):
        return 2 if delta[0] > 0 else 1
    return 4 if delta[1] > 0 else 3


def chase_episode(seed, targets):
    """One episode in which each predator chases its target prey; checks every step's payment.

    Returns the predators' returns, the number of paid steps, the unwrapped env's capture table
    and the last step's info of predator_1.
    """
    par = parallel_env()
    par.reset(seed=seed)
    world = par.unwrapped.world
    returns, joint, last_info = np.zeros(2), 0.0, None
    while par.agents:
        acts = {name: toward(world.prey[t].state.p_pos - world.agents[k].state.p_pos)
                for k, (name, t) in enumerate(zip(par.agents, targets, strict=True))}
        _, rewards, _, _, infos = par.step(acts)
        assert rewards["predator_0"] == rewards["predator_1"]
        assert infos["predator_0"]["capture_payoff"] == rewards["predator_0"]
        returns += [rewards["predator_0"], rewards["predator_1"]]
        joint += infos["predator_0"]["joint_capture"]
        last_info = infos["predator_1"]
    bodies = np.concatenate([world.predator_positions(), world.prey_positions()])
    assert np.abs(bodies).max() <= 1.0
    return returns, joint, par.unwrapped.captures, last_info


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), targets=st.tuples(st.integers(0, 2), st.integers(0, 2)))
def test_paid_rewards_add_up_to_the_capture_table(seed, targets):
    returns, joint, captures, last_info = chase_episode(seed, targets)
    np.testing.assert_array_equal(last_info["captures"], captures)
    assert joint == captures.sum()
    np.testing.assert_allclose(returns, (captures * CLIMBING).sum())


def test_chasing_the_slow_prey_together_pays():  # so the property above is not vacuous
    for seed in range(4):
        _, joint, captures, _ = chase_episode(seed, (C, C))
        assert joint >= 1 and captures.sum() == joint


@pytest.mark.parametrize("weight", [0.1, 0.5])
def test_distance_shaping_subtracts_the_summed_nearest_prey_distances(weight):
    far = np.array([[-0.9, -0.9], [0.9, 0.9]])
    par, world = staged(far, distance_shaping=weight)
    par.step(NOOP)  # prey rest: no predator within the flee radius, nothing moves
    place(world, far)
    _, rewards, _, _, infos = par.step(NOOP)
    nearest = np.linalg.norm(PREY_AT[None] - far[:, None], axis=-1).min(axis=1)
    expected = -weight * nearest.sum()
    assert rewards["predator_0"] == pytest.approx(expected)
    assert rewards["predator_1"] == pytest.approx(expected)
    assert infos["predator_0"]["capture_payoff"] == 0.0  # the payoff stays unshaped


def test_distance_shaping_keeps_the_capture_payoff():
    par, _ = staged([PREY_AT[A], PREY_AT[A]], distance_shaping=0.1)
    _, rewards, _, _, infos = par.step(NOOP)
    assert infos["predator_0"]["capture_payoff"] == 11.0
    assert 11.0 - 0.1 * 2 * 2.0 * np.sqrt(2) <= rewards["predator_0"] <= 11.0


def test_random_predators_never_capture_together():  # why the recipe shapes the reward
    rng = np.random.default_rng(0)
    par = parallel_env()
    for seed in range(10):
        par.reset(seed=seed)
        while par.agents:
            par.step({name: int(rng.integers(5)) for name in par.agents})
        assert par.unwrapped.captures.sum() == 0


def test_a_lone_chaser_catches_the_slow_prey_more_often_than_the_fast_one():
    def grabbed(seed, target):
        par = parallel_env()
        par.reset(seed=seed)
        world = par.unwrapped.world
        while par.agents and world.held[0] != target:
            delta = world.prey[target].state.p_pos - world.agents[0].state.p_pos
            par.step({"predator_0": toward(delta), "predator_1": 0})
        return world.held[0] == target

    seeds = range(30)
    assert sum(grabbed(s, A) for s in seeds) < sum(grabbed(s, C) for s in seeds)


@settings(max_examples=25, deadline=None)
@given(
    prey=st.integers(0, 2),
    x=st.floats(-0.3, 0.3),
    y=st.floats(-0.3, 0.3),
    angle=st.floats(0.0, 2 * np.pi),
    gap=st.floats(0.13, FLEE_RADIUS - 0.01),
)
def test_prey_flee_from_the_nearest_predator(prey, x, y, angle, gap):
    start = np.array([x, y])
    hunter = start + gap * np.array([np.cos(angle), np.sin(angle)])
    positions = np.array([[-0.95, 0.95], [-0.95, -0.95], [0.95, -0.95]])
    positions[prey] = start
    par, world = staged([hunter, CORNERS[1]], prey=positions)
    nearest = [np.linalg.norm(world.predator_positions() - start, axis=-1).min()]
    for _ in range(4):  # predators at rest do nothing: only the prey move
        par.step(NOOP)
        pos = world.prey[prey].state.p_pos
        nearest.append(np.linalg.norm(world.predator_positions() - pos, axis=-1).min())
    np.testing.assert_array_equal(world.predator_positions(), [hunter, CORNERS[1]])
    assert np.all(np.diff(nearest) >= 0.0)
    assert nearest[-1] > nearest[0] + 0.05


def test_walls_stop_bodies():
    par, world = staged([[0.9, 0.0], CORNERS[0]])
    for _ in range(6):
        obs = par.step({"predator_0": 2, "predator_1": 0})[0]["predator_0"]  # +x into the wall
    assert obs[2] == 1.0 and obs[0] == 0.0  # at the wall, no velocity across it
    assert np.abs(world.prey_positions()).max() <= 1.0


def test_prey_rest_when_no_predator_is_near():
    par, world = staged(CORNERS)
    for _ in range(3):
        par.step(NOOP)
    np.testing.assert_array_equal(world.prey_positions(), PREY_AT)


def test_same_seed_same_rollout_different_seed_different_start():
    def rollout(seed):
        torch.manual_seed(0)
        return wrapped(seed=seed).rollout(60, break_when_any_done=True)

    first, again, other = rollout(1), rollout(1), rollout(2)
    torch.testing.assert_close(first, again)
    assert not torch.equal(first["predator", "observation"][0], other["predator", "observation"][0])


def test_rgb_render():
    par = parallel_env(render_mode="rgb_array")
    par.reset(seed=0)
    frame = par.render()
    assert frame.shape == (700, 700, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_cycles": 0}, "max_cycles"),
        ({"hold_steps": 0}, "hold_steps"),
        ({"hold_steps": 2.5}, "hold_steps"),
        ({"render_mode": "video"}, "render_mode"),
        ({"distance_shaping": -0.1}, "distance_shaping"),
    ],
)
def test_bad_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        raw_env(**kwargs)


def test_non_bool_flags_are_refused():
    with pytest.raises(TypeError, match="continuous_actions"):
        raw_env(continuous_actions="yes")
