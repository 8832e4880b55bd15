"""HIRO's Ant tasks: model facts, task facts, success, truncation, blocks, chasm, gather, seeding,
gymnasium's checker and TorchRL's spec check."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from torchrl_hrl.envs import (
    ANT_ENV_IDS,
    AntFallEnv,
    AntGatherEnv,
    AntMazeEnv,
    AntPushEnv,
    plot_task,
    register_ant_envs,
)
from torchrl_hrl.envs.ant_gather import sensor_readings

MAZE_CLASSES = [AntMazeEnv, AntPushEnv, AntFallEnv]
ALL_CLASSES = [*MAZE_CLASSES, AntGatherEnv]
IDS = list(ANT_ENV_IDS)
ZERO = np.zeros(8, dtype=np.float32)


def ant_obs(obs):
    return obs["observation"]


def place_torso(env, xyz, yaw=0.0):
    """Put the torso at ``xyz`` with heading ``yaw``, at rest (joints as they are)."""
    qpos = env.data.qpos.copy()
    qpos[:3] = xyz
    qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    env.set_state(qpos, np.zeros(env.model.nv))


def body_id(env, name):
    return mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, name)


def push_torso(env, force, steps):
    """Step with zero controls while an external force pushes the torso."""
    tid = body_id(env, "torso")
    for _ in range(steps):
        env.data.xfrc_applied[tid, :3] = force
        env.step(ZERO)
    env.data.xfrc_applied[:] = 0


# -- model facts ------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", ALL_CLASSES)
def test_model_facts_and_spaces(cls):
    env = cls()
    m = env.model
    assert env.dt == pytest.approx(0.1) and m.opt.timestep == pytest.approx(0.02) and env.frame_skip == 5
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.nu == 8
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.tile([-30.0, 30.0], (8, 1)))
    np.testing.assert_array_equal(m.actuator_gear[:, 0], np.ones(8))
    assert (m.actuator_ctrllimited == 1).all()
    # Motors drive the 8 hinges, in qpos order: action[k] -> qpos[7 + k].
    joints = m.actuator_trnid[:, 0]
    assert (m.jnt_type[joints] == mujoco.mjtJoint.mjJNT_HINGE).all()
    np.testing.assert_array_equal(m.jnt_qposadr[joints], np.arange(7, 15))
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_array_equal(env.action_space.low, -30.0)
    np.testing.assert_array_equal(env.action_space.high, 30.0)
    obs, _ = env.reset(seed=0)
    assert isinstance(env.observation_space, gym.spaces.Dict)
    assert obs["observation"].dtype == np.float32
    if cls is AntGatherEnv:
        assert list(env.observation_space) == ["observation"]
        assert env.observation_space["observation"].shape == (50,) and obs["observation"].shape == (50,)
    else:
        assert env.observation_space["observation"].shape == (30,)
        assert env.observation_space["target"].shape == (len(cls.GOAL_DIMS),)
        assert obs["observation"].shape == (30,) and obs["target"].shape == (len(cls.GOAL_DIMS),)
        assert obs["observation"].dtype == np.float32
    # qpos[:15] ++ qvel[:14] ++ 0.001 t.
    obs, *_ = env.step(ZERO)
    obs, *_ = env.step(ZERO)
    o = ant_obs(obs)
    np.testing.assert_allclose(o[:15], env.data.qpos[:15], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(o[15:29], env.data.qvel[:14], rtol=1e-6, atol=1e-5)
    assert o[29] == pytest.approx(0.002)


@pytest.mark.parametrize("cls", ALL_CLASSES)
def test_contact_softness_is_hiros(cls):
    """HIRO's ant.xml sets solref ".02 1" and solimp ".8 .8 .01" on every geom."""
    m = cls().model
    np.testing.assert_allclose(m.geom_solimp[:, :3], np.tile([0.8, 0.8, 0.01], (m.ngeom, 1)))
    np.testing.assert_allclose(m.geom_solref, np.tile([0.02, 1.0], (m.ngeom, 1)))

def test_ant_does_not_collide_with_itself_and_walls_do_not_collide_with_each_other():
    env = AntPushEnv()
    m = env.model
    ant = [g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == body_id(env, "torso")]
    assert len(ant) == 13  # torso + 4 x (hip, thigh, foot)

    def collide(a, b):
        return bool(m.geom_contype[a] & m.geom_conaffinity[b] or m.geom_contype[b] & m.geom_conaffinity[a])

    assert not any(collide(a, b) for a in ant for b in ant)
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    block = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "block_mxy_0_geom")
    wall = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wall_0_geom")
    assert collide(ant[0], floor) and collide(ant[0], wall) and collide(ant[0], block)
    assert collide(block, wall) and not collide(block, floor)


@pytest.mark.parametrize("cls", ALL_CLASSES)
def test_start_position_and_reset_noise(cls):
    env = cls()
    z0 = 4.75 if cls is AntFallEnv else 0.75
    starts, vels = [], []
    for seed in range(20):
        env.reset(seed=seed)
        starts.append(env.data.qpos[:15].copy())
        vels.append(env.data.qvel[:14].copy())
    starts, vels = np.array(starts), np.array(vels)
    assert np.abs(starts[:, :2]).max() <= 0.1 and np.abs(starts[:, 2] - z0).max() <= 0.1
    deviation = starts - env.model.qpos0[:15]
    assert np.abs(deviation).max() <= 0.1 and deviation.std() > 0.04  # U(-0.1, 0.1): std 0.058
    assert 0.07 < vels.std() < 0.13  # N(0, 0.1)


# -- task facts -------------------------------------------------------------------------------
def test_task_facts():
    assert AntMazeEnv.EVAL_TARGETS == [(16.0, 0.0), (16.0, 16.0), (0.0, 16.0)]
    assert (AntMazeEnv.TRAIN_TARGET_LOW, AntMazeEnv.TRAIN_TARGET_HIGH) == ((-4, -4), (20, 20))
    assert AntPushEnv.EVAL_TARGETS == [(0.0, 19.0)]
    assert (AntPushEnv.TRAIN_TARGET_LOW, AntPushEnv.TRAIN_TARGET_HIGH) == ((-16, -4), (16, 20))
    assert AntFallEnv.EVAL_TARGETS == [(0.0, 27.0, 4.5)]
    assert (AntFallEnv.TRAIN_TARGET_LOW, AntFallEnv.TRAIN_TARGET_HIGH) == ((-4, -4, 0), (12, 28, 5))
    assert AntMazeEnv.GOAL_DIMS == AntPushEnv.GOAL_DIMS == (0, 1) and AntFallEnv.GOAL_DIMS == (0, 1, 2)
    assert all(c.SUCCESS_RADIUS == 5.0 for c in MAZE_CLASSES)
    assert AntGatherEnv.EVAL_TARGETS == [] and AntGatherEnv.GOAL_DIMS == (0, 1)  # no goal


def test_maze_geometry():
    maze = AntMazeEnv()
    assert maze.walls.shape == (18, 4) and len(maze.chasm) == 0 and len(maze.blocks) == 0
    # The U: free cells (0,0) (8,0) (16,0) (16,8) (16,16) (8,16) (0,16); (0,8) and (8,8) are walls.
    centers = (maze.walls[:, :2] + maze.walls[:, 2:]) / 2
    for free in [(0, 0), (8, 0), (16, 0), (16, 8), (16, 16), (8, 16), (0, 16)]:
        assert not (np.abs(centers - free).sum(1) == 0).any()
    for wall in [(0, 8), (8, 8), (-8, 0), (0, -8), (24, 8)]:
        assert (np.abs(centers - wall).sum(1) == 0).any()
    wall_geom = mujoco.mj_name2id(maze.model, mujoco.mjtObj.mjOBJ_GEOM, "wall_0_geom")
    assert maze.model.geom_size[wall_geom, 2] * 2 == pytest.approx(4.0)  # 0.5 x 8 high

    push = AntPushEnv()
    np.testing.assert_allclose(push.block_positions[0, :2], (0.0, 8.0))
    fall = AntFallEnv()
    np.testing.assert_allclose(fall.block_positions[0], (8.0, 8.0, 6.0))
    np.testing.assert_allclose(fall.chasm, [[-4, 12, 4, 20], [4, 12, 12, 20]])
    assert fall.elevation == 4.0


def test_training_and_fixed_targets():
    env = AntPushEnv()
    targets = np.array([env.reset(seed=s)[0]["target"] for s in range(200)])
    assert (targets >= (-16, -4)).all() and (targets <= (16, 20)).all()
    assert targets.std(0).min() > 5.0
    fall = AntFallEnv()
    t3 = np.array([fall.reset(seed=s)[0]["target"] for s in range(200)])
    assert (t3 >= (-4, -4, 0)).all() and (t3 <= (12, 28, 5)).all() and t3[:, 2].std() > 1.0
    fixed = AntMazeEnv(target=(0.0, 16.0))
    for s in range(3):
        np.testing.assert_array_equal(fixed.reset(seed=s)[0]["target"], (0.0, 16.0))
    obs, _ = fixed.reset(options={"target": (16.0, 0.0)})
    np.testing.assert_array_equal(obs["target"], (16.0, 0.0))


@pytest.mark.parametrize("cls", MAZE_CLASSES)
def test_success_at_the_final_step_and_reward(cls):
    here = (0.0, 0.0, 4.6)[: len(cls.GOAL_DIMS)]
    far = cls.EVAL_TARGETS[-1]
    for target, expected in ((here, True), (far, False)):
        env = cls(target=target, max_episode_steps=5)
        obs, _ = env.reset(seed=1)
        truncated = False
        while not truncated:
            obs, reward, terminated, truncated, info = env.step(ZERO)
        distance = np.linalg.norm(obs["observation"][list(cls.GOAL_DIMS)] - np.asarray(target))
        assert info["distance"] == pytest.approx(distance, abs=1e-4)
        assert reward == pytest.approx(-distance, abs=1e-4)
        assert isinstance(info["success"], np.bool_) and bool(info["success"]) is expected
        assert bool(cls.success(obs["observation"], obs["target"])) is expected
    # Batched, numpy and torch.
    obs = np.zeros((2, 30))
    obs[1, :2] = (3.0, 4.0)  # distance exactly 5: not a success
    np.testing.assert_array_equal(cls.success(obs, here[:2] + (0.0,) * (len(here) - 2)), [True, False])
    np.testing.assert_array_equal(
        cls.success(torch.as_tensor(obs), torch.zeros(len(here))).numpy(), [True, False]
    )


@pytest.mark.parametrize("env_id", IDS)
def test_registered_ids_truncate_at_500_and_never_terminate(env_id):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == 500
    env.reset(seed=0)
    for t in range(1, 501):
        obs, _, terminated, truncated, _ = env.step(ZERO)
        assert not terminated
        assert truncated == (t == 500)
    assert ant_obs(obs)[29] == pytest.approx(0.5)
    short = gym.make(env_id, max_episode_steps=3)  # the TimeLimit, not the env, truncates
    short.reset(seed=0)
    assert [short.step(ZERO)[3] for _ in range(3)] == [False, False, True]


def test_direct_construction_truncates_at_500():
    env = AntMazeEnv()
    assert env.max_episode_steps == 500
    env.reset(seed=0)
    flags = [env.step(ZERO)[2:4] for _ in range(500)]
    assert not any(term for term, _ in flags)
    assert [trunc for _, trunc in flags].index(True) == 499


# -- movable blocks and the chasm ---------------------------------------------------------------
def block_joint_axes(env, body):
    m = env.model
    joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == body]
    assert all(m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE for j in joints)
    return sorted(tuple(m.jnt_axis[j]) for j in joints)


def block_moved_by_the_ant(env, torso_xyz, force, steps):
    """How far the first movable block moves while, from a reset with the torso put at
    ``torso_xyz``, the torso is pushed with ``force`` for ``steps`` steps."""
    env.reset(seed=0)
    place_torso(env, torso_xyz)
    before = env.block_positions[0].copy()
    push_torso(env, force, steps)
    return env.block_positions[0] - before


def push_block(env, block, force, steps):
    """Step with zero controls while ``force`` pushes the block itself; its centre afterwards."""
    env.data.xfrc_applied[block] = (*force, 0.0, 0.0, 0.0)
    for _ in range(steps):
        env.step(ZERO)
    env.data.xfrc_applied[:] = 0
    env.set_state()  # mj_forward: xpos of the current qpos
    return env.data.xpos[block]


def test_push_block_moves_in_xy_not_z():
    env = AntPushEnv()
    block = body_id(env, "block_mxy_0")
    assert block_joint_axes(env, block) == [(0, 1, 0), (1, 0, 0)]
    # The ant pushed into the block's lower face moves it up (+y).
    moved = block_moved_by_the_ant(env, (0.0, 2.6, 0.7), (0.0, 10.0, 0.0), 20)
    assert moved[1] > 1.0 and abs(moved[0]) < 0.3
    # Pushed from the left cell, it moves right (+x).
    moved = block_moved_by_the_ant(env, (-6.6, 8.0, 0.7), (10.0, 0.0, 0.0), 20)
    assert moved[0] > 1.0 and abs(moved[1]) < 0.3
    # A strong upward force on the block itself does not lift it.
    env.reset(seed=0)
    z0 = env.data.xpos[block, 2]
    assert push_block(env, block, (0.0, 0.0, 100.0), 5)[2] == pytest.approx(z0, abs=1e-9)


def test_fall_block_moves_in_yz_not_x_and_bridges_the_chasm():
    env = AntFallEnv()
    block = body_id(env, "block_myz_0")
    assert block_joint_axes(env, block) == [(0, 0, 1), (0, 1, 0)]
    moved = block_moved_by_the_ant(env, (8.0, 2.6, 4.7), (0.0, 10.0, 0.0), 20)
    assert moved[1] > 1.5 and moved[0] == pytest.approx(0.0, abs=1e-9)
    assert abs(moved[2]) < 0.1  # still on the platform
    # A sideways force on the block itself does not move it in x.
    assert push_block(env, block, (100.0, 0.0, 0.0), 1)[0] == pytest.approx(8.0, abs=1e-9)
    # Pushed on, it reaches the chasm cell, falls in (top flush with the platform) ...
    push_torso(env, (0.0, 10.0, 0.0), 100)
    y, z = env.block_positions[0, 1:]
    assert y == pytest.approx(16.0, abs=0.1) and z == pytest.approx(2.0, abs=0.1)
    # ... and the ant crosses on it to the far side, staying on the platform.
    push_torso(env, (0.0, 10.0, 0.0), 30)
    assert env.torso_position[1] > 20.0 and env.torso_position[2] > 4.0


def test_ant_over_the_chasm_falls():
    env = AntFallEnv()
    env.reset(seed=0)
    place_torso(env, (0.0, 16.0, 4.75))
    for _ in range(20):
        env.step(ZERO)
    assert env.torso_position[2] < 1.5  # on the ground plane, 4 below the platform
    env.reset(seed=0)  # control: on the platform it stays up
    for _ in range(20):
        env.step(ZERO)
    assert env.torso_position[2] > 4.2


# -- AntGather ------------------------------------------------------------------------------
def test_gather_objects_layout_and_seeding():
    env = AntGatherEnv()
    env.reset(seed=3)
    assert env.apples.shape == (8, 2) and env.bombs.shape == (8, 2)
    objects = np.concatenate([env.apples, env.bombs])
    assert np.abs(objects).max() <= 6.0
    assert np.linalg.norm(objects, axis=1).min() >= 2.0
    gaps = np.linalg.norm(objects[:, None] - objects[None], axis=-1) + 100 * np.eye(16)
    assert gaps.min() >= 2.0
    apples = env.apples.copy()
    env.reset(seed=3)
    np.testing.assert_array_equal(env.apples, apples)
    env.reset(seed=4)
    assert not np.allclose(env.apples, apples)


def test_gather_collects_apples_and_bombs():
    env = AntGatherEnv()
    env.reset(seed=0)
    env.set_objects(apples=[[3.0, 0.0], [0.0, 5.0]], bombs=[[-3.0, 0.0]])
    _, reward, *_ = env.step(ZERO)
    assert reward == 0.0
    place_torso(env, (3.0, 0.2, 0.7))
    _, reward, _, _, info = env.step(ZERO)
    assert reward == 1.0 and info == {"apples": 1, "bombs": 0}
    np.testing.assert_array_equal(env.apples, [[0.0, 5.0]])  # collected: gone
    _, reward, *_ = env.step(ZERO)
    assert reward == 0.0  # not collected twice
    place_torso(env, (-3.0, -0.3, 0.7))
    _, reward, _, _, info = env.step(ZERO)
    assert reward == -1.0 and info == {"apples": 1, "bombs": 1} and len(env.bombs) == 0


def test_gather_sensor_bins():
    env = AntGatherEnv()
    env.reset(seed=0)
    yaw = 0.3
    place_torso(env, (1.0, -1.0, 0.7), yaw=yaw)
    assert env.heading == pytest.approx(yaw)

    def at(bearing, dist):
        return (1.0 + dist * math.cos(yaw + bearing), -1.0 + dist * math.sin(yaw + bearing))

    # Apple at +0.5 rad (left of the heading), 3 away -> bin floor((0.5 + pi/2) / (pi/10)) = 6.
    # Bomb at -1.2 rad, 1.5 away -> bin 1; a farther bomb in the same bin does not count; one
    # behind the ant and one out of range are not seen.
    env.set_objects(apples=[at(0.5, 3.0)],
                    bombs=[at(-1.2, 1.5), at(-1.15, 4.0), at(math.pi, 2.0), at(0.0, 6.5)])
    readings = env.readings()
    expected_apples = np.zeros(10)
    expected_apples[6] = 1 - 3.0 / 6
    expected_bombs = np.zeros(10)
    expected_bombs[1] = 1 - 1.5 / 6
    np.testing.assert_allclose(readings, np.concatenate([expected_apples, expected_bombs]), atol=1e-9)
    obs, *_ = env.step(ZERO)  # the observation carries the bins after the 30 Ant numbers
    obs = obs["observation"]
    np.testing.assert_allclose(obs[30:], env.readings(), atol=1e-6)
    assert obs[36] > 0.4 and obs[41] > 0.6


def test_sensor_readings_edges():
    assert sensor_readings((0, 0), 0.0, np.zeros((0, 2))).tolist() == [0.0] * 10
    # Right at the span's edges (bearing -pi/2 and +pi/2): first and last bin.
    r = sensor_readings((0, 0), 0.0, [(0.0, -3.0), (0.0, 3.0)])
    assert r[0] == pytest.approx(0.5) and r[9] == pytest.approx(0.5) and r[1:9].sum() == 0
    # Bearings wrap around: heading pi, object at (-2, 0) straight ahead (bins 4/5 boundary -> 5).
    r = sensor_readings((0, 0), math.pi, [(-2.0, 1e-9)])
    assert r.argmax() in (4, 5) and r.max() == pytest.approx(1 - 2 / 6)


# -- seeding, checkers, TorchRL ---------------------------------------------------------------
@pytest.mark.parametrize("cls", ALL_CLASSES)
def test_seeded_reset_is_deterministic(cls):
    def episode(seed):
        env = cls()
        obs, _ = env.reset(seed=seed)
        first = ant_obs(obs).copy()
        rng = np.random.default_rng(0)
        for _ in range(10):
            obs, *_ = env.step(rng.uniform(-30, 30, 8))
        extra = env.apples if cls is AntGatherEnv else obs["target"]  # random parts of the task
        return first, ant_obs(obs).copy(), np.array(extra)

    a, b, c = episode(7), episode(7), episode(8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[2], c[2])


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advisory: ±30 actions, infinite observation bounds
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_torchrl_gym_env_specs(env_id):
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(env_id)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape[-1] == (50 if "Gather" in env_id else 30)
    if "Gather" not in env_id:
        assert td["target"].shape[-1] == (3 if "Fall" in env_id else 2)


def test_torchrl_reads_success_from_info():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("torchrl_hrl/AntMaze-v0", target=(0.0, 0.0))
    env.auto_register_info_dict()
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "success"].dtype == torch.bool and td["next", "success"].all()
    assert (td["next", "distance"] < 1.0).all()
    far = GymEnv("torchrl_hrl/AntMaze-v0", target=(0.0, 16.0))
    far.auto_register_info_dict()
    assert not far.rollout(2)["next", "success"].any()


def test_registration_is_idempotent():
    register_ant_envs()
    register_ant_envs()
    assert all(env_id in gym.registry for env_id in IDS)


def test_bad_arguments_fail_early():
    with pytest.raises(ValueError, match="target must hold 2"):
        AntMazeEnv(target=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="target must hold 3"):
        AntFallEnv(target=(1.0, 2.0))
    with pytest.raises(ValueError, match="max_episode_steps"):
        AntPushEnv(max_episode_steps=0)
    with pytest.raises(ValueError, match="render_mode"):
        AntGatherEnv(render_mode="human")
    with pytest.raises(ValueError, match="min_separation"):
        AntGatherEnv(n_apples=40, n_bombs=40).reset(seed=0)


def test_plot_task_writes_pngs(tmp_path):
    for cls in (AntFallEnv, AntGatherEnv):
        env = cls()
        env.reset(seed=0)
        positions = [env.torso_position]
        for _ in range(5):
            env.step(env.action_space.sample())
            positions.append(env.torso_position)
        path = tmp_path / f"{cls.__name__}.png"
        plot_task(env, path, np.array(positions), subgoals=np.array(positions[::2]) + 1.0)
        assert path.stat().st_size > 10_000
