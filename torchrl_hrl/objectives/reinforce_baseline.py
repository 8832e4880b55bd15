"""Episodic REINFORCE with the per-parameter optimal baseline and a normalised gradient.

Thesis eqs. 2.25-2.27 (after Williams 1992 and Deisenroth, Neumann & Peters 2013, "A Survey
on Policy Search for Robotics"): with ``S_ih = sum_t d log pi(a_t^i | s_t^i) / d theta_h`` the
score of episode ``i`` and ``R_i`` its return,

    b_h = sum_i S_ih^2 R_i / sum_i S_ih^2                         (2.27)
    g_h = 1/N sum_i S_ih (R_i - b_h)                              (2.26)

and the step is ``theta <- theta + alpha * g / ||g||`` (the thesis's normalised gradient).
The policy is a :class:`~torchrl_hrl.modules.gaussian_linear.GaussianLinearPolicy`, whose score
has a closed form, so no autograd pass over the episodes is needed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy

__all__ = ["ReinforceOptimalBaselineLoss", "optimal_baseline_gradient"]


def optimal_baseline_gradient(scores: torch.Tensor, returns: torch.Tensor, *,
                              baseline: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 2.26-2.27 from per-episode scores ``[N, P]`` and returns ``[N]``: ``(gradient [P], baseline [P])``.

    The returns are centred on their mean before the sums (the gradient is unchanged, since
    the baseline absorbs any constant, and the float32 sums stay small); the baseline is
    reported in the returns' own units. A parameter that no episode touched (all its scores
    zero) gets baseline 0 and gradient 0.

    Examples:
        >>> import torch
        >>> scores = torch.tensor([[1.0, 0.0], [-1.0, 2.0]])
        >>> returns = torch.tensor([10.0, 6.0])
        >>> g, b = optimal_baseline_gradient(scores, returns)
        >>> b
        tensor([8., 6.])
        >>> g
        tensor([2., 0.])
    """
    if scores.dim() != 2 or returns.shape != scores.shape[:1]:
        raise ValueError(f"need scores [N, P] and returns [N], got {tuple(scores.shape)} and {tuple(returns.shape)}")
    mean = returns.double().mean()
    r = (returns.double() - mean).to(scores.dtype)
    n = scores.shape[0]
    grad_plain = r @ scores  # sum_i S_ih (R_i - mean)
    if not baseline:
        return (grad_plain + mean.to(scores.dtype) * scores.sum(0)) / n, torch.zeros_like(grad_plain)
    s2 = scores * scores
    den = s2.sum(0)
    touched = den > 0
    b_c = torch.where(touched, (r @ s2) / den.clamp_min(torch.finfo(scores.dtype).tiny), torch.zeros_like(den))
    grad = (grad_plain - b_c * scores.sum(0)) / n
    return grad, torch.where(touched, b_c + mean.to(scores.dtype), torch.zeros_like(den))


class ReinforceOptimalBaselineLoss(LossModule):
    """REINFORCE over a batch of whole episodes with the optimal per-parameter baseline.

    The input is a TensorDict of ``N`` episodes padded to ``T`` steps, batch size ``[N, T]``:
    the tile indices, the raw actions and a mask of the valid steps; the returns are read
    per episode (``[N]`` or ``[N, 1]`` at the root, batch size ``[N]`` entries stored in a
    ``[N, T]`` tensordict are repeated along ``T`` and read at ``t = 0``) or, if absent, summed
    from the per-step rewards under the mask.

    The output's ``"loss_reinforce"`` is the surrogate ``-sum_h theta_h * g_h`` with ``g``
    detached, so that ``loss.backward()`` leaves ``-g`` in the parameters' ``.grad`` and
    ``torch.optim.SGD(policy.parameters(), lr=alpha).step()`` performs ``theta += alpha * g``,
    the thesis's gradient ascent (eq. 2.19). ``g`` is normalised to unit L2 norm when
    ``normalize`` is set. The other outputs (``out_keys``) are detached statistics: the
    ``"gradient"`` ``g``, its raw ``"grad_norm"``, ``"baseline_mean"``, ``"return_mean"`` and
    ``"return_std"``.

    Args:
        policy: the :class:`GaussianLinearPolicy` that produced the actions.

    Keyword Args:
        normalize: divide the gradient by its L2 norm. Defaults to ``True``.
        baseline: use the optimal baseline (``False``: plain REINFORCE). Defaults to ``True``.

    The keys it reads are listed in :class:`ReinforceOptimalBaselineLoss._AcceptedKeys` and set
    with ``set_keys``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> policy = GaussianLinearPolicy(4, init_std=1.0, learn_std=False)
        >>> loss = ReinforceOptimalBaselineLoss(policy)
        >>> episodes = TensorDict(
        ...     features=torch.tensor([[[0], [1]], [[0], [2]]]),
        ...     action=torch.tensor([[[1.0], [0.0]], [[-1.0], [0.5]]]),
        ...     mask=torch.tensor([[True, False], [True, True]]),
        ...     episode_return=torch.tensor([[-1.0, -1.0], [-3.0, -3.0]]), batch_size=[2, 2])
        >>> out = loss(episodes)
        >>> out["loss_reinforce"].backward()
        >>> policy.weight.grad  # -g / ||g||: raise w_0 (the better episode's action was +1)
        tensor([-1., -0., -0., -0.])
        >>> opt = torch.optim.SGD(policy.parameters(), lr=0.5); opt.step()
        >>> policy.weight.data
        tensor([0.5000, 0.0000, 0.0000, 0.0000])
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys this loss reads; ``set_keys(name=key)`` changes them.

        Attributes:
            features (NestedKey): the ``[N, T, K]`` int64 indices of the active tiles.
                Defaults to ``"features"``.
            action (NestedKey): the ``[N, T, 1]`` raw actions. Defaults to ``"action"``.
            mask (NestedKey): the ``[N, T]`` bool valid steps. Defaults to ``"mask"``.
            episode_return (NestedKey): each episode's return, ``[N]`` or repeated along ``T``.
                Defaults to ``"episode_return"``.
            reward (NestedKey): the per-step rewards, summed under the mask when
                ``episode_return`` is absent. Defaults to ``("next", "reward")``.
            loc (NestedKey): optional ``[N, T, 1]`` means the actions were drawn around; when
                absent they are recomputed from the current weights. Defaults to ``"loc"``.
        """

        features: NestedKey = "features"
        action: NestedKey = "action"
        mask: NestedKey = "mask"
        episode_return: NestedKey = "episode_return"
        reward: NestedKey = ("next", "reward")
        loc: NestedKey = "loc"

    default_keys = _AcceptedKeys
    out_keys = ["loss_reinforce", "gradient", "grad_norm", "baseline_mean", "return_mean",
                "return_std"]

    def __init__(self, policy: GaussianLinearPolicy, *, normalize: bool = True, baseline: bool = True):
        if not isinstance(policy, GaussianLinearPolicy):
            raise TypeError(f"policy must be a GaussianLinearPolicy, got {type(policy).__name__}")
        super().__init__()
        self.policy = policy
        self.normalize = bool(normalize)
        self.baseline = bool(baseline)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _returns(self, td: TensorDictBase, mask: torch.Tensor) -> torch.Tensor:
        ret = td.get(self.tensor_keys.episode_return, None)
        if ret is None:
            reward = td.get(self.tensor_keys.reward, None)
            if reward is None:
                raise KeyError(f"need {self.tensor_keys.episode_return!r} or {self.tensor_keys.reward!r} "
                               "in the episodes")
            return (reward.reshape(mask.shape) * mask).sum(-1)
        if ret.dim() >= 2 and ret.shape[:2] == mask.shape:
            ret = ret[:, 0]
        return ret.reshape(mask.shape[0])

    def estimate(self, episodes: TensorDictBase) -> TensorDict:
        """The (normalised) gradient ``g`` and its statistics, without touching ``.grad``."""
        if episodes.batch_dims != 2:
            raise ValueError(f"episodes must have batch size [N, T], got {tuple(episodes.batch_size)}")
        mask = episodes.get(self.tensor_keys.mask).reshape(episodes.batch_size).bool()
        index = episodes.get(self.tensor_keys.features)
        action = episodes.get(self.tensor_keys.action).reshape(episodes.batch_size)
        returns = self._returns(episodes, mask)
        loc = episodes.get(self.tensor_keys.loc, None)
        loc = None if loc is None else loc.reshape(episodes.batch_size)
        scores = self.policy.score(index, action, mask, loc)
        grad, base = optimal_baseline_gradient(scores, returns, baseline=self.baseline)
        norm = grad.norm()
        if not torch.isfinite(norm):
            raise FloatingPointError(f"non-finite REINFORCE gradient (norm {norm.item()}) on {mask.shape[0]} episodes")
        direction = grad / norm.clamp_min(torch.finfo(grad.dtype).tiny) if self.normalize else grad
        touched = base != 0
        return TensorDict(
            gradient=direction, grad_norm=norm,
            baseline_mean=base[touched].mean() if touched.any() else base.sum(),
            return_mean=returns.mean(), return_std=returns.std() if returns.numel() > 1 else returns.sum() * 0,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        stats = self.estimate(tensordict)
        g = stats["gradient"]
        params = self.policy.flat_parameters()
        flat = torch.cat([p.reshape(-1) for p in params])
        stats["loss_reinforce"] = -(flat * g).sum()
        return stats
