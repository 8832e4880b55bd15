"""COMA assembled: decentralised actors, a counterfactual critic, :class:`COMALoss`, optimisers.

Foerster et al., "Counterfactual Multi-Agent Policy Gradients" (AAAI 2018),
https://arxiv.org/abs/1705.08926. :func:`make_coma` builds the actors (one ``MultiAgentMLP`` of
logits, an ε floor under the softmax that anneals with the frames seen, a ``ProbabilisticActor``
sampling one-hot actions), the critic of :func:`~torchrl_hrl.objectives.coma.make_coma_critic`
on the root state, the loss, one Adam per side and a hard-updated target critic. COMA is
on-policy: :meth:`COMA.update` trains on the collector's own ``[n_envs, T]`` batch.

Several agent groups (mpe2's speaker-listener) are merged into one padded group with an action
mask (:class:`~torchrl_hrl.modules.group_merge.GroupMerge`): the masked actions get neither
probability nor floor, so an agent never samples an action it does not have.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Composite, OneHot
from torchrl.modules import MultiAgentMLP, OneHotCategorical, ProbabilisticActor
from torchrl.objectives import HardUpdate

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl._state import PartsState
from torchrl_hrl.modules.group_merge import GroupMerge, GroupSplit, group_layout
from torchrl_hrl.objectives.coma import COMALoss, EpsilonFloorSoftmax, make_coma_critic

__all__ = ["COMA", "MaskedEpsilonFloorSoftmax", "make_coma"]


class MaskedEpsilonFloorSoftmax(EpsilonFloorSoftmax):
    """:class:`~torchrl_hrl.objectives.coma.EpsilonFloorSoftmax` over the allowed actions only.

    ``(1 - epsilon) * softmax(logits | mask) + epsilon * mask / mask.sum()``: an action outside
    the mask has probability zero.

    Examples:
        >>> floor = MaskedEpsilonFloorSoftmax(0.5)
        >>> floor(torch.tensor([0.0, 100.0, 5.0]), torch.tensor([True, True, False]))
        tensor([0.2500, 0.7500, 0.0000])
    """

    def forward(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        mask = mask.bool()
        probs = torch.where(mask, logits, -torch.inf).softmax(-1)
        uniform = mask.to(probs.dtype) / mask.sum(-1, keepdim=True)
        return (1 - self.eps) * probs + self.eps * uniform


@dataclass
class COMA(PartsState):
    """What :func:`make_coma` builds.

    Attributes:
        policy (TensorDictSequential): what a collector runs: merge, the sampling actor, split;
            writes every group's ``(group, "action")`` (in evaluation under
            ``ExplorationType.DETERMINISTIC`` the most likely action).
        actor (ProbabilisticActor): the merged group's actor, writing ``(merged, "probs")`` and
            ``(merged, "action")``.
        floor (MaskedEpsilonFloorSoftmax): the exploration floor, set from :attr:`frames_seen`.
        critic (TensorDictModule): the counterfactual critic, ``(merged, "action_value")``.
        loss (COMALoss): the critic's TD(lambda) loss and the actors' counterfactual policy
            gradient.
        actor_optimizer, critic_optimizer (torch.optim.Optimizer): Adam, one per side.
        target (HardUpdate): copies the critic to its target every ``target_update_interval``
            updates.
        merge (GroupMerge): lays a tensordict's groups out as the merged group.
        eps_init, eps_end (float), anneal_frames (int): the floor's linear schedule.
        max_grad_norm (float): the gradient norm clip of both sides.
        frames_seen (int): the frames :meth:`update` has trained on (drives the floor).
    """

    policy: TensorDictSequential
    actor: ProbabilisticActor
    floor: MaskedEpsilonFloorSoftmax
    critic: TensorDictModule
    loss: COMALoss
    actor_optimizer: torch.optim.Optimizer
    critic_optimizer: torch.optim.Optimizer
    target: HardUpdate
    merge: GroupMerge
    eps_init: float
    eps_end: float
    anneal_frames: int
    max_grad_norm: float
    frames_seen: int = 0

    state_parts = {"loss": "loss", "actor_optimizer": "actor_optimizer",
                   "critic_optimizer": "critic_optimizer", "target": "target"}
    state_counters = ("frames_seen",)

    @property
    def group(self) -> str:
        return self.merge.layout.merged

    @property
    def epsilon(self) -> float:
        """The floor's weight after :attr:`frames_seen` frames."""
        progress = min(self.frames_seen / self.anneal_frames, 1.0)
        return self.eps_init + (self.eps_end - self.eps_init) * progress

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.floor.epsilon = self.epsilon

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One critic and one actor step on a collector batch ``[n_envs, T]`` (time last).

        Returns ``{"loss_actor", "loss_critic", "entropy", "epsilon"}``.
        """
        if batch.batch_dims != 2:
            raise ValueError(f"COMA trains on a collector batch [n_envs, T] (time last), got "
                             f"batch {tuple(batch.batch_size)}; build the collector on a batched "
                             "env")
        merged = (self.group, "action")
        if merged not in batch.keys(True):
            raise ValueError(f"the batch has no {merged!r}: collect it with this learner's policy")
        out = self.loss(batch)
        losses = {k: out.get(k) for k in ("loss_actor", "loss_critic")}
        actor_loss = losses["loss_actor"] + out.get("loss_entropy", 0.0)
        for name, value in losses.items():
            if not torch.isfinite(value):
                raise FloatingPointError(f"non-finite COMA {name}: {float(value)}")
        self.critic_optimizer.zero_grad(set_to_none=True)
        self.actor_optimizer.zero_grad(set_to_none=True)
        # The two losses reach disjoint parameters (COMALoss), so one backward serves both.
        (losses["loss_critic"] + actor_loss).backward()
        for optimizer in (self.critic_optimizer, self.actor_optimizer):
            params = [p for g in optimizer.param_groups for p in g["params"]]
            nn.utils.clip_grad_norm_(params, self.max_grad_norm)
            optimizer.step()
        self.target.step()
        self.frames_seen += batch.numel()
        self.floor.epsilon = self.epsilon
        return {"loss_actor": float(losses["loss_actor"].detach()),
                "loss_critic": float(losses["loss_critic"].detach()),
                "entropy": float(out.get("entropy")), "epsilon": self.floor.epsilon}


def make_coma(
    observation_spec: Composite,
    action_spec: Composite,
    *,
    groups: Sequence[str],
    merged_group: str = "agents",
    state_key: str = "state",
    actor_cells: Sequence[int] = (64, 64),
    critic_cells: Sequence[int] = (128, 128),
    share_params: bool = True,
    actor_lr: float = 5e-4,
    critic_lr: float = 5e-4,
    gamma: float = 0.99,
    lmbda: float = 0.8,
    entropy_coeff: float = 0.0,
    eps_init: float = 0.5,
    eps_end: float = 0.01,
    anneal_frames: int = 100_000,
    target_update_interval: int = 20,
    max_grad_norm: float = 10.0,
    device: torch.device | str = "cpu",
) -> COMA:
    """COMA for the agents of ``groups`` (merged into one group when there are several).

    Args:
        observation_spec (Composite): the env's ``full_observation_spec``: every group's
            ``(group, "observation")`` ``[n_agents, obs_dim]`` and the root ``state_key``.
        action_spec (Composite): the env's ``full_action_spec``: every group's one-hot ``(group,
            "action")``.

    Keyword Args:
        groups (sequence of str): the agent groups.
        merged_group (str): the merged group's name. Defaults to ``"agents"``.
        state_key (str): the global state the critic reads. Defaults to ``"state"``.
        actor_cells, critic_cells (sequence of int): hidden sizes. Default ``(64, 64)`` and
            ``(128, 128)``.
        share_params (bool): one actor network for all agents (a group id in the input when
            groups are merged). Defaults to ``True``.
        actor_lr, critic_lr (float): Adam's learning rates. Default ``5e-4``.
        gamma, lmbda (float): the discount and TD(lambda) weight. Default ``0.99``, ``0.8``.
        entropy_coeff (float): the entropy bonus. Defaults to ``0.0`` (the paper has none).
        eps_init, eps_end, anneal_frames: the floor falls linearly from ``eps_init`` to
            ``eps_end`` over ``anneal_frames`` trained frames (the paper: 0.5 to 0.01).
        target_update_interval (int): updates between copies of the critic into its target.
            Defaults to ``20``.
        max_grad_norm (float): the gradient norm clip. Defaults to ``10.0``.
        device: where the networks live. Defaults to the CPU.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Composite, OneHot, Unbounded
        >>> obs = Composite(team=Composite(observation=Unbounded(shape=(2, 3)), shape=(2,)),
        ...                 state=Unbounded(shape=(6,)))
        >>> act = Composite(team=Composite(action=OneHot(4, shape=(2, 4)), shape=(2,)))
        >>> coma = make_coma(obs, act, groups=["team"], actor_cells=(8,), critic_cells=(8,))
        >>> batch = TensorDict(team=TensorDict(observation=torch.randn(2, 5, 2, 3),
        ...                                    batch_size=[2, 5, 2]),
        ...                    state=torch.randn(2, 5, 6), batch_size=[2, 5])
        >>> batch = coma.policy(batch)
        >>> batch["team", "action"].shape
        torch.Size([2, 5, 2, 4])
        >>> done = torch.zeros(2, 5, 1, dtype=torch.bool)
        >>> batch["next"] = TensorDict(reward=torch.randn(2, 5, 1), done=done, terminated=done,
        ...                            batch_size=[2, 5])
        >>> sorted(coma.update(batch))
        ['entropy', 'epsilon', 'loss_actor', 'loss_critic']
    """
    layout = group_layout(observation_spec, action_spec, groups, merged_group)
    state_key = check_key(state_key, "state_key")
    if state_key not in observation_spec.keys(True, True):
        raise ValueError(f"the COMA critic reads the global state {state_key!r}, which "
                         "observation_spec lacks (PettingZooWrapper(..., return_state=True))")
    state_shape = observation_spec[state_key].shape[observation_spec.ndim:]
    if len(state_shape) != 1:
        raise ValueError(f"the state {state_key!r} must be one vector, got shape "
                         f"{tuple(state_shape)}")
    for name, cells in (("actor_cells", actor_cells), ("critic_cells", critic_cells)):
        if isinstance(cells, (int, str)) or not all(
                isinstance(c, int) and not isinstance(c, bool) and c > 0 for c in cells):
            raise ValueError(f"{name} must be a sequence of positive ints, got {cells!r}")
    if not isinstance(share_params, bool):
        raise TypeError(f"share_params must be a bool, got {share_params!r}")
    for name, value in (("actor_lr", actor_lr), ("critic_lr", critic_lr),
                        ("max_grad_norm", max_grad_norm)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    for name, value in (("eps_init", eps_init), ("eps_end", eps_end)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
            raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    merged, n, n_actions = layout.merged, layout.total_agents, layout.max_actions
    net = MultiAgentMLP(layout.observation_dim, n_actions, n, centralized=False,
                        share_params=share_params, num_cells=list(actor_cells),
                        activation_class=nn.ReLU, device=device)
    floor = MaskedEpsilonFloorSoftmax(eps_init)
    probs = TensorDictSequential(
        TensorDictModule(net, [(merged, "observation")], [(merged, "logits")]),
        TensorDictModule(floor, [(merged, "logits"), (merged, "action_mask")],
                         [(merged, "probs")]))
    spec = Composite({merged: Composite(action=OneHot(n_actions, shape=(n, n_actions),
                                                      device=device), shape=(n,))})
    actor = ProbabilisticActor(probs, in_keys={"probs": (merged, "probs")},
                               out_keys=[(merged, "action")], spec=spec,
                               distribution_class=OneHotCategorical)
    critic = make_coma_critic(n, n_actions, layout.observation_dim, group=merged,
                              state_key=state_key, state_dim=int(state_shape[0]),
                              num_cells=tuple(critic_cells)).to(device)
    loss = COMALoss(actor, critic, group=merged, gamma=gamma, lmbda=lmbda,
                    entropy_coeff=entropy_coeff)
    merge = GroupMerge(layout)
    policy = TensorDictSequential(merge, actor, GroupSplit(layout))
    return COMA(
        policy=policy, actor=actor, floor=floor, critic=critic, loss=loss,
        actor_optimizer=torch.optim.Adam(loss.actor_network_params.values(True, True), lr=actor_lr),
        critic_optimizer=torch.optim.Adam(loss.critic_network_params.values(True, True),
                                          lr=critic_lr),
        target=HardUpdate(loss, value_network_update_interval=check_positive_int(
            target_update_interval, "target_update_interval")),
        merge=merge, eps_init=float(eps_init), eps_end=float(eps_end),
        anneal_frames=check_positive_int(anneal_frames, "anneal_frames"),
        max_grad_norm=float(max_grad_norm))
