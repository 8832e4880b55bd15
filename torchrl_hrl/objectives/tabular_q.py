"""Q-learning over tile features with an epsilon-greedy policy (thesis eq. 4.7), batched.

``Q(s, a) = sum_j phi_j(s) q[j, a]`` over the active tiles of a CMAC coding; with one tiling
this is a table. A batch of transitions is applied at once: transitions that share a
``(tile, action)`` pair are averaged and applied with the rate ``1 - (1 - alpha)^n`` of ``n``
successive updates towards the same target, so a batch of ``n`` copies of one transition
moves ``q`` exactly as ``n`` sequential updates would (for one tiling).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["TileQLearning"]


class TileQLearning(torch.nn.Module):
    """Linear Q-learning over tile indices, with an epsilon-greedy action choice.

    Args:
        num_features: number of tiles (``TileCoder.num_features``).
        num_actions: number of discrete actions (subtasks at the top level).

    Keyword Args:
        lr: the step size ``alpha`` (per transition, shared over the active tiles).
        gamma: discount; ``1.0`` for the thesis's finite-horizon top level.
        epsilon: exploration rate of :meth:`act`.
        init_value: initial ``Q`` (0 is optimistic when rewards are punishments).
        generator: ``torch.Generator`` for the exploration draws.

    Attributes:
        keys: ``features`` (``"features"``, ``[N, K]`` int64), ``action`` (``"action"``, ``[N]``),
            ``reward`` (``("next", "reward")``), ``next_features`` (``("next", "features")``),
            ``terminated`` (``("next", "terminated")``: no bootstrap), all settable with :meth:`set_keys`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = TileQLearning(3, 2, lr=0.5, gamma=1.0, epsilon=0.0)
        >>> batch = TensorDict(features=torch.tensor([[0], [0]]), action=torch.tensor([1, 1]),
        ...     next=TensorDict(reward=torch.tensor([-2.0, -2.0]), features=torch.tensor([[1], [1]]),
        ...                     terminated=torch.tensor([True, True]), batch_size=[2]), batch_size=[2])
        >>> out = q(batch)  # two identical updates: q = -2 * (1 - 0.5 ** 2)
        >>> q.values(torch.tensor([[0]]))
        tensor([[ 0.0000, -1.5000]])
        >>> q.act(torch.tensor([[0], [0]]))  # greedy: action 0 still has the optimistic 0
        tensor([0, 0])
    """

    @dataclass
    class _Keys:
        features: NestedKey = "features"
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        next_features: NestedKey = ("next", "features")
        terminated: NestedKey = ("next", "terminated")

    def __init__(self, num_features: int, num_actions: int, *, lr: float = 0.1, gamma: float = 1.0,
                 epsilon: float = 0.2, init_value: float = 0.0, generator: torch.Generator | None = None):
        super().__init__()
        self.num_features = check_positive_int(num_features, "num_features")
        self.num_actions = check_positive_int(num_actions, "num_actions")
        if not 0.0 < lr <= 1.0:
            raise ValueError(f"lr must be in (0, 1], got {lr}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        self.lr, self.gamma, self.epsilon = float(lr), float(gamma), float(epsilon)
        self.register_buffer("table", torch.full((self.num_features, self.num_actions), float(init_value)))
        self.generator = generator
        self.keys = self._Keys()

    def set_keys(self, **kwargs) -> None:
        for name, key in kwargs.items():
            if name not in self._Keys.__dataclass_fields__:
                raise ValueError(f"{name} is not an accepted key; accepted: {sorted(self._Keys.__dataclass_fields__)}")
            setattr(self.keys, name, check_key(key, name))

    def values(self, index: torch.Tensor) -> torch.Tensor:
        """``Q(s, .)`` ``[..., num_actions]`` from the ``[..., K]`` active tiles."""
        if index.dtype != torch.long:
            raise TypeError(f"index must hold int64 tile indices, got {index.dtype}")
        return self.table[index].sum(-2)

    def act(self, index: torch.Tensor, epsilon: float | None = None) -> torch.Tensor:
        """Epsilon-greedy actions ``[...]``; ties between greedy actions are broken uniformly."""
        eps = self.epsilon if epsilon is None else float(epsilon)
        q = self.values(index)
        shape = q.shape[:-1]
        tie = torch.rand(q.shape, generator=self.generator, device=q.device)
        greedy = torch.where(q >= q.max(-1, keepdim=True).values, tie, torch.full_like(tie, -1.0)).argmax(-1)
        if eps <= 0.0:
            return greedy
        explore = torch.rand(shape, generator=self.generator, device=q.device) < eps
        rand = torch.randint(self.num_actions, shape, generator=self.generator, device=q.device)
        return torch.where(explore, rand, greedy)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """One batched Q-learning update; returns ``td_error`` statistics."""
        k = self.keys
        index = tensordict.get(k.features)
        n, ntil = index.shape[0], index.shape[-1]
        action = tensordict.get(k.action).reshape(n).long()
        reward = tensordict.get(k.reward).reshape(n).to(self.table.dtype)
        term = tensordict.get(k.terminated).reshape(n).bool()
        nxt = self.values(tensordict.get(k.next_features)).max(-1).values
        target = reward + self.gamma * torch.where(term, torch.zeros_like(nxt), nxt)
        q_sa = self.values(index).gather(-1, action[:, None]).squeeze(-1)
        delta = target - q_sa
        flat = (index.reshape(n, ntil) * self.num_actions + action[:, None]).reshape(-1)
        size = self.num_features * self.num_actions
        count = torch.zeros(size, device=flat.device).index_add_(0, flat, torch.ones_like(flat, dtype=torch.float32))
        total = torch.zeros(size, dtype=delta.dtype, device=flat.device).index_add_(
            0, flat, delta.repeat_interleave(ntil))
        hit = count > 0
        rate = 1.0 - (1.0 - self.lr) ** count[hit]
        self.table.view(-1)[hit] += rate * total[hit] / count[hit] / ntil
        return TensorDict(td_error=delta.abs().mean(), q_mean=q_sa.mean())
