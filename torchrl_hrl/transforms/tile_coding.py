"""CMAC tile coding: one active tile per tiling, tilings shifted by equidistant offsets.

Thesis section 4.3 (after Albus' CMAC and Sutton & Barto's tile coding): the bounded state
box is cut into a grid of tiles; each tile is a binary feature, 1 when the state lies in it.
With ``k`` tilings, tiling ``i`` is shifted by ``i / k`` of a tile width along every
dimension and gets one extra tile per dimension, so that every state in the box activates
exactly one tile of each tiling, ``k`` features in all.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["TileCoder", "TileCoding"]


class TileCoder(torch.nn.Module):
    """Maps ``[..., D]`` states to the indices of their active tiles (or a binary feature vector).

    Args:
        low / high: the state box, ``D`` numbers each; states outside are clamped into it.
        num_tiles: tiles per dimension of one tiling (``D`` ints).

    Keyword Args:
        num_tilings: number of tilings; tiling ``i`` is offset by ``i / num_tilings`` of a tile.
            With more than one tiling each has ``num_tiles + 1`` tiles per dimension.

    Attributes:
        num_features: total number of tiles over all tilings.
        tiles_per_tiling: number of tiles in one tiling.

    Examples:
        >>> import torch
        >>> coder = TileCoder([0.0, 0.0], [10.0, 10.0], [2, 2])
        >>> coder.num_features
        4
        >>> coder(torch.tensor([[1.0, 1.0], [9.0, 1.0], [9.0, 9.0]]))
        tensor([[0],
                [2],
                [3]])
        >>> coder = TileCoder([0.0], [10.0], [2], num_tilings=2)
        >>> coder(torch.tensor([[4.0], [6.0]]))  # tiling 1 is shifted by half a tile
        tensor([[0, 4],
                [1, 4]])
        >>> coder.dense(torch.tensor([[4.0]]))
        tensor([[1., 0., 0., 0., 1., 0.]])
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], num_tiles: Sequence[int], *,
                 num_tilings: int = 1):
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float32).flatten()
        high_t = torch.as_tensor(high, dtype=torch.float32).flatten()
        if isinstance(num_tiles, int):
            raise ValueError(f"num_tiles must be a sequence of ints, one per dimension, got {num_tiles!r}")
        tiles = [check_positive_int(n, "num_tiles") for n in num_tiles]
        if not (low_t.numel() == high_t.numel() == len(tiles)) or not tiles:
            raise ValueError(f"low, high and num_tiles must have the same non-zero length, got "
                             f"{low_t.numel()}, {high_t.numel()}, {len(tiles)}")
        if not (high_t > low_t).all():
            raise ValueError(f"high must be > low in every dimension, got low={low_t.tolist()} high={high_t.tolist()}")
        self.num_tilings = check_positive_int(num_tilings, "num_tilings")
        extra = 1 if self.num_tilings > 1 else 0
        bins = torch.tensor(tiles) + extra
        strides = torch.ones(len(tiles), dtype=torch.long)
        for d in range(len(tiles) - 2, -1, -1):
            strides[d] = strides[d + 1] * bins[d + 1]
        self.num_dims = len(tiles)
        self.num_tiles = tiles
        self.tiles_per_tiling = int(bins.prod())
        self.num_features = self.tiles_per_tiling * self.num_tilings
        self.register_buffer("low", low_t)
        self.register_buffer("high", high_t)
        self.register_buffer("width", (high_t - low_t) / torch.tensor(tiles, dtype=torch.float32))
        self.register_buffer("bins", bins)
        self.register_buffer("strides", strides)
        self.register_buffer("offsets", torch.arange(self.num_tilings, dtype=torch.float32) / self.num_tilings)
        self.register_buffer("base", torch.arange(self.num_tilings) * self.tiles_per_tiling)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """``[..., num_tilings]`` global indices of the active tiles, tiling ``i`` in its own block."""
        if state.shape[-1] != self.num_dims:
            raise ValueError(f"state must end in {self.num_dims} dims, got shape {tuple(state.shape)}")
        scaled = (torch.minimum(torch.maximum(state, self.low), self.high) - self.low) / self.width
        # [..., K, D]: the coordinate of each tiling's grid, shifted by its offset.
        cells = torch.floor(scaled.unsqueeze(-2) + self.offsets.unsqueeze(-1)).long()
        cells = torch.minimum(cells.clamp_min(0), self.bins - 1)
        return (cells * self.strides).sum(-1) + self.base

    def dense(self, state: torch.Tensor) -> torch.Tensor:
        """The binary feature vector ``[..., num_features]`` (eq. 4.8)."""
        index = self(state)
        out = torch.zeros(*index.shape[:-1], self.num_features, dtype=torch.float32, device=index.device)
        return out.scatter_(-1, index, 1.0)

    def extra_repr(self) -> str:
        return f"num_tiles={self.num_tiles}, num_tilings={self.num_tilings}, num_features={self.num_features}"


class TileCoding(Transform):
    """Writes the CMAC features of an observation under a new key.

    Args:
        coder: a :class:`TileCoder` for the observation's box.

    Keyword Args:
        in_key (NestedKey): the state entry. Defaults to ``"observation"``.
        out_key (NestedKey): where the features go. Defaults to ``"features"``.
        as_index (bool): write the ``[*B, num_tilings]`` int64 indices of the active tiles
            (compact; what linear policies over tiles gather with) instead of the binary
            ``[*B, num_features]`` float vector. Defaults to ``False``.

    The features are written at reset and at every step, and registered in the observation
    spec. As ``forward`` it also codes a batch of stored transitions (``in_key`` and
    ``("next", in_key)`` when present).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs.ship_steering import ShipSteeringEnv
        >>> base = ShipSteeringEnv(batch_size=[2], task="gate")
        >>> coder = TileCoder(base.state_low, base.state_high, [10, 10, 10, 5])
        >>> env = TransformedEnv(base, TileCoding(coder, as_index=True))
        >>> check_env_specs(env)
        >>> env.rollout(3)["next", "features"].shape
        torch.Size([2, 3, 1])
        >>> dense = TileCoding(coder)
        >>> dense(env.reset())["features"].sum(-1)
        tensor([1., 1.])
    """

    def __init__(self, coder: TileCoder, *, in_key: NestedKey = "observation", out_key: NestedKey = "features",
                 as_index: bool = False):
        if not isinstance(coder, TileCoder):
            raise TypeError(f"coder must be a TileCoder, got {type(coder).__name__}")
        in_key, out_key = check_key(in_key, "in_key"), check_key(out_key, "out_key")
        if in_key == out_key:
            raise ValueError(f"out_key must differ from in_key, got {out_key!r} for both")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.coder = coder
        self.as_index = bool(as_index)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self.coder(obs) if self.as_index else self.coder.dense(obs)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self._call(tensordict)
        nxt = tensordict.get("next", None)
        if isinstance(nxt, TensorDictBase) and self.in_keys[0] in nxt.keys(True, True):
            self._call(nxt)
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = list(observation_spec.keys(True, True))
        if self.in_keys[0] not in keys:
            raise ValueError(f"TileCoding: in_key={self.in_keys[0]!r} is not in the observation spec; "
                             f"available keys are {keys}")
        spec = observation_spec[self.in_keys[0]]
        if spec.shape[-1:] != (self.coder.num_dims,):
            raise ValueError(f"TileCoding: {self.in_keys[0]!r} has shape {tuple(spec.shape)}, the coder "
                             f"expects {self.coder.num_dims} dims")
        lead = spec.shape[:-1]
        if self.as_index:
            out = Bounded(0, self.coder.num_features - 1, shape=(*lead, self.coder.num_tilings),
                          dtype=torch.long, device=spec.device)
        else:
            out = Bounded(0.0, 1.0, shape=(*lead, self.coder.num_features), dtype=torch.float32,
                          device=spec.device)
        observation_spec[self.out_keys[0]] = out
        return observation_spec
