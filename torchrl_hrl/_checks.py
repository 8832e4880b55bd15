"""Argument checks shared by the components: fail early, name the argument and what is allowed."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey, unravel_key


def check_positive_int(value, name: str) -> int:
    """Return ``value`` as an int, or raise ValueError if it is not an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int (>= 1), got {value!r}")
    return value


def check_goal_dims(goal_dims: Sequence[int], obs_dim: int | None = None, name: str = "goal_dims") -> list[int]:
    """Validate a list of observation indices: non-empty, unique ints in ``[0, obs_dim)``.

    Negative indices are allowed and normalised when ``obs_dim`` is known.
    """
    if isinstance(goal_dims, (int, str)) or not isinstance(goal_dims, Sequence | torch.Tensor):
        raise ValueError(f"{name} must be a sequence of observation indices, got {goal_dims!r}")
    if isinstance(goal_dims, torch.Tensor):
        goal_dims = goal_dims.tolist()
    if any(isinstance(d, bool) or int(d) != d for d in goal_dims):
        raise ValueError(f"{name} must hold integer indices, got {list(goal_dims)}")
    dims = [int(d) for d in goal_dims]
    if not dims:
        raise ValueError(f"{name} must name at least one observation dimension")
    if obs_dim is not None:
        bad = [d for d in dims if not -obs_dim <= d < obs_dim]
        if bad:
            raise ValueError(
                f"{name} {bad} out of range: the observation has {obs_dim} dims, "
                f"allowed indices are 0..{obs_dim - 1} (or negative from the end)"
            )
        dims = [d % obs_dim for d in dims]
    if len(set(dims)) != len(dims):
        raise ValueError(f"{name} must not repeat an index, got {dims}")
    return dims


def check_key(key, name: str) -> NestedKey:
    """Return ``key`` unravelled, or raise TypeError if it is not a str or tuple of str."""
    # unravel_key alone drops non-str tuple entries silently, so check the structure first.
    def valid(k) -> bool:
        if isinstance(k, str):
            return bool(k)
        return isinstance(k, tuple) and len(k) > 0 and all(valid(x) for x in k)

    if not valid(key):
        raise TypeError(f"{name} must be a NestedKey (a non-empty str or tuple of str), got {key!r}")
    return unravel_key(key)
