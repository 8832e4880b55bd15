"""Goal-conditioned agents with and without hindsight relabeling, assembled for a goal task.

Three methods over one goal-conditioned actor ``pi(observation, goal) -> action``:

- ``"td3_her"``: TorchRL's TD3Loss on TorchRL's ``HERReplayBuffer`` (Andrychowicz et al.,
  2017, https://arxiv.org/abs/1707.01495), goals relabeled at sample time;
- ``"td3"``: the same TD3 on a plain replay buffer: the original goals only;
- ``"gcsl"``: goal-conditioned supervised learning (Ghosh et al., 2019,
  https://arxiv.org/abs/1912.06088): whole trajectories are stored, each sample is relabeled
  with a state its trajectory reached later, and the actor behaviour-clones it
  (:class:`~torchrl_hrl.objectives.gcsl.GCSLLoss`).

The TD3 methods learn from the sparse :class:`GoalReachedReward` (0 within the success
radius of the goal, -1 otherwise), which overwrites the env's reward when frames are stored.
:func:`make_goal_relabel_agent` builds a :class:`TD3GoalAgent` (with TorchRL's HERReplayBuffer
or a plain one) or a :class:`GCSLAgent`; both are :class:`GoalRelabelAgent` s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer, TensorSpec
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import TD3Loss

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl._state import PartsState
from torchrl_hrl.data.hindsight_relabel import (
    STRATEGIES,
    GoalReachedReward,
    HindsightRelabel,
    flatten_trajectories,
    make_her_replay_buffer,
)
from torchrl_hrl.modules.networks import make_actor, make_critic, spec_bounds
from torchrl_hrl.objectives.gcsl import GCSLLoss
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater

__all__ = ["METHODS", "GCSLAgent", "GoalRelabelAgent", "TD3GoalAgent", "make_goal_relabel_agent"]

#: The methods :func:`make_goal_relabel_agent` builds.
METHODS = ("td3_her", "gcsl", "td3")


@dataclass
class GoalRelabelAgent(PartsState):
    """What the goal-conditioned methods share: an actor, its exploration policy, the stored frames.

    Attributes:
        method (str): ``"td3_her"``, ``"td3"`` or ``"gcsl"`` (the metrics' names carry it).
        actor (TensorDictModule): the deterministic goal-conditioned actor (evaluate it under
            ``ExplorationType.DETERMINISTIC``, or call it directly).
        policy (TensorDictSequential): the exploration policy (actor + additive Gaussian noise).
        reward_fn (GoalReachedReward): the sparse goal reward written into every stored frame.
        keys (list of NestedKey): the entries of a frame that are stored.
        batch_size (int): transitions per update.
        buffer_size (int): frames kept.
        device (torch.device): where the networks and the stored frames live.
    """

    method: str
    actor: TensorDictModule
    policy: TensorDictSequential
    reward_fn: GoalReachedReward
    keys: list[NestedKey]
    batch_size: int
    buffer_size: int
    device: torch.device

    def stored(self, frames: TensorDictBase) -> TensorDictBase:
        """The stored entries of collector frames ``[*B, T]``, with the sparse goal reward."""
        if frames.batch_dims < 1:
            raise ValueError("frames must have a time dimension: batch_size [*B, T]")
        frames = frames.detach().select(*self.keys, strict=True).to(self.device)
        frames.set(("next", "reward"), self.reward_fn(frames))
        return frames

    def extend(self, frames: TensorDictBase) -> int:
        """Store collector frames ``[*B, T]`` (whole or cut episodes); returns the frame count."""
        raise NotImplementedError

    def update(self, num_updates: int) -> dict[str, float]:
        """Run ``num_updates`` gradient steps (none until a batch is available); averaged losses."""
        raise NotImplementedError


@dataclass
class TD3GoalAgent(GoalRelabelAgent):
    """TD3 on goal-conditioned transitions, hindsight-relabeled (``"td3_her"``) or not (``"td3"``).

    Attributes:
        buffer (ReplayBuffer): TorchRL's ``HERReplayBuffer`` (goals relabeled at sample time) or a
            plain replay buffer of the original transitions; frames are stored flat, env by env.
        updater (OffPolicyUpdater): TD3Loss, its optimisers and target networks.
    """

    buffer: ReplayBuffer
    updater: OffPolicyUpdater

    #: Networks, optimisers and update counts (not the replay buffer).
    state_parts = {"updater": "updater"}

    def extend(self, frames: TensorDictBase) -> int:
        frames = self.stored(frames)
        self.buffer.extend(flatten_trajectories(frames))
        return frames.numel()

    def update(self, num_updates: int) -> dict[str, float]:
        if len(self.buffer) < self.batch_size:
            return {}
        metrics: dict[str, list[float]] = {}
        for _ in range(num_updates):
            for k, v in self.updater.step(self.buffer.sample()).items():
                metrics.setdefault(f"train/{k}", []).append(v.item())
        return {k: sum(v) / len(v) for k, v in metrics.items()}


@dataclass
class GCSLAgent(GoalRelabelAgent):
    """Goal-conditioned supervised learning: the actor behaviour-clones hindsight-relabeled steps.

    Attributes:
        loss (GCSLLoss): behaviour cloning of the actor.
        optimizer (torch.optim.Optimizer): Adam on the actor's parameters.
        relabel (HindsightRelabel): the buffer's transform: each sampled trajectory is relabeled
            with states it reached later (``"future"``).
        buffer (ReplayBuffer or None): whole trajectories, one per element; created at the first
            :meth:`extend`, when their length is known (``buffer_size // T`` of them).
        num_updates (int): gradient steps taken so far.
    """

    loss: GCSLLoss
    optimizer: torch.optim.Optimizer
    relabel: HindsightRelabel
    buffer: ReplayBuffer | None = None
    num_updates: int = 0

    #: Networks, optimisers and update counts (not the replay buffer).
    state_parts = {"loss": "loss", "optimizer": "optimizer"}
    state_counters = ("num_updates",)

    def extend(self, frames: TensorDictBase) -> int:
        frames = self.stored(frames)
        trajectories = frames.reshape(-1, frames.shape[-1])
        if self.buffer is None:
            capacity = max(1, self.buffer_size // trajectories.shape[-1])
            self.buffer = ReplayBuffer(
                storage=LazyTensorStorage(capacity, device=self.device),
                batch_size=self.batch_size,
                transform=self.relabel,
            )
        self.buffer.extend(trajectories)
        return frames.numel()

    def sample(self) -> TensorDictBase:
        """One relabeled step from each of ``batch_size`` sampled trajectories.

        GCSL's sampling of (trajectory, t, h > t), the goal ``s_h`` drawn by the "future" strategy.
        """
        trajectories = self.buffer.sample()
        t = torch.randint(trajectories.shape[-1], (trajectories.shape[0],)).to(trajectories.device)
        return trajectories[torch.arange(trajectories.shape[0], device=trajectories.device), t]

    def update(self, num_updates: int) -> dict[str, float]:
        if self.buffer is None or len(self.buffer) == 0:
            return {}
        values = []
        for _ in range(num_updates):
            self.optimizer.zero_grad(set_to_none=True)
            out = self.loss(self.sample())
            value = out["loss_bc"].item()
            if value != value or abs(value) == float(
                "inf"
            ):  # before the step: a bad update never lands
                raise FloatingPointError(
                    f"gcsl: non-finite loss_bc={value} at update {self.num_updates}"
                )
            out["loss_bc"].backward()
            self.optimizer.step()
            self.num_updates += 1
            values.append(value)
        return {"train/loss_bc": sum(values) / len(values)} if values else {}


def make_goal_relabel_agent(
    observation_spec: Composite,
    action_spec: TensorSpec | Composite,
    method: str = "td3_her",
    *,
    success_radius: float,
    goal_key: NestedKey = "goal",
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    strategy: str = "future",
    her_ratio: float = 0.8,
    num_cells: Sequence[int] = (256, 256),
    gamma: float = 0.98,
    tau: float = 0.005,
    actor_lr: float = 1e-3,
    critic_lr: float = 1e-3,
    policy_delay: int = 2,
    exploration_sigma: float = 0.2,
    batch_size: int = 256,
    buffer_size: int = 100_000,
    device: str | torch.device = "cpu",
) -> TD3GoalAgent | GCSLAgent:
    """Assemble ``method`` for a goal task observing ``observation_key`` and ``goal_key``.

    The achieved goal of a transition is ``("next", observation_key)``; goal and observation
    must have the same size (for a task whose goal is part of the state, select it first).

    Args:
        observation_spec: the env's observation spec (``env.full_observation_spec``): the sizes.
        action_spec: the env's action spec (``env.full_action_spec``, or the bounded action leaf):
            it gives the action box.
        method: ``"td3_her"``, ``"td3"`` or ``"gcsl"``.

    Keyword Args:
        success_radius: the goal counts as reached within this distance (the sparse reward).
        goal_key / observation_key / action_key: the keys.
        strategy: HER's goal strategy for ``"td3_her"`` (``"final"``, ``"future"``, ``"episode"``).
            GCSL always relabels with ``"future"`` (states reached later).
        her_ratio: fraction of each TD3+HER batch that is relabeled.
        num_cells: hidden sizes of the actor and critic.
        gamma, tau, actor_lr, critic_lr, policy_delay: TD3's settings (GCSL uses actor_lr).
        exploration_sigma: std of the additive Gaussian action noise, fraction of the half-range.
        batch_size: transitions per update.
        buffer_size: frames kept.
        device: where the networks and the replay buffer live.

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> env = PointNavEnv(batch_size=[4], max_steps=10)
        >>> agents = {m: make_goal_relabel_agent(env.full_observation_spec, env.full_action_spec, m,
        ...                                      success_radius=1.0, goal_key="target",
        ...                                      num_cells=(16,), batch_size=8) for m in METHODS}
        >>> [type(a).__name__ for a in agents.values()]
        ['TD3GoalAgent', 'GCSLAgent', 'TD3GoalAgent']
        >>> frames = env.rollout(10, agents["td3_her"].policy, break_when_any_done=False)
        >>> [agents[m].extend(frames) for m in METHODS]
        [40, 40, 40]
        >>> for m in METHODS:
        ...     print(m, sorted(agents[m].update(2)))
        td3_her ['train/loss_actor', 'train/loss_qvalue']
        gcsl ['train/loss_bc']
        td3 ['train/loss_actor', 'train/loss_qvalue']
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {list(STRATEGIES)}, got {strategy!r}")
    if not isinstance(observation_spec, Composite):
        raise TypeError(
            f"observation_spec must be a Composite spec, got {type(observation_spec).__name__}"
        )
    goal_key = check_key(goal_key, "goal_key")
    observation_key = check_key(observation_key, "observation_key")
    action_key = check_key(action_key, "action_key")
    check_positive_int(batch_size, "batch_size")
    check_positive_int(buffer_size, "buffer_size")
    if exploration_sigma < 0:
        raise ValueError(f"exploration_sigma must be >= 0, got {exploration_sigma}")
    for name, key in (("observation_key", observation_key), ("goal_key", goal_key)):
        if key not in observation_spec.keys(True):
            raise ValueError(
                f"{name} {key!r} is not in the observation spec "
                f"{list(observation_spec.keys(True, True))}"
            )
    obs_dim = int(observation_spec[observation_key].shape[-1])
    goal_dim = int(observation_spec[goal_key].shape[-1])
    if obs_dim != goal_dim:
        raise ValueError(
            f"the goal {goal_key!r} ({goal_dim} dims) must be a state like {observation_key!r} "
            f"({obs_dim} dims): the achieved goal is the next observation"
        )
    if isinstance(action_spec, Composite):
        if action_key not in action_spec.keys(True):
            raise ValueError(
                f"action_key {action_key!r} is not in the action spec "
                f"{list(action_spec.keys(True, True))}"
            )
        action_spec = action_spec[action_key]
    device = torch.device(device)
    low, high = (b.to(device) for b in spec_bounds(action_spec))
    box = Bounded(low, high, shape=low.shape, device=device)
    act_dim = int(low.shape[-1])

    actor = make_actor(
        [observation_key, goal_key], action_key, box, obs_dim + goal_dim, num_cells=num_cells
    ).to(device)
    std = (exploration_sigma * (high - low) / 2).tolist()
    policy = TensorDictSequential(
        actor,
        AdditiveGaussianModule(
            spec=box, sigma_init=1.0, sigma_end=1.0, std=std, action_key=action_key
        ),
    )
    reward_fn = GoalReachedReward(
        success_radius, goal_key=goal_key, achieved_goal_key=("next", observation_key)
    )
    keys = [
        observation_key,
        goal_key,
        action_key,
        ("next", observation_key),
        ("next", goal_key),
        ("next", "done"),
        ("next", "terminated"),
    ]
    shared = dict(
        method=method,
        actor=actor,
        policy=policy,
        reward_fn=reward_fn,
        keys=keys,
        batch_size=batch_size,
        buffer_size=buffer_size,
        device=device,
    )
    if method == "gcsl":
        loss = GCSLLoss(actor, goal_key=goal_key)
        loss.set_keys(action=action_key)
        relabel = HindsightRelabel(
            strategy="future",
            goal_key=goal_key,
            achieved_goal_key=("next", observation_key),
            reward_fn=reward_fn,
        )
        params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        return GCSLAgent(
            **shared, loss=loss, optimizer=torch.optim.Adam(params, lr=actor_lr), relabel=relabel
        )
    critic = make_critic(
        [observation_key, goal_key, action_key], obs_dim + goal_dim + act_dim, num_cells=num_cells
    ).to(device)
    loss = TD3Loss(actor, critic, action_spec=box)
    loss.set_keys(action=action_key)
    updater = OffPolicyUpdater(
        loss,
        actor_lr=actor_lr,
        critic_lr=critic_lr,
        gamma=gamma,
        tau=tau,
        policy_delay=policy_delay,
        name=method,
    )
    if method == "td3_her":
        buffer = make_her_replay_buffer(
            reward_fn,
            capacity=buffer_size,
            batch_size=batch_size,
            strategy=strategy,
            her_ratio=her_ratio,
            goal_key=goal_key,
            achieved_goal_key=("next", observation_key),
            device=device,
        )
    else:
        buffer = ReplayBuffer(
            storage=LazyTensorStorage(buffer_size, device=device), batch_size=batch_size
        )
    return TD3GoalAgent(**shared, buffer=buffer, updater=updater)
