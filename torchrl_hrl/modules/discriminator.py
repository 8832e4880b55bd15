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
from torchrl.modules import MLP, MultiAgentMLP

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

    Per-agent data (a group sub-tensordict with batch ``[*B, n_agents]``, keys such as
    ``("agents", "observation")`` of shape ``[*B, n_agents, obs_dim]``) is scored in one of three
    ways:

    * ``n_agents=None`` (the default): one network for every leading dim, agents included; it cannot
      tell the agents apart.
    * ``n_agents=n, share_params=True``: one network shared by the agents, whose input carries a
      one-hot agent index, so that each agent can be judged by its own standard.
    * ``n_agents=n, share_params=False``: one network per agent (TorchRL's
      :class:`~torchrl.modules.MultiAgentMLP`, evaluated for all agents at once).

    With ``n_agents`` set, the agent dim is the one before the features and must have ``n``
    entries; the output keys then hold one score per agent, ``[*B, n_agents, 1]``.

    Args:
        observation_dim (int): size of the observation's last dim.
        action_dim (int or None): size of the action's last dim; ``None`` gives an
            observation-only discriminator ``D(s)`` whose ``in_keys`` omit the action.

    Keyword Args:
        num_cells (sequence of int, optional): hidden layer sizes. Defaults to ``(64, 64)``.
        activation (type, optional): hidden activation class. Defaults to :class:`torch.nn.Tanh`.
        n_agents (int, optional): the size of the agent dim, for an agent-aware discriminator
            (see above). Defaults to ``None``.
        share_params (bool, optional): with ``n_agents``, one network with an agent index
            (``True``) or one network per agent (``False``). Defaults to ``True``.
        observation_key (NestedKey, optional): defaults to ``"observation"``.
        action_key (NestedKey, optional): defaults to ``"action"``.
        out_key (NestedKey, optional): where ``D`` (a probability) is written; GAILLoss's
            ``discriminator_pred``. Defaults to ``"d_logits"`` in the observation's group
            (``(group, "d_logits")`` for ``(group, "observation")``).
        logit_key (NestedKey, optional): where ``log D - log(1 - D)`` is written.
            Defaults to ``"d_logit"`` in the observation's group.
        device (torch.device, optional): where the parameters live. Defaults to the CPU.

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

        One network per agent over a group of 2 agents; the outputs follow the group:

        >>> per_agent = Discriminator(3, None, n_agents=2, share_params=False,
        ...                           observation_key=("agents", "observation"))
        >>> per_agent.out_keys
        [('agents', 'd_logits'), ('agents', 'd_logit')]
        >>> td = TensorDict({("agents", "observation"): torch.zeros(4, 2, 3)}, batch_size=[4])
        >>> per_agent(td)["agents", "d_logit"].shape
        torch.Size([4, 2, 1])
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int | None,
        *,
        num_cells: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.Tanh,
        n_agents: int | None = None,
        share_params: bool = True,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        out_key: NestedKey | None = None,
        logit_key: NestedKey | None = None,
        device: torch.device | str | None = None,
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
        self.n_agents = None if n_agents is None else check_positive_int(n_agents, "n_agents")
        if not isinstance(share_params, bool):
            raise TypeError(f"share_params must be a bool, got {share_params!r}")
        if n_agents is None and not share_params:
            raise ValueError("share_params=False (one network per agent) needs n_agents")
        self.share_params = share_params
        self.observation_key = check_key(observation_key, "observation_key")
        self.action_key = check_key(action_key, "action_key")
        group = self.observation_key[:-1] if isinstance(self.observation_key, tuple) else ()
        out_key = (*group, "d_logits") if out_key is None else out_key
        logit_key = (*group, "d_logit") if logit_key is None else logit_key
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
        if self.n_agents is not None and share_params:
            in_features += self.n_agents  # the one-hot agent index
        if share_params:
            self.net = MLP(in_features=in_features, out_features=1, num_cells=list(num_cells),
                           activation_class=activation, device=device)
        else:
            self.net = MultiAgentMLP(
                in_features, 1, self.n_agents, centralized=False, share_params=False,
                num_cells=list(num_cells), activation_class=activation, device=device,
            )

    @property
    def uses_action(self) -> bool:
        """Whether ``D`` reads the action (``False`` for an observation-only discriminator)."""
        return self.action_dim is not None

    @property
    def device(self) -> torch.device:
        """The parameters' device (TorchRL's GAILLoss reads it)."""
        return next(self.net.parameters()).device

    def logit(self, observation: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """``log D - log(1 - D)`` of shape ``[*B, 1]`` (``[*B, n_agents, 1]`` with ``n_agents``)."""
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"{self.observation_key!r} has last dim {observation.shape[-1]}, the discriminator "
                f"was built for observation_dim={self.observation_dim}"
            )
        dtype = next(self.net.parameters()).dtype  # integer observations are read as numbers
        x = observation.to(dtype)
        if self.uses_action:
            if action is None:
                raise ValueError(f"this discriminator reads {self.action_key!r}, no action was given")
            if action.shape[-1] != self.action_dim:
                raise ValueError(
                    f"{self.action_key!r} has last dim {action.shape[-1]}, the discriminator was "
                    f"built for action_dim={self.action_dim}"
                )
            x = torch.cat([x, action.to(dtype)], dim=-1)
        if self.n_agents is None:
            return self.net(x)
        if x.ndim < 2 or x.shape[-2] != self.n_agents:
            raise ValueError(
                f"{self.observation_key!r} has shape {tuple(observation.shape)}: the discriminator "
                f"was built for n_agents={self.n_agents} in the dim before the features"
            )
        if self.share_params:
            index = torch.eye(self.n_agents, dtype=x.dtype, device=x.device)
            x = torch.cat([x, index.expand(*x.shape[:-1], self.n_agents)], dim=-1)
        return self.net(x)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        action = tensordict.get(self.action_key) if self.uses_action else None
        logit = self.logit(obs, action)
        tensordict.set(self.logit_key, logit)
        tensordict.set(self.out_key, torch.sigmoid(logit))
        return tensordict
