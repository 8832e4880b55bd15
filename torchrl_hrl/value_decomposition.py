"""QMIX and VDN over TorchRL's ``QMixerLoss``, on one agent group or on several merged into one.

Rashid et al., "QMIX: Monotonic Value Function Factorisation for Deep Multi-Agent Reinforcement
Learning" (ICML 2018), https://arxiv.org/abs/1803.11485; Sunehag et al., "Value-Decomposition
Networks For Cooperative Multi-Agent Learning" (AAMAS 2018), https://arxiv.org/abs/1706.05296.

:func:`make_value_decomposition` follows TorchRL's ``sota-implementations/multiagent/qmix_vdn.py``:
a decentralised ``MultiAgentMLP`` of per-agent Q-values, ``QValueModule``'s greedy action, an
``EGreedyModule``, a ``QMixer`` (on the root ``"state"``) or a ``VDNMixer``, ``QMixerLoss`` with
TD(0) targets of a soft-updated target copy, one Adam over agents and mixer.

``QMixerLoss`` reads one agent group. Tasks with several groups of different sizes (mpe2's
speaker-listener: a speaker with 3 observations and 3 actions, a listener with 11 and 5) are
laid out as one padded group by :class:`~torchrl_hrl.modules.group_merge.GroupMerge`: observations zero-padded to the largest
size with a one-hot of the agent's group appended, actions one-hot over the largest action
count with an ``action_mask`` that rules out the actions an agent does not have (the greedy
choice, the exploration and the TD target's max all respect it); :class:`~torchrl_hrl.modules.group_merge.GroupSplit` hands each
group its own slice of the chosen actions back. With one group the merge only copies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Composite, LazyTensorStorage, OneHot, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule, MultiAgentMLP, QMixer, QValueModule, VDNMixer
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators
from torchrl.objectives.multiagent import QMixerLoss

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl._state import PartsState
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.modules.group_merge import GroupMerge, GroupSplit, group_layout

__all__ = ["ValueDecomposition", "make_value_decomposition"]


@dataclass
class ValueDecomposition(PartsState):
    """What :func:`make_value_decomposition` builds: QMIX or VDN over one (merged) agent group.

    Attributes:
        policy (TensorDictSequential): what a collector runs: merge, greedy Q, ε-greedy, split;
            writes every group's ``(group, "action")``.
        greedy_policy (TensorDictSequential): the same without exploration (evaluation).
        qnet (TensorDictSequential): the per-agent Q network and ``QValueModule`` on the merged
            group (``action_value``, masked ``action``, ``chosen_action_value``).
        mixer (TensorDictModule): ``QMixer`` or ``VDNMixer``, writing the root
            ``"chosen_action_value"``.
        loss (QMixerLoss): TorchRL's loss, with target copies of the Q network and the mixer.
        optimizer (torch.optim.Optimizer): Adam over the Q network and the mixer.
        target (SoftUpdate or HardUpdate): the target copies' update, stepped after every
            gradient step (soft, or a copy every ``target_update_interval`` steps).
        buffer (TensorDictReplayBuffer): joint transitions, one per env frame, holding ``keys``.
        explore (EGreedyModule): one annealed ε; each agent draws its own coin and action.
        merge (GroupMerge): lays a tensordict's groups out as the merged group.
        keys (list of NestedKey): what the buffer keeps of a frame (what the loss reads).
        state_key (NestedKey or None): the root state QMIX's mixer reads (``None`` for VDN).
        max_grad_norm (float): the gradient norm clip of every step.
    """

    policy: TensorDictSequential
    greedy_policy: TensorDictSequential
    qnet: TensorDictSequential
    mixer: TensorDictModule
    loss: QMixerLoss
    optimizer: torch.optim.Optimizer
    target: SoftUpdate | HardUpdate
    buffer: TensorDictReplayBuffer
    explore: EGreedyModule
    merge: GroupMerge
    keys: list
    state_key: object
    max_grad_norm: float

    #: Networks, target updater, optimiser and ε (:meth:`state_dict` adds the buffer's rows).
    state_parts = {"loss": "loss", "target": "target", "optimizer": "optimizer",
                   "explore": "explore"}

    @property
    def group(self) -> str:
        """The merged group the loss reads."""
        return self.merge.layout.merged

    def transitions(self, frames: TensorDictBase) -> TensorDictBase:
        """Collector frames (any batch shape) as flat transitions of the merged group."""
        state = [] if self.state_key is None else [self.state_key]
        root = [(g, k) for g in self.merge.layout.groups for k in ("observation", "action")]
        nxt = [("next", g, "observation") for g in self.merge.layout.groups]
        nxt += [("next", k) for k in ("reward", "done", "terminated", *state)]
        missing = [k for k in [*root, *state, *nxt] if k not in frames.keys(True)]
        if missing:
            raise ValueError(f"frames lack {missing}: the loss reads every group's observation "
                             "and one-hot action, the team reward and done flags under 'next' "
                             "(and QMIX the root state, now and next)")
        flat = frames.select(*root, *state, *nxt).reshape(-1)
        self.merge(flat)
        self.merge.merge_actions(flat)
        self.merge(flat.get("next"))
        return flat.select(*self.keys)

    def extend(self, frames: TensorDictBase) -> int:
        """Files collector frames as transitions; steps ε by their number. Returns the number."""
        transitions = self.transitions(frames)
        self.buffer.extend(transitions)
        self.explore.step(transitions.numel())
        return transitions.numel()

    def update(self, batch: TensorDictBase | None = None) -> dict[str, float]:
        """One gradient step on ``batch`` (a buffer sample by default), then the target update.

        Returns ``{"loss", "q_tot"}``: the TD loss and the mixed value of the actions taken
        (before the step); ``{}`` while the buffer holds less than a batch.
        """
        if batch is None:
            if len(self.buffer) < self.buffer.batch_size:
                return {}
            batch = self.buffer.sample()
        loss = self.loss(batch).get("loss")
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite {self.mixer.module.__class__.__name__} loss: "
                                     f"{float(loss)}")
        with torch.no_grad():
            q_tot = self.q_tot(batch).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.loss.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self.target.step()
        return {"loss": float(loss.detach()), "q_tot": float(q_tot)}

    def q_tot(self, batch: TensorDictBase) -> torch.Tensor:
        """The mixed value ``[*B, 1]`` of the actions taken in ``batch`` (a transitions batch)."""
        state = [] if self.state_key is None else [self.state_key]
        td = self.qnet(batch.select(*self.qnet.in_keys, *state).copy())
        values = td.get((self.group, "action_value"))
        taken = batch.get((self.group, "action")).to(values.dtype)
        td.set((self.group, "chosen_action_value"), (values * taken).sum(-1, keepdim=True))
        return self.mixer(td).get("chosen_action_value")

    def state_dict(self) -> dict:
        """What resuming needs: networks, target, optimiser, ε and the buffer's rows."""
        state = super().state_dict()
        state["buffer"] = replay_buffer_state(self.buffer)
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        load_replay_buffer_state(self.buffer, state["buffer"])


def _check_number(value, name: str, low: float, high: float, *, open_low: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low < value <= high if open_low else low <= value <= high):
        bracket = "(" if open_low else "["
        raise ValueError(f"{name} must be a number in {bracket}{low}, {high}], got {value!r}")
    return float(value)


def make_value_decomposition(
    observation_spec: Composite,
    action_spec: Composite,
    *,
    groups: Sequence[str],
    mixer: Literal["qmix", "vdn"] = "qmix",
    merged_group: str = "agents",
    state_key: str = "state",
    share_params: bool = True,
    num_cells: Sequence[int] = (64, 64),
    mixing_embed_dim: int = 32,
    lr: float = 5e-4,
    gamma: float = 0.99,
    tau: float = 0.01,
    target_update_interval: int | None = None,
    batch_size: int = 32,
    buffer_size: int = 50_000,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    anneal_frames: int = 50_000,
    max_grad_norm: float = 10.0,
    device: torch.device | str = "cpu",
) -> ValueDecomposition:
    """QMIX (``mixer="qmix"``) or VDN (``mixer="vdn"``) for the agents of ``groups``.

    Args:
        observation_spec (Composite): the env's ``full_observation_spec``: every group's
            ``(group, "observation")`` ``[n_agents, obs_dim]`` and, for QMIX, the root
            ``state_key``.
        action_spec (Composite): the env's ``full_action_spec``: every group's ``(group,
            "action")``, a ``OneHot`` ``[n_agents, n_actions]``.

    Keyword Args:
        groups (sequence of str): the agent groups (one, or several merged by
            :class:`~torchrl_hrl.modules.group_merge.GroupMerge`).
        mixer (str): ``"qmix"`` (TorchRL's ``QMixer`` on the state) or ``"vdn"`` (the sum).
            Defaults to ``"qmix"``.
        merged_group (str): the merged group's name. Defaults to ``"agents"``.
        state_key (str): the root global state QMIX's hypernetworks read. Defaults to
            ``"state"``.
        share_params (bool): one Q network for every agent (with a group id in its input when
            groups are merged), as EPyMARL does by default. Defaults to ``True``.
        num_cells (sequence of int): the Q network's hidden sizes (ReLU). Defaults to
            ``(64, 64)``.
        mixing_embed_dim (int): QMIX's mixing width. Defaults to ``32``.
        lr (float): Adam's learning rate. Defaults to ``5e-4``.
        gamma (float): the discount. Defaults to ``0.99``.
        tau (float): the soft target update's rate. Defaults to ``0.01``.
        target_update_interval (int, optional): copy the targets every this many gradient
            steps instead (TorchRL's ``HardUpdate``; EPyMARL's QMIX copies every 200
            episodes); ``tau`` is then unused. Defaults to ``None`` (soft updates).
        batch_size (int): transitions per gradient step. Defaults to ``32``.
        buffer_size (int): transitions the buffer keeps. Defaults to ``50_000``.
        eps_init, eps_end, anneal_frames: ε falls linearly from ``eps_init`` to ``eps_end`` over
            ``anneal_frames`` env frames (stepped by :meth:`ValueDecomposition.extend`).
            Default to ``1.0``, ``0.05``, ``50_000``.
        max_grad_norm (float): the gradient norm clip. Defaults to ``10.0``.
        device: where the networks and the buffer live. Defaults to the CPU.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Composite, OneHot, Unbounded
        >>> obs = Composite(team=Composite(observation=Unbounded(shape=(2, 3)), shape=(2,)),
        ...                 state=Unbounded(shape=(6,)))
        >>> act = Composite(team=Composite(action=OneHot(4, shape=(2, 4)), shape=(2,)))
        >>> agent = make_value_decomposition(obs, act, groups=["team"], batch_size=8,
        ...                                  num_cells=(16,))
        >>> frames = TensorDict(team=TensorDict(observation=torch.randn(10, 2, 3),
        ...                                     batch_size=[10, 2]),
        ...                     state=torch.randn(10, 6), batch_size=[10])
        >>> frames = agent.policy(frames)
        >>> frames["team", "action"].shape
        torch.Size([10, 2, 4])
        >>> done = torch.zeros(10, 1, dtype=torch.bool)
        >>> frames["next"] = TensorDict(
        ...     team=TensorDict(observation=torch.randn(10, 2, 3), batch_size=[10, 2]),
        ...     state=torch.randn(10, 6), reward=torch.randn(10, 1), done=done, terminated=done,
        ...     batch_size=[10])
        >>> agent.extend(frames)
        10
        >>> sorted(agent.update())
        ['loss', 'q_tot']
    """
    if mixer not in ("qmix", "vdn"):
        raise ValueError(f"mixer must be 'qmix' or 'vdn', got {mixer!r}")
    layout = group_layout(observation_spec, action_spec, groups, merged_group)
    state_key = check_key(state_key, "state_key")
    if mixer == "qmix" and state_key not in observation_spec.keys(True, True):
        raise ValueError(f"QMIX reads the global state {state_key!r}, which observation_spec "
                         f"lacks (PettingZooWrapper(..., return_state=True) adds 'state')")
    if not isinstance(share_params, bool):
        raise TypeError(f"share_params must be a bool, got {share_params!r}")
    if isinstance(num_cells, (int, str)) or not all(
            isinstance(c, int) and not isinstance(c, bool) and c > 0 for c in num_cells):
        raise ValueError(f"num_cells must be a sequence of positive ints, got {num_cells!r}")
    lr = _check_number(lr, "lr", 0.0, math.inf, open_low=True)
    gamma = _check_number(gamma, "gamma", 0.0, 1.0)
    tau = _check_number(tau, "tau", 0.0, 1.0, open_low=True)
    eps_init, eps_end = _check_number(eps_init, "eps_init", 0, 1), _check_number(eps_end,
                                                                                "eps_end", 0, 1)
    max_grad_norm = _check_number(max_grad_norm, "max_grad_norm", 0.0, math.inf, open_low=True)
    merged, n, n_actions = layout.merged, layout.total_agents, layout.max_actions
    # Unbatched: the exploration and the argmax then serve any leading batch (env, time, sample).
    spec = Composite({merged: Composite(
        action=OneHot(n_actions, shape=(n, n_actions), device=device), shape=(n,),
        device=device)}, device=device)
    net = MultiAgentMLP(layout.observation_dim, n_actions, n, centralized=False,
                        share_params=share_params, num_cells=list(num_cells),
                        activation_class=nn.ReLU, device=device)
    qnet = TensorDictSequential(
        TensorDictModule(net, in_keys=[(merged, "observation")],
                         out_keys=[(merged, "action_value")]),
        QValueModule(action_value_key=(merged, "action_value"), spec=spec,
                     action_mask_key=(merged, "action_mask"),
                     out_keys=[(merged, "action"), (merged, "action_value"),
                               (merged, "chosen_action_value")]),
    )
    if mixer == "qmix":
        state_shape = tuple(observation_spec[state_key].shape[observation_spec.ndim:])
        mixer_module = TensorDictModule(
            QMixer(state_shape=state_shape, mixing_embed_dim=check_positive_int(
                mixing_embed_dim, "mixing_embed_dim"), n_agents=n, device=device),
            in_keys=[(merged, "chosen_action_value"), state_key], out_keys=["chosen_action_value"])
    else:
        mixer_module = TensorDictModule(VDNMixer(n_agents=n, device=device),
                                        in_keys=[(merged, "chosen_action_value")],
                                        out_keys=["chosen_action_value"])
    explore = EGreedyModule(spec, eps_init, eps_end,
                            check_positive_int(anneal_frames, "anneal_frames"),
                            action_key=(merged, "action"), action_mask_key=(merged, "action_mask"),
                            device=device)
    merge, split = GroupMerge(layout), GroupSplit(layout)
    policy = TensorDictSequential(merge, qnet, explore, split)
    greedy_policy = TensorDictSequential(merge, qnet, split)
    loss = QMixerLoss(qnet, mixer_module, delay_value=True, action_space=spec[merged, "action"])
    loss.set_keys(action_value=(merged, "action_value"), local_value=(merged, "chosen_action_value"),
                  global_value="chosen_action_value", action=(merged, "action"))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    if target_update_interval is None:
        target = SoftUpdate(loss, tau=tau)
    else:
        # HardUpdate copies when its counter, which starts at 0, reaches the interval: once
        # every interval + 1 steps.
        target = HardUpdate(loss, value_network_update_interval=check_positive_int(
            target_update_interval, "target_update_interval") - 1)
    state = [state_key] if mixer == "qmix" else []
    keys = [(merged, k) for k in ("observation", "action_mask", "action")] + state
    keys += [("next", merged, k) for k in ("observation", "action_mask")]
    keys += [("next", k) for k in ("reward", "done", "terminated", *state)]
    storage = LazyTensorStorage(check_positive_int(buffer_size, "buffer_size"), device=device)
    buffer = TensorDictReplayBuffer(storage=storage,
                                    batch_size=check_positive_int(batch_size, "batch_size"))
    return ValueDecomposition(
        policy=policy, greedy_policy=greedy_policy, qnet=qnet, mixer=mixer_module, loss=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=lr), target=target,
        buffer=buffer, explore=explore, merge=merge, keys=keys,
        state_key=state_key if mixer == "qmix" else None, max_grad_norm=max_grad_norm)
