"""Actor and critic networks for the levels of a hierarchy.

Both are TorchRL ``MLP`` s over the concatenation of their inputs; an optional
``observation_dims`` selects part of the first input, which is how HIRO hides x and y
from the low level while the goal still speaks about them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ValueOperator


class BoundedMLP(nn.Module):
    """An MLP whose first input may be sliced and whose output may be squashed into a box.

    Args:
        in_features: size of the concatenated inputs (after slicing the first).
        out_features: output size.

    Keyword Args:
        num_cells: hidden layer sizes.
        observation_dims: indices kept from the first input (``None`` keeps all).
        low / high: if given, the output is ``low + (tanh(x) + 1) / 2 * (high - low)``.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        num_cells: Sequence[int] = (300, 300),
        observation_dims: Sequence[int] | None = None,
        low: torch.Tensor | None = None,
        high: torch.Tensor | None = None,
    ):
        super().__init__()
        self.mlp = MLP(in_features=in_features, out_features=out_features, num_cells=list(num_cells), activation_class=nn.ReLU)
        if observation_dims is None:
            self.observation_dims = None
        else:
            self.register_buffer("observation_dims", torch.as_tensor(list(observation_dims), dtype=torch.long))
        if (low is None) != (high is None):
            raise ValueError("low and high must be given together")
        if low is None:
            self.low = self.high = None
        else:
            self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if self.observation_dims is not None:
            inputs = (inputs[0].index_select(-1, self.observation_dims), *inputs[1:])
        out = self.mlp(*inputs)
        if self.low is not None:
            out = self.low + (torch.tanh(out) + 1) * 0.5 * (self.high - self.low)
        return out


def spec_bounds(spec: Bounded) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of one element of a Bounded spec (env batch dims dropped)."""
    if not isinstance(spec, Bounded):
        raise TypeError(f"the output spec must be a Bounded spec, got {type(spec).__name__}")
    # Drop any env batch dims: the bounds of one element.
    low, high = spec.space.low, spec.space.high
    while low.ndim > 1:
        low, high = low[0], high[0]
    return low, high


def make_actor(
    in_keys: Sequence[NestedKey],
    out_key: NestedKey,
    spec: Bounded,
    in_features: int,
    *,
    num_cells: Sequence[int] = (300, 300),
    observation_dims: Sequence[int] | None = None,
) -> TensorDictModule:
    """A deterministic actor ``in_keys -> out_key`` squashed into ``spec``'s box.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(2,)), 6, num_cells=(8,))
        >>> td = actor(TensorDict(observation=torch.zeros(3, 4), goal=torch.zeros(3, 2), batch_size=[3]))
        >>> td["action"].shape
        torch.Size([3, 2])
    """
    low, high = spec_bounds(spec)
    net = BoundedMLP(in_features, low.shape[-1], num_cells=num_cells, observation_dims=observation_dims, low=low, high=high)
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=[out_key])


def make_critic(
    in_keys: Sequence[NestedKey],
    in_features: int,
    *,
    num_cells: Sequence[int] = (300, 300),
    observation_dims: Sequence[int] | None = None,
) -> ValueOperator:
    """A state-action value ``Q(in_keys) -> "state_action_value"`` (the key TorchRL's losses read).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(["observation", "action"], 6, num_cells=(8,))
        >>> td = critic(TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(3, 2), batch_size=[3]))
        >>> td["state_action_value"].shape
        torch.Size([3, 1])
    """
    net = BoundedMLP(in_features, 1, num_cells=num_cells, observation_dims=observation_dims)
    # Explicit out key: ValueOperator would name it "state_value" when no in_key is "action".
    return ValueOperator(net, in_keys=list(in_keys), out_keys=["state_action_value"])
