"""Path integrated gradients: integrated gradients along a piecewise-linear path of points.

For a path ``p_0, p_1, ..., p_{P-1}`` the gradient of ``F`` is integrated along each straight
segment ``p_i -> p_{i+1}``: segment ``i`` is the integrated gradients of ``F`` at ``p_{i+1}`` from
the baseline ``p_i``. Completeness holds per segment, so the attributions of all segments sum to
``F(p_{P-1}) - F(p_0)``; a straight path (``P = 2``) is plain integrated gradients.

All segments of all rows are one batch of ``(P - 1) * rows`` rows to
:func:`~torchrl_hrl.attribution.integrated_gradients`: one forward and one backward for the whole
path (chunked when ``max_rows_per_chunk`` is given).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_hrl._checks import check_key
from torchrl_hrl.attribution.integrated_gradients import (
    Inputs,
    _float_keys,
    integrated_gradients,
)

__all__ = ["PathAttribution", "path_integrated_gradients"]


@dataclass
class PathAttribution:
    """What :func:`path_integrated_gradients` returns (``S = P - 1`` segments, ``N`` rows).

    Attributes:
        segments (Tensor or TensorDict): the attributions of each segment, ``[S, N, *features]``
            (a TensorDict of batch ``[S, N, ...]`` for TensorDict paths).
        total (Tensor or TensorDict): their sum over the segments, ``[N, *features]``.
        per_point (Tensor): each segment's attribution summed over all features, ``[S, N]``: what
            the move from point ``i`` to point ``i + 1`` contributed to ``F``.
        per_group (dict): group name -> that group's features summed, ``[S, N]``.
        delta (Tensor): ``F(end) - F(start) - sum(per_point)`` per row, ``[N]``.
        start_output (Tensor): ``F(p_0)`` per row, ``[N]``.
        end_output (Tensor): ``F(p_{P-1})`` per row, ``[N]``.
    """

    segments: Inputs
    total: Inputs
    per_point: torch.Tensor
    per_group: dict
    delta: torch.Tensor
    start_output: torch.Tensor
    end_output: torch.Tensor


def _check_groups(groups, path: Inputs) -> dict:
    """``groups`` as name -> feature indices (tensor paths) or name -> keys (TensorDict paths)."""
    if isinstance(path, torch.Tensor):
        if groups is None:
            return {}
        width = path.shape[-1]
        out = {}
        for name, idx in groups.items():
            idx = list(range(width))[idx] if isinstance(idx, slice) else list(idx)
            bad = [i for i in idx if isinstance(i, bool) or not isinstance(i, int)
                   or not -width <= i < width]
            if bad or not idx:
                raise ValueError(f"groups[{name!r}] must be feature indices in 0..{width - 1} of "
                                 f"the path's last dim, got {idx}")
            out[name] = idx
        return out
    keys = _float_keys(path)
    if groups is None:
        return {k: [k] for k in keys}
    out = {}
    for name, members in groups.items():
        members = [members] if isinstance(members, (str, tuple)) else list(members)
        members = [check_key(m, f"groups[{name!r}]") for m in members]
        missing = [m for m in members if m not in keys]
        if missing:
            raise ValueError(f"groups[{name!r}] names {missing}, which are not floating-point "
                             f"entries of the path (it holds {keys})")
        out[name] = members
    return out


def _feature_sum(x: torch.Tensor, lead: int) -> torch.Tensor:
    return x.reshape(*x.shape[:lead], -1).sum(-1)


def path_integrated_gradients(
    fn: Callable,
    path: Inputs,
    *,
    steps_per_segment: int = 16,
    method: str = "gausslegendre",
    groups: Mapping[str, Sequence[int] | slice | NestedKey | Sequence[NestedKey]] | None = None,
    target: int | torch.Tensor | None = None,
    max_rows_per_chunk: int | None = None,
    output_key: NestedKey | None = None,
) -> PathAttribution:
    """Integrated gradients of ``fn`` along the piecewise-linear ``path``, all segments at once.

    Args:
        fn (callable or TensorDictModule): ``F``, as for
            :func:`~torchrl_hrl.attribution.integrated_gradients`: rows in, one output per row out.
        path (Tensor or TensorDict): the points, ``[P, N, *features]`` (``P >= 2`` points of ``N``
            independent paths; ``F`` sees rows of ``[*features]``), or a TensorDict of batch
            ``[P, N, ...]``.

    Keyword Args:
        steps_per_segment (int, optional): ``k``, quadrature points per segment. Defaults to ``16``.
        method (str, optional): the integration rule. Defaults to ``"gausslegendre"``.
        groups (mapping, optional): named feature groups to sum the attributions over: for a
            tensor path, name -> indices (or a slice) of the last dim; for a TensorDict path,
            name -> an entry or a list of entries. Defaults to none for tensors and one group per
            floating-point entry for TensorDicts.
        target (int or Tensor, optional): the output index when ``F`` returns a vector per row
            (an int, or one index per path row ``[N]``).
        max_rows_per_chunk (int, optional): the memory cap of the batched forward/backward.
        output_key (NestedKey, optional): which entry of a TensorDict output is ``F``.

    Returns:
        :class:`PathAttribution`.

    Examples:
        >>> import torch
        >>> f = lambda x: x[:, 0] * x[:, 1]
        >>> path = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]], [[1.0, 2.0]]])  # right, then up
        >>> out = path_integrated_gradients(f, path, steps_per_segment=4, groups={"y": [1]})
        >>> out.per_point[:, 0], out.total[0], out.per_group["y"][:, 0]
        (tensor([0., 2.]), tensor([0., 2.]), tensor([0., 2.]))
    """
    if isinstance(path, torch.Tensor):
        if path.ndim < 2:
            raise ValueError(f"path must be [points, rows, *features], got shape "
                             f"{tuple(path.shape)}")
        points, rows = path.shape[:2]
    elif isinstance(path, TensorDictBase):
        if path.batch_dims < 2:
            raise ValueError(f"path must have batch dims [points, rows, ...], got batch size "
                             f"{tuple(path.batch_size)}")
        points, rows = path.batch_size[:2]
    else:
        raise TypeError(f"path must be a Tensor or a TensorDict, got {type(path).__name__}")
    if points < 2:
        raise ValueError(f"path needs at least 2 points, got {points}")
    groups = _check_groups(groups, path)
    segs = points - 1
    if isinstance(target, torch.Tensor) and target.numel() == rows and rows > 1:
        target = target.reshape(-1).repeat(segs)  # the same index on every segment of a row
    ig = integrated_gradients(
        fn, path[1:].flatten(0, 1), path[:-1].flatten(0, 1), n_steps=steps_per_segment,
        method=method, target=target, max_rows_per_chunk=max_rows_per_chunk,
        output_key=output_key)
    segments = ig.attributions.unflatten(0, (segs, rows))
    if isinstance(segments, torch.Tensor):
        per_point = _feature_sum(segments, 2)
        per_group = {name: _feature_sum(segments[..., idx], 2) for name, idx in groups.items()}
    else:
        per_group = {name: sum(_feature_sum(segments.get(k), 2) for k in keys)
                     for name, keys in groups.items()}
        per_point = sum(_feature_sum(segments.get(k), 2) for k in _float_keys(segments))
    start = ig.baseline_output.reshape(segs, rows)[0]
    end = ig.output.reshape(segs, rows)[-1]
    return PathAttribution(segments=segments, total=segments.sum(0), per_point=per_point,
                           per_group=per_group, delta=end - start - per_point.sum(0),
                           start_output=start, end_output=end)
