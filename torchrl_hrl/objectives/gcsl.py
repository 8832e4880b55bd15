"""Goal-conditioned supervised learning (GCSL): behaviour cloning of a goal-conditioned policy
on hindsight-relabeled data.

Ghosh, Gupta, Reddy, Fu, Devin, Eysenbach, Levine (2019), "Learning to Reach Goals via
Iterated Supervised Learning", https://arxiv.org/abs/1912.06088. The lecture notes' version:
relabel each collected trajectory with a state it reached as the goal; such data is optimal
for the relabeled goal, so imitate it: maximise ``log pi(a_t | s_t, g')``.

The relabeling is data work (:class:`torchrl_hrl.data.hindsight_relabel.HindsightRelabel`);
the loss is TorchRL's :class:`~torchrl.objectives.BCLoss` on a goal-conditioned actor, with
the goal made a checked, configurable key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import BCLoss

from torchrl_hrl._checks import check_key

__all__ = ["GCSLLoss"]


class GCSLLoss(BCLoss):
    """Behaviour cloning of ``pi(a | s, g)`` on hindsight-relabeled transitions.

    The loss depends on the actor (TorchRL's BCLoss rules): for a deterministic actor (for
    example :func:`torchrl_hrl.modules.networks.make_actor`) it is the mean squared error
    between the predicted and the stored action, which is the negative Gaussian
    log-likelihood with a fixed unit variance up to a constant and a factor 1/2; for a
    probabilistic actor (``loc``/``scale`` outputs) it is the negative log-likelihood of the
    stored action. ``loss_function`` (``"l2"``, ``"l1"``, ``"smooth_l1"``) forces an
    elementwise loss.

    Args:
        actor_network: the goal-conditioned actor; the goal key must be one of its in_keys.

    Keyword Args:
        goal_key: shorthand for ``set_keys(goal=...)`` at construction. Default ``"goal"``.
        loss_function: ``None`` (as above), or ``"l2"`` / ``"mse"`` / ``"l1"`` / ``"smooth_l1"``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Attributes:
        tensor_keys: the configurable keys (see ``_AcceptedKeys``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_hrl.modules.networks import make_actor
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = make_actor(["observation", "target"], "action", Bounded(-1.0, 1.0, shape=(2,)), 4, num_cells=(8,))
        >>> loss = GCSLLoss(actor, goal_key="target")
        >>> batch = TensorDict(observation=torch.randn(5, 2), target=torch.randn(5, 2),
        ...                    action=torch.rand(5, 2) * 2 - 1, batch_size=[5])
        >>> out = loss(batch)
        >>> list(out.keys()), out["loss_bc"].shape
        (['loss_bc'], torch.Size([]))
        >>> out["loss_bc"].backward()
    """

    @dataclass
    class _AcceptedKeys(BCLoss._AcceptedKeys):
        """Maintains default values for all configurable tensordict keys.

        Attributes:
            action (NestedKey): the stored (relabeled) action to imitate; the actor writes its
                prediction there in its output copy. Defaults to ``"action"``.
            pad_mask (NestedKey, optional): elements to leave out (BCLoss). Defaults to ``None``.
            goal (NestedKey): the goal the policy conditions on, one of the actor's in_keys.
                Defaults to ``"goal"``.
        """

        goal: NestedKey = "goal"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc"]
    target_actor_network_params: TensorDictParams  # made by BCLoss, unused

    def __init__(self, actor_network: TensorDictModule, *, goal_key: NestedKey = "goal",
                 loss_function: Literal["l1", "l2", "mse", "smooth_l1"] | None = None,
                 reduction: Literal["mean", "sum", "none"] | None = None):
        if not isinstance(actor_network, TensorDictModule):
            raise TypeError(f"actor_network must be a TensorDictModule, got {type(actor_network).__name__}")
        if loss_function is not None and loss_function not in ("l1", "l2", "mse", "smooth_l1"):
            raise ValueError(f"loss_function must be None, 'l1', 'l2', 'mse' or 'smooth_l1', got {loss_function!r}")
        if reduction not in (None, "mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self._actor_in_keys = [unravel_key(k) for k in actor_network.in_keys]
        super().__init__(actor_network, loss_function=loss_function, reduction=reduction)
        self.set_keys(goal=goal_key)

    def set_keys(self, **kwargs) -> None:
        if "goal" in kwargs:
            goal = check_key(kwargs["goal"], "goal")
            if goal not in self._actor_in_keys:
                raise ValueError(f"goal key {goal!r} is not an input of the actor: its in_keys are "
                                 f"{self._actor_in_keys}; a goal-conditioned policy must read the goal")
            kwargs["goal"] = goal
        super().set_keys(**kwargs)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The behaviour-cloning loss ``"loss_bc"`` on relabeled ``(observation, goal, action)``."""
        if self.tensor_keys.goal not in tensordict.keys(True):
            raise KeyError(f"GCSLLoss: the batch has no goal at {self.tensor_keys.goal!r}")
        return super().forward(tensordict)
