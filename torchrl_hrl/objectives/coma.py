"""COMA: an actor-critic loss whose centralised critic gives each agent a counterfactual baseline.

Foerster, Farquhar, Afouras, Nardelli, Whiteson, "Counterfactual Multi-Agent Policy Gradients"
(AAAI 2018), https://arxiv.org/abs/1705.08926. The critic outputs, per agent, ``Q`` for each of
its actions with the other agents' actions held fixed (:class:`CounterfactualCritic`), so that
``A^a = Q(s, u) - sum_u' pi^a(u' | tau^a) Q(s, (u^-a, u'))`` comes from one output tensor for all
agents (:func:`counterfactual_advantage`); :class:`COMALoss` trains the critic on TD(lambda)
returns of a target copy and the decentralised actors on ``log pi^a(u^a) * A^a``. The paper's
actors explore through an annealed floor under their softmax (:class:`EpsilonFloorSoftmax`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import MLP
from torchrl.objectives import LossModule
from torchrl.objectives.common import AUTO_LOSS_MASK_KEYS
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td_lambda_return_estimate

from torchrl_hrl._checks import check_positive_int

__all__ = ["COMALoss", "CounterfactualCritic", "EpsilonFloorSoftmax", "counterfactual_advantage",
           "make_coma_critic"]


def counterfactual_advantage(action_value: torch.Tensor, probs: torch.Tensor,
                             action: torch.Tensor) -> torch.Tensor:
    """COMA's advantage ``Q(s, u)[u^a] - sum_u' pi^a(u') Q(s, (u^-a, u'))``, ``[*B, n_agents, 1]``.

    Args:
        action_value (Tensor): the critic's ``[*B, n_agents, n_actions]`` values of each agent's
            actions, the other agents' actions fixed.
        probs (Tensor): each agent's policy, same shape.
        action (Tensor): the actions taken, one-hot, same shape.

    Examples:
        >>> q = torch.tensor([[1.0, 2.0, 4.0]])
        >>> probs, action = torch.tensor([[0.5, 0.5, 0.0]]), torch.tensor([[0.0, 0.0, 1.0]])
        >>> counterfactual_advantage(q, probs, action)
        tensor([[2.5000]])
    """
    taken = (action_value * action).sum(-1, keepdim=True)
    return taken - (action_value * probs).sum(-1, keepdim=True)


class CounterfactualCritic(nn.Module):
    """COMA's critic: per agent, the ``Q`` of each of its actions, all agents in one pass.

    Agent ``a``'s input is the global state (or, without one, the joint observation), the joint
    one-hot action with ``a``'s own block zeroed, ``a``'s one-hot id and ``a``'s observation; one
    MLP shared by the agents maps it to ``n_actions`` values.

    Args:
        n_agents (int): the agents of the group.
        n_actions (int): each agent's number of discrete actions.
        observation_dim (int): the size of one agent's observation.

    Keyword Args:
        state_dim (int, optional): the global state's size; ``None`` (default) uses the joint
            observation instead.
        num_cells (sequence of int, optional): the MLP's hidden sizes. Defaults to ``(128, 128)``.
    """

    def __init__(self, n_agents: int, n_actions: int, observation_dim: int, *,
                 state_dim: int | None = None, num_cells: Sequence[int] = (128, 128)):
        super().__init__()
        self.n_agents = check_positive_int(n_agents, "n_agents")
        self.n_actions = check_positive_int(n_actions, "n_actions")
        self.observation_dim = check_positive_int(observation_dim, "observation_dim")
        self.state_dim = None if state_dim is None else check_positive_int(state_dim, "state_dim")
        context = n_agents * observation_dim if state_dim is None else state_dim
        in_features = context + n_agents * n_actions + n_agents + observation_dim
        self.mlp = MLP(in_features=in_features, out_features=n_actions, num_cells=list(num_cells))

    def forward(self, observation: torch.Tensor, action: torch.Tensor,
                state: torch.Tensor | None = None) -> torch.Tensor:
        n, n_actions = self.n_agents, self.n_actions
        for name, value, size in (("observation", observation, self.observation_dim),
                                  ("action", action, n_actions)):
            if value.shape[-2:] != (n, size):
                raise ValueError(f"{name} must end in (n_agents, {size}) = ({n}, {size}), "
                                 f"got {tuple(value.shape)}")
        if (state is None) != (self.state_dim is None):
            raise ValueError("state must be given exactly when the critic was built with state_dim")
        batch = observation.shape[:-2]
        context = observation.flatten(-2) if state is None else state
        eye = torch.eye(n, dtype=observation.dtype, device=observation.device)
        # Row a keeps every agent's action block but its own.
        others = (1 - eye).repeat_interleave(n_actions, dim=-1)
        joint = action.to(observation.dtype).flatten(-2).unsqueeze(-2) * others
        rows = torch.cat([context.unsqueeze(-2).expand(*batch, n, -1), joint,
                          eye.expand(*batch, n, n), observation], dim=-1)
        return self.mlp(rows)


def make_coma_critic(n_agents: int, n_actions: int, observation_dim: int, *,
                     group: NestedKey = "agents", state_key: NestedKey | None = None,
                     state_dim: int | None = None,
                     num_cells: Sequence[int] = (128, 128)) -> TensorDictModule:
    """A :class:`CounterfactualCritic` reading ``(group, "observation")``, ``(group, "action")``
    and the root ``state_key`` if given; it writes ``(group, "action_value")``.

    Args:
        n_agents, n_actions, observation_dim (int): see :class:`CounterfactualCritic`.

    Keyword Args:
        group (NestedKey, optional): the agent group. Defaults to ``"agents"``.
        state_key (NestedKey, optional): the global state (``"state"`` in TorchRL's multi-agent
            envs); ``None`` (default) uses the joint observation.
        state_dim (int, optional): the state's size, given exactly when ``state_key`` is.
        num_cells (sequence of int, optional): the hidden sizes. Defaults to ``(128, 128)``.

    Examples:
        >>> critic = make_coma_critic(2, 3, 4, state_key="state", state_dim=5, num_cells=(8,))
        >>> td = TensorDict(state=torch.zeros(7, 5), agents=TensorDict(
        ...     observation=torch.zeros(7, 2, 4), action=torch.eye(3)[torch.tensor([[0, 2]] * 7)],
        ...     batch_size=[7, 2]), batch_size=[7])
        >>> critic(td)["agents", "action_value"].shape
        torch.Size([7, 2, 3])
    """
    if (state_key is None) != (state_dim is None):
        raise ValueError("state_key and state_dim go together: give both or neither, got "
                         f"state_key={state_key!r}, state_dim={state_dim!r}")
    group = as_tuple(group)
    in_keys = [(*group, "observation"), (*group, "action")] + ([state_key] if state_key else [])
    net = CounterfactualCritic(n_agents, n_actions, observation_dim, state_dim=state_dim,
                               num_cells=num_cells)
    return TensorDictModule(net, in_keys=in_keys, out_keys=[(*group, "action_value")])


class EpsilonFloorSoftmax(nn.Module):
    """``(1 - epsilon) * softmax(logits) + epsilon / n_actions``: COMA's exploring policy.

    Set :attr:`epsilon` from the training loop to anneal it. Put the module after the logit
    network and let :class:`COMALoss` read the probabilities, so that the loss and the collector
    share one policy.

    Args:
        epsilon (float): the weight of the uniform policy, in ``[0, 1]``.

    Examples:
        >>> EpsilonFloorSoftmax(0.5)(torch.tensor([0.0, 100.0]))
        tensor([0.2500, 0.7500])
    """

    def __init__(self, epsilon: float):
        super().__init__()
        # A buffer, so that a saved policy keeps the floor it was trained to.
        self.register_buffer("eps", torch.zeros(()))
        self.epsilon = epsilon

    @property
    def epsilon(self) -> float:
        return float(self.eps)

    @epsilon.setter
    def epsilon(self, value: float) -> None:
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {value!r}")
        self.eps.fill_(float(value))

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return (1 - self.eps) * logits.softmax(-1) + self.eps / logits.shape[-1]


class COMALoss(LossModule):
    """COMA's critic and actor losses on rows of consecutive steps of one agent group.

    Data: TorchRL's multi-agent layout, time the last batch dimension of the root (``[*B, T]``
    rows, e.g. a collector's ``[n_envs, T]`` or ``split_trajectories``' ``[N, T]``; transpose
    time-major data first): the group has batch ``[*B, T, n_agents]``, the team reward
    ``[*B, T, 1]`` and the done flags sit at the root of ``"next"``, as for QMixerLoss. A row may
    hold episodes one after another; padded steps are dropped through :attr:`loss_mask_key`
    (``"auto"`` finds TorchRL's ``("collector", "mask")``).

    * ``loss_critic``: ``(Q(s_t, u_t)[u_t^a] - G_t)^2`` over agents and steps, ``G`` the
      TD(lambda) return ``G_t = r_t + gamma ((1 - lambda) Q'(s_{t+1}, u_{t+1}) + lambda G_{t+1})``
      of the target critic ``Q'`` on the joint actions taken, cut at episode ends (``lmbda=0``:
      TD(0)). The next joint action is the row's next step, so a step with no successor in the
      row (the last of a truncated or cut episode) gets no target: it is left out, and the step
      before it bootstraps from its value.
    * ``loss_actor``: ``-log pi^a(u^a | tau^a) A^a``, the advantage of
      :func:`counterfactual_advantage` without gradient, over agents and valid steps. The two
      losses reach disjoint parameters (``actor_network_params``, ``critic_network_params``)
      and may have their own optimisers; ``target_critic_network_params`` follow TorchRL's
      ``SoftUpdate`` / ``HardUpdate``.
    * ``loss_entropy`` (when ``entropy_coeff > 0``): ``-entropy_coeff * entropy``.

    Args:
        actor_network (TensorDictModuleBase): the agents' policy; writes ``tensor_keys.probs``
            (e.g. through :class:`EpsilonFloorSoftmax`), read first, or ``tensor_keys.logits``,
            ``[*B, T, n_agents, n_actions]``. Only those are read, so a ``ProbabilisticActor``
            fits.
        critic_network (TensorDictModuleBase): writes ``tensor_keys.action_value`` from the
            batch's actions, e.g. :func:`make_coma_critic`.

    Keyword Args:
        group (NestedKey, optional): the group of the per-agent keys. Defaults to ``"agents"``.
        gamma (float, optional): the discount. Defaults to ``0.99``.
        lmbda (float, optional): the TD(lambda) weight. Defaults to ``0.8``, the paper's.
        entropy_coeff (float, optional): the entropy bonus's weight. Defaults to ``0.0``.
        loss_critic_type (str, optional): ``"l2"`` (default), ``"l1"`` or ``"smooth_l1"``.

    Examples:
        >>> actor = TensorDictModule(nn.Linear(4, 3), [("agents", "observation")],
        ...                          [("agents", "logits")])
        >>> loss = COMALoss(actor, make_coma_critic(2, 3, 4, num_cells=(8,)), gamma=0.9)
        >>> done = torch.tensor([False, False, True]).expand(5, 3).unsqueeze(-1)
        >>> batch = TensorDict(
        ...     agents=TensorDict(observation=torch.randn(5, 3, 2, 4), batch_size=[5, 3, 2],
        ...                       action=torch.eye(3)[torch.randint(3, (5, 3, 2))]),
        ...     next=TensorDict(reward=torch.randn(5, 3, 1), done=done, terminated=done,
        ...                     batch_size=[5, 3]), batch_size=[5, 3])
        >>> sorted(loss(batch).keys())
        ['entropy', 'loss_actor', 'loss_critic']
    """

    @dataclass
    class _AcceptedKeys:
        """The entries the loss reads; the per-agent ones in the group.

        Attributes:
            action (NestedKey): the actions taken, one-hot ``[*B, T, n, A]``. Defaults to
                ``("agents", "action")``.
            logits (NestedKey): the actor's logits. Defaults to ``("agents", "logits")``.
            probs (NestedKey): the actor's probabilities. Defaults to ``("agents", "probs")``.
            action_value (NestedKey): the critic's values ``[*B, T, n, A]``. Defaults to
                ``("agents", "action_value")``.
            reward (NestedKey): the team reward ``[*B, T, 1]`` under ``"next"``. Defaults to
                ``"reward"``.
            done (NestedKey): an episode's end, under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): an end with no future reward, under ``"next"``. Defaults to
                ``"terminated"``.
        """

        action: NestedKey = ("agents", "action")
        logits: NestedKey = ("agents", "logits")
        probs: NestedKey = ("agents", "probs")
        action_value: NestedKey = ("agents", "action_value")
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    critic_network: TensorDictModule
    critic_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams
    GROUP_KEYS = ("action", "logits", "probs", "action_value")
    CRITIC_LOSSES = ("l1", "l2", "smooth_l1")

    def __init__(self, actor_network: TensorDictModuleBase, critic_network: TensorDictModuleBase,
                 *, group: NestedKey = "agents", gamma: float = 0.99, lmbda: float = 0.8,
                 entropy_coeff: float = 0.0, loss_critic_type: str = "l2"):
        super().__init__()
        for name, module in (("actor_network", actor_network), ("critic_network", critic_network)):
            if not isinstance(module, TensorDictModuleBase):
                raise TypeError(f"{name} must be a TensorDictModuleBase, got {type(module)}")
        for name, value, ok in (("gamma", gamma, 0 <= gamma <= 1),
                                ("lmbda", lmbda, 0 <= lmbda <= 1),
                                ("entropy_coeff", entropy_coeff, entropy_coeff >= 0),
                                ("loss_critic_type", loss_critic_type,
                                 loss_critic_type in self.CRITIC_LOSSES)):
            if not ok:
                raise ValueError(f"{name} {value!r} is out of range: gamma and lmbda in [0, 1], "
                                 f"entropy_coeff >= 0, loss_critic_type in {self.CRITIC_LOSSES}")
        self.gamma, self.lmbda = float(gamma), float(lmbda)
        self.entropy_coeff, self.loss_critic_type = float(entropy_coeff), loss_critic_type
        self.actor_in_keys = list(actor_network.in_keys)
        self.critic_in_keys = list(critic_network.in_keys)
        self.actor_out_keys = [unravel_key(k) for k in actor_network.out_keys]
        self.critic_out_keys = [unravel_key(k) for k in critic_network.out_keys]
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(critic_network, "critic_network", create_target_params=True)
        self.set_keys(**{name: (*as_tuple(group), name) for name in self.GROUP_KEYS})

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # set_keys calls this: the modules must still write what the loss reads.
        self.policy_key()
        if unravel_key(self.tensor_keys.action_value) not in self.critic_out_keys:
            raise ValueError(f"the critic writes {self.critic_out_keys}, not the action_value key "
                             f"{self.tensor_keys.action_value!r}")

    def policy_key(self) -> tuple[str, NestedKey]:
        """``("probs" or "logits", key)``: what the loss reads of the actor's output."""
        for kind in ("probs", "logits"):
            key = unravel_key(getattr(self.tensor_keys, kind))
            if key in self.actor_out_keys:
                return kind, key
        raise ValueError(f"the actor writes {self.actor_out_keys}, neither the probs key "
                         f"{self.tensor_keys.probs!r} nor the logits key "
                         f"{self.tensor_keys.logits!r}")

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        nxt = [("next", k) for k in (keys.reward, keys.done, keys.terminated)]
        return list(dict.fromkeys([*self.actor_in_keys, *self.critic_in_keys, keys.action, *nxt]))

    @property
    def out_keys(self) -> list[str]:
        entropy = ["loss_entropy"] if self.entropy_coeff else []
        return ["loss_actor", "loss_critic", *entropy, "entropy"]

    def valid_steps(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The ``[*B, T]`` steps holding data, from the entries :attr:`loss_mask_key` names."""
        key = self.loss_mask_key
        names = () if key is None else AUTO_LOSS_MASK_KEYS if key == "auto" else (key,)
        valid = torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        for name in names:
            mask = tensordict.get(name, default=None)
            if mask is not None:
                valid = valid & mask.reshape(tensordict.batch_size).bool()
        return valid

    def action_values(self, tensordict: TensorDictBase, *, target: bool = False) -> torch.Tensor:
        """The critic's (or target critic's) ``[*B, T, n, A]`` values on the batch's actions."""
        missing = [k for k in self.critic_in_keys if k not in tensordict.keys(True, True)]
        if missing:
            raise ValueError(f"the critic's input {missing} is missing from the batch")
        params = self.target_critic_network_params if target else self.critic_network_params
        with params.to_module(self.critic_network, preserve_module_state=False):
            out = self.critic_network(tensordict.select(*self.critic_in_keys))
        return out.get(self.tensor_keys.action_value)

    def value_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The TD(lambda) returns ``[*B, T, n, 1]`` and the ``[*B, T]`` steps that have one."""
        if tensordict.batch_dims < 1:
            raise ValueError("the batch needs a time dimension: batch_size [*B, T], got []")
        flags = {}
        for name in ("reward", "done", "terminated"):
            key = ("next", getattr(self.tensor_keys, name))
            flags[name] = value = tensordict.get(key, default=None)
            if value is None or value.shape != (*tensordict.batch_size, 1):
                raise ValueError(f"{key} must be a team {name} {(*tensordict.batch_size, 1)} at "
                                 f"the root, got {None if value is None else tuple(value.shape)}")
        done, terminated = flags["done"].squeeze(-1).bool(), flags["terminated"].squeeze(-1).bool()
        valid = self.valid_steps(tensordict)
        with torch.no_grad():
            action = tensordict.get(self.tensor_keys.action)
            taken = (self.action_values(tensordict, target=True) * action).sum(-1, keepdim=True)
        # A successor: the row's next step, in the same episode and holding data.
        has_next = valid & ~done
        has_next[..., :-1] &= valid[..., 1:]
        has_next[..., -1] = False
        trainable = valid & (terminated | has_next)
        # torch.where, not a product: a padded step may hold anything, NaN included.
        next_value = torch.where(has_next[..., None, None], taken.roll(-1, dims=-3), 0.0)
        reward = torch.where(valid.unsqueeze(-1), flags["reward"].float(), 0.0)
        # Where the successor has no return of its own, the return takes its value alone.
        chain_end = ~has_next
        chain_end[..., :-1] |= ~trainable[..., 1:]

        def per_agent(x):  # [*B, T, 1] -> [*B, n, T, 1]: time at -2, as the estimator wants
            return x.unsqueeze(-3).expand(*x.shape[:-2], taken.shape[-2], *x.shape[-2:])

        returns = td_lambda_return_estimate(
            self.gamma, self.lmbda, next_value.movedim(-2, -3),
            per_agent(reward), per_agent(chain_end.unsqueeze(-1)),
            per_agent(terminated.unsqueeze(-1)))
        return returns.movedim(-3, -2), trainable

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.tensor_keys.action, default=None)
        if action is None:
            raise ValueError(f"the action key {self.tensor_keys.action!r} is not in the batch")
        target, trainable = self.value_target(tensordict)
        action_value = self.action_values(tensordict)
        if action_value.shape != action.shape:
            raise ValueError(f"the critic's values {tuple(action_value.shape)} and the one-hot "
                             f"actions {tuple(action.shape)} must have one shape")
        action = action.to(action_value.dtype)
        taken = (action_value * action).sum(-1, keepdim=True)
        loss_critic = masked_mean(distance_loss(taken, target, self.loss_critic_type), trainable)

        kind, policy_key = self.policy_key()
        inputs = tensordict.select(*self.actor_in_keys, strict=True).copy()
        params = self.actor_network_params
        with params.to_module(self.actor_network, preserve_module_state=False), \
                set_exploration_type(self.deterministic_sampling_mode):
            policy = self.actor_network(inputs).get(policy_key)
        if kind == "logits":
            log_probs = policy.log_softmax(-1)
            probs = log_probs.exp()
        else:
            probs, log_probs = policy, policy.clamp_min(torch.finfo(policy.dtype).tiny).log()
        advantage = counterfactual_advantage(action_value.detach(), probs.detach(), action)
        log_pi = (log_probs * action).sum(-1, keepdim=True)
        valid = self.valid_steps(tensordict)
        entropy = masked_mean(-(probs * log_probs).sum(-1, keepdim=True), valid)
        out = TensorDict(loss_actor=masked_mean(-log_pi * advantage, valid),
                         loss_critic=loss_critic, batch_size=[])
        if self.entropy_coeff:
            out.set("loss_entropy", -self.entropy_coeff * entropy)
        out.set("entropy", entropy.detach())
        return out


def as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


def masked_mean(per_agent: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The mean of ``[*B, T, n, 1]`` values over agents and the ``[*B, T]`` steps kept."""
    keep = steps[..., None, None].expand_as(per_agent)
    # where, not a product: a dropped step may hold a non-finite value.
    return torch.where(keep, per_agent, 0.0).sum() / keep.sum().clamp_min(1)
