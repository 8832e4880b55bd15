"""Actor and critic networks for the levels of a hierarchy.

Both are TorchRL ``MLP`` s over the concatenation of their inputs; an optional
``observation_dims`` selects part of the first input, which is how HIRO hides x and y
from the low level while the goal still speaks about them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey, unravel_key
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


def spec_bounds(spec: Bounded, batch_dims: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)`` of one env element of a Bounded spec: its env batch dims dropped.

    With ``batch_dims=None`` every leading dim is dropped (the bounds of one action vector);
    pass the env's number of batch dims to keep the dims that follow them, for example the
    agent dim of a group's action spec ``[*B, n_agents, act_dim]``, so that every agent keeps
    its own bounds (``[n_agents, act_dim]``).

    Args:
        spec (Bounded): the action (or goal) spec, with or without env batch dims.
        batch_dims (int, optional): how many leading dims are env batch dims. Defaults to
            ``None``: all but the last.

    Raises:
        TypeError: if ``spec`` is not Bounded.
        ValueError: if ``batch_dims`` is out of range, or if the bounds differ along a
            dropped dim (they would be lost: pass ``batch_dims`` to keep them).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> high = torch.tensor([[1.0], [2.0]])
        >>> spec = Bounded(-high, high, shape=(2, 1))
        >>> spec_bounds(spec.expand(4, 2, 1), batch_dims=1)[1]  # 4 envs, 2 agents
        tensor([[1.],
                [2.]])
    """
    if not isinstance(spec, Bounded):
        raise TypeError(f"the output spec must be a Bounded spec, got {type(spec).__name__}")
    low, high = spec.space.low, spec.space.high
    if low.ndim == 0:
        raise ValueError("the spec must have a feature dim (shape [..., dim]), got a scalar spec")
    drop = low.ndim - 1 if batch_dims is None else batch_dims
    if isinstance(drop, bool) or not isinstance(drop, int) or not 0 <= drop < low.ndim:
        raise ValueError(
            f"batch_dims must be an int in [0, {low.ndim - 1}] for a spec of shape "
            f"{tuple(low.shape)}, got {batch_dims!r}"
        )
    flat_low, flat_high = low.reshape(-1, *low.shape[drop:]), high.reshape(-1, *high.shape[drop:])
    if not ((flat_low == flat_low[0]).all() and (flat_high == flat_high[0]).all()):
        raise ValueError(
            f"the bounds of the spec of shape {tuple(low.shape)} differ along its first {drop} "
            "dim(s), which spec_bounds drops; pass batch_dims (the env's batch dims) to keep "
            "per-agent bounds"
        )
    return flat_low[0], flat_high[0]


def group_of(keys: Sequence[NestedKey]) -> tuple[str, ...]:
    """The namespace every key of ``keys`` lives in: their longest common parent (``()``: the root).

    Outputs of a module follow their inputs there, so that per-agent inputs such as
    ``("agents", "observation")`` give per-agent outputs such as
    ``("agents", "state_action_value")``.

    Examples:
        >>> group_of([("agents", "observation"), ("agents", "action")])
        ('agents',)
        >>> group_of(["observation", ("agents", "action")])
        ()
    """
    parents = [unravel_key(k) for k in keys]
    parents = [(k,) if isinstance(k, str) else k for k in parents]
    parents = [k[:-1] for k in parents]
    if not parents:
        return ()
    common = parents[0]
    for p in parents[1:]:
        n = 0
        while n < min(len(common), len(p)) and common[n] == p[n]:
            n += 1
        common = common[:n]
    return common


def in_group(group: tuple[str, ...], name: str) -> NestedKey:
    """``name`` inside ``group`` (a plain str at the root)."""
    return unravel_key((*group, name))


def make_actor(
    in_keys: Sequence[NestedKey],
    out_key: NestedKey,
    spec: Bounded,
    in_features: int,
    *,
    num_cells: Sequence[int] = (300, 300),
    observation_dims: Sequence[int] | None = None,
    batch_dims: int | None = None,
) -> TensorDictModule:
    """A deterministic actor ``in_keys -> out_key`` squashed into ``spec``'s box.

    The network is shared by every element of the input's batch (agents included); the box
    is :func:`spec_bounds` of ``spec`` and broadcasts over the batch, so a group's action spec
    with ``batch_dims`` (the env's batch dims) keeps each agent's own bounds.

    Args:
        in_keys (sequence of NestedKey): the inputs, concatenated on their last dim.
        out_key (NestedKey): where the action is written.
        spec (Bounded): the action box.
        in_features (int): size of the concatenated inputs (after ``observation_dims``).

    Keyword Args:
        num_cells (sequence of int): hidden layer sizes. Defaults to ``(300, 300)``.
        observation_dims (sequence of int, optional): indices kept from the first input.
        batch_dims (int, optional): the env batch dims of ``spec`` (see :func:`spec_bounds`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(2,)), 6, num_cells=(8,))
        >>> td = actor(TensorDict(observation=torch.zeros(3, 4), goal=torch.zeros(3, 2), batch_size=[3]))
        >>> td["action"].shape
        torch.Size([3, 2])
    """
    low, high = spec_bounds(spec, batch_dims)
    net = BoundedMLP(in_features, low.shape[-1], num_cells=num_cells,
                     observation_dims=observation_dims, low=low, high=high)
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=[out_key])


def make_critic(
    in_keys: Sequence[NestedKey],
    in_features: int,
    *,
    num_cells: Sequence[int] = (300, 300),
    observation_dims: Sequence[int] | None = None,
) -> ValueOperator:
    """A state-action value ``Q(in_keys) -> "state_action_value"`` (the key TorchRL's losses read).

    The value is written beside the inputs: at the root for root inputs, at
    ``(group, "state_action_value")`` when every input lives in ``group`` (per-agent values
    for per-agent inputs; point the loss's ``state_action_value`` key there).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(["observation", "action"], 6, num_cells=(8,))
        >>> td = critic(TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(3, 2), batch_size=[3]))
        >>> td["state_action_value"].shape
        torch.Size([3, 1])
        >>> keys = [("agents", "observation"), ("agents", "action")]
        >>> critic = make_critic(keys, 6, num_cells=(8,))
        >>> critic.out_keys
        [('agents', 'state_action_value')]
    """
    net = BoundedMLP(in_features, 1, num_cells=num_cells, observation_dims=observation_dims)
    # Explicit out key: ValueOperator would name it "state_value" when no in_key is "action".
    out_key = in_group(group_of(in_keys), "state_action_value")
    return ValueOperator(net, in_keys=list(in_keys), out_keys=[out_key])
