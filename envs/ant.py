"""HIRO's Ant on today's MuJoCo: the MJCF builder and the shared gymnasium base env.

The Ant of HIRO (Nachum et al., 2018, "Data-Efficient Hierarchical Reinforcement Learning",
https://arxiv.org/abs/1805.08296) is rllab's Ant: a spherical torso on a free joint and four
two-segment legs, each with a hip (rotation about the torso's z axis) and an ankle hinge, driven
by 8 torque motors with ``ctrlrange`` ±30 and gear 1, simulated with RK4 at ``timestep`` 0.02 and
``frame_skip`` 5 (control dt 0.1 s). The observation is ``qpos[:15] ++ qvel[:14] ++ [0.001 * t]``
(30 numbers, t = steps taken in the episode), x and y of the torso included.

The model is generated here as an XML string (:func:`ant_mjcf`) and loaded with
``mujoco.MjModel.from_xml_string``: no file is read or written at run time.

Contacts are kept lean with contype/conaffinity bits (a pair collides when
``contype_a & conaffinity_b or contype_b & conaffinity_a``):

============  =======  ===========  ================================================
geom          contype  conaffinity  collides with
============  =======  ===========  ================================================
ant           1        0            floor, walls, blocks (never with itself)
floor plane   0        1            ant
walls         0        3            ant, blocks (platforms of AntFall are walls too)
blocks        2        1            ant, walls (not the floor plane: see ant_maze)
============  =======  ===========  ================================================
"""

from __future__ import annotations

import os

# Off-screen rendering: MuJoCo picks its GL backend when it is first imported. Without a display,
# default to EGL (headless) unless the user chose a backend.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

#: Simulation and actuation facts of HIRO's Ant.
TIMESTEP = 0.02
FRAME_SKIP = 5
CTRL_LIMIT = 30.0
GEAR = 1.0
#: Reset noise: qpos += U(-0.1, 0.1), qvel = N(0, 0.1) on the ant's coordinates.
RESET_NOISE_QPOS = 0.1
RESET_NOISE_QVEL = 0.1
#: Torso height at the start (above the ground the ant stands on).
TORSO_Z = 0.75
#: The ant's coordinates: 7 of the free joint + 8 hinges; 6 + 8 velocities.
ANT_NQ = 15
ANT_NV = 14
ANT_OBS_DIM = ANT_NQ + ANT_NV + 1
#: Scale of the time feature appended to the observation.
TIME_SCALE = 0.001
#: Contact softness of every geom, HIRO's (and rllab's) ant.xml defaults (MuJoCo's own default
#: solimp is 0.9 0.95 0.001). HIRO's maze code also raises solimp to ".995 .995 .01" when the maze
#: has movable blocks; that is not done here (with it the AntFall block no longer drops into the
#: chasm in this model: not yet understood).
GEOM_SOLREF = ".02 1"
GEOM_SOLIMP = ".8 .8 .01"
#: HIRO's relative-goal spaces on the Ant: observation dims and the box bound per dim (the box is
#: [-bound, bound]). "full" is the paper's, qpos[:15]: x, y, z, the torso quaternion, then
#: (hip, ankle) for each of the four legs. "xy" is the authors' code's x-y configuration: the
#: torso's x and y within +-10.
ANT_GOAL_SPACES = {
    "full": (list(range(ANT_NQ)), [10.0, 10.0, 0.5, 1.0, 1.0, 1.0, 1.0] + [0.5, 0.3] * 4),
    "xy": ([0, 1], [10.0, 10.0]),
}

# Contact bits (see the module docstring).
ANT_CONTACT = 'contype="1" conaffinity="0"'
FLOOR_CONTACT = 'contype="0" conaffinity="1"'
WALL_CONTACT = 'contype="0" conaffinity="3"'
BLOCK_CONTACT = 'contype="2" conaffinity="1"'

# Leg geometry (rllab Ant sizes): hip offset, thigh and foot as capsules of radius 0.08 along the
# leg's horizontal diagonal; the ankle bends the foot down between 30 and 70 degrees.
_LEG_RADIUS = 0.08
_HIP = 0.2  # per axis: the hip sits at (±0.2, ±0.2) from the torso centre
_THIGH = 0.2
_FOOT = 0.4
_HIP_RANGE = (-30.0, 30.0)
_ANKLE_RANGE = (30.0, 70.0)
# The four legs point along the torso's diagonals (+x,+y), (-x,+y), (-x,-y), (+x,-y); the torso's
# +x axis is its heading (between legs 1 and 4).
_LEGS = (("1", 1, 1), ("2", -1, 1), ("3", -1, -1), ("4", 1, -1))


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def ant_body_xml(*, z: float = TORSO_Z) -> str:
    """The Ant's ``<body>`` (torso on a free joint + 4 legs), its torso ``z`` above the origin.

    Joint order (= qpos[7:15], = actuator order): hip_1, ankle_1, hip_2, ankle_2, ..., hip_4,
    ankle_4 for the legs pointing to (+x,+y), (-x,+y), (-x,-y), (+x,-y).
    """
    legs = []
    for name, sx, sy in _LEGS:
        # Ankle axis = z × (leg direction): a positive angle turns the foot downwards.
        ankle_axis = _f(-sy, sx, 0)
        legs.append(f"""
      <body name="leg_{name}" pos="0 0 0">
        <geom name="hip_geom_{name}" type="capsule" fromto="0 0 0 {_f(_HIP * sx, _HIP * sy)} 0"
              size="{_LEG_RADIUS}" {ANT_CONTACT}/>
        <body name="thigh_{name}" pos="{_f(_HIP * sx, _HIP * sy)} 0">
          <joint name="hip_{name}" type="hinge" axis="0 0 1" range="{_f(*_HIP_RANGE)}"/>
          <geom name="thigh_geom_{name}" type="capsule"
                fromto="0 0 0 {_f(_THIGH * sx, _THIGH * sy)} 0" size="{_LEG_RADIUS}" {ANT_CONTACT}/>
          <body name="foot_{name}" pos="{_f(_THIGH * sx, _THIGH * sy)} 0">
            <joint name="ankle_{name}" type="hinge" axis="{ankle_axis}" range="{_f(*_ANKLE_RANGE)}"/>
            <geom name="foot_geom_{name}" type="capsule"
                  fromto="0 0 0 {_f(_FOOT * sx, _FOOT * sy)} 0" size="{_LEG_RADIUS}" {ANT_CONTACT}/>
          </body>
        </body>
      </body>""")
    return f"""
    <body name="torso" pos="0 0 {z:.6g}">
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25" {ANT_CONTACT}/>
      <camera name="track" mode="trackcom" pos="0 -8 8" xyaxes="1 0 0 0 0.707 0.707"/>{"".join(legs)}
    </body>"""


def ant_actuators_xml() -> str:
    """8 torque motors (hip, ankle per leg), ``ctrlrange`` ±30, gear 1."""
    motors = []
    for name, _, _ in _LEGS:
        for joint in (f"hip_{name}", f"ankle_{name}"):
            motors.append(
                f'<motor name="{joint}" joint="{joint}" gear="{GEAR:g}" ctrllimited="true" '
                f'ctrlrange="{-CTRL_LIMIT:g} {CTRL_LIMIT:g}"/>'
            )
    return "\n    ".join(motors)


def ant_mjcf(*, worldbody: str = "", torso_z: float = TORSO_Z, floor_size: float = 40.0,
             model_name: str = "hiro_ant", solimp: str = GEOM_SOLIMP) -> str:
    """The whole MJCF: options, defaults, floor plane, the Ant, ``worldbody`` extras, motors.

    Args:
        worldbody: extra XML placed in ``<worldbody>`` after the Ant (walls, blocks, ...); bodies
            with joints declared here come after the Ant's in qpos/qvel, so ``qpos[:15]`` and
            ``qvel[:14]`` stay the Ant's.
        torso_z: absolute start height of the torso.
        floor_size: half-extent of the (visual) floor plane; the plane collides everywhere.
        solimp: the geoms' default contact impedance (HIRO's ``".8 .8 .01"``).
    """
    return f"""<mujoco model="{model_name}">
  <compiler angle="degree" inertiafromgeom="true" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="RK4"/>
  <visual>
    <global offwidth="640" offheight="640"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <joint damping="1" armature="1" limited="true"/>
    <geom condim="3" friction="1 0.5 0.5" density="5" margin="0.01" solref="{GEOM_SOLREF}"
          solimp="{solimp}" rgba="0.8 0.6 0.4 1"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="{floor_size / 2:g} {floor_size / 2:g}"
              reflectance="0.1"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 40" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="{floor_size:g} {floor_size:g} 1" material="grid"
          {FLOOR_CONTACT}/>{ant_body_xml(z=torso_z)}
{worldbody}
  </worldbody>
  <actuator>
    {ant_actuators_xml()}
  </actuator>
</mujoco>
"""


def box_geom_xml(name: str, center: tuple[float, float, float], half: tuple[float, float, float],
                 *, contact: str = WALL_CONTACT, rgba: str = "0.55 0.55 0.6 1",
                 extra: str = "") -> str:
    """One static (or body-attached) box geom."""
    return (f'<geom name="{name}" type="box" pos="{_f(*center)}" size="{_f(*half)}" '
            f'rgba="{rgba}" {contact} {extra}/>')


def static_box_xml(name: str, center: tuple[float, float, float], half: tuple[float, float, float],
                   *, rgba: str = "0.55 0.55 0.6 1") -> str:
    """A wall box in its own static body (welded to the world).

    One body per box lets MuJoCo's body-level broad phase skip the walls far from the ant (boxes
    in the world body all share the world's bounding box, which costs narrow-phase tests), and
    static bodies never collide with each other.
    """
    return (f'<body name="{name}" pos="{_f(*center)}">'
            f'{box_geom_xml(f"{name}_geom", (0.0, 0.0, 0.0), half, rgba=rgba)}</body>')


def torso_heading(quat: np.ndarray) -> float:
    """Yaw (radians) of the torso's +x axis in the world x-y plane, from its (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(quat, dtype=np.float64) / np.linalg.norm(quat)
    return float(np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z)))


class AntEnv(gym.Env):
    """The shared base of the Ant tasks: model, reset noise, frame skip, observation, rendering.

    Subclasses build the task's MJCF with :func:`ant_mjcf`, call ``super().__init__(xml, ...)``
    and implement :meth:`_reset_task` and :meth:`_task_step` (reward, info) and set
    ``observation_space``; :meth:`ant_observation` gives the 30 Ant numbers.

    Args:
        xml: the MJCF string.

    Keyword Args:
        max_episode_steps: truncation after that many steps (``None``: never truncate here, e.g.
            when a ``TimeLimit`` wrapper does it); episodes never terminate.
        render_mode: ``None`` or ``"rgb_array"`` (off-screen, EGL when there is no display).
        render_size: ``(width, height)`` of rendered frames.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, xml: str, *, max_episode_steps: int | None = 500,
                 render_mode: str | None = None, render_size: tuple[int, int] = (480, 480)):
        if max_episode_steps is not None and int(max_episode_steps) <= 0:
            raise ValueError(f"max_episode_steps must be a positive int or None, got {max_episode_steps}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.frame_skip = FRAME_SKIP
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.render_mode = render_mode
        self.render_size = tuple(render_size)
        self._renderer: mujoco.Renderer | None = None
        self._init_qpos = self.model.qpos0.copy()
        self._init_qvel = np.zeros(self.model.nv)
        self._t = 0
        ctrl = self.model.actuator_ctrlrange
        self.action_space = gym.spaces.Box(ctrl[:, 0].astype(np.float32),
                                           ctrl[:, 1].astype(np.float32), dtype=np.float32)

    # -- facts --------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period: ``model.opt.timestep * frame_skip`` (0.1 s)."""
        return float(self.model.opt.timestep) * self.frame_skip

    @property
    def torso_position(self) -> np.ndarray:
        """Absolute (x, y, z) of the torso."""
        return self.data.qpos[:3].copy()

    @property
    def heading(self) -> float:
        """Yaw of the torso's +x axis (its heading), radians."""
        return torso_heading(self.data.qpos[3:7])

    # -- state --------------------------------------------------------------------------------
    def set_state(self, qpos: np.ndarray | None = None, qvel: np.ndarray | None = None) -> None:
        """Overwrite (part of) ``qpos``/``qvel`` from index 0 and recompute the kinematics."""
        if qpos is not None:
            qpos = np.asarray(qpos, dtype=np.float64)
            self.data.qpos[: len(qpos)] = qpos
        if qvel is not None:
            qvel = np.asarray(qvel, dtype=np.float64)
            self.data.qvel[: len(qvel)] = qvel
        mujoco.mj_forward(self.model, self.data)

    def ant_observation(self) -> np.ndarray:
        """``qpos[:15] ++ qvel[:14] ++ [0.001 t]`` as float32 (30 numbers)."""
        obs = np.empty(ANT_OBS_DIM, dtype=np.float32)
        obs[:ANT_NQ] = self.data.qpos[:ANT_NQ]
        obs[ANT_NQ:ANT_NQ + ANT_NV] = self.data.qvel[:ANT_NV]
        obs[-1] = TIME_SCALE * self._t
        return obs

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        qpos = self._init_qpos.copy()
        qvel = self._init_qvel.copy()
        rng = self.np_random
        qpos[:ANT_NQ] += rng.uniform(-RESET_NOISE_QPOS, RESET_NOISE_QPOS, size=ANT_NQ)
        qvel[:ANT_NV] += RESET_NOISE_QVEL * rng.standard_normal(ANT_NV)
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)
        self._t = 0
        self._reset_task(options or {})
        return self._observation(), self._reset_info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(self.model.nu)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        self.data.ctrl[:] = action  # ctrllimited: MuJoCo clamps to ±30
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        self._t += 1
        reward, info = self._task_step()
        truncated = self.max_episode_steps is not None and self._t >= self.max_episode_steps
        return self._observation(), float(reward), False, bool(truncated), info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode='rgb_array'; returning None")
            return None
        if self._renderer is None:
            width, height = self.render_size
            self._renderer = mujoco.Renderer(self.model, height=height, width=width)
        self._renderer.update_scene(self.data, camera=self._render_camera())
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- hooks --------------------------------------------------------------------------------
    def _render_camera(self) -> mujoco.MjvCamera | str:
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self.model, cam)
        cam.lookat[:] = self.data.qpos[:3]
        cam.distance = 12.0
        cam.elevation = -50.0
        cam.azimuth = 90.0
        return cam

    def _reset_task(self, options: dict) -> None:
        """Draw the task's random parts (goal, objects) with ``self.np_random``."""

    def _task_step(self) -> tuple[float, dict]:
        """The task's reward and info after a step; the bare ant has no task (reward 0)."""
        return 0.0, {}

    def _observation(self):
        return self.ant_observation()

    def _reset_info(self) -> dict:
        return {}
