"""A batched, torch-native point-mass navigation task with a far target.

The point moves by ``max_speed * action`` per step (actions in [-1, 1]^2) inside an
open square arena or a maze made of square wall cells; moves into a wall slide along
it (each axis is tried separately). The task is to be within ``success_radius`` of the
target at the episode's last step, HIRO's success rule for its Ant tasks, scaled down.

Keys (TorchRL names):
    "observation"  the position (x, y)                         [*B, 2]
    "target"       the task goal the high level conditions on  [*B, 2]
    ("next", "reward")  -L2 distance to the target after the move
    ("next", "success") distance < success_radius                [*B, 1] bool
    "done" / "terminated" / "truncated": episodes end only by truncation at ``max_steps``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from torchrl_hrl._batched_env import BatchedTorchEnv

#: HIRO's AntMaze layout (1 = wall, "r" = start), used here with small cells.
U_MAZE: tuple[tuple, ...] = (
    (1, 1, 1, 1, 1),
    (1, "r", 0, 0, 1),
    (1, 1, 1, 0, 1),
    (1, 0, 0, 0, 1),
    (1, 1, 1, 1, 1),
)


def maze_walls(layout: Sequence[Sequence], cell: float) -> torch.Tensor:
    """Wall rectangles ``[W, 4]`` as (x_lo, y_lo, x_hi, y_hi) for a maze layout.

    Row ``i`` of the layout is at y = (i - i_start) * cell and column ``j`` at
    x = (j - j_start) * cell, so the start cell "r" is centred on the origin and
    the layout reads top-down the way HIRO's maze is drawn with y growing downwards.
    """
    starts = [(i, j) for i, row in enumerate(layout) for j, v in enumerate(row) if v == "r"]
    if len(starts) != 1:
        raise ValueError(f"layout must hold exactly one start cell 'r', found {len(starts)}")
    i0, j0 = starts[0]
    rects = [
        ((j - j0 - 0.5) * cell, (i - i0 - 0.5) * cell, (j - j0 + 0.5) * cell, (i - i0 + 0.5) * cell)
        for i, row in enumerate(layout)
        for j, v in enumerate(row)
        if v == 1
    ]
    return torch.tensor(rects, dtype=torch.float32).reshape(-1, 4)


class PointNavEnv(BatchedTorchEnv):
    """Point-mass navigation to a far target, batched over ``batch_size`` envs.

    Args:
        batch_size: number of parallel points (``[]`` for one).

    Keyword Args:
        maze: ``None`` for an open square arena of half-width ``arena``; ``"u"`` for
            HIRO's U-shaped maze; or any layout of rows with 1 (wall), 0 (free), "r" (start).
        cell: maze cell width.
        arena: half-width of the open arena (ignored with a maze).
        max_speed: distance covered per step at full action.
        max_steps: episode length (truncation).
        target: a fixed target ``(x, y)``; if ``None`` each reset draws one uniformly
            from ``target_low``..``target_high``.
        target_low / target_high: the training target box.
        success_radius: distance under which the point counts as at the target.
        start_noise: the start is the origin plus U(-start_noise, start_noise) per axis.
        device: torch device.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = PointNavEnv(batch_size=[4], target=(8.0, 8.0))
        >>> check_env_specs(env)
        >>> td = env.rollout(5)
        >>> td["next", "reward"].shape
        torch.Size([4, 5, 1])
    """

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        maze: str | Sequence[Sequence] | None = None,
        cell: float = 4.0,
        arena: float = 10.0,
        max_speed: float = 0.5,
        max_steps: int = 50,
        target: Sequence[float] | None = None,
        target_low: Sequence[float] = (-10.0, -10.0),
        target_high: Sequence[float] = (10.0, 10.0),
        success_radius: float = 1.0,
        start_noise: float = 0.1,
        device: str | torch.device = "cpu",
    ):
        super().__init__(batch_size, device)
        if max_steps <= 0:
            raise ValueError(f"max_steps must be a positive int, got {max_steps}")
        if max_speed <= 0:
            raise ValueError(f"max_speed must be > 0, got {max_speed}")
        if success_radius <= 0:
            raise ValueError(f"success_radius must be > 0, got {success_radius}")
        if maze is None:
            self.walls = torch.zeros(0, 4, device=self.device)
            lo = torch.full((2,), -arena)
            hi = torch.full((2,), arena)
        else:
            layout = U_MAZE if maze == "u" else maze
            if isinstance(layout, str):
                raise ValueError(f"maze must be None, 'u' or a layout of rows, got {maze!r}")
            self.walls = maze_walls(layout, cell).to(self.device)
            lo = self.walls[:, :2].min(0).values
            hi = self.walls[:, 2:].max(0).values
        self.bounds_low = lo.to(self.device)
        self.bounds_high = hi.to(self.device)
        self.max_speed = float(max_speed)
        self.max_steps = int(max_steps)
        self.success_radius = float(success_radius)
        self.start_noise = float(start_noise)
        self.fixed_target = (
            None if target is None else torch.as_tensor(target, dtype=torch.float32, device=self.device)
        )
        self.target_low = torch.as_tensor(target_low, dtype=torch.float32, device=self.device)
        self.target_high = torch.as_tensor(target_high, dtype=torch.float32, device=self.device)
        for name, value in (("target", self.fixed_target), ("target_low", self.target_low),
                            ("target_high", self.target_high)):
            if value is not None and value.shape != (2,):
                raise ValueError(f"{name} must hold 2 numbers (x, y), got shape {tuple(value.shape)}")
        if (self.target_low > self.target_high).any():
            raise ValueError("target_low must be <= target_high on both axes")

        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(self.bounds_low.expand(*bs, 2), self.bounds_high.expand(*bs, 2),
                                shape=(*bs, 2), device=self.device),
            target=Unbounded(shape=(*bs, 2), device=self.device),
            success=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device),
            shape=bs,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self._position = torch.zeros(*bs, 2, device=self.device)
        self._target = torch.zeros(*bs, 2, device=self.device)
        self._steps = torch.zeros(bs, dtype=torch.long, device=self.device)

    def _rand(self, *shape) -> torch.Tensor:
        return torch.rand(shape, generator=self._generator, device=self.device)

    def _in_wall(self, pos: torch.Tensor) -> torch.Tensor:
        if self.walls.numel() == 0:
            return torch.zeros(pos.shape[:-1], dtype=torch.bool, device=self.device)
        p = pos.unsqueeze(-2)  # [..., 1, 2] against walls [W, 4]
        inside = (p >= self.walls[:, :2]) & (p <= self.walls[:, 2:])
        return inside.all(-1).any(-1)

    def _observe(self, reward: torch.Tensor | None = None) -> TensorDict:
        distance = (self._position - self._target).norm(dim=-1, keepdim=True)
        truncated = (self._steps >= self.max_steps).unsqueeze(-1)
        return self._output(
            torch.zeros_like(truncated),
            truncated,
            reward,
            observation=self._position.clone(),
            target=self._target.clone(),
            success=distance < self.success_radius,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        bs = self.batch_size
        mask = self._reset_mask(tensordict)
        start = (2 * self._rand(*bs, 2) - 1) * self.start_noise
        if self.fixed_target is not None:
            target = self.fixed_target.expand(*bs, 2)
        else:
            target = self.target_low + (self.target_high - self.target_low) * self._rand(*bs, 2)
        m = mask.unsqueeze(-1)
        self._position = torch.where(m, start, self._position)
        self._target = torch.where(m, target, self._target)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        return self._observe()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").clamp(-1.0, 1.0)
        move = self.max_speed * action
        pos = self._position
        # Slide along walls: apply the x move, undo it where it enters a wall, then y.
        for axis in range(2):
            trial = pos.clone()
            trial[..., axis] = trial[..., axis] + move[..., axis]
            trial = torch.maximum(torch.minimum(trial, self.bounds_high), self.bounds_low)
            blocked = self._in_wall(trial).unsqueeze(-1)
            pos = torch.where(blocked, pos, trial)
        self._position = pos
        self._steps = self._steps + 1
        reward = -(self._position - self._target).norm(dim=-1, keepdim=True)
        return self._observe(reward)
