"""A GAIL / GASIL discriminator over (observation, action) pairs, or observations alone.

Ho and Ermon, "Generative Adversarial Imitation Learning" (NeurIPS 2016),
https://arxiv.org/abs/1606.03476; Guo, Oh, Singh, Lee, "Generative Adversarial Self-Imitation
Learning" (2018), https://arxiv.org/abs/1812.00950.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["Discriminator"]


class Discriminator(TensorDictModuleBase):
    """``D(s, a) = sigmoid(f(s, a))``: the probability that a pair comes from the *expert* side.

    The sign convention is TorchRL's :class:`~torchrl.objectives.GAILLoss`: it labels the
    expert (or good-trajectory) pairs 1 and the policy's pairs 0 and applies a BCE loss to
    ``discriminator_pred``, so ``out_key`` holds a probability (GAILLoss's default key is
    named ``"d_logits"`` although it holds a probability; ours follows it). The raw score
    ``f(s, a) = log D - log(1 - D)`` is written to ``logit_key`` as well; reward transforms
    read it to avoid taking ``log`` of a saturated sigmoid. The source's GASIL slide writes the
    objective with ``D`` the probability of the *policy*, which is ``1 - D`` here (see
    :class:`~torchrl_hrl.transforms.discriminator_reward.DiscriminatorReward`).

    Any number of leading batch dims is accepted (``[*B, obs_dim]``), so per-agent data such as
    ``(group, "observation")`` of shape ``[*B, n_agents, obs_dim]`` works with nested keys.

    Args:
        observation_dim (int): size of the observation's last dim.
        action_dim (int or None): size of the action's last dim; ``None`` gives an
            observation-only discriminator ``D(s)`` whose ``in_keys`` omit the action.

    Keyword Args:
        num_cells (sequence of int, optional): hidden layer sizes. Defaults to ``(64, 64)``.
        activation (type, optional): hidden activation class. Defaults to :class:`torch.nn.Tanh`.
        observation_key (NestedKey, optional): defaults to ``"observation"``.
        action_key (NestedKey, optional): defaults to ``"action"``.
        out_key (NestedKey, optional): where ``D`` (a probability) is written; GAILLoss's
            ``discriminator_pred``. Defaults to ``"d_logits"``.
        logit_key (NestedKey, optional): where ``log D - log(1 - D)`` is written.
            Defaults to ``"d_logit"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> _ = torch.manual_seed(0)
        >>> disc = Discriminator(3, 2, num_cells=(8,))
        >>> disc.in_keys, disc.out_keys
        (['observation', 'action'], ['d_logits', 'd_logit'])
        >>> td = disc(TensorDict(observation=torch.randn(4, 3), action=torch.randn(4, 2), batch_size=[4]))
        >>> td["d_logits"].shape
        torch.Size([4, 1])
        >>> bool(torch.allclose(td["d_logits"], torch.sigmoid(td["d_logit"])))
        True
        >>> Discriminator(3, None, observation_key=("agents", "observation")).in_keys
        [('agents', 'observation')]
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int | None,
        *,
        num_cells: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.Tanh,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey = "d_logits",
        logit_key: NestedKey = "d_logit",
    ):
        super().__init__()
        self.observation_dim = check_positive_int(observation_dim, "observation_dim")
        if action_dim is not None:
            check_positive_int(action_dim, "action_dim")
        self.action_dim = action_dim
        if isinstance(num_cells, int) or not all(
            isinstance(c, int) and not isinstance(c, bool) and c > 0 for c in num_cells
        ):
            raise ValueError(f"num_cells must be a sequence of positive ints, got {num_cells!r}")
        self.observation_key = check_key(observation_key, "observation_key")
        self.action_key = check_key(action_key, "action_key")
        self.out_key = check_key(out_key, "out_key")
        self.logit_key = check_key(logit_key, "logit_key")
        keys = [self.observation_key] + ([self.action_key] if action_dim is not None else [])
        if len(set(keys + [self.out_key, self.logit_key])) != len(keys) + 2:
            raise ValueError(
                f"observation_key, action_key, out_key and logit_key must all differ, got "
                f"{self.observation_key!r}, {self.action_key!r}, {self.out_key!r}, {self.logit_key!r}"
            )
        self.in_keys = keys
        self.out_keys = [self.out_key, self.logit_key]
        in_features = observation_dim + (action_dim or 0)
        self.net = MLP(in_features=in_features, out_features=1, num_cells=list(num_cells),
                       activation_class=activation)

    @property
    def uses_action(self) -> bool:
        """Whether ``D`` reads the action (``False`` for an observation-only discriminator)."""
        return self.action_dim is not None

    @property
    def device(self) -> torch.device:
        """The parameters' device (TorchRL's GAILLoss reads it)."""
        return next(self.net.parameters()).device

    def logit(self, observation: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """``log D - log(1 - D)`` of shape ``[*B, 1]``."""
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.observation_key!r} has last dim {observation.shape[-1]}, the discriminator "
                f"was built for observation_dim={self.observation_dim}"
            )
        x = observation
        if self.uses_action:
            if action is None:
                raise ValueError(f"this discriminator reads {self.action_key!r}, no action was given")
            if action.shape[-1] != self.action_dim:
                raise ValueError(
                    f"{self.action_key!r} has last dim {action.shape[-1]}, the discriminator was "
                    f"built for action_dim={self.action_dim}"
                )
            x = torch.cat([observation, action.to(observation.dtype)], dim=-1)
        return self.net(x)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        action = tensordict.get(self.action_key) if self.uses_action else None
        logit = self.logit(obs, action)
        tensordict.set(self.logit_key, logit)
        tensordict.set(self.out_key, torch.sigmoid(logit))
        return tensordict
