"""HIRO's AntMaze, AntPush and AntFall on today's MuJoCo and gymnasium.

The maze is a grid of square cells ``CELL = 8`` units wide (HIRO's ``MAZE_SIZE_SCALING``) read from a
layout whose rows run along +y and columns along +x: cell ``(i, j)`` is centred at
``x = (j - j_r) * 8, y = (i - i_r) * 8`` with ``(i_r, j_r)`` the start cell ``"r"``, so the ant
starts at the origin. Cell values:

* ``1`` a wall, ``WALL_HEIGHT = 0.5 * 8 = 4`` units high;
* ``0`` / ``"r"`` free floor (``"r"`` is the start);
* ``"Mxy"`` a block, one cell wide, on two slide joints (x, y) that the ant can push;
* ``"Myz"`` a block on slide joints y (±8) and z (0 down to -4): pushed into a chasm it falls in
  and becomes a bridge;
* ``-1`` a chasm: no floor. A layout with a chasm is *elevated*: every other cell stands on a
  4-unit platform, the walls rise 4 units above it and the torso starts at z = 0.75 + 4 = 4.75;
  the chasm's bottom is the ground plane at z = 0, too deep for the ant to climb out of.

Tasks (the goal is the high level's context, observed under "target"):

=========  ==================================  ==============================  ==========
task       training goals                      evaluation goals                goal dims
=========  ==================================  ==============================  ==========
AntMaze    U((-4, -4), (20, 20))               (16, 0), (16, 16), (0, 16)      x, y
AntPush    U((-16, -4), (16, 20))              (0, 19)                         x, y
AntFall    U((-4, -4, 0), (12, 28, 5))         (0, 27, 4.5)                    x, y, z
=========  ==================================  ==============================  ==========

Reward: minus the L2 distance from the torso to the goal on the goal dims; success: that distance
is under ``SUCCESS_RADIUS = 5`` (HIRO scores the final step of the episode). Episodes last 500
steps and never terminate.

Observation (gymnasium ``Dict``, so that TorchRL's ``GymEnv`` yields the keys of the point env):
``"observation"`` the Ant's 30 numbers ``qpos[:15] ++ qvel[:14] ++ [0.001 t]`` (blocks unobserved)
and ``"target"`` the goal (2 numbers, 3 for AntFall), both float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from torchrl_hrl.envs.ant import (
    ANT_OBS_DIM,
    BLOCK_CONTACT,
    TORSO_Z,
    AntEnv,
    ant_mjcf,
    box_geom_xml,
    static_box_xml,
)
from torchrl_hrl.envs.point_nav import U_MAZE

#: Cell width (HIRO's maze size scaling) and wall height (0.5 of a cell).
CELL = 8.0
WALL_HEIGHT = 0.5 * CELL

#: HIRO's layouts (rows along +y, columns along +x; see the module docstring). The U-shaped
#: maze is the one PointNavEnv walks with small cells.
ANT_MAZE_LAYOUT: tuple[tuple, ...] = U_MAZE
ANT_PUSH_LAYOUT: tuple[tuple, ...] = (
    (1, 1, 1, 1, 1),
    (1, 0, "r", 1, 1),
    (1, 0, "Mxy", 0, 1),
    (1, 1, 0, 1, 1),
    (1, 1, 1, 1, 1),
)
ANT_FALL_LAYOUT: tuple[tuple, ...] = (
    (1, 1, 1, 1),
    (1, "r", 0, 1),
    (1, 0, "Myz", 1),
    (1, -1, -1, 1),
    (1, 0, 0, 1),
    (1, 1, 1, 1),
)

_CELL_VALUES = {0, 1, -1, "r", "Mxy", "Myz"}

#: Movable blocks: mass (about the ant's 0.91), joint damping and contact friction (the block's
#: friction wins in its contacts through ``priority``). The x-y block does not touch the floor
#: plane (its height is held by the joints), so only the damping resists it; the y-z block rests
#: on the platform and slides on it with friction 0.3.
BLOCK_MASS = 0.5
BLOCK_DAMPING = 1.0
BLOCK_FRICTION = 0.3
#: Blocks are 1% narrower than a cell (0.04 clearance per side, above the 0.01 contact margin):
#: a block exactly one cell wide would touch the corners of the walls around its cell and jam
#: there, and a falling block must drop cleanly into a chasm cell.
BLOCK_SHRINK = 0.99
#: The y-z block's z joint goes from -elevation (fallen: its top flush with the platform) up to
#: this headroom. The upper limit must stay inactive while the block rests on the platform: a limit
#: at exactly 0 fights the contact (which settles at the 0.01 margin) and the large opposing
#: forces jam the block by friction.
Z_HEADROOM = 1.0


def _validate_layout(layout: Sequence[Sequence]) -> tuple[int, int]:
    if len(layout) == 0 or any(len(row) != len(layout[0]) for row in layout):
        raise ValueError("layout must be a non-empty list of rows of equal length")
    for row in layout:
        for v in row:
            if v not in _CELL_VALUES or isinstance(v, bool):
                raise ValueError(f"layout cells must be one of {sorted(map(str, _CELL_VALUES))}, got {v!r}")
    starts = [(i, j) for i, row in enumerate(layout) for j, v in enumerate(row) if v == "r"]
    if len(starts) != 1:
        raise ValueError(f"layout must hold exactly one start cell 'r', found {len(starts)}")
    return starts[0]


def cell_centers(layout: Sequence[Sequence], value: Any, cell: float = CELL) -> np.ndarray:
    """Centres ``[N, 2]`` (x, y) of the cells holding ``value``."""
    i0, j0 = _validate_layout(layout)
    out = [((j - j0) * cell, (i - i0) * cell)
           for i, row in enumerate(layout) for j, v in enumerate(row)
           if v == value and not isinstance(v, bool)]
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def cell_rects(layout: Sequence[Sequence], value: Any, cell: float = CELL) -> np.ndarray:
    """Top-down rectangles ``[N, 4]`` (x_lo, y_lo, x_hi, y_hi) of the cells holding ``value``."""
    c = cell_centers(layout, value, cell)
    return np.concatenate([c - cell / 2, c + cell / 2], axis=1)


def maze_mjcf(layout: Sequence[Sequence], *, cell: float = CELL,
              wall_height: float = WALL_HEIGHT) -> tuple[str, dict[str, Any]]:
    """The MJCF of the Ant in a maze layout, and facts about it (elevation, blocks).

    Returns ``(xml, facts)`` with ``facts["elevation"]`` the platform height (0 without chasm),
    ``facts["blocks"]`` a list of ``(name, kind, center_xyz, half_xyz)``.
    """
    _validate_layout(layout)
    elevated = any(v == -1 and not isinstance(v, bool) for row in layout for v in row)
    elevation = wall_height if elevated else 0.0
    half = cell / 2
    parts: list[str] = []
    for k, (x, y) in enumerate(cell_centers(layout, 1, cell)):
        top = elevation + wall_height  # walls of an elevated maze stand on the platform
        parts.append(static_box_xml(f"wall_{k}", (x, y, top / 2), (half, half, top / 2)))
    if elevated:
        floor_cells = np.concatenate([cell_centers(layout, v, cell) for v in (0, "r", "Mxy", "Myz")])
        for k, (x, y) in enumerate(floor_cells):
            parts.append(static_box_xml(f"platform_{k}", (x, y, elevation / 2),
                                      (half, half, elevation / 2), rgba="0.45 0.5 0.45 1"))
    blocks = []
    for kind in ("Mxy", "Myz"):
        for k, (x, y) in enumerate(cell_centers(layout, kind, cell)):
            name = f"block_{kind.lower()}_{k}"
            center = (x, y, elevation + wall_height / 2)
            size = (half * BLOCK_SHRINK, half * BLOCK_SHRINK, wall_height / 2)
            if kind == "Mxy":
                joints = (
                    f'<joint name="{name}_x" type="slide" axis="1 0 0" limited="false" '
                    f'damping="{BLOCK_DAMPING:g}" armature="0"/>'
                    f'<joint name="{name}_y" type="slide" axis="0 1 0" limited="false" '
                    f'damping="{BLOCK_DAMPING:g}" armature="0"/>'
                )
            else:
                joints = (
                    f'<joint name="{name}_y" type="slide" axis="0 1 0" range="{-cell:g} {cell:g}" '
                    f'damping="{BLOCK_DAMPING:g}" armature="0"/>'
                    f'<joint name="{name}_z" type="slide" axis="0 0 1" range="{-elevation:g} {Z_HEADROOM:g}" '
                    f'damping="{BLOCK_DAMPING:g}" armature="0"/>'
                )
            geom = box_geom_xml(
                f"{name}_geom", (0, 0, 0), size, contact=BLOCK_CONTACT, rgba="0.85 0.25 0.2 1",
                extra=f'mass="{BLOCK_MASS:g}" friction="{BLOCK_FRICTION:g} 0.005 0.0001" priority="1"',
            )
            parts.append(f'<body name="{name}" pos="{x:.6g} {y:.6g} {center[2]:.6g}">'
                         f"{joints}{geom}</body>")
            blocks.append((name, kind, center, size))
    rects = cell_rects(layout, 1, cell)
    extent = float(np.abs(rects).max()) + cell
    xml = ant_mjcf(worldbody="\n    ".join(parts), torso_z=TORSO_Z + elevation, floor_size=extent,
                   model_name="hiro_ant_maze")
    return xml, {"elevation": elevation, "blocks": blocks}


class AntMazeTaskEnv(AntEnv):
    """Base of HIRO's Ant maze tasks: a layout, a goal on ``GOAL_DIMS`` and the success rule.

    Keyword Args:
        target: ``None`` draws a training goal ``U(TRAIN_TARGET_LOW, TRAIN_TARGET_HIGH)`` at each
            reset; a tuple fixes the goal (evaluation, e.g. one of ``EVAL_TARGETS``).
            ``reset(options={"target": ...})`` fixes it for one episode.
        max_episode_steps: truncation (500); ``None`` leaves it to a ``TimeLimit`` wrapper (the
            registered ids do that, so ``gym.make(id, max_episode_steps=N)`` works for any N).
        render_mode: ``None`` or ``"rgb_array"``.
        render_size: ``(width, height)`` of rendered frames.

    Attributes:
        walls: ``[W, 4]`` wall rectangles (x_lo, y_lo, x_hi, y_hi), top-down.
        chasm: ``[C, 4]`` chasm rectangles.
        blocks: ``[B, 4]`` current rectangles of the movable blocks (:attr:`block_positions`
            gives their centres in 3-D).
        elevation: height of the platform (4 for AntFall, else 0).

    ``info`` holds ``"distance"`` (float32) and ``"success"`` (numpy bool, distance < 5 now);
    in TorchRL, ``GymEnv(id).auto_register_info_dict()`` turns them into ``("next", "success")``
    and ``("next", "distance")``.

    Examples:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import torchrl_hrl.envs
        >>> env = gym.make("torchrl_hrl/AntMaze-v0", target=(0.0, 16.0))
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, obs["target"].tolist(), bool(info["success"])
        ((30,), [0.0, 16.0], False)
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        >>> bool(np.isclose(reward, -info["distance"])), terminated, truncated
        (True, False, False)
        >>> bool(env.unwrapped.success(obs["observation"], (0.0, 0.0)))
        True
    """

    LAYOUT: ClassVar[tuple[tuple, ...]] = ANT_MAZE_LAYOUT
    EVAL_TARGETS: ClassVar[list[tuple[float, ...]]] = []
    TRAIN_TARGET_LOW: ClassVar[tuple[float, ...]] = ()
    TRAIN_TARGET_HIGH: ClassVar[tuple[float, ...]] = ()
    GOAL_DIMS: ClassVar[tuple[int, ...]] = (0, 1)
    SUCCESS_RADIUS: ClassVar[float] = 5.0
    CELL: ClassVar[float] = CELL
    WALL_HEIGHT: ClassVar[float] = WALL_HEIGHT

    def __init__(self, *, target: Sequence[float] | None = None,
                 max_episode_steps: int | None = 500, render_mode: str | None = None,
                 render_size: tuple[int, int] = (480, 480)):
        xml, facts = maze_mjcf(self.LAYOUT, cell=self.CELL, wall_height=self.WALL_HEIGHT)
        super().__init__(xml, max_episode_steps=max_episode_steps, render_mode=render_mode,
                         render_size=render_size)
        n_goal = len(self.GOAL_DIMS)
        self._goal_dims = np.asarray(self.GOAL_DIMS, dtype=np.int64)
        self.fixed_target = None if target is None else self._check_target(target, "target")
        self._target = np.zeros(n_goal)
        self.elevation = facts["elevation"]
        self.walls = cell_rects(self.LAYOUT, 1, self.CELL)
        self.chasm = cell_rects(self.LAYOUT, -1, self.CELL)
        self._blocks = facts["blocks"]
        # Block centres from their slide joints (exact after a step, unlike the stale data.xpos).
        self._block_centers0 = np.asarray([b[2] for b in self._blocks], dtype=np.float64).reshape(-1, 3)
        self._block_joints = [
            [(int(self.model.jnt_qposadr[j]), self.model.jnt_axis[j].copy())
             for j in range(self.model.njnt) if self.model.jnt_bodyid[j] == body]
            for body in (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, b[0])
                         for b in self._blocks)
        ]
        self.block_half_sizes = np.asarray([b[3] for b in self._blocks]).reshape(-1, 3)
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.inf, np.inf, (ANT_OBS_DIM,), np.float32),
            "target": gym.spaces.Box(-np.inf, np.inf, (n_goal,), np.float32),
        })

    # -- task facts ---------------------------------------------------------------------------
    def _check_target(self, target, name: str) -> np.ndarray:
        t = np.asarray(target, dtype=np.float64)
        if t.shape != (len(self.GOAL_DIMS),):
            raise ValueError(
                f"{name} must hold {len(self.GOAL_DIMS)} numbers (observation dims {self.GOAL_DIMS}), "
                f"got shape {t.shape}"
            )
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{name} must be finite, got {t}")
        return t

    @classmethod
    def goal_distance(cls, observation, target):
        """L2 distance between ``observation[..., GOAL_DIMS]`` and ``target`` (numpy or torch)."""
        dims = list(cls.GOAL_DIMS)
        try:
            import torch

            if isinstance(observation, torch.Tensor):
                target = torch.as_tensor(target, dtype=observation.dtype, device=observation.device)
                return (observation[..., dims] - target).norm(dim=-1)
        except ImportError:  # pragma: no cover - torch is a dependency of the package
            pass
        observation = np.asarray(observation)
        return np.linalg.norm(observation[..., dims] - np.asarray(target), axis=-1)

    @classmethod
    def success(cls, observation, target):
        """HIRO's success rule: the goal dims of ``observation`` within ``SUCCESS_RADIUS`` (5) of
        ``target``; apply it to the final observation of an episode. Batched, numpy or torch."""
        return cls.goal_distance(observation, target) < cls.SUCCESS_RADIUS

    @property
    def target(self) -> np.ndarray:
        """The current episode's goal."""
        return self._target.copy()

    @property
    def block_positions(self) -> np.ndarray:
        """Current centres ``[B, 3]`` of the movable blocks."""
        out = self._block_centers0.copy()
        for k, joints in enumerate(self._block_joints):
            for adr, axis in joints:
                out[k] += axis * self.data.qpos[adr]
        return out

    @property
    def blocks(self) -> np.ndarray:
        """Current top-down rectangles ``[B, 4]`` of the movable blocks."""
        c = self.block_positions[:, :2]
        h = self.block_half_sizes[:, :2]
        return np.concatenate([c - h, c + h], axis=1)

    # -- hooks --------------------------------------------------------------------------------
    def _reset_task(self, options: dict) -> None:
        if options.get("target") is not None:
            self._target = self._check_target(options["target"], "options['target']")
        elif self.fixed_target is not None:
            self._target = self.fixed_target.copy()
        else:
            self._target = self.np_random.uniform(self.TRAIN_TARGET_LOW, self.TRAIN_TARGET_HIGH)

    def _distance(self) -> float:
        return float(np.linalg.norm(self.data.qpos[self._goal_dims] - self._target))

    def _info(self, distance: float) -> dict:
        # numpy scalars, so that TorchRL's default info reader (``auto_register_info_dict``) can
        # turn them into ("next", "distance") / ("next", "success") entries.
        return {"distance": np.float32(distance), "success": np.bool_(distance < self.SUCCESS_RADIUS)}

    def _task_step(self) -> tuple[float, dict]:
        distance = self._distance()
        return -distance, self._info(distance)

    def _reset_info(self) -> dict:
        return self._info(self._distance())

    def _observation(self):
        return {"observation": self.ant_observation(), "target": self._target.astype(np.float32)}

    def _render_camera(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self.model, cam)
        lo, hi = self.walls[:, :2].min(0), self.walls[:, 2:].max(0)
        cam.lookat[:] = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, self.elevation)
        cam.distance = 1.3 * float(max(hi - lo))
        cam.elevation = -65.0
        cam.azimuth = 90.0
        return cam


class AntMazeEnv(AntMazeTaskEnv):
    """AntMaze: walk the U-shaped corridor from (0, 0) to the goal (headline (0, 16))."""

    LAYOUT = ANT_MAZE_LAYOUT
    EVAL_TARGETS = [(16.0, 0.0), (16.0, 16.0), (0.0, 16.0)]
    TRAIN_TARGET_LOW = (-4.0, -4.0)
    TRAIN_TARGET_HIGH = (20.0, 20.0)
    GOAL_DIMS = (0, 1)


class AntPushEnv(AntMazeTaskEnv):
    """AntPush: the block above the start must be pushed aside (go left, up, push it right)
    before the ant can reach (0, 19); pushing it straight up blocks the way."""

    LAYOUT = ANT_PUSH_LAYOUT
    EVAL_TARGETS = [(0.0, 19.0)]
    TRAIN_TARGET_LOW = (-16.0, -4.0)
    TRAIN_TARGET_HIGH = (16.0, 20.0)
    GOAL_DIMS = (0, 1)


class AntFallEnv(AntMazeTaskEnv):
    """AntFall: on a platform 4 units high, push the block into the chasm and cross it on the
    block to reach (0, 27, 4.5); the goal includes the torso height z."""

    LAYOUT = ANT_FALL_LAYOUT
    EVAL_TARGETS = [(0.0, 27.0, 4.5)]
    TRAIN_TARGET_LOW = (-4.0, -4.0, 0.0)
    TRAIN_TARGET_HIGH = (12.0, 28.0, 5.0)
    GOAL_DIMS = (0, 1, 2)


def plot_task(env: gym.Env, path: str | Path, positions, subgoals=None, *,
              target: Sequence[float] | None = None, title: str | None = None) -> None:
    """Top-down PNG of an Ant task: walls, chasm, movable blocks (now), apples/bombs (AntGather,
    those left), the path ``positions`` ``[T, >=2]`` and absolute ``subgoals`` ``[K, >=2]``.

    ``target`` defaults to the env's current goal (none for AntGather).
    """
    import torch

    from torchrl_hrl.plotting import plot_topdown

    env = env.unwrapped
    regions: dict[str, tuple[Any, str]] = {}
    if len(getattr(env, "chasm", ())):
        regions["chasm"] = (env.chasm, "black")
    if len(getattr(env, "blocks", ())):
        regions["movable block"] = (env.blocks, "tab:red")
    for name, color in (("apples", "tab:green"), ("bombs", "tab:purple")):
        pts = getattr(env, name, None)
        if pts is not None and len(pts):
            pts = np.asarray(pts)[:, :2]
            regions[name] = (np.concatenate([pts - 0.3, pts + 0.3], axis=1), color)
    if target is None and hasattr(env, "target"):
        target = np.asarray(env.target)[:2].tolist()
    pos = torch.as_tensor(np.asarray(positions, dtype=np.float32)[:, :2])
    sg = None if subgoals is None else torch.as_tensor(np.asarray(subgoals, dtype=np.float32)[:, :2])
    walls = getattr(env, "walls", None)
    plot_topdown(
        Path(path), positions=pos, subgoals=sg, target=target,
        walls=None if walls is None else torch.as_tensor(np.asarray(walls, dtype=np.float32)),
        success_radius=getattr(env, "SUCCESS_RADIUS", None) if target is not None else None,
        title=title if title is not None else type(env).__name__, regions=regions,
    )
