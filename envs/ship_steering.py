"""The ship steering problem (Miller et al.; Ghavamzadeh & Mahadevan), batched over thousands of ships.

A ship at ``(x, y)`` sails at a constant speed ``V`` on a course ``theta`` (measured from the
+y axis towards +x, so ``x`` grows with ``sin(theta)``) and steers by asking for a turning rate
``u``; the actual turning rate follows it with the water's inertia (time constant ``T``).
Every ``Delta`` seconds (eqs. 4.1-4.4 of the thesis)::

    x'         = x + Delta V sin(theta)
    y'         = y + Delta V cos(theta)
    theta'     = theta + Delta theta_dot
    theta_dot' = theta_dot + Delta / T (u - theta_dot)

The policy's raw Gaussian action ``a`` is squashed into ``u`` in [-15, 15] degrees per second by
eq. 4.6, ``u = 30 / (1 + exp(-a)) - 15``. Angles are stored in radians, the turning rate in
radians per second.

Tasks (:data:`TASKS`): on the 1000 x 1000 field with a uniformly random start (position, course
and turning rate), ``"gate"`` is passing the horizontal gate of width 100 centred at
(600, 600) and ``"region"`` is reaching the circle of radius 10 around (600, 600); the two
subtasks of the hierarchy live on a 150 x 150 field, ``"diagonal"`` from (40, 40) to
(140, 140) and ``"horizontal"`` from (40, 75) to (100, 75), and end within 10 of their target.
Every episode also ends when the ship leaves the field and after ``max_steps`` steps.

Reward: the finite-horizon punishment of eq. 4.11, ``R = -sum_{t=1}^{T_max} ||(x_t, y_t) -
target||^2`` with the last position repeated after an early end: each step pays ``-scale *
d_t^2`` and the step that terminates the episode early also pays ``-scale * d_T^2 *
(max_steps - T)``.

Keys of :class:`ShipSteeringEnv` (TorchRL names):
    "observation"  (x, y, theta, theta_dot)                      [*B, 4]
    "action"       the raw Gaussian sample ``a`` (squashed inside)  [*B, 1]
    ("next", "reward")   eq. 4.11's per-step share                  [*B, 1]
    ("next", "success")  crossed the gate / reached the region      [*B, 1] bool
    "done" / "terminated" (success or out of bounds) / "truncated" (``max_steps``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["ShipTask", "TASKS", "ShipSteeringEnv", "ship_step", "squash_turn_rate", "wrap_angle"]

#: Speed V (m/s), sampling interval Delta (s), turning-rate time constant T (s) and the largest
#: turning rate (rad/s). V and Delta are the thesis's; T = 5 s and +-15 deg/s are Miller et al.'s
#: (the thesis names T without a value and squashes the action into +-15).
SPEED, DT, TURN_TIME, MAX_TURN_RATE = 3.0, 0.2, 5.0, math.radians(15.0)


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Map angles into ``[-pi, pi)``."""
    return torch.remainder(theta + math.pi, 2 * math.pi) - math.pi


def squash_turn_rate(action: torch.Tensor) -> torch.Tensor:
    """Eq. 4.6: the raw action ``a`` to a desired turning rate in [-15, 15] deg/s, returned in rad/s.

    Examples:
        >>> import torch
        >>> squash_turn_rate(torch.tensor([0.0, 100.0, -100.0])).rad2deg().round()
        tensor([  0.,  15., -15.])
    """
    return (30.0 * torch.sigmoid(action) - 15.0) * (math.pi / 180.0)


def ship_step(state: torch.Tensor, turn_rate: torch.Tensor, *, speed: float = SPEED, dt: float = DT,
              turn_time: float = TURN_TIME) -> torch.Tensor:
    """One step of eqs. 4.1-4.4 for a batch of ships.

    Args:
        state: ``[..., 4]`` (x, y, theta, theta_dot), angles in radians.
        turn_rate: ``[...]`` the desired turning rate ``u`` in rad/s (already squashed).

    Examples:
        >>> import math, torch
        >>> s = torch.tensor([[100.0, 100.0, 0.0, 0.0], [100.0, 100.0, math.pi / 2, 0.1]])
        >>> ship_step(s, torch.tensor([0.0, 0.2]))
        tensor([[100.0000, 100.6000,   0.0000,   0.0000],
                [100.6000, 100.0000,   1.5908,   0.1040]])
    """
    x, y, theta, omega = state.unbind(-1)
    return torch.stack(
        (
            x + dt * speed * torch.sin(theta),
            y + dt * speed * torch.cos(theta),
            wrap_angle(theta + dt * omega),
            omega + dt / turn_time * (turn_rate - omega),
        ),
        -1,
    )


@dataclass(frozen=True)
class ShipTask:
    """Where a ship starts, what ends its episode and what it is punished for.

    Args:
        field_size: the field is ``[0, field_size]^2``; leaving it ends the episode.
        target: the point the reward measures the squared distance to (the gate's centre).
        goal: ``"gate"`` (cross the horizontal segment of width ``gate_width`` centred at
            ``target``) or ``"region"`` (come within ``radius`` of ``target``).
        gate_width: width of the gate.
        radius: radius of the target region.
        max_steps: ``T_max`` of eq. 4.11.
        start: ``None`` for a uniformly random position on the field, or a fixed ``(x, y)``;
            the course and turning rate are uniformly random either way.
    """

    field_size: float = 1000.0
    target: tuple[float, float] = (600.0, 600.0)
    goal: str = "gate"
    gate_width: float = 100.0
    radius: float = 10.0
    max_steps: int = 6000
    start: tuple[float, float] | None = None

    def __post_init__(self):
        if self.goal not in ("gate", "region"):
            raise ValueError(f"goal must be 'gate' or 'region', got {self.goal!r}")
        if not self.field_size > 0:
            raise ValueError(f"field_size must be > 0, got {self.field_size}")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps <= 0:
            raise ValueError(f"max_steps must be a positive int, got {self.max_steps!r}")
        if len(self.target) != 2:
            raise ValueError(f"target must be (x, y), got {self.target!r}")
        if self.start is not None and len(self.start) != 2:
            raise ValueError(f"start must be None or (x, y), got {self.start!r}")
        if self.gate_width <= 0 or self.radius <= 0:
            raise ValueError(f"gate_width and radius must be > 0, got {self.gate_width}, {self.radius}")

    def sample_start(self, n: int, generator: torch.Generator | None = None,
                     device: torch.device | str = "cpu") -> torch.Tensor:
        """``[n, 4]`` start states: position (random or ``start``), course and turning rate uniform."""
        u = torch.rand(n, 4, generator=generator, device=device)
        if self.start is None:
            xy = u[:, :2] * self.field_size
        else:
            xy = torch.tensor(self.start, dtype=u.dtype, device=device).expand(n, 2)
        theta = (2 * u[:, 2] - 1) * math.pi
        omega = (2 * u[:, 3] - 1) * MAX_TURN_RATE
        return torch.cat((xy, theta[:, None], omega[:, None]), -1)

    def sq_distance(self, xy: torch.Tensor) -> torch.Tensor:
        t = torch.tensor(self.target, dtype=xy.dtype, device=xy.device)
        return (xy - t).square().sum(-1)

    def out_of_bounds(self, xy: torch.Tensor) -> torch.Tensor:
        return ((xy < 0) | (xy > self.field_size)).any(-1)

    def success(self, xy: torch.Tensor, next_xy: torch.Tensor) -> torch.Tensor:
        """Did the move ``xy -> next_xy`` cross the gate (or end in the region)?"""
        tx, ty = self.target
        if self.goal == "region":
            return self.sq_distance(next_xy) <= self.radius**2
        y0, y1 = xy[..., 1] - ty, next_xy[..., 1] - ty
        crossed = (y0 * y1 <= 0) & (y0 != y1)
        frac = y0 / torch.where(y0 != y1, y0 - y1, torch.ones_like(y0))
        x_cross = xy[..., 0] + frac * (next_xy[..., 0] - xy[..., 0])
        return crossed & ((x_cross - tx).abs() <= self.gate_width / 2)


#: The thesis's tasks: the two top-level problems and the two subtasks (section 4.5, 5.1, 5.2).
TASKS: dict[str, ShipTask] = {
    "gate": ShipTask(goal="gate", max_steps=6000),
    "region": ShipTask(goal="region", max_steps=6000),
    "diagonal": ShipTask(field_size=150.0, target=(140.0, 140.0), goal="region", max_steps=600,
                         start=(40.0, 40.0)),
    "horizontal": ShipTask(field_size=150.0, target=(100.0, 75.0), goal="region", max_steps=600,
                           start=(40.0, 75.0)),
}


class ShipSteeringEnv(EnvBase):
    """The ship steering problem as a batched TorchRL env, one ship per batch element.

    Args:
        batch_size: number of parallel ships.

    Keyword Args:
        task: a name in :data:`TASKS` (``"gate"``, ``"region"``, ``"diagonal"``, ``"horizontal"``)
            or a :class:`ShipTask`.
        max_steps: overrides the task's ``T_max`` when given.
        reward_scale: factor on the squared distances (for example ``1 / field_size**2``).
        device: torch device.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ShipSteeringEnv(batch_size=[3], task="gate")
        >>> check_env_specs(env)
        >>> td = env.rollout(4)
        >>> td["next", "observation"].shape
        torch.Size([3, 4, 4])
        >>> env = ShipSteeringEnv(batch_size=[1], task="horizontal", max_steps=5)
        >>> td = env.reset()
        >>> td["observation"][0, :2]
        tensor([40., 75.])
    """

    def __init__(self, batch_size: Sequence[int] | torch.Size = (), *, task: str | ShipTask = "gate",
                 max_steps: int | None = None, reward_scale: float = 1.0,
                 device: str | torch.device = "cpu"):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        if isinstance(task, str):
            if task not in TASKS:
                raise ValueError(f"task must be one of {sorted(TASKS)} or a ShipTask, got {task!r}")
            task = TASKS[task]
        elif not isinstance(task, ShipTask):
            raise TypeError(f"task must be a str or ShipTask, got {type(task).__name__}")
        if max_steps is not None:
            task = replace(task, max_steps=max_steps)
        if not reward_scale > 0:
            raise ValueError(f"reward_scale must be > 0, got {reward_scale}")
        self.task = task
        self.reward_scale = float(reward_scale)
        bs = self.batch_size
        f = task.field_size
        low = torch.tensor([0.0, 0.0, -math.pi, -MAX_TURN_RATE], device=self.device)
        high = torch.tensor([f, f, math.pi, MAX_TURN_RATE], device=self.device)
        # The observation is unbounded: the ship may end its last step just outside the field.
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, 4), device=self.device),
            success=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device),
            shape=bs,
        )
        #: the box the state lives in while the episode runs (tile coders use it)
        self.state_low, self.state_high = low, high
        self.action_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(),
                                        shape=bs)
        self._state = torch.zeros(*bs, 4, device=self.device)
        self._steps = torch.zeros(bs, dtype=torch.long, device=self.device)
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(0)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else 0)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(bs, dtype=torch.bool, device=self.device) if mask is None else mask.reshape(bs)
        n = max(bs.numel(), 1)
        start = self.task.sample_start(n, self._generator, self.device).reshape(*bs, 4)
        self._state = torch.where(mask.unsqueeze(-1), start, self._state)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        false = torch.zeros(*bs, 1, dtype=torch.bool, device=self.device)
        return TensorDict(observation=self._state.clone(), success=false.clone(), done=false.clone(),
                          terminated=false.clone(), truncated=false.clone(), batch_size=bs, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(*self.batch_size)
        state = self._state
        nxt = ship_step(state, squash_turn_rate(action))
        self._steps = self._steps + 1
        success = self.task.success(state[..., :2], nxt[..., :2])
        terminated = success | self.task.out_of_bounds(nxt[..., :2])
        truncated = (self._steps >= self.task.max_steps) & ~terminated
        d2 = self.task.sq_distance(nxt[..., :2])
        missed = torch.where(terminated, self.task.max_steps - self._steps, torch.zeros_like(self._steps))
        reward = -self.reward_scale * d2 * (1 + missed.clamp_min(0).to(d2.dtype))
        self._state = nxt
        return TensorDict(
            observation=nxt.clone(), reward=reward.unsqueeze(-1), success=success.unsqueeze(-1),
            done=(terminated | truncated).unsqueeze(-1), terminated=terminated.unsqueeze(-1),
            truncated=truncated.unsqueeze(-1), batch_size=self.batch_size, device=self.device,
        )
