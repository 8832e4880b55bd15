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
    "step_count"   steps taken in the episode (part of the state)    [*B, 1] int64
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
from torchrl.data import Bounded, Categorical, Composite, Unbounded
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

    def sq_distance(self, xy: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
        """``[...]`` squared distances of positions ``[..., 2]`` to the target.

        ``target``: ``[..., 2]`` per-position targets instead of the task's.
        """
        if target is not None:
            return (xy - target).square().sum(-1)
        tx, ty = self.target  # Python floats: no tensor is built per call (this runs at every step)
        return (xy[..., 0] - tx).square() + (xy[..., 1] - ty).square()

    def out_of_bounds(self, xy: torch.Tensor) -> torch.Tensor:
        return ((xy < 0) | (xy > self.field_size)).any(-1)

    def success(self, xy: torch.Tensor, next_xy: torch.Tensor, *,
                next_sq_distance: torch.Tensor | None = None,
                target: torch.Tensor | None = None) -> torch.Tensor:
        """Did the move ``xy -> next_xy`` cross the gate (or end in the region)?

        ``next_sq_distance``: ``sq_distance(next_xy)`` when the caller has it already (region goal).
        ``target``: ``[..., 2]`` per-move targets instead of the task's.
        """
        if self.goal == "region":
            d2 = self.sq_distance(next_xy, target) if next_sq_distance is None else next_sq_distance
            return d2 <= self.radius**2
        tx, ty = self.target if target is None else target.unbind(-1)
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
    """The ship steering problem as a stateless, batched TorchRL env, one ship per batch element.

    The state travels in the tensordict (``"observation"`` and ``"step_count"``), as in TorchRL's
    ``PendulumEnv``. Built with the default ``batch_size=()`` the env is not batch-locked: a
    tensordict of any batch size steps that many ships, and ``rollout(...,
    break_when_any_done=False, break_when_all_done=True)`` steps only the ships still sailing.
    ``reset(td, set_state=True)`` (or ``rollout(..., tensordict=td, set_state=True)``) starts the
    episodes from the states in ``td["observation"]`` instead of drawing them from the task (the
    step count restarts at 0 unless ``td`` gives one).

    Args:
        batch_size: a fixed number of ships; ``()`` (default) takes it from the tensordict.

    Keyword Args:
        task: a name in :data:`TASKS` (``"gate"``, ``"region"``, ``"diagonal"``, ``"horizontal"``)
            or a :class:`ShipTask`.
        max_steps: overrides the task's ``T_max`` when given.
        reward_scale: factor on the squared distances (for example ``1 / field_size**2``).
        target_key: when given, every ship has its own ``[*B, 2]`` target under this key, part
            of the state (given at reset, the task's target when absent): reward and success
            measure against it. Ships with different subtargets on one field then share an env.
            Default ``None``: the task's target for every ship.
        generator: the ``torch.Generator`` that draws the starts (``set_seed`` seeds it);
            default: the env's own.
        device: torch device.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = ShipSteeringEnv(batch_size=[3], task="gate")
        >>> check_env_specs(env)
        >>> td = env.rollout(4)
        >>> td["next", "observation"].shape
        torch.Size([3, 4, 4])
        >>> env = ShipSteeringEnv(task="horizontal", max_steps=5)
        >>> env.reset(TensorDict(batch_size=[2]))["observation"][:, :2]
        tensor([[40., 75.],
                [40., 75.]])
        >>> start = TensorDict(
        ...     observation=torch.tensor([[50.0, 75.0, 1.5708, 0.0], [50.0, 75.0, 0.0, 0.0]]),
        ...     batch_size=[2])
        >>> straight = lambda td: td.set("action", torch.zeros(*td.shape, 1))
        >>> td = env.rollout(5, straight, tensordict=start, set_state=True)  # heading east, north
        >>> td["next", "observation"][:, -1, :2].round()
        tensor([[53., 75.],
                [50., 78.]])
    """

    batch_locked = False
    _supports_set_state = True

    def __init__(self, batch_size: Sequence[int] | torch.Size = (), *, task: str | ShipTask = "gate",
                 max_steps: int | None = None, reward_scale: float = 1.0,
                 target_key: str | None = None, generator: torch.Generator | None = None, device: str | torch.device = "cpu"):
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
        #: the box the state lives in while the episode runs (tile coders use it)
        self.state_low = torch.tensor([0.0, 0.0, -math.pi, -MAX_TURN_RATE], device=self.device)
        self.state_high = torch.tensor([f, f, math.pi, MAX_TURN_RATE], device=self.device)
        # The observation is unbounded: the ship may end its last step just outside the field.
        state = Composite(
            observation=Unbounded(shape=(*bs, 4), device=self.device),
            step_count=Bounded(0, task.max_steps, shape=(*bs, 1), dtype=torch.int64,
                               device=self.device),
            shape=bs,
        )
        if target_key is not None:
            if not isinstance(target_key, str) or not target_key or target_key in state.keys():
                raise ValueError(f"target_key must be a new str key, got {target_key!r}")
            state[target_key] = Unbounded(shape=(*bs, 2), device=self.device)
        self.target_key = target_key
        self.observation_spec = state.clone().set(
            "success", Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device))
        self.state_spec = state
        self.action_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(),
                                        shape=bs)
        if generator is None:
            generator = torch.Generator(device=self.device).manual_seed(0)
        elif not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        self.generator = generator

    def _set_seed(self, seed: int | None) -> None:
        self.generator.manual_seed(int(seed) if seed is not None else 0)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        bs = self.batch_size if tensordict is None else tensordict.batch_size
        if kwargs.get("set_state") and "observation" in tensordict.keys():
            state = tensordict.get("observation").to(self.device, torch.float32).clone()
            steps = tensordict.get("step_count", None)
            if steps is None:
                steps = torch.zeros(*bs, 1, dtype=torch.int64, device=self.device)
            else:
                steps = steps.clone()
        else:
            state = self.task.sample_start(max(bs.numel(), 1), self.generator, self.device)
            state = state.reshape(*bs, 4)
            steps = torch.zeros(*bs, 1, dtype=torch.int64, device=self.device)
        false = torch.zeros(*bs, 1, dtype=torch.bool, device=self.device)
        out = TensorDict(observation=state, step_count=steps, success=false, done=false.clone(),
                         terminated=false.clone(), truncated=false.clone(), batch_size=bs,
                         device=self.device)
        if self.target_key is not None:
            given = None if tensordict is None else tensordict.get(self.target_key, None)
            if given is None:
                given = torch.tensor(self.task.target, device=self.device).expand(*bs, 2)
            out.set(self.target_key, given.to(self.device, torch.float32).clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        task = self.task
        state = tensordict.get("observation")
        steps = tensordict.get("step_count") + 1
        nxt = ship_step(state, squash_turn_rate(tensordict.get("action").squeeze(-1)))
        target = None if self.target_key is None else tensordict.get(self.target_key)
        d2 = task.sq_distance(nxt[..., :2], target)
        success = task.success(state[..., :2], nxt[..., :2], next_sq_distance=d2, target=target)
        success = success.unsqueeze(-1)
        terminated = success | task.out_of_bounds(nxt[..., :2]).unsqueeze(-1)
        truncated = (steps >= task.max_steps) & ~terminated
        # eq. 4.11: an early end pays the last distance once more for every step left
        missed = torch.where(terminated, task.max_steps - steps, 0).clamp_min_(0)
        reward = d2.unsqueeze(-1) * (missed.to(d2.dtype) + 1).mul_(-self.reward_scale)
        out = TensorDict(
            observation=nxt, step_count=steps, reward=reward, success=success,
            done=terminated | truncated, terminated=terminated, truncated=truncated,
            batch_size=tensordict.batch_size, device=self.device,
        )
        if target is not None:
            out.set(self.target_key, target)
        return out
