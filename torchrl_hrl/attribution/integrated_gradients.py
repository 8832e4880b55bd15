"""Integrated gradients: attribute ``F(x) - F(b)`` to the entries of ``x``.

Sundararajan, Taly, Yan, "Axiomatic Attribution for Deep Networks" (ICML 2017),
https://arxiv.org/abs/1703.01365:

    IG_j(x) = (x_j - b_j) * integral_0^1 dF(b + a (x - b)) / dx_j da,

approximated by a quadrature rule ``sum_i w_i dF(b + a_i (x - b)) / dx_j``. Completeness,
``sum_j IG_j(x) = F(x) - F(b)``, holds up to the quadrature's error; the difference is returned as
the ``delta``.

Every integration step of every row goes through ``F`` in one batched forward and one backward
(``n_steps * rows`` rows), or in chunks of at most ``max_rows_per_chunk`` rows when memory is short;
there is no Python loop over the steps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["METHODS", "Attribution", "integrated_gradients", "quadrature"]

#: The integration rules :func:`integrated_gradients` knows.
METHODS = ("gausslegendre", "riemann_left", "riemann_right", "riemann_middle", "riemann_trapezoid")

Inputs = torch.Tensor | TensorDictBase


def quadrature(method: str, n_steps: int, *, dtype=torch.float64,
               device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The points ``a_i`` in ``[0, 1]`` and weights ``w_i`` of a rule for ``integral_0^1 f(a) da``.

    ``riemann_left`` / ``right`` / ``middle`` put ``n_steps`` points of weight ``1 / n`` at the left
    ends, right ends or midpoints of ``n`` equal cells; ``riemann_trapezoid`` puts them at
    ``linspace(0, 1, n)`` with weights ``1 / (n - 1)`` (halved at both ends), so that its weights
    sum to 1; ``gausslegendre`` is Gauss-Legendre quadrature mapped from ``[-1, 1]``, exact for
    polynomials of degree ``2 n - 1``.

    Examples:
        >>> a, w = quadrature("riemann_trapezoid", 3)
        >>> a.tolist(), w.tolist()
        ([0.0, 0.5, 1.0], [0.25, 0.5, 0.25])
        >>> a, w = quadrature("gausslegendre", 4)
        >>> round(float((w * a**7).sum()), 12)  # integral of a^7 over [0, 1], exactly
        0.125
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    n = check_positive_int(n_steps, "n_steps")
    if method.startswith("riemann") and n < 2:
        raise ValueError(f"n_steps must be >= 2 for {method!r}, got {n}")
    if method == "gausslegendre":
        x, w = np.polynomial.legendre.leggauss(n)
        alphas, weights = 0.5 * (1.0 + x), 0.5 * w
    else:
        rule = method.split("_")[1]
        cells = np.arange(n, dtype=np.float64)
        weights = np.full(n, 1.0 / n)
        if rule == "left":
            alphas = cells / n
        elif rule == "right":
            alphas = (cells + 1) / n
        elif rule == "middle":
            alphas = (cells + 0.5) / n
        else:
            alphas = cells / (n - 1)
            weights = np.full(n, 1.0 / (n - 1))
            weights[[0, -1]] /= 2
    as_tensor = dict(dtype=dtype, device=device)
    return torch.as_tensor(alphas, **as_tensor), torch.as_tensor(weights, **as_tensor)


@dataclass
class Attribution:
    """What :func:`integrated_gradients` returns.

    Attributes:
        attributions (Tensor or TensorDict): ``IG``, shaped like the inputs (a TensorDict input
            gives a TensorDict of its floating-point entries, same keys and batch size).
        delta (Tensor): ``F(x) - F(b) - sum(IG)`` per row, shape ``[rows]``: the quadrature's error.
        output (Tensor): ``F(x)`` per row, shape ``[rows]``.
        baseline_output (Tensor): ``F(b)`` per row, shape ``[rows]``.
    """

    attributions: Inputs
    delta: torch.Tensor
    output: torch.Tensor
    baseline_output: torch.Tensor


def _float_keys(td: TensorDictBase) -> list[NestedKey]:
    return [k for k in td.keys(True, True) if td.get(k).is_floating_point()]


def _rows(inputs: Inputs, name: str) -> int:
    if isinstance(inputs, torch.Tensor):
        if inputs.ndim < 1 or not inputs.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor with a row dim, got dtype "
                             f"{inputs.dtype} and shape {tuple(inputs.shape)}")
        return inputs.shape[0]
    if isinstance(inputs, TensorDictBase):
        if inputs.batch_dims < 1:
            raise ValueError(f"{name} must have at least one batch dim (the rows), got batch size "
                             f"{tuple(inputs.batch_size)}")
        if not _float_keys(inputs):
            raise ValueError(f"{name} holds no floating-point entry to attribute to")
        return inputs.batch_size[0]
    raise TypeError(f"{name} must be a Tensor or a TensorDict, got {type(inputs).__name__}")


def _baseline_leaf(b, x: torch.Tensor, where: str) -> torch.Tensor:
    """``b`` broadcast to ``x``: a number, ``x``'s shape, or ``x``'s shape without the row dim."""
    if isinstance(b, (int, float)) and not isinstance(b, bool):
        return torch.full_like(x, float(b))
    if not isinstance(b, torch.Tensor):
        raise TypeError(f"baseline{where} must be a number or a tensor, got {type(b).__name__}")
    if b.shape != x.shape and b.shape != x.shape[1:]:
        raise ValueError(
            f"baseline{where} has shape {tuple(b.shape)}; allowed: the input's {tuple(x.shape)} or "
            f"one row's {tuple(x.shape[1:])}"
        )
    return b.to(dtype=x.dtype, device=x.device).expand_as(x)


def _baseline(baseline, inputs: Inputs) -> Inputs:
    """The baseline as a tensor / TensorDict holding exactly the attributed entries of ``inputs``."""
    if isinstance(inputs, torch.Tensor):
        if baseline is None:
            return torch.zeros_like(inputs)
        return _baseline_leaf(baseline, inputs, "")
    keys = _float_keys(inputs)
    if isinstance(baseline, TensorDictBase):
        missing = [k for k in keys if k not in baseline.keys(True, True)]
        if missing:
            raise ValueError(f"baseline lacks the input entries {missing}; it must hold every "
                             f"floating-point entry of the inputs ({keys})")
    elif baseline is not None and not isinstance(baseline, (int, float)):
        raise TypeError(f"baseline for TensorDict inputs must be None, a number or a TensorDict, "
                        f"got {type(baseline).__name__}")
    out = inputs.select(*keys).clone()
    for k in keys:
        x = inputs.get(k)
        if baseline is None:
            b = torch.zeros_like(x)
        else:
            b = baseline.get(k) if isinstance(baseline, TensorDictBase) else baseline
            b = _baseline_leaf(b, x, f"[{k!r}]")
        out.set(k, b)
    return out


def _path(inputs: Inputs, baseline: Inputs, alphas: torch.Tensor) -> Inputs:
    """``b + a (x - b)`` for every ``a``, the steps stacked in front of the rows and flattened;
    entries that are not attributed stay as they are along the path."""

    def leaf(x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        a = alphas.to(x.dtype).view(-1, *([1] * x.ndim))
        return (b + a * (x - b)).reshape(-1, *x.shape[1:])

    if isinstance(inputs, torch.Tensor):
        return leaf(inputs.detach(), baseline.detach())
    bs = inputs.batch_size
    # expand + reshape keeps each sub-tensordict's own batch dims (a group's [rows, n_agents])
    out = inputs.detach().expand(alphas.shape[0], *bs).reshape(-1, *bs[1:])
    for k in baseline.keys(True, True):
        out.set(k, leaf(inputs.get(k).detach(), baseline.get(k).detach()))
    return out


def _row_output(out, rows: int, target, output_key: NestedKey | None, fn) -> torch.Tensor:
    """``F``'s output as one number per row ``[rows]`` (``target`` picks it from a vector)."""
    if isinstance(out, TensorDictBase):
        if output_key is None:
            out_keys = list(getattr(fn, "out_keys", []))
            if len(out_keys) != 1:
                raise ValueError(f"fn returned a TensorDict; pass output_key to say which entry "
                                 f"is F (its out_keys: {out_keys})")
            output_key = out_keys[0]
        if output_key not in out.keys(True, True):
            raise ValueError(f"output_key={output_key!r} is not in fn's output "
                             f"(it holds {list(out.keys(True, True))})")
        out = out.get(output_key)
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"fn must return a Tensor or a TensorDict, got {type(out).__name__}")
    if out.ndim == 0 or out.shape[0] != rows:
        raise ValueError(f"fn must return one output per row ({rows} rows), got shape "
                         f"{tuple(out.shape)}")
    flat = out.reshape(rows, -1)
    if target is None:
        if flat.shape[1] != 1:
            raise ValueError(
                f"fn's output is not a scalar per row (shape {tuple(out.shape)}, "
                f"{flat.shape[1]} values a row): pass target= to pick the output to attribute"
            )
        return flat[:, 0]
    if isinstance(target, torch.Tensor):
        index = target.reshape(-1, 1).to(device=flat.device, dtype=torch.long)
        return flat.gather(1, index)[:, 0]
    return flat[:, target]


def _check_target(target, rows: int):
    if target is None:
        return None
    if isinstance(target, torch.Tensor):
        if target.is_floating_point() or target.numel() not in (1, rows):
            raise ValueError(f"target must be an int or an integer tensor of {rows} entries (one "
                             f"per row), got dtype {target.dtype} and shape {tuple(target.shape)}")
        return target.reshape(-1) if target.numel() == rows else int(target)
    if isinstance(target, bool) or not isinstance(target, int):
        raise TypeError(f"target must be None, an int or an integer tensor, got {target!r}")
    return target


def _evaluate(fn, path: Inputs, rows: int, target, output_key, chunk: int | None,
              with_grad: bool) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """``F`` on every row of ``path`` (and its gradient w.r.t. the floating-point entries)."""
    total = path.shape[0] if isinstance(path, torch.Tensor) else path.batch_size[0]
    chunk = total if chunk is None else chunk
    keys = None if isinstance(path, torch.Tensor) else _float_keys(path)
    outputs, grads = [], []
    for start in range(0, total, chunk):  # one pass unless a memory cap is given
        piece = path[start:start + chunk]
        if with_grad:
            leaves = [piece.detach().requires_grad_()] if keys is None else []
            if keys is None:
                piece = leaves[0]
            else:
                piece = piece.clone(False)
                for k in keys:
                    leaves.append(piece.get(k).detach().requires_grad_())
                    piece.set(k, leaves[-1])
        n = piece.shape[0] if keys is None else piece.batch_size[0]
        tgt = target
        if isinstance(target, torch.Tensor):  # one index per input row, repeated along the steps
            tgt = target.repeat(total // rows)[start:start + n]
        with torch.set_grad_enabled(with_grad):
            out = _row_output(fn(piece), n, tgt, output_key, fn)
            if with_grad:
                g = torch.autograd.grad(out.sum(), leaves, allow_unused=True)
                grads.append([torch.zeros_like(t) if gi is None else gi
                              for gi, t in zip(g, leaves, strict=True)])
        outputs.append(out.detach())
    if not with_grad:
        return torch.cat(outputs), None
    return torch.cat(outputs), [torch.cat(gs) for gs in zip(*grads, strict=True)]


def integrated_gradients(
    fn: Callable | TensorDictModuleBase,
    inputs: Inputs,
    baseline: Inputs | float | None = None,
    *,
    n_steps: int = 50,
    method: str = "gausslegendre",
    target: int | torch.Tensor | None = None,
    max_rows_per_chunk: int | None = None,
    output_key: NestedKey | None = None,
) -> Attribution:
    """Integrated gradients of ``fn`` at ``inputs`` from ``baseline``, for every row at once.

    Args:
        fn (callable or TensorDictModule): ``F``, mapping a batch of rows to one output per row
            (shape ``[rows]`` or ``[rows, 1]``, or ``[rows, K]`` with ``target``). For TensorDict
            inputs it takes a TensorDict and returns a tensor or a TensorDict (the entry
            ``output_key``, or a TensorDictModule's one out_key, is ``F``).
        inputs (Tensor or TensorDict): ``x``; dim 0 (the first batch dim) indexes rows, which are
            attributed independently. Every floating-point entry of a TensorDict is attributed
            (nested and group keys included); other entries pass through unchanged.
        baseline (Tensor, TensorDict or float, optional): ``b``: zeros (``None``), a number, a
            tensor of the inputs' shape or of one row's shape (shared by every row), or a
            TensorDict holding every floating-point entry of the inputs. Defaults to ``None``.

    Keyword Args:
        n_steps (int, optional): quadrature points. Defaults to ``50``.
        method (str, optional): one of :data:`METHODS` (see :func:`quadrature`).
            Defaults to ``"gausslegendre"``.
        target (int or Tensor, optional): the output index to attribute when ``F`` returns a
            vector per row: one int, or one index per row. Defaults to ``None`` (scalar output).
        max_rows_per_chunk (int, optional): at most this many rows per forward/backward (the
            ``n_steps * rows`` path rows are cut in chunks). Defaults to ``None``: one pass.
        output_key (NestedKey, optional): which entry of a TensorDict output is ``F``.

    Returns:
        :class:`Attribution`: the attributions (shaped like the inputs), the completeness
        ``delta = F(x) - F(b) - sum(IG)`` per row, ``F(x)`` and ``F(b)``.

    Raises:
        ValueError: a baseline whose shape or keys do not match the inputs', an output that is
            not a scalar per row without ``target``, an unknown method, a bad ``n_steps``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> x = torch.tensor([[1.0, 2.0], [3.0, -1.0]])
        >>> ig = integrated_gradients(lambda x: (x**2).sum(-1), x, n_steps=4)
        >>> ig.attributions  # F = sum x_j^2 from 0: IG_j = x_j^2
        tensor([[1., 4.],
                [9., 1.]])
        >>> module = TensorDictModule(lambda o, a: (o * a).sum(-1), in_keys=["obs", ("agent", "act")],
        ...                           out_keys=["value"])
        >>> td = TensorDict(obs=torch.ones(2, 3), agent=TensorDict(act=torch.full((2, 3), 2.0),
        ...                 batch_size=[2]), batch_size=[2])
        >>> ig = integrated_gradients(module, td, n_steps=8)
        >>> ig.attributions["agent", "act"][0].round(decimals=4)  # half of each product o * a
        tensor([1., 1., 1.])
        >>> bool(ig.delta.abs().max() < 1e-5)
        True
    """
    if not callable(fn):
        raise TypeError(f"fn must be callable (a function or a module), got {type(fn).__name__}")
    rows = _rows(inputs, "inputs")
    if max_rows_per_chunk is not None:
        check_positive_int(max_rows_per_chunk, "max_rows_per_chunk")
    if output_key is not None:
        output_key = check_key(output_key, "output_key")
    target = _check_target(target, rows)
    b = _baseline(baseline, inputs)
    ref = inputs if isinstance(inputs, torch.Tensor) else inputs.get(_float_keys(inputs)[0])
    alphas, weights = quadrature(method, n_steps, dtype=ref.dtype, device=ref.device)

    ends = _path(inputs, b, torch.tensor([1.0, 0.0], dtype=ref.dtype, device=ref.device))
    values, _ = _evaluate(fn, ends, rows, target, output_key, max_rows_per_chunk, False)
    output, baseline_output = values[:rows], values[rows:]
    path = _path(inputs, b, alphas)
    _, grads = _evaluate(fn, path, rows, target, output_key, max_rows_per_chunk, True)

    def integrate(g: torch.Tensor, x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        g = g.reshape(n_steps, -1)
        return (weights.to(g.dtype) @ g).reshape(x.shape) * (x.detach() - b)

    if isinstance(inputs, torch.Tensor):
        attributions = integrate(grads[0], inputs, b)
        total = attributions.reshape(rows, -1).sum(-1)
    else:
        attributions = b.empty(recurse=True)
        total = torch.zeros_like(output)
        for k, g in zip(_float_keys(path), grads, strict=True):
            attributions.set(k, integrate(g, inputs.get(k), b.get(k)))
            total = total + attributions.get(k).reshape(rows, -1).sum(-1)
    return Attribution(attributions=attributions, delta=output - baseline_output - total,
                       output=output, baseline_output=baseline_output)
