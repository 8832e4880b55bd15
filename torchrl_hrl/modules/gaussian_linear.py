"""A Gaussian policy whose mean is linear in binary tile features (thesis eq. 4.5).

``pi(a | s) = N(a | w^T phi(s), sigma^2)`` with ``phi`` a CMAC tile coding: the mean is the
sum of the weights of the active tiles, so the policy reads the tile *indices* and never
builds the binary vector. Its score function has a closed form, which is what
:class:`~torchrl_hrl.objectives.reinforce_baseline.ReinforceOptimalBaselineLoss` sums per episode::

    d log pi / d w_j   = (a - mu) / sigma^2 * phi_j(s)
    d log pi / d sigma = ((a - mu)^2 - sigma^2) / sigma^3
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["GaussianLinearPolicy"]


class GaussianLinearPolicy(TensorDictModuleBase):
    """``a ~ N(sum of the active tiles' weights, sigma^2)``, as a TensorDict module.

    Args:
        num_features: number of tiles (``TileCoder.num_features``).

    Keyword Args:
        init_std: initial ``sigma``.
        min_std: ``sigma`` is kept at or above this (:meth:`project_` after each update).
        learn_std: whether ``sigma`` is a learned parameter (the thesis learns ``{w, sigma}``).
        in_key: the ``[*B, num_tilings]`` int64 tile indices. Defaults to ``"features"``.
        out_keys: where ``loc``, ``scale`` and the ``[*B, 1]`` action go.
            Defaults to ``("loc", "scale", "action")``.
        generator: a ``torch.Generator`` for the samples (``None``: torch's global one).

    Under ``ExplorationType.DETERMINISTIC`` (or ``MODE``/``MEAN``) the action is the mean.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = GaussianLinearPolicy(6, init_std=0.5)
        >>> with torch.no_grad():
        ...     policy.weight[:] = torch.arange(6.0)
        >>> td = TensorDict(features=torch.tensor([[0, 4], [1, 5]]), batch_size=[2])
        >>> policy.loc(td["features"])
        tensor([4., 6.])
        >>> policy(td)["action"].shape
        torch.Size([2, 1])
        >>> policy.score(torch.tensor([[[0, 4], [1, 5]]]), torch.tensor([[4.5, 5.5]]),
        ...              torch.tensor([[True, True]]))
        tensor([[ 2., -2.,  0.,  0.,  2., -2.,  0.]])
    """

    def __init__(self, num_features: int, *, init_std: float = 1.0, min_std: float = 0.05, learn_std: bool = True,
                 in_key: NestedKey = "features", out_keys: tuple[NestedKey, NestedKey, NestedKey] = (
                     "loc", "scale", "action"), generator: torch.Generator | None = None):
        super().__init__()
        self.num_features = check_positive_int(num_features, "num_features")
        if not init_std > 0 or not min_std > 0 or min_std > init_std:
            raise ValueError(f"need 0 < min_std <= init_std, got min_std={min_std}, init_std={init_std}")
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must name (loc, scale, action), got {out_keys!r}")
        self.in_keys = [check_key(in_key, "in_key")]
        self.out_keys = [check_key(k, "out_keys") for k in out_keys]
        self.weight = torch.nn.Parameter(torch.zeros(self.num_features))
        self.std = torch.nn.Parameter(torch.tensor(float(init_std)), requires_grad=bool(learn_std))
        self.min_std = float(min_std)
        self.generator = generator

    @property
    def learn_std(self) -> bool:
        return self.std.requires_grad

    @property
    def num_parameters(self) -> int:
        """Length of the score vector: the weights, then ``sigma`` when it is learned."""
        return self.num_features + int(self.learn_std)

    def loc(self, index: torch.Tensor) -> torch.Tensor:
        """The mean ``w^T phi(s)`` from the ``[..., K]`` active tile indices, shape ``[...]``."""
        if index.dtype != torch.long:
            raise TypeError(f"index must hold int64 tile indices, got {index.dtype}")
        return self.weight.detach()[index].sum(-1)

    def sample(self, index: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Raw actions ``[...]`` (before eq. 4.6's squashing)."""
        mu = self.loc(index)
        if deterministic:
            return mu
        noise = torch.randn(mu.shape, generator=self.generator, device=mu.device, dtype=mu.dtype)
        return mu + self.std.detach() * noise

    def score(self, index: torch.Tensor, action: torch.Tensor, mask: torch.Tensor,
              loc: torch.Tensor | None = None) -> torch.Tensor:
        """Per-episode sums of ``grad log pi`` over the valid steps, ``[N, num_parameters]``.

        Args:
            index: ``[N, T, K]`` tile indices; action: ``[N, T]`` raw actions; mask: ``[N, T]`` valid steps.
            loc: ``[N, T]`` the means the actions were drawn around, if they may differ from the
                current weights' (episodes that straddle an update); ``None`` recomputes them.
        """
        if index.dim() != 3 or action.shape != index.shape[:2] or mask.shape != index.shape[:2]:
            raise ValueError(f"need index [N, T, K], action and mask [N, T]; got {tuple(index.shape)}, "
                             f"{tuple(action.shape)}, {tuple(mask.shape)}")
        n, t, k = index.shape
        sigma = self.std.detach()
        mu = self.loc(index) if loc is None else loc
        if mu.shape != action.shape:
            raise ValueError(f"loc must have the action's shape {tuple(action.shape)}, got {tuple(mu.shape)}")
        diff = (action - mu) * mask
        coef = (diff / sigma**2).unsqueeze(-1).expand(n, t, k).reshape(n, t * k)
        out = torch.zeros(n, self.num_parameters, dtype=coef.dtype, device=coef.device)
        out[:, : self.num_features].scatter_add_(1, index.reshape(n, t * k), coef)
        if self.learn_std:
            out[:, -1] = ((diff.square() - sigma**2) * mask / sigma**3).sum(-1)
        return out

    def flat_parameters(self) -> list[torch.nn.Parameter]:
        """The parameters in score order."""
        return [self.weight, self.std] if self.learn_std else [self.weight]

    @torch.no_grad()
    def project_(self) -> None:
        """Keep ``sigma >= min_std`` (call after each update)."""
        self.std.clamp_(min=self.min_std)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.in_keys[0])
        deterministic = exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE,
                                               ExplorationType.MEAN)
        mu = self.loc(index)
        tensordict.set(self.out_keys[0], mu.unsqueeze(-1))
        tensordict.set(self.out_keys[1], self.std.detach().expand_as(mu).unsqueeze(-1))
        tensordict.set(self.out_keys[2], self.sample(index, deterministic).unsqueeze(-1))
        return tensordict
