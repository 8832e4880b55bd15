"""QPD: Q-value path decomposition of a centralised multi-channel critic into per-agent targets.

Yang, Hao, Chen, Tang, Chen, Hu, Fan, Wei, "Q-value Path Decomposition for Deep Multiagent
Reinforcement Learning" (ICML 2020), https://arxiv.org/abs/2002.03950.

A critic ``Q_tot(x)`` over the joint per-agent features ``x = (o, a)`` is trained by TD. Along an
episode's own trajectory ``x_t -> x_{t+1} -> ... -> x_T`` (straight segments) the path integrated
gradients of ``Q_tot`` split ``Q_tot(x_t) - Q_tot(x_T)`` among the features (Theorem 1; exact
for the integral, up to the quadrature's error in practice). Theorem 1 reads this as a split of
``Q_tot(x_t)`` itself, i.e. it takes ``Q_tot(x_T) = 0``; as the authors' code does, the path ends
at a point whose value the critic learns to be zero (the episode's final observation with no
action), so the agents' targets sum to ``Q_tot(x_t)``, not to a difference whose end term
depends on how the episode went.
Agent ``i``'s target ``Q_i(t)`` is the part that falls on its own observation and action, and
each agent's Q network is regressed onto it. Every step ``t`` of every episode comes from ONE
path integral per episode: the segment attributions of the reversed trajectory, summed from the
end backwards (a cumulative sum), all episodes, segments and quadrature points in one batched
forward and backward (:func:`torchrl_hrl.attribution.path_integrated_gradients`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value.functional import td0_return_estimate

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.attribution import METHODS, path_integrated_gradients

__all__ = ["ENDS", "MultiChannelCritic", "QPDLoss", "make_qpd_critic"]

#: Where an episode's integration path ends (see :class:`QPDLoss`).
ENDS = ("anchored", "origin", "last_step")


def _in_group(group: NestedKey, leaf: NestedKey) -> NestedKey:
    as_tuple = lambda k: (k,) if isinstance(k, str) else tuple(k)  # noqa: E731
    return unravel_key((*as_tuple(group), *as_tuple(leaf)))


class MultiChannelCritic(nn.Module):
    """``Q_tot`` from one channel per agent group, the channels combined linearly.

    A group's channel is a 2-layer network over its agents' features ``[o_i, a_i]``: a layer
    shared by the group's (homogeneous) agents encodes each agent, the encodings are averaged over
    the agents (so the channel does not depend on the agents' order) and a second layer maps the
    average to the group's hidden state. A linear layer over all groups' hidden states gives
    ``Q_tot``. The average sits after the first nonlinearity, so a channel models the interactions
    of its agents; groups interact only through the linear head. The paper feeds a group's joint
    features to its channel; one encoder shared by the group's agents (the paper shares
    parameters among homogeneous agents) keeps the channel's size independent of the number of
    agents and its value independent of their order.

    Args:
        groups (mapping): group name -> ``(n_agents, feature_dim)``, where ``feature_dim`` is the
            observation size plus the number of actions.

    Keyword Args:
        num_cells (int, optional): the width of both layers. Defaults to ``64``.
        activation_class (type, optional): the nonlinearity. Defaults to ``nn.Tanh``: a smooth
            critic makes the path integrals converge fast under Gauss-Legendre quadrature (a
            ReLU kink on a segment makes the error decay only like ``1 / steps``).
        interaction_actions (mapping, optional): not in the paper. Group name -> its number of
            actions ``A``, for the groups whose encoder also reads the products ``a_i ⊗ o_i``
            (the observation copied into the slot of the action taken, ``A x obs`` more
            inputs): each action then has its own first-layer weights on the observation, so
            how good an action is may depend on the observation at first order, as with a
            DQN's one output per action, where the plain ``[o_i, a_i]`` input leaves that
            interaction to the nonlinearity. Computed inside the network, so the attribution
            still falls on ``o_i`` and ``a_i``; bilinear along a path segment, so the quadrature
            stays exact to the same order. Defaults to ``None`` (the plain input everywhere).

    The forward takes ``observation, action`` of each group in ``groups``' order, each
    ``[*B, n_agents, *]``, and returns ``[*B, 1]``.
    """

    def __init__(self, groups: Mapping[str, tuple[int, int]], *, num_cells: int = 64,
                 activation_class: type[nn.Module] = nn.Tanh,
                 interaction_actions: Mapping[str, int] | None = None):
        super().__init__()
        if not isinstance(groups, Mapping) or not groups:
            raise ValueError(f"groups must be a non-empty mapping name -> (n_agents, feature_dim), "
                             f"got {groups!r}")
        self.names, self.sizes = list(groups), []
        for name, size in groups.items():
            ok = isinstance(size, Sequence) and len(size) == 2 and all(
                isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in size)
            if not ok or size[1] < 2:
                raise ValueError(f"groups[{name!r}] must be (n_agents >= 1, feature_dim >= 2), "
                                 f"got {size!r}")
            self.sizes.append(tuple(size))
        interaction_actions = dict(interaction_actions or {})
        unknown = [g for g in interaction_actions if g not in groups]
        if unknown:
            raise ValueError(f"interaction_actions names groups {unknown} that are not in groups "
                             f"{self.names}")
        # per group: its number of actions when it reads the interactions, else 0
        self.interactions = []
        for name, (_, f) in zip(self.names, self.sizes, strict=True):
            a = interaction_actions.get(name, 0)
            if a and (isinstance(a, bool) or not isinstance(a, int) or not 1 <= a < f):
                raise ValueError(f"interaction_actions[{name!r}] must be the group's number of "
                                 f"actions, an int in [1, {f - 1}], got {a!r}")
            self.interactions.append(a)
        width = check_positive_int(num_cells, "num_cells")
        self.encoders = nn.ModuleList(nn.Linear(f + a * (f - a), width)
                                      for (_, f), a in zip(self.sizes, self.interactions, strict=True))
        self.channels = nn.ModuleList(nn.Linear(width, width) for _ in self.sizes)
        self.head = nn.Linear(width * len(self.sizes), 1)
        self.activation = activation_class()

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != 2 * len(self.sizes):
            raise ValueError(f"expected an observation and an action for each of the "
                             f"{len(self.sizes)} groups, got {len(inputs)} tensors")
        hidden = []
        for g, (n, f) in enumerate(self.sizes):  # a loop over groups; agents are batched
            obs, action = inputs[2 * g], inputs[2 * g + 1]
            x = torch.cat([obs, action.to(obs.dtype)], -1)
            if tuple(x.shape[-2:]) != (n, f):
                raise ValueError(f"group {self.names[g]!r} expects [*B, {n} agents, {f} features] "
                                 f"(observation + one-hot action), got {tuple(x.shape)}")
            if self.interactions[g]:
                if action.shape[-1] != self.interactions[g]:
                    raise ValueError(f"group {self.names[g]!r} reads the interactions of "
                                     f"{self.interactions[g]} actions, got {action.shape[-1]}")
                products = action.to(obs.dtype).unsqueeze(-1) * obs.unsqueeze(-2)
                x = torch.cat([x, products.flatten(-2)], -1)
            encoded = self.activation(self.encoders[g](x)).mean(-2)
            hidden.append(self.activation(self.channels[g](encoded)))
        return self.head(torch.cat(hidden, -1))


def make_qpd_critic(groups: Mapping[str, tuple[int, int]], *, num_cells: int = 64,
                    activation_class: type[nn.Module] = nn.Tanh,
                    interaction_actions: Mapping[str, int] | None = None,
                    observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                    out_key: NestedKey = "state_action_value") -> TensorDictModule:
    """QPD's multi-channel critic as a TensorDictModule (see :class:`MultiChannelCritic`).

    Args:
        groups (mapping): group name -> ``(n_agents, feature_dim)`` (observation size plus number
            of actions).

    Keyword Args:
        num_cells (int, optional): hidden width. Defaults to ``64``.
        activation_class (type, optional): nonlinearity. Defaults to ``nn.Tanh``.
        interaction_actions (mapping, optional): the groups whose encoders also read ``a_i ⊗
            o_i``, with their numbers of actions (see :class:`MultiChannelCritic`).
        observation_key, action_key (NestedKey, optional): each agent's entries inside its group:
            the critic reads ``(group, observation_key)`` ``[*B, n, obs]`` and ``(group,
            action_key)`` (one-hot) ``[*B, n, A]``. Default ``"observation"``, ``"action"``.
        out_key (NestedKey, optional): where ``Q_tot`` ``[*B, 1]`` goes, at the root.
            Defaults to ``"state_action_value"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_qpd_critic({"speaker": (1, 3 + 3), "listener": (1, 4 + 5)}, num_cells=8)
        >>> td = TensorDict(
        ...     speaker=TensorDict(observation=torch.zeros(2, 1, 3), action=torch.eye(3)[torch.tensor([[0], [1]])],
        ...                        batch_size=[2, 1]),
        ...     listener=TensorDict(observation=torch.zeros(2, 1, 4), action=torch.eye(5)[torch.tensor([[4], [2]])],
        ...                         batch_size=[2, 1]),
        ...     batch_size=[2])
        >>> critic(td)["state_action_value"].shape
        torch.Size([2, 1])
    """
    net = MultiChannelCritic(groups, num_cells=num_cells, activation_class=activation_class,
                             interaction_actions=interaction_actions)
    in_keys = [_in_group(g, k) for g in groups for k in (observation_key, action_key)]
    return TensorDictModule(net, in_keys=in_keys, out_keys=[check_key(out_key, "out_key")])


class QPDLoss(LossModule):
    """QPD's two separable losses: the critic's TD loss and the agents' regression to their credit.

    * ``loss_critic``: TD(0) of ``Q_tot(x_t)`` against ``r_{t+1} + gamma (1 - terminated)
      Q_tot'(x_{t+1})``, where ``Q_tot'`` is the target critic (``convert_to_functional(...,
      create_target_params=True)``: TorchRL's ``SoftUpdate`` / ``HardUpdate`` drive it) and
      ``x_{t+1}`` pairs the next observations with the agents' greedy actions there (a Q-learning
      target, like QMIX's; the paper's text leaves the next action open and the authors' code
      was not consulted, so this is a choice).
    * ``loss_agents``: the mean squared error of each agent's chosen ``Q_i(o_t, a_t)`` (from
      ``(group, "action_value")``) against its attributed target ``sum over its features of
      PathIG(Q_tot)`` along the episode from ``t`` to its end point ``x_E``. Segment ``t``
      integrates from ``x_{t+1}`` (the baseline) to ``x_t``, so the targets sum to ``Q_tot(x_t) -
      Q_tot(x_E)`` up to the quadrature error, reported as ``"decomposition_error"``: the largest
      gap over the batch relative to the largest ``|Q_tot(x_t) - Q_tot(x_E)|``. The current
      critic's weights (detached) are decomposed.
    * ``loss_critic_end`` (``end="anchored"``, the default): the end point ``x_E`` is the last
      step's next observations with an all-zero action (no action taken: off the one-hot
      actions the TD loss sees, so anchoring it does not fight the TD targets), and this loss
      regresses ``Q_tot(x_E)`` to zero, so that the targets sum to ``Q_tot(x_t)`` as Theorem 1
      states (the authors' code appends the final observation with a no-op action and trains
      the critic's value there to zero). ``end="last_step"`` ends the path at the last step
      ``x_T`` itself (no anchor, no ``loss_critic_end``): the targets then sum to ``Q_tot(x_t) -
      Q_tot(x_T)``, zero at ``T``, and a badly ending episode (low ``Q_tot(x_T)``) raises the
      targets of all its actions: on simple_spread this fed a greedy drift in one direction.
      ``end="origin"`` ends every path at the same point, all features zero (the usual
      integrated-gradients baseline), and trains nothing there: the targets sum to
      ``Q_tot(x_t) - Q_tot(0)``, i.e. to ``Q_tot(x_t)`` up to one constant shared by every
      episode, which no agent's argmax sees.

    The input is a batch of padded episodes, batch ``[N, T]`` (what TorchRL's
    ``split_trajectories`` returns), with a validity mask; steps past an episode's end repeat
    its last point, so their segments are empty and attribute nothing. Each loss averages over
    valid steps (and agents). Groups are any number of sub-tensordicts ``[N, T, n_g]``; team
    reward and terminated flag are at the root of ``"next"`` (as TorchRL's ``QMixerLoss`` reads).

    Args:
        agent_network (TensorDictModuleBase): the agents' Q networks, writing ``(group,
            action_value)`` ``[*B, n_g, A_g]`` for every group (e.g. a shared MLP, or a recurrent
            net over an observation window); run on the batch and on its ``"next"``.
        critic_network (TensorDictModuleBase): ``Q_tot``, reading exactly ``(group,
            observation)`` and ``(group, action)`` of every group (so that every feature belongs
            to an agent) and writing ``global_value`` ``[*B, 1]``, e.g. :func:`make_qpd_critic`.

    Keyword Args:
        groups (sequence of NestedKey): the agent groups, e.g. ``["speaker", "listener"]``.
        gamma (float, optional): discount in ``[0, 1]``. Defaults to ``0.99``.
        end (str, optional): where each episode's path ends: ``"anchored"`` (a zero-action end
            point whose value is learned to be zero), ``"origin"`` (the all-zero point) or
            ``"last_step"`` (see above). Defaults to ``"anchored"``.
        steps_per_segment (int, optional): quadrature points per segment. Defaults to ``8``.
        method (str, optional): the rule (:data:`torchrl_hrl.attribution.METHODS`). Defaults to
            ``"gausslegendre"``: with 8 points the targets of random tanh critics on random
            trajectories summed to ``Q_tot(x_t) - Q_tot(x_T)`` within ``1.1e-5`` relative
            (worst of 60 cases; 5 points: ``9e-4``). The authors use 5 steps of
            ``"riemann_left"``, a first-order rule: ``21%`` median error on the same cases.
        loss_function (str, optional): ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Defaults to ``"l2"``.
        horizon (int, optional): not in the paper. ``None`` (the paper): agent ``i``'s target is
            its credit along the whole rest of the path. ``n``: its credit over the next ``n``
            segments only, plus its own (detached) value ``Q_i(o_{t+n}, a_{t+n})`` of the action
            it took there when the episode goes on that long, an ``n``-step bootstrap in place
            of the path's far end. Over the agents the window's credit still sums to ``Q_tot(x_t)
            - Q_tot(x_{t+n})`` (Theorem 1 on the window), and the bootstraps to the agents' own
            estimate of ``Q_tot(x_{t+n})``; the target's variance no longer grows with the
            episode's remaining length. Defaults to ``None``.
        max_rows_per_chunk (int, optional): memory cap of the path integral's batched pass.

    Attributes:
        tensor_keys: the configurable keys (see ``_AcceptedKeys``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import SoftUpdate
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> agents = TensorDictModule(torch.nn.Linear(2, 3), [("agents", "observation")],
        ...                           [("agents", "action_value")])
        >>> critic = make_qpd_critic({"agents": (2, 2 + 3)}, num_cells=8)
        >>> loss = QPDLoss(agents, critic, groups=["agents"], gamma=0.9)
        >>> target_update = SoftUpdate(loss, eps=0.99)  # moves the target critic
        >>> N, T = 2, 4
        >>> group = lambda: TensorDict(observation=torch.randn(N, T, 2, 2),
        ...                            action=torch.eye(3)[torch.randint(3, (N, T, 2))],
        ...                            batch_size=[N, T, 2])
        >>> nxt = TensorDict(agents=group(), reward=torch.randn(N, T, 1),
        ...                  terminated=torch.zeros(N, T, 1, dtype=torch.bool), batch_size=[N, T])
        >>> mask = torch.tensor([[True] * 4, [True, True, True, False]])
        >>> batch = TensorDict(agents=group(), next=nxt, collector=TensorDict(mask=mask),
        ...                    batch_size=[N, T])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_agents', 'loss_critic', 'loss_critic_end']
        >>> bool(out["decomposition_error"] < 1e-3)
        True
        >>> sum(out[k] for k in loss.out_keys).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Maintains default values for all configurable tensordict keys.

        Attributes:
            observation (NestedKey): each agent's observation, inside every group (the critic
                reads ``(group, observation)``). Defaults to ``"observation"``.
            action (NestedKey): each agent's one-hot action taken, inside every group, ``[*B, n,
                A]``. Defaults to ``"action"``.
            action_value (NestedKey): the agent network's per-action values, inside every group,
                ``[*B, n, A]``. Defaults to ``"action_value"``.
            global_value (NestedKey): ``Q_tot``, the critic's output ``[*B, 1]``. Defaults to
                ``"state_action_value"``.
            reward (NestedKey): the team reward, read at ``("next", reward)``. Defaults to
                ``"reward"``.
            terminated (NestedKey): the team's terminated flag, read at ``("next",
                terminated)``: no bootstrap past it. Defaults to ``"terminated"``.
            mask (NestedKey): the ``[N, T]`` validity mask of the padded episodes (a prefix of
                ``True`` per episode). Defaults to ``("collector", "mask")``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        action_value: NestedKey = "action_value"
        global_value: NestedKey = "state_action_value"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        mask: NestedKey = ("collector", "mask")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_critic", "loss_critic_end", "loss_agents"]

    agent_network: TensorDictModuleBase
    agent_network_params: TensorDictParams
    target_agent_network_params: TensorDictParams  # made by convert_to_functional, unused
    critic_network: TensorDictModuleBase
    critic_network_params: TensorDictParams
    target_critic_network_params: TensorDictParams

    def __init__(self, agent_network: TensorDictModuleBase, critic_network: TensorDictModuleBase,
                 *, groups: Sequence[NestedKey], gamma: float = 0.99, end: str = "anchored",
                 steps_per_segment: int = 8,
                 method: str = "gausslegendre", loss_function: str = "l2",
                 horizon: int | None = None, max_rows_per_chunk: int | None = None):
        for name, net in (("agent_network", agent_network), ("critic_network", critic_network)):
            if not isinstance(net, TensorDictModuleBase):
                raise TypeError(f"{name} must be a TensorDictModuleBase, got {type(net).__name__}")
        if isinstance(groups, (str, tuple)) or not isinstance(groups, Sequence) or not groups:
            raise ValueError(f"groups must be a non-empty list of group keys, got {groups!r}")
        groups = [check_key(g, "groups") for g in groups]
        if len(set(groups)) != len(groups):
            raise ValueError(f"groups must not repeat a group, got {groups}")
        if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be a number in [0, 1], got {gamma!r}")
        if end not in ENDS:
            raise ValueError(f"end must be one of {ENDS}, got {end!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(f"loss_function must be 'l2', 'l1' or 'smooth_l1', got "
                             f"{loss_function!r}")
        super().__init__()
        self.groups = groups
        self.gamma = float(gamma)
        self.end = end
        if end != "anchored":
            self.out_keys = ["loss_critic", "loss_agents"]
        self.steps_per_segment = check_positive_int(steps_per_segment, "steps_per_segment")
        self.method, self.loss_function = method, loss_function
        if max_rows_per_chunk is not None:
            check_positive_int(max_rows_per_chunk, "max_rows_per_chunk")
        self.max_rows_per_chunk = max_rows_per_chunk
        self.horizon = None if horizon is None else check_positive_int(horizon, "horizon")
        self._critic_in = [unravel_key(k) for k in critic_network.in_keys]
        self._critic_out = [unravel_key(k) for k in critic_network.out_keys]
        self._agent_out = [unravel_key(k) for k in agent_network.out_keys]
        self._agent_in = [unravel_key(k) for k in agent_network.in_keys]
        self._check_keys(self.tensor_keys)
        self.convert_to_functional(agent_network, "agent_network")
        self.convert_to_functional(critic_network, "critic_network", create_target_params=True)

    def _check_keys(self, keys: _AcceptedKeys) -> None:
        features = [_in_group(g, k) for g in self.groups for k in (keys.observation, keys.action)]
        if sorted(map(str, features)) != sorted(map(str, self._critic_in)):
            raise ValueError(f"critic_network must read exactly the groups' observations and "
                             f"actions {features} (every feature must belong to an agent), "
                             f"it reads {self._critic_in}")
        if unravel_key(keys.global_value) not in self._critic_out:
            raise ValueError(f"global_value {keys.global_value!r} is not written by the critic "
                             f"(its out_keys: {self._critic_out})")
        missing = [_in_group(g, keys.action_value) for g in self.groups
                   if _in_group(g, keys.action_value) not in self._agent_out]
        if missing:
            raise ValueError(f"agent_network must write {missing} (its out_keys: "
                             f"{self._agent_out})")

    def set_keys(self, **kwargs) -> None:
        """Set key names; refuses unknown names and keys the networks do not read or write."""
        fields = self._AcceptedKeys.__dataclass_fields__
        unknown = [k for k in kwargs if k not in fields]
        if unknown:
            raise ValueError(f"{unknown} are not accepted keys; accepted: {list(fields)}")
        new = {k: getattr(self.default_keys(), k) if v is None else check_key(v, k)
               for k, v in kwargs.items()}
        self._check_keys(dataclasses.replace(self.tensor_keys, **new))
        super().set_keys(**new)

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every entry the loss reads (the networks' inputs now and at ``"next"``, the mask)."""
        keys = self.tensor_keys
        now = [*self._agent_in, *(_in_group(g, keys.action) for g in self.groups),
               *(_in_group(g, keys.observation) for g in self.groups)]
        nxt = [*self._agent_in, *(_in_group(g, keys.observation) for g in self.groups),
               keys.reward, keys.terminated]
        out = [*now, *(_in_group("next", k) for k in nxt), unravel_key(keys.mask)]
        return list(dict.fromkeys(out))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: the TD(0) target is computed in :meth:`forward`."""

    # ------------------------------------------------------------ pieces
    def _episodes(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The checked ``[N, T]`` mask of a batch of padded episodes."""
        if tensordict.batch_dims != 2 or tensordict.batch_size[1] < 2:
            raise ValueError(f"QPDLoss needs padded episodes of batch [N, T] with T >= 2 (e.g. "
                             f"split_trajectories), got batch {tuple(tensordict.batch_size)}")
        key = self.tensor_keys.mask
        if key not in tensordict.keys(True, True):
            raise KeyError(f"QPDLoss: the batch has no validity mask at {key!r}")
        mask = tensordict.get(key)
        if mask.shape == (*tensordict.batch_size, 1):
            mask = mask.squeeze(-1)
        if mask.dtype != torch.bool or mask.shape != tensordict.batch_size:
            raise ValueError(f"mask {key!r} must be a bool tensor of shape "
                             f"{tuple(tensordict.batch_size)}, got {mask.dtype} {tuple(mask.shape)}")
        if not mask[:, 0].all() or (mask[:, 1:] & ~mask[:, :-1]).any():
            raise ValueError(f"mask {key!r} must be a prefix of True per episode (valid steps "
                             f"first, then padding), with at least one valid step")
        return mask

    def _features(self, tensordict: TensorDictBase, actions: dict) -> TensorDictBase:
        """The critic's inputs: each group's float observation and one-hot action."""
        out = tensordict.select(*(_in_group(g, self.tensor_keys.observation)
                                  for g in self.groups))
        for g in self.groups:
            obs = out.get(_in_group(g, self.tensor_keys.observation))
            if not obs.is_floating_point():
                raise ValueError(f"{_in_group(g, self.tensor_keys.observation)!r} must be "
                                 f"floating point, got {obs.dtype}")
            out.set(_in_group(g, self.tensor_keys.action), actions[g].to(obs.dtype))
        return out

    def _q_tot(self, features: TensorDictBase, params: TensorDictBase) -> torch.Tensor:
        with params.to_module(self.critic_network):
            return self.critic_network(features.clone(False)).get(self.tensor_keys.global_value)

    def _action_values(self, tensordict: TensorDictBase) -> dict:
        with self.agent_network_params.to_module(self.agent_network):
            out = self.agent_network(tensordict.clone(False))
        return {g: out.get(_in_group(g, self.tensor_keys.action_value)) for g in self.groups}

    def _end_point(self, tensordict: TensorDictBase, mask: torch.Tensor) -> TensorDictBase | None:
        """Each episode's path end ``[N]``: ``"anchored"``, its last step's next observations with
        no action; ``"origin"``, every feature zero; ``None`` for ``"last_step"``."""
        if self.end == "last_step":
            return None
        last = mask.sum(-1) - 1
        final = tensordict.get("next")[torch.arange(mask.shape[0], device=mask.device), last]
        zero = {g: torch.zeros_like(tensordict.get(_in_group(g, self.tensor_keys.action))[:, 0])
                for g in self.groups}
        end = self._features(final, zero)
        return end.apply(torch.zeros_like) if self.end == "origin" else end

    def _attributed(self, features: TensorDictBase, end: TensorDictBase | None,
                    mask: torch.Tensor):
        """Per group ``Q_i(t)`` ``[N, T, n_g]`` and the path integral, all episodes at once."""
        n, t = mask.shape
        last = mask.sum(-1, keepdim=True) - 1
        steps = torch.arange(t, device=mask.device)
        # Points in reversed time, [T, N]: x_{T-1}, ..., x_0, padding repeating each episode's
        # last step (empty segments), all after the end point when there is one.
        time_index = torch.minimum(steps.flip(0).unsqueeze(-1), last.T)
        path = features[torch.arange(n, device=mask.device).expand(t, n), time_index]
        if end is not None:
            path = torch.cat([end.unsqueeze(0), path], 0)
        params = self.critic_network_params.detach()
        ig = path_integrated_gradients(
            lambda td: self._q_tot(td, params), path, steps_per_segment=self.steps_per_segment,
            method=self.method, max_rows_per_chunk=self.max_rows_per_chunk,
            output_key=self.tensor_keys.global_value)
        credit = {}
        for g in self.groups:
            seg = sum(ig.segments.get(_in_group(g, k)).sum(-1)
                      for k in (self.tensor_keys.observation, self.tensor_keys.action))
            # Credit at a point: every segment from the path's end up to it (a cumulative sum).
            summed = seg.cumsum(0)
            if end is None:  # the last step is the path's end: nothing attributed to it
                summed = torch.cat([torch.zeros_like(seg[:1]), summed])
            credit[g] = summed.flip(0).transpose(0, 1) * mask.unsqueeze(-1).to(seg.dtype)
        return credit

    def _windowed(self, credit: torch.Tensor, chosen: torch.Tensor,
                  mask: torch.Tensor) -> torch.Tensor:
        """``horizon``'s targets ``[N, T, n]`` from the whole-path credit: the credit of the next
        ``n`` segments (a difference of the whole-path sums) plus the detached chosen value
        ``n`` steps on, where the episode has a step there."""
        n = self.horizon
        later = torch.zeros_like(credit)
        later[:, :-n] = credit[:, n:]
        boot = torch.zeros_like(credit)
        boot[:, :-n] = chosen.detach()[:, n:] * mask[:, n:].unsqueeze(-1).to(chosen.dtype)
        return credit - later + boot

    def _inputs(self, tensordict: TensorDictBase):
        """The mask, the agents' action values, the taken actions and the critic's features."""
        mask = self._episodes(tensordict)
        values = self._action_values(tensordict)
        actions = {}
        for g in self.groups:
            key = _in_group(g, self.tensor_keys.action)
            actions[g] = tensordict.get(key)
            if actions[g].shape != values[g].shape:
                raise ValueError(f"{key!r} must be one-hot like the agents' action values "
                                 f"{tuple(values[g].shape)}, got shape {tuple(actions[g].shape)} "
                                 f"(PettingZooWrapper: categorical_actions=False)")
        return mask, values, actions, self._features(tensordict, actions)

    def _team(self, nxt: TensorDictBase, key: NestedKey, like: torch.Tensor) -> torch.Tensor:
        value = nxt.get(key)
        if value.numel() != like.numel():
            raise ValueError(f"('next', {key!r}) must be one team value per step, shape "
                             f"{tuple(like.shape)}, got {tuple(value.shape)}")
        return value.reshape(like.shape)

    # ------------------------------------------------------------ API
    def decompose(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Each agent's attributed ``Q_i(t)`` on a batch of padded episodes, without gradients.

        Returns:
            TensorDict of batch ``[N, T]``: ``(group, "attributed_value")`` ``[N, T, n_g]``,
            ``"q_tot"`` (``Q_tot(x_t)``) and ``"q_tot_end"`` (``Q_tot`` at the episode's path end:
            the anchored end point, or the last step for ``end="last_step"``); over valid steps
            all agents' attributed values sum to ``q_tot - q_tot_end``.
        """
        with torch.no_grad():
            mask, _, _, features = self._inputs(tensordict)
            end = self._end_point(tensordict, mask)
            credit = self._attributed(features, end, mask)
            q = self._q_tot(features, self.critic_network_params).squeeze(-1)
            q_end = self._path_end_value(q, end, mask, self.critic_network_params)
        out = TensorDict(q_tot=q, q_tot_end=q_end.expand_as(q), batch_size=tensordict.batch_size)
        for g in self.groups:
            out.set(_in_group(g, "attributed_value"), credit[g])
        return out

    def _path_end_value(self, q: torch.Tensor, end: TensorDictBase | None, mask: torch.Tensor,
                        params: TensorDictBase) -> torch.Tensor:
        """``Q_tot`` at each episode's path end ``[N, 1]`` (``q``: ``Q_tot(x_t)`` ``[N, T]``)."""
        if end is None:
            return q.gather(1, mask.sum(-1, keepdim=True) - 1)
        return self._q_tot(end, params)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_critic``, ``loss_critic_end`` (anchored end) and ``loss_agents`` on a ``[N, T]``
        batch of padded episodes."""
        mask, values, actions, features = self._inputs(tensordict)
        q = self._q_tot(features, self.critic_network_params)  # [N, T, 1]
        valid = mask.to(q.dtype)
        end = self._end_point(tensordict, mask)
        out = {}
        if self.end == "anchored":
            q_end = self._q_tot(end, self.critic_network_params)  # [N, 1]
            out["loss_critic_end"] = distance_loss(q_end, torch.zeros_like(q_end),
                                                   self.loss_function).mean()
        with torch.no_grad():
            nxt = tensordict.get("next")
            greedy = {g: nn.functional.one_hot(v.argmax(-1), v.shape[-1])
                      for g, v in self._action_values(nxt).items()}
            q_next = self._q_tot(self._features(nxt, greedy), self.target_critic_network_params)
            reward = self._team(nxt, self.tensor_keys.reward, q).to(q.dtype)
            target = td0_return_estimate(self.gamma, q_next, reward,
                                         self._team(nxt, self.tensor_keys.terminated, q))
            credit = self._attributed(features, end, mask)
            gap = q.squeeze(-1) - self._path_end_value(q.squeeze(-1), end, mask,
                                                       self.critic_network_params)
            total = sum(c.sum(-1) for c in credit.values())
            error = ((total - gap).abs() * valid).max() / ((gap.abs() * valid).max() + 1e-6)
        loss_critic = (distance_loss(q, target, self.loss_function).squeeze(-1) * valid).sum()
        chosen = torch.cat([(values[g] * actions[g].to(values[g].dtype)).sum(-1)
                            for g in self.groups], -1)  # [N, T, all agents]
        targets = torch.cat([credit[g] for g in self.groups], -1)
        if self.horizon is not None:
            targets = self._windowed(targets, chosen, mask)
        loss_agents = distance_loss(chosen, targets, self.loss_function).mean(-1)
        return TensorDict(
            loss_critic=loss_critic / valid.sum(),
            loss_agents=(loss_agents * valid).sum() / valid.sum(), **out,
            decomposition_error=error, q_tot=(q.detach().squeeze(-1) * valid).sum() / valid.sum(),
        )
