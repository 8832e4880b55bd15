"""HIRO's AntGather (rllab's gather task with HIRO's Ant) on today's MuJoCo and gymnasium.

8 apples and 8 bombs lie at random in the activity range: uniformly in ``[-6, 6]^2``, at least
``min_separation = 2`` from the ant's start (the origin) and from each other. The ant collects an
object by bringing its torso within ``catch_range = 1`` of it (x-y distance): +1 for an apple, -1
for a bomb, and the object disappears. A square wall fence with inner faces at ±6.5 keeps the ant
near the objects. Episodes last 500 steps and never terminate. There is no goal.

Observation: a gymnasium ``Dict({"observation": Box(50,)})`` (float32), the same layout as the
maze tasks without "target" (TorchRL's ``GymEnv`` yields the key "observation"): the Ant's 30 numbers ``qpos[:15] ++ qvel[:14] ++ [0.001 t]``, then 10 apple and 10 bomb sensor bins. The
sensors are egocentric: bearing ``a`` of an object relative to the torso heading (the torso's +x
axis), wrapped to ``[-pi, pi)``; objects with ``|a| <= span / 2 = pi / 2`` and distance
``d <= range = 6`` fall into bin ``floor((a + span / 2) / (span / 10))`` (bin 0 on the ant's right,
bin 9 on its left) with intensity ``1 - d / range``; the closest object per bin counts.

The objects are not part of the MuJoCo model (they are not physical in rllab either): rendered
frames show the ant and the fence only; :func:`torchrl_hrl.envs.ant_maze.plot_task` draws them.
"""

from __future__ import annotations

import math
from typing import ClassVar

import gymnasium as gym
import numpy as np

from torchrl_hrl.envs.ant import ANT_OBS_DIM, AntEnv, ant_mjcf, static_box_xml


def sensor_readings(position: np.ndarray, heading: float, objects: np.ndarray, *,
                    n_bins: int = 10, sensor_range: float = 6.0,
                    sensor_span: float = math.pi) -> np.ndarray:
    """Egocentric range-sensor bins ``[n_bins]`` for objects ``[N, 2]`` seen from ``position``
    (x, y) with the given ``heading``; each bin holds ``1 - d / range`` of its closest object."""
    out = np.zeros(n_bins)
    objects = np.asarray(objects, dtype=np.float64).reshape(-1, 2)
    if len(objects) == 0:
        return out
    delta = objects - np.asarray(position, dtype=np.float64)[:2]
    dist = np.hypot(delta[:, 0], delta[:, 1])
    bearing = np.arctan2(delta[:, 1], delta[:, 0]) - heading
    bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
    half = sensor_span / 2
    seen = (dist <= sensor_range) & (np.abs(bearing) <= half)
    if not seen.any():
        return out
    bins = np.minimum(((bearing[seen] + half) / (sensor_span / n_bins)).astype(np.int64), n_bins - 1)
    np.maximum.at(out, bins, 1.0 - dist[seen] / sensor_range)  # closest = largest intensity
    return out


class AntGatherEnv(AntEnv):
    """AntGather: collect apples (+1), avoid bombs (-1); 50-d observation with sensor bins.

    Keyword Args:
        n_apples / n_bombs: objects per episode (8 / 8).
        activity_range: objects lie in ``[-activity_range, activity_range]^2`` (6).
        min_separation: minimum distance between objects and from the start (2).
        catch_range: collection distance (1).
        n_bins / sensor_range / sensor_span: the sensors (10, 6, pi).
        max_episode_steps: truncation (500); ``None`` leaves it to a ``TimeLimit`` wrapper.
        render_mode: ``None`` or ``"rgb_array"``.

    Attributes:
        apples / bombs: ``[N, 2]`` positions of the objects not collected yet.
        walls: ``[4, 4]`` fence rectangles (x_lo, y_lo, x_hi, y_hi).
    info: ``"apples"`` / ``"bombs"`` collected so far this episode (numpy ints).

    Examples:
        >>> import gymnasium as gym
        >>> import torchrl_hrl.envs
        >>> env = gym.make("torchrl_hrl/AntGather-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["observation"].shape, len(env.unwrapped.apples), len(env.unwrapped.bombs)
        ((50,), 8, 8)
    """

    #: No goal and no evaluation targets (score: the return); the attributes mirror the maze
    #: tasks' so that code can treat the four alike (``not EVAL_TARGETS`` means "no goal"), and
    #: ``GOAL_DIMS`` names the observation's x-y position dims (for plots).
    EVAL_TARGETS: ClassVar[list[tuple[float, ...]]] = []
    GOAL_DIMS: ClassVar[tuple[int, ...]] = (0, 1)

    def __init__(self, *, n_apples: int = 8, n_bombs: int = 8, activity_range: float = 6.0,
                 min_separation: float = 2.0, catch_range: float = 1.0, n_bins: int = 10,
                 sensor_range: float = 6.0, sensor_span: float = math.pi,
                 max_episode_steps: int | None = 500, render_mode: str | None = None,
                 render_size: tuple[int, int] = (480, 480)):
        for name, value in (("n_apples", n_apples), ("n_bombs", n_bombs)):
            if int(value) < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        for name, value in (("activity_range", activity_range), ("catch_range", catch_range),
                            ("sensor_range", sensor_range), ("sensor_span", sensor_span),
                            ("n_bins", n_bins)):
            if value <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if min_separation < 0:
            raise ValueError(f"min_separation must be >= 0, got {min_separation}")
        self.n_apples, self.n_bombs = int(n_apples), int(n_bombs)
        self.activity_range = float(activity_range)
        self.min_separation = float(min_separation)
        self.catch_range = float(catch_range)
        self.n_bins = int(n_bins)
        self.sensor_range = float(sensor_range)
        self.sensor_span = float(sensor_span)
        # Fence: 1-thick, 2-high walls centred at ±(range + 1).
        d = self.activity_range + 1.0
        fence = [((0.0, d), (d + 0.5, 0.5)), ((0.0, -d), (d + 0.5, 0.5)),
                 ((d, 0.0), (0.5, d + 0.5)), ((-d, 0.0), (0.5, d + 0.5))]
        xml = ant_mjcf(
            worldbody="\n    ".join(
                static_box_xml(f"fence_{k}", (cx, cy, 1.0), (hx, hy, 1.0))
                for k, ((cx, cy), (hx, hy)) in enumerate(fence)
            ),
            floor_size=d + 2, model_name="hiro_ant_gather",
        )
        super().__init__(xml, max_episode_steps=max_episode_steps, render_mode=render_mode,
                         render_size=render_size)
        self.walls = np.asarray([(cx - hx, cy - hy, cx + hx, cy + hy)
                                 for (cx, cy), (hx, hy) in fence])
        self.apples = np.zeros((0, 2))
        self.bombs = np.zeros((0, 2))
        self._eaten = {"apples": 0, "bombs": 0}
        obs_dim = ANT_OBS_DIM + 2 * self.n_bins
        self.observation_space = gym.spaces.Dict(
            {"observation": gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)}
        )

    def set_objects(self, apples: np.ndarray, bombs: np.ndarray) -> None:
        """Replace the objects left (``[N, 2]`` each), e.g. to set up a test."""
        self.apples = np.asarray(apples, dtype=np.float64).reshape(-1, 2).copy()
        self.bombs = np.asarray(bombs, dtype=np.float64).reshape(-1, 2).copy()

    def _reset_task(self, options: dict) -> None:
        rng = self.np_random
        r, sep = self.activity_range, self.min_separation
        n = self.n_apples + self.n_bombs
        placed = np.zeros((n + 1, 2))  # row 0: the start
        count = 1
        for _ in range(200 * max(n, 1)):
            if count == n + 1:
                break
            p = rng.uniform(-r, r, size=2)
            if np.hypot(*(placed[:count] - p).T).min() >= sep:
                placed[count] = p
                count += 1
        if count < n + 1:
            raise ValueError(
                f"cannot place {n} objects {sep} apart in [-{r}, {r}]^2; lower min_separation"
            )
        objects = placed[1:]
        self.set_objects(objects[: self.n_apples], objects[self.n_apples:])
        self._eaten = {"apples": 0, "bombs": 0}

    def _collect(self, objects: np.ndarray) -> tuple[np.ndarray, int]:
        if len(objects) == 0:
            return objects, 0
        near = np.hypot(*(objects - self.data.qpos[:2]).T) < self.catch_range
        return objects[~near], int(near.sum())

    def _task_step(self) -> tuple[float, dict]:
        self.apples, n_apples = self._collect(self.apples)
        self.bombs, n_bombs = self._collect(self.bombs)
        self._eaten["apples"] += n_apples
        self._eaten["bombs"] += n_bombs
        return float(n_apples - n_bombs), self._reset_info()

    def _reset_info(self) -> dict:
        return {k: np.int64(v) for k, v in self._eaten.items()}  # numpy: TorchRL info reader

    def readings(self) -> np.ndarray:
        """The 20 sensor numbers: 10 apple bins then 10 bomb bins."""
        kw = {"n_bins": self.n_bins, "sensor_range": self.sensor_range,
              "sensor_span": self.sensor_span}
        pos, heading = self.data.qpos[:2], self.heading
        return np.concatenate([sensor_readings(pos, heading, self.apples, **kw),
                               sensor_readings(pos, heading, self.bombs, **kw)])

    def _observation(self):
        return {"observation": np.concatenate([self.ant_observation(),
                                               self.readings().astype(np.float32)])}
