"""The loss of one HAC level: DDPG with Q-values bounded to ``[-H, 0]``.

Levy, Konidaris, Platt, Saenko (2019), "Learning Multi-Level Hierarchies with Hindsight",
https://arxiv.org/abs/1712.00948.

Every HAC level is a goal-conditioned DDPG actor-critic. The rewards are -1 per attempt, 0 on reaching
the goal and ``-H`` for a missed tested subgoal, so a level's value lies in ``[-H, 0]``; HAC bounds the
critic's output to that range (a squashed output layer) and clips the TD target into it, which keeps
the critics stable without target-network tricks. Transitions that reach their goal or carry the
subgoal-test penalty do not bootstrap: the data builder
(:class:`torchrl_hrl.data.hindsight.HindsightTransitions`) marks them ``("next", "terminated")``.

:class:`HACLoss` is TorchRL's :class:`~torchrl.objectives.DDPGLoss` with a TD(0) estimator whose target is
clipped to ``[-H, 0]`` (:class:`BoundedTD0Estimator`); :func:`make_hac_critic` builds the bounded critic.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules import ValueOperator
from torchrl.objectives import DDPGLoss
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs
from torchrl.objectives.value import TD0Estimator

from torchrl_hrl._checks import check_positive_int
from torchrl_hrl.modules.networks import BoundedMLP

__all__ = ["BoundedTD0Estimator", "HACLoss", "make_hac_critic"]


class BoundedTD0Estimator(TD0Estimator):
    """TorchRL's TD(0) estimator with its target clipped into ``[low, high]``.

    Keyword Args:
        low / high (float): the bounds of the value (HAC: ``-H`` and ``0``).
        **kwargs: TD0Estimator's arguments (``gamma``, ``value_network``, ...).
    """

    def __init__(self, *, low: float, high: float, **kwargs):
        if not low < high:
            raise ValueError(f"low must be < high, got low={low}, high={high}")
        super().__init__(**kwargs)
        self.low, self.high = float(low), float(high)

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs):
        target = super().value_estimate(tensordict, target_params=target_params, next_value=next_value, **kwargs)
        return target.clamp(self.low, self.high)


def make_hac_critic(
    in_keys: Sequence[NestedKey],
    in_features: int,
    horizon: int,
    *,
    num_cells: Sequence[int] = (64, 64, 64),
) -> ValueOperator:
    """A critic ``Q(in_keys) -> "state_action_value"`` whose output lies in ``[-horizon, 0]`` for any input.

    The last layer is squashed, ``-H + (tanh(x) + 1) / 2 * H`` (the paper squashes with a sigmoid scaled
    by ``-H``; the two are the same function up to an input scale of 2).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=10, num_cells=(8,))
        >>> td = critic(TensorDict(observation=1e3 * torch.randn(6, 2), goal=torch.zeros(6, 2),
        ...                        action=torch.zeros(6, 1), batch_size=[6]))
        >>> bool(((td["state_action_value"] >= -10) & (td["state_action_value"] <= 0)).all())
        True
    """
    horizon = check_positive_int(horizon, "horizon")
    net = BoundedMLP(in_features, 1, num_cells=num_cells, low=torch.tensor([-float(horizon)]),
                     high=torch.tensor([0.0]))
    return ValueOperator(net, in_keys=list(in_keys), out_keys=["state_action_value"])


class HACLoss(DDPGLoss):
    """DDPG for one HAC level: TD(0) target clipped to ``[-H, 0]``, no bootstrap where ``terminated``.

    Pass a critic whose output is already bounded (:func:`make_hac_critic`): the paper bounds both the
    critic's output and its target. By default there is no target actor and a target critic that
    :class:`~torchrl.objectives.SoftUpdate` moves (``tau = 1`` makes it a copy: the paper uses no target
    networks).

    Args:
        actor_network (TensorDictModule): the level's deterministic policy ``(observation, goal) -> action``.
        value_network (TensorDictModule): its bounded critic ``(observation, goal, action) -> state_action_value``.

    Keyword Args:
        horizon (int): ``H``, the level's attempts per goal; Q-values and targets lie in ``[-H, 0]``.
        loss_function (str): critic loss (``"l2"``, ``"smooth_l1"``, ``"l1"``). Default ``"l2"`` (the paper's).
        delay_actor / delay_value (bool): target actor / critic parameters, as in DDPGLoss.

    Attributes:
        tensor_keys: DDPGLoss's ``_AcceptedKeys`` (``state_action_value``, ``reward``, ``done``,
            ``terminated``, ``priority``, ``priority_weight``), changed with :meth:`set_keys`. The actor's
            and critic's own in_keys say where the observation, goal and action live.

    Out keys: ``loss_actor`` (``-Q(s, g, pi(s, g))``), ``loss_value`` (critic regression to the clipped
    target) and DDPGLoss's diagnostics (``pred_value``, ``target_value``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_hrl.modules.networks import make_actor
        >>> actor = make_actor(["observation", "goal"], "action", Bounded(-1.0, 1.0, shape=(1,)), 4, num_cells=(8,))
        >>> critic = make_hac_critic(["observation", "goal", "action"], 5, horizon=5, num_cells=(8,))
        >>> loss = HACLoss(actor, critic, horizon=5)
        >>> loss.make_value_estimator(gamma=0.98)
        >>> n = 4
        >>> batch = TensorDict(observation=torch.randn(n, 2), goal=torch.randn(n, 2), action=torch.rand(n, 1),
        ...     next=TensorDict(observation=torch.randn(n, 2), goal=torch.randn(n, 2),
        ...     reward=torch.tensor([[-1.0], [0.0], [-5.0], [-1.0]]),
        ...     done=torch.tensor([[False], [True], [True], [False]]),
        ...     terminated=torch.tensor([[False], [True], [True], [False]]), batch_size=[n]), batch_size=[n])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
        >>> out["target_value"][1:3]      # terminated rows: the reward itself, no bootstrap
        tensor([ 0., -5.])
    """

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        horizon: int,
        loss_function: str = "l2",
        delay_actor: bool = False,
        delay_value: bool = True,
    ):
        self.horizon = check_positive_int(horizon, "horizon")
        if loss_function not in ("l2", "smooth_l1", "l1"):
            raise ValueError(f"loss_function must be 'l2', 'smooth_l1' or 'l1', got {loss_function!r}")
        super().__init__(actor_network, value_network, loss_function=loss_function, delay_actor=delay_actor,
                         delay_value=delay_value)

    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> None:
        """A :class:`BoundedTD0Estimator` in ``[-H, 0]`` (``gamma`` and TD0Estimator's other options)."""
        if value_type is None:
            value_type = ValueEstimators.TD0
        if value_type not in self.SUPPORTED_VALUE_ESTIMATORS:
            raise NotImplementedError(f"HACLoss supports only the TD0 value estimator, got {value_type}")
        self.value_type = value_type
        hp = dict(default_value_kwargs(value_type))
        hp.update(hyperparams)
        self._value_estimator = BoundedTD0Estimator(low=-float(self.horizon), high=0.0,
                                                    value_network=self.actor_critic, **hp)
        self._value_estimator.set_keys(
            value=self.tensor_keys.state_action_value,
            reward=self.tensor_keys.reward,
            done=self.tensor_keys.done,
            terminated=self.tensor_keys.terminated,
        )
