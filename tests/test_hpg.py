"""REINFORCE with the optimal baseline, tile Q-learning, the subtask state mapping and the two learners."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from torchrl_hrl.envs.ship_steering import (
    TASKS,
    ShipSteeringEnv,
    ShipTask,
    ship_step,
    squash_turn_rate,
)
from torchrl_hrl.hpg import (
    ROTATIONS,
    SUBTASKS,
    SubtaskPolicies,
    TopLevelFrame,
    from_subtask,
    make_flat_ship_learner,
    make_hierarchical_ship_learner,
    rollout_episodes,
    subtask_frame,
    to_subtask,
)
from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy
from torchrl_hrl.objectives.reinforce_baseline import (
    ReinforceOptimalBaselineLoss,
    optimal_baseline_gradient,
)
from torchrl_hrl.objectives.tabular_q import TileQLearning

torch.set_num_threads(1)
coord = st.floats(0.0, 1000.0)
angle = st.floats(-math.pi, math.pi, exclude_max=True)


# -- state mapping (eqs. 4.12-4.14) ------------------------------------------------------------------
@pytest.mark.parametrize("rot", range(4))
@given(
    x=coord,
    y=coord,
    theta=angle,
    omega=st.floats(-0.26, 0.26),
    which=st.sampled_from(["diagonal", "horizontal"]),
    frac=st.sampled_from([1.0, 0.8, 0.6, 0.4, 0.2]),
)
def test_subtask_mapping_round_trips(rot, x, y, theta, omega, which, frac):
    task = TASKS[which]
    state = torch.tensor([[x, y, theta, omega]])
    alpha = torch.tensor([ROTATIONS[rot]])
    start, target = torch.tensor([task.start]), torch.tensor([task.target])
    length = (start - target).norm(dim=-1)
    s_local, offset = subtask_frame(state[:, :2], alpha, start, target, length * frac)
    local = to_subtask(state, alpha, offset)
    # the ship lands on the line from the subtarget towards the subtask's start, l away (eq. 4.13)
    torch.testing.assert_close(local[:, :2], s_local, atol=1e-3, rtol=0)
    torch.testing.assert_close((s_local - target).norm(dim=-1), length * frac, atol=1e-3, rtol=0)
    assert local[0, 3] == state[0, 3]  # the turning rate stays the same
    back = from_subtask(local, alpha, offset)
    torch.testing.assert_close(back[:, :2], state[:, :2], atol=1e-3, rtol=0)
    dtheta = torch.remainder(back[0, 2] - state[0, 2] + math.pi, 2 * math.pi) - math.pi
    assert abs(dtheta.item()) < 1e-4


@pytest.mark.parametrize("rot", range(4))
def test_dynamics_commute_with_the_mapping(rot):
    """Sailing in the subtask frame and mapping back equals sailing in the top-level frame."""
    g = torch.Generator().manual_seed(rot)
    state = TASKS["gate"].sample_start(64, g)
    u = (torch.rand(64, generator=g) - 0.5) * 0.5
    alpha = torch.full((64,), ROTATIONS[rot])
    offset = torch.rand(64, 2, generator=g) * 100
    local = to_subtask(state, alpha, offset)
    for _ in range(20):
        local, state = ship_step(local, u), ship_step(state, u)
    back = from_subtask(local, alpha, offset)
    torch.testing.assert_close(back[:, :2], state[:, :2], atol=1e-2, rtol=0)


def test_rotations_give_eight_directions():
    h = make_hierarchical_ship_learner(TASKS["gate"])
    assert h.num_actions == 8
    dirs = set()
    for a in range(8):
        sub, rot, _ = h.decode(torch.tensor([a]))
        task = SUBTASKS[h.subtask_names[int(sub)]]
        alpha = torch.tensor(ROTATIONS[int(rot)])
        move = torch.tensor(task.target) - torch.tensor(task.start)
        c, s = torch.cos(alpha), torch.sin(alpha)
        world = torch.stack((c * move[0] - s * move[1], s * move[0] + c * move[1]))
        dirs.add(round(math.degrees(math.atan2(world[1], world[0]))) % 360)
    assert dirs == {0, 45, 90, 135, 180, 225, 270, 315}


# -- REINFORCE with the optimal baseline (eqs. 2.25-2.27) --------------------------------------------
@given(
    st.lists(st.tuples(st.floats(-5, 5), st.floats(-100, 100)), min_size=2, max_size=30),
    st.floats(-10, 10),
)
def test_optimal_baseline_minimises_the_second_moment(pairs, delta):
    s = torch.tensor([[p[0]] for p in pairs], dtype=torch.float64)
    r = torch.tensor([p[1] for p in pairs], dtype=torch.float64)
    if (s == 0).all():
        return
    _, b = optimal_baseline_gradient(s, r)

    def moment(base):
        return ((s[:, 0] * (r - base)) ** 2).sum().item()

    assert moment(b[0].item()) <= moment(b[0].item() + delta) + 1e-6 * (1 + moment(b[0].item()))


def test_optimal_baseline_reduces_gradient_variance_on_a_bandit():
    """One-step Gaussian bandit, reward -(a - 2)^2 - 50: the estimate's variance over repeated batches drops."""
    g = torch.Generator().manual_seed(0)
    policy = GaussianLinearPolicy(1, init_std=1.0, learn_std=True)
    index = torch.zeros(200, 1, 1, dtype=torch.long)
    mask = torch.ones(200, 1, dtype=torch.bool)
    plain, based = [], []
    for _ in range(300):
        a = torch.randn(200, 1, generator=g)
        scores = policy.score(index, a, mask)
        ret = -((a[:, 0] - 2.0) ** 2) - 50.0
        plain.append(optimal_baseline_gradient(scores, ret, baseline=False)[0])
        based.append(optimal_baseline_gradient(scores, ret)[0])
    plain, based = torch.stack(plain), torch.stack(based)
    torch.testing.assert_close(
        plain.mean(0), based.mean(0), atol=0.6, rtol=0.1
    )  # both ~ the true gradient
    assert (based.var(0) < 0.2 * plain.var(0)).all()
    # the true gradient: d/dmu E[-(a-2)^2] = 4, d/dsigma = -2 sigma = -2
    torch.testing.assert_close(based.mean(0).float(), torch.tensor([4.0, -2.0]), atol=0.3, rtol=0)


def test_loss_step_is_normalised_gradient_ascent():
    policy = GaussianLinearPolicy(5, init_std=0.7)
    loss = ReinforceOptimalBaselineLoss(policy)
    g = torch.Generator().manual_seed(1)
    idx = torch.randint(5, (16, 7, 2), generator=g)
    td = TensorDict(
        features=idx,
        action=torch.randn(16, 7, 1, generator=g),
        mask=torch.rand(16, 7, generator=g) > 0.3,
        episode_return=torch.randn(16, 1, generator=g).expand(16, 7),
        batch_size=[16, 7],
    )
    est = loss.estimate(td)
    assert est["gradient"].norm().item() == pytest.approx(1.0, rel=1e-5)
    before = torch.cat([policy.weight.detach(), policy.std.detach()[None]])
    opt = torch.optim.SGD(policy.parameters(), lr=0.3)
    loss(td)["loss_reinforce"].backward()
    opt.step()
    after = torch.cat([policy.weight.detach(), policy.std.detach()[None]])
    torch.testing.assert_close(after - before, 0.3 * est["gradient"], atol=1e-6, rtol=0)
    # returns from per-step rewards give the same estimate
    td2 = td.exclude("episode_return")
    td2["next", "reward"] = torch.zeros(16, 7, 1)
    td2["next", "reward"][:, 0] = td["episode_return"][:, :1]
    td2["mask"][:, 0] = True
    td["mask"][:, 0] = True
    torch.testing.assert_close(loss.estimate(td2)["gradient"], loss.estimate(td)["gradient"])


def test_loss_rejects_bad_input():
    with pytest.raises(TypeError, match="GaussianLinearPolicy"):
        ReinforceOptimalBaselineLoss(torch.nn.Linear(2, 1))
    loss = ReinforceOptimalBaselineLoss(GaussianLinearPolicy(3))
    with pytest.raises(ValueError, match="batch size"):
        loss(TensorDict(features=torch.zeros(4, 1, dtype=torch.long), batch_size=[4]))
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(bogus="x")
    with pytest.raises(ValueError, match="min_std"):
        GaussianLinearPolicy(3, init_std=0.01, min_std=0.05)


# -- Q-learning over tiles ---------------------------------------------------------------------------
def test_batched_duplicates_equal_sequential_updates():
    batch = TensorDict(
        features=torch.tensor([[2]] * 3),
        action=torch.tensor([1] * 3),
        next=TensorDict(
            reward=torch.tensor([-1.0] * 3),
            features=torch.tensor([[0]] * 3),
            terminated=torch.tensor([True] * 3),
            batch_size=[3],
        ),
        batch_size=[3],
    )
    q_batch, q_seq = TileQLearning(4, 2, lr=0.3), TileQLearning(4, 2, lr=0.3)
    q_batch(batch)
    for i in range(3):
        q_seq(batch[i : i + 1])
    torch.testing.assert_close(q_batch.table, q_seq.table)


def test_q_learning_solves_a_chain():
    """States 0 -> 1 -> 2 (goal); action 1 moves right (reward -1), action 0 stays (reward -1)."""
    q = TileQLearning(
        3, 2, lr=0.5, gamma=1.0, epsilon=1.0, generator=torch.Generator().manual_seed(0)
    )
    for _ in range(200):
        s = torch.randint(2, (8, 1), generator=q.generator)
        a = q.act(s)
        s2 = torch.where(a[:, None] == 1, s + 1, s)
        q(
            TensorDict(
                features=s,
                action=a,
                next=TensorDict(
                    reward=-torch.ones(8),
                    features=s2,
                    terminated=(s2 == 2).squeeze(-1),
                    batch_size=[8],
                ),
                batch_size=[8],
            )
        )
    assert q.act(torch.tensor([[0], [1]]), epsilon=0.0).tolist() == [1, 1]
    torch.testing.assert_close(
        q.values(torch.tensor([[0]]))[0, 1], torch.tensor(-2.0), atol=0.05, rtol=0
    )


def test_epsilon_greedy_frequencies():
    q = TileQLearning(1, 4, epsilon=0.2, generator=torch.Generator().manual_seed(0))
    q.table[0, 2] = 1.0
    a = q.act(torch.zeros(20000, 1, dtype=torch.long))
    assert (a == 2).float().mean().item() == pytest.approx(0.8 + 0.2 / 4, abs=0.01)
    with pytest.raises(ValueError, match="epsilon"):
        TileQLearning(1, 4, epsilon=1.5)


# -- stepping the env: rollout_episodes and TopLevelFrame ------------------------------------
def test_rollout_steps_only_the_ships_still_sailing():
    env = ShipSteeringEnv(task=ShipTask(goal="gate", max_steps=40))
    seen = []

    def straight(td):
        seen.append(td.shape[0])
        return td.set("action", torch.zeros(*td.shape, 1))

    # heading south from y = 0.5, 2.5, 4.5 and 500: out of the field after 1, 5, 8 steps; the last
    # one is truncated
    start = torch.tensor([[500.0, y, math.pi, 0.0] for y in (0.5, 2.5, 4.5, 500.0)])
    episodes = rollout_episodes(
        env,
        straight,
        env.reset(TensorDict(observation=start, batch_size=[4]), set_state=True),
        max_steps=40,
        keys=[("next", "terminated"), ("next", "step_count")],
    )
    lengths = episodes["mask"].sum(-1).tolist()
    assert lengths == [1, 5, 8, 40] and episodes.shape == (4, 40)
    assert seen == [4] + [3] * 4 + [2] * 3 + [1] * 32  # the ships that ended are not stepped again
    assert episodes["next", "terminated"].squeeze(-1).sum(-1).tolist() == [1, 1, 1, 0]
    steps = episodes["next", "step_count"].squeeze(-1)
    assert torch.equal(
        steps[episodes["mask"]], torch.cat([torch.arange(1, n + 1) for n in lengths])
    )
    assert (steps[~episodes["mask"]] == 0).all()
    with pytest.raises(ValueError, match="batch size"):
        rollout_episodes(env, straight, env.reset(), max_steps=3)


def sail_straight(env, observation, *, offset, max_steps, keys):
    """One call of a ship that never turns, from the local ``observation``, in an unrotated
    subtask frame shifted by ``offset`` from the top-level one."""
    call = TensorDict(
        observation=torch.tensor([observation]),
        rotation=torch.zeros(1, 1),
        offset=torch.tensor([offset]),
        batch_size=[1],
    )
    return rollout_episodes(
        env,
        lambda td: td.set("action", torch.zeros(1, 1)),
        env.reset(call, set_state=True),
        max_steps=max_steps,
        keys=keys,
    )


def test_top_level_frame_ends_the_call_and_pays_the_steps_left():
    """Leaving the top-level field ends a call early and repeats its last reward (eq. 4.11); the
    gate task's goal only ends it with stop_on_success."""
    base = ShipSteeringEnv(task="horizontal", max_steps=50, reward_scale=1 / 150**2)
    world = TASKS["gate"]
    for stop in (True, False):
        env = TransformedEnv(base, TopLevelFrame(world, max_steps=50, stop_on_success=stop))
        check_env_specs(env)
        # local (40, 75) is world (40, 75) + (0, -72): 3 m above the world's edge, heading south
        episodes = sail_straight(
            env, [40.0, 75.0, math.pi, 0.0], offset=[0.0, -72.0], max_steps=50,
            keys=[("next", "reward"), ("next", "out_of_world"), ("next", "observation")],
        )
        assert episodes["mask"].sum().item() == 6  # 3.6 m south after 6 steps of 0.6 m
        assert episodes["next", "out_of_world"][0, 5].item()
        local_y = episodes["next", "observation"][0, :6, 1]
        d2 = (local_y - 75.0) ** 2 + 60.0**2  # distance to the subtarget (100, 75)
        expected = -(d2.sum() + d2[-1] * (50 - 6)) / 150**2
        torch.testing.assert_close(
            episodes["next", "reward"][0, :6].sum(), expected, rtol=1e-5, atol=0
        )
    # crossing the gate: the region-style stop ends the call, the gate-style one sails on
    for stop, length in ((True, 1), (False, 10)):
        env = TransformedEnv(
            ShipSteeringEnv(task="horizontal", max_steps=10),
            TopLevelFrame(world, max_steps=10, stop_on_success=stop),
        )
        episodes = sail_straight(
            env, [40.0, 75.0, 0.0, 0.0], offset=[560.0, 524.8], max_steps=10,
            keys=[("next", "top_success")],
        )
        assert episodes["mask"].sum().item() == length
        assert episodes["next", "top_success"][0, 0].item()  # y 599.8 -> 600.4 crosses the gate


@pytest.mark.parametrize("task,stop", [("region", True), ("gate", False)])
def test_a_subtask_call_sails_as_in_the_top_level_frame(task, stop):
    """The call stepped in the subtask's frame, mapped back, equals sailing the same policy in the
    top-level frame (eqs. 4.12-4.14), the subtask's reward, padding and ends recomputed there."""
    h = make_hierarchical_ship_learner(
        task, num_distances=5, low_max_steps=80, generator=torch.Generator().manual_seed(1)
    )
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in h.policies:
            p.weight.normal_(0.0, 0.5, generator=g)
    # ships near the target, so that some reach the top-level goal during the call
    state = TASKS[task].sample_start(64, g)
    state[:32, :2] = torch.tensor([600.0, 600.0]) + (torch.rand(32, 2, generator=g) - 0.5) * 60
    rot, dist = torch.randint(4, (64,), generator=g), torch.randint(5, (64,), generator=g)
    sub = torch.randint(2, (64,), generator=g)  # both subtasks in one call
    new_state, episodes, ended = h.call_subtasks(state, sub, rot, dist, explore=False)
    coder = h.call_env.transform[-1].coder
    tasks = [SUBTASKS[name] for name in h.subtask_names]
    start = torch.tensor([t.start for t in tasks])[sub]
    target = torch.tensor([t.target for t in tasks])[sub]
    weights = torch.stack([p.weight.detach() for p in h.policies])[sub]  # [64, features]
    alpha = torch.tensor(ROTATIONS)[rot]
    length = (start - target).norm(dim=-1) * (5 - dist).float() / 5
    s_local, offset = subtask_frame(state[:, :2], alpha, start, target, length)
    local = torch.cat((s_local, to_subtask(state, alpha, offset)[:, 2:]), -1)
    xy = state[:, :2].clone()
    ret, hit = torch.zeros(64, dtype=torch.float64), torch.zeros(64, dtype=torch.bool)
    running, steps = torch.ones(64, dtype=torch.bool), torch.zeros(64, dtype=torch.long)
    final = local.clone()
    for t in range(80):
        raw = weights.gather(1, coder(local)).sum(-1)
        nxt = ship_step(local, squash_turn_rate(raw))
        nxt_xy = from_subtask(nxt, alpha, offset)[:, :2]
        top = TASKS[task].success(xy, nxt_xy) & running
        d2 = (nxt[:, :2] - target).square().sum(-1)
        end = (
            (d2 <= 10.0**2) | tasks[0].out_of_bounds(nxt[:, :2]) | TASKS[task].out_of_bounds(nxt_xy)
        )
        end = end | top if stop else end
        ret -= torch.where(running, d2.double() / 150**2 * (1 + end.double() * (80 - t - 1)), 0.0)
        hit |= top
        steps += running.long()
        final = torch.where(running.unsqueeze(-1), nxt, final)
        running &= ~end
        local, xy = nxt, nxt_xy
    assert torch.equal(episodes["mask"].sum(-1), steps)
    assert torch.equal(ended["top_success"], hit) and hit.any()
    assert ended["reached"].any() and ended["out_of_world"].any()
    returns = episodes["episode_return"][:, 0].double()
    torch.testing.assert_close(returns, ret, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(new_state, from_subtask(final, alpha, offset), rtol=0, atol=1e-3)


def test_subtask_policies_act_with_each_ships_subtask():
    policies = [GaussianLinearPolicy(4, init_std=0.5, learn_std=False) for _ in range(2)]
    with torch.no_grad():
        policies[0].weight[:] = torch.tensor([1.0, 2.0, 3.0, 4.0])
        policies[1].weight[:] = -10.0
        policies[1].std.fill_(2.0)
    acting = SubtaskPolicies(policies, generator=torch.Generator().manual_seed(0))
    td = TensorDict(
        features=torch.tensor([[0, 3]] * 2000),
        subtask=torch.tensor([[0], [1]] * 1000),
        batch_size=[2000],
    )
    out = acting(td.clone())
    assert out["loc"][:2].squeeze(-1).tolist() == [5.0, -20.0]
    assert out["scale"][:2].squeeze(-1).tolist() == [0.5, 2.0]
    noise = (out["action"] - out["loc"]).squeeze(-1)
    assert noise[0::2].std().item() == pytest.approx(0.5, rel=0.1)
    assert noise[1::2].std().item() == pytest.approx(2.0, rel=0.1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(acting(td.clone())["action"], out["loc"])
    with pytest.raises(ValueError, match="same tiles"):
        SubtaskPolicies([GaussianLinearPolicy(4), GaussianLinearPolicy(5)])


def test_flat_rollout_episodes_hold_the_env_returns():
    flat = make_flat_ship_learner(
        ShipTask(goal="region", max_steps=300), generator=torch.Generator().manual_seed(0)
    )
    episodes, stats = flat.rollout(16)
    mask = episodes["mask"]
    assert episodes.shape[0] == 16 and mask[:, 0].all()
    assert stats["steps"] == mask.sum().item()
    assert (episodes["episode_return"] < 0).all()
    # deterministic episodes use the mean: the stored action is the stored loc
    episodes, _ = flat.rollout(4, deterministic=True)
    assert torch.equal(episodes["action"][episodes["mask"]], episodes["loc"][episodes["mask"]])


# -- the learners ------------------------------------------------------------------------------------
def test_hierarchical_run_is_deterministic_and_counts_calls():
    def run(seed):
        h = make_hierarchical_ship_learner(
            "gate",
            low_batch=20,
            low_max_steps=60,
            max_calls=3,
            generator=torch.Generator().manual_seed(seed),
        )
        return [h.run(40) for _ in range(2)], h

    (a, ha), (b, _), (c, _) = run(0), run(0), run(1)
    assert a == b and a != c
    assert all(s["calls"] <= 3 for s in a)
    assert ha.low_updates[0] + ha.low_updates[1] > 0 and ha.q.table.abs().sum() > 0


def test_state_dict_round_trip_continues_identically():
    def make():
        return make_hierarchical_ship_learner(
            "region",
            num_distances=5,
            low_batch=30,
            low_max_steps=50,
            max_calls=2,
            generator=torch.Generator().manual_seed(3),
        )

    h1 = make()
    h1.run(25)
    state, gen = h1.state_dict(), h1.generator.get_state()
    expected = h1.run(25)
    h2 = make()
    h2.load_state_dict(state)
    h2.generator.set_state(gen)
    assert h2.run(25) == expected


def test_low_level_reinforce_learns_the_horizontal_subtask():
    """The fast learning test: REINFORCE on the horizontal subtask (200-step episodes) improves its return."""
    task = dataclasses.replace(TASKS["horizontal"], max_steps=200)
    learner = make_flat_ship_learner(
        task,
        tiles=(5, 5, 10, 5),
        num_tilings=3,
        lr=4.0,
        lr_decay=1.0,
        generator=torch.Generator().manual_seed(0),
    )
    returns = [learner.run(100)["return_mean"] for _ in range(20)]
    assert sum(returns[-4:]) / 4 > sum(returns[:3]) / 3 + 8.0, returns


@pytest.mark.slow
def test_hierarchical_gate_learns():
    h = make_hierarchical_ship_learner("gate", generator=torch.Generator().manual_seed(0))
    success = [h.run(1000)["success"] for _ in range(10)]
    assert max(success[-3:]) > 0.6, success


def test_learners_reject_bad_input():
    with pytest.raises(TypeError, match="ShipTask"):
        make_hierarchical_ship_learner(3)
    with pytest.raises(ValueError, match="task must be one of"):
        make_flat_ship_learner("lake")
    with pytest.raises(ValueError, match="subtasks"):
        make_hierarchical_ship_learner("gate", subtasks=("zigzag",))
    with pytest.raises(ValueError, match="num_distances"):
        make_hierarchical_ship_learner("gate", num_distances=0)
    with pytest.raises(ValueError, match="lr"):
        make_flat_ship_learner(ShipTask(), lr=0.0)
