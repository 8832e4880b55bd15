"""PointNavEnv: specs, dynamics, walls, success, truncation, seeding, partial reset, bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_hrl.envs import U_MAZE, PointNavEnv, maze_walls


@pytest.mark.parametrize("batch_size", [(), (3,), (2, 2)])
@pytest.mark.parametrize("maze", [None, "u"])
def test_specs(batch_size, maze):
    check_env_specs(PointNavEnv(batch_size=batch_size, maze=maze))


def step(env, action):
    td = TensorDict(action=torch.as_tensor(action, dtype=torch.float32), batch_size=env.batch_size)
    return env.step(td)["next"]


def test_moves_by_max_speed_times_action_and_rewards_minus_distance():
    env = PointNavEnv(start_noise=0.0, target=(3.0, 4.0), max_speed=0.5)
    env.reset()
    out = step(env, [1.0, -1.0])
    assert out["observation"].tolist() == [0.5, -0.5]
    expected = -torch.tensor([3.0 - 0.5, 4.0 + 0.5]).norm()
    assert torch.isclose(out["reward"], expected).all()
    out = step(env, [5.0, 0.0])  # actions are clipped to [-1, 1]
    assert out["observation"].tolist() == [1.0, -0.5]


def test_arena_bounds_clip_the_position():
    env = PointNavEnv(start_noise=0.0, arena=1.0, max_speed=0.75)
    env.reset()
    step(env, [1.0, 1.0])
    out = step(env, [1.0, 1.0])
    assert out["observation"].tolist() == [1.0, 1.0]


def test_walls_block_and_slide():
    # U-maze with cells of 4: the start cell spans [-2, 2]^2 and is walled at y < -2 and x < -2;
    # the cell below the start (y in [2, 6]) is a wall too.
    env = PointNavEnv(maze="u", cell=4.0, start_noise=0.0, max_speed=1.0)
    env.reset()
    for _ in range(5):
        out = step(env, [0.0, 1.0])  # push into the wall below the start
    assert out["observation"][1] <= 2.0
    out = step(env, [1.0, 1.0])  # blocked in y, still slides in x
    assert out["observation"][0] == 1.0


def test_maze_layout_geometry():
    walls = maze_walls(U_MAZE, 8.0)
    assert walls.shape == (5 * 5 - 7, 4)
    assert walls[:, 0].min() == -12.0 and walls[:, 2].max() == 28.0
    with pytest.raises(ValueError, match="exactly one start"):
        maze_walls([[1, 0], [0, 1]], 1.0)


def test_success_and_truncation():
    env = PointNavEnv(start_noise=0.0, target=(0.5, 0.0), max_steps=3, success_radius=0.6)
    td = env.reset()
    assert td["success"].item()  # the start is within 0.6 of the target
    out = step(env, [-1.0, 0.0])
    assert not out["success"].item() and not out["done"].item()
    step(env, [0.0, 0.0])
    out = step(env, [0.0, 0.0])
    assert out["done"].item() and out["truncated"].item() and not out["terminated"].item()


def test_random_targets_in_box_and_fixed_targets():
    env = PointNavEnv(batch_size=[256], target_low=(1.0, -2.0), target_high=(3.0, 2.0))
    t = env.reset()["target"]
    assert (t[:, 0] >= 1).all() and (t[:, 0] <= 3).all() and (t[:, 1].abs() <= 2).all()
    assert t.std(0).min() > 0.3
    fixed = PointNavEnv(batch_size=[4], target=(8.0, 8.0)).reset()["target"]
    assert (fixed == 8.0).all()


def test_same_seed_same_episode():
    def episode(seed):
        env = PointNavEnv(batch_size=[3])
        env.set_seed(seed)
        torch.manual_seed(0)
        return env.rollout(10, break_when_any_done=False)

    a, b, c = episode(1), episode(1), episode(2)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert not torch.equal(a["observation"][:, 0], c["observation"][:, 0])


def test_partial_reset_only_touches_masked_envs():
    env = PointNavEnv(batch_size=[3], start_noise=0.0)
    env.reset()
    current = step(env, [[1.0, 0.0]] * 3).exclude("done", "terminated", "truncated", "reward")
    current["_reset"] = torch.tensor([[True], [False], [True]])
    td = env.reset(current)
    assert td["observation"][:, 0].tolist() == [0.0, 0.5, 0.0]
    assert step(env, [[0.0, 0.0]] * 3)["observation"][:, 0].tolist() == [0.0, 0.5, 0.0]


def test_speed_thousands_of_steps_per_second_batched():
    import time

    env = PointNavEnv(batch_size=[64])
    env.rollout(5, break_when_any_done=False)
    t0 = time.perf_counter()
    env.rollout(100, break_when_any_done=False)
    assert 64 * 100 / (time.perf_counter() - t0) > 2_000


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_steps=0), "max_steps"),
        (dict(max_speed=0.0), "max_speed"),
        (dict(success_radius=-1.0), "success_radius"),
        (dict(target=(1.0, 2.0, 3.0)), "target must hold 2"),
        (dict(target_low=(1.0, 1.0), target_high=(0.0, 0.0)), "target_low"),
        (dict(maze="zigzag"), "maze must be"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PointNavEnv(**kwargs)
