"""Assembly of h-DQN (and of the flat DQN baseline) from TorchRL pieces.

Kulkarni, Narasimhan, Saeedi, Tenenbaum, "Hierarchical Deep Reinforcement Learning:
Integrating Temporal Abstraction and Intrinsic Motivation" (NeurIPS 2016),
https://arxiv.org/abs/1604.06057, Algorithm 1.

A TorchRL collector steps an env that carries :func:`hdqn_transforms` (InitTracker, GoalReached,
OptionTracker) with the policy of :func:`make_hdqn`: ``MetaControllerStep`` (the meta-controller's
Q-network and ``EGreedyModule``), the controller's Q-network and ``GoalAdaptiveEGreedy``. The
meta-controller picks a goal at the start of an episode and whenever the previous goal was
reached, the controller acts on ``(observation, goal)``, and the env writes the intrinsic reward,
the option's end and its extrinsic return into the frames. :meth:`HDQNAgent.extend` files every
frame into the controller's replay buffer and every frame that ends an option, as an option
transition, into the meta-controller's; :meth:`HDQNAgent.update` takes one step of
:class:`~torchrl_hrl.objectives.hdqn.HDQNLoss` (both levels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, LazyTensorStorage, OneHot, ReplayBuffer, TensorSpec
from torchrl.envs import Compose, InitTracker
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.modules.meta_controller import (
    GoalAdaptiveEGreedy,
    MetaControllerStep,
    make_meta_controller,
)
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitions
from torchrl_hrl.transforms.goal_reached import GoalReached, OptionTracker

__all__ = ["FlatDQNAgent", "HDQNAgent", "hdqn_transforms", "make_flat_dqn", "make_hdqn"]

def hdqn_transforms(*, observation_key: NestedKey = "observation", goal_key: NestedKey = "goal",
                    reward_key: NestedKey | None = None) -> Compose:
    """The env transforms h-DQN's policy and :func:`make_hdqn` expect, with matching keys.

    ``Compose(InitTracker(), GoalReached(...), OptionTracker(...))``: the episode start that makes
    the meta-controller choose, the internal critic (intrinsic reward 1 where the one-hot goal
    state is reached) and the option bookkeeping. ``reward_key`` is the extrinsic reward summed
    over an option (default: the env's ``reward_key``).
    """
    return Compose(
        InitTracker(),
        GoalReached(observation_key=observation_key, goal_key=goal_key),
        OptionTracker(observation_key=observation_key, reward_key=reward_key),
    )


def _one_hot_size(spec: TensorSpec, name: str) -> int:
    if not isinstance(spec, OneHot):
        raise TypeError(f"{name} must be a OneHot spec (a discrete action), "
                        f"got {type(spec).__name__}")
    return spec.shape[-1]


def _observation_size(observation_spec: Composite, observation_key: NestedKey) -> int:
    if not isinstance(observation_spec, Composite):
        raise TypeError(f"observation_spec must be the env's Composite observation spec "
                        f"(env.full_observation_spec), got {type(observation_spec).__name__}")
    if observation_key not in observation_spec.keys(True, True):
        raise ValueError(f"observation_key {observation_key!r} is not in the observation spec; "
                         f"its entries are {list(observation_spec.keys(True, True))}")
    return observation_spec[observation_key].shape[-1]


def _optimizer_step(optimizer: torch.optim.Optimizer, losses: TensorDictBase) -> torch.Tensor:
    """Sums the ``loss_*`` terms and steps; a non-finite loss raises before any parameter moves."""
    total = sum(losses.values())
    if not torch.isfinite(total):
        values = {k: float(v) for k, v in losses.items()}
        raise FloatingPointError(f"non-finite DQN loss: {values}")
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    return total


@dataclass
class HDQNAgent:
    """What :func:`make_hdqn` builds: the hierarchical policy, both DQN levels and their data path.

    Attributes:
        policy (TensorDictSequential): what the collector runs: ``MetaControllerStep`` (the
            meta-controller's Q-network and its ``EGreedyModule``, run where an option ends), the
            controller's ``QValueActor`` and its ``GoalAdaptiveEGreedy``.
        loss (HDQNLoss): both levels' DQN losses (``loss.controller_loss``, ``loss.meta_loss``).
        optimizer (torch.optim.Optimizer): Adam over both levels' Q-networks.
        controller_target, meta_target (SoftUpdate): each level's target network, moved after a
            step of that level.
        controller_buffer (ReplayBuffer): the controller's transitions, one per frame.
        meta_buffer (ReplayBuffer): the meta-controller's option transitions.
        option_transitions (OptionTransitions): turns the frames that end an option into the
            meta-controller's transitions.
        meta_explore (EGreedyModule): the meta-controller's annealed ε.
        controller_explore (GoalAdaptiveEGreedy): the controller's ε, per goal.
        controller_keys (list of NestedKey): the entries of a frame the controller's buffer keeps.
    """

    policy: TensorDictSequential
    loss: HDQNLoss
    optimizer: torch.optim.Optimizer
    controller_target: SoftUpdate
    meta_target: SoftUpdate
    controller_buffer: ReplayBuffer
    meta_buffer: ReplayBuffer
    option_transitions: OptionTransitions
    meta_explore: EGreedyModule
    controller_explore: GoalAdaptiveEGreedy
    controller_keys: list

    def extend(self, frames: TensorDictBase) -> int:
        """Files collected frames (any batch shape); returns the number of options they ended."""
        self.controller_buffer.extend(frames.select(*self.controller_keys).reshape(-1))
        options = self.option_transitions(frames)
        if options.batch_size[0]:
            self.meta_buffer.extend(options)
            layout = self.option_transitions
            self.controller_explore.record(options.get(layout.goal_key),
                                           options.get(("next", layout.reached_key)))
        return int(options.batch_size[0])

    def update(self) -> dict[str, float]:
        """One HDQNLoss step on the levels whose buffers hold a batch; returns their losses."""
        keys = self.loss.tensor_keys
        batch = TensorDict()
        if len(self.controller_buffer) >= self.controller_buffer.batch_size:
            batch.set(keys.controller, self.controller_buffer.sample())
        if len(self.meta_buffer) >= self.meta_buffer.batch_size:
            batch.set(keys.meta_controller, self.meta_buffer.sample())
        if batch.is_empty():
            return {}
        losses = self.loss(batch)
        _optimizer_step(self.optimizer, losses)
        if "loss_controller" in losses.keys():
            self.controller_target.step()
        if "loss_meta_controller" in losses.keys():
            self.meta_target.step()
        return {k: float(v.detach()) for k, v in losses.items()}

    def exploration_step(self, frames: int) -> None:
        self.meta_explore.step(frames)
        self.controller_explore.step(frames)

    def epsilon(self) -> dict[str, float]:
        return {"eps_meta": float(self.meta_explore.eps),
                "eps_controller": float(self.controller_explore.eps)}

    def state_dict(self) -> dict:
        """What resuming needs: networks, targets, optimiser, exploration, the buffers' rows."""
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "meta_explore": self.meta_explore.state_dict(),
                "controller_explore": self.controller_explore.state_dict(),
                "controller_buffer": replay_buffer_state(self.controller_buffer),
                "meta_buffer": replay_buffer_state(self.meta_buffer)}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.meta_explore.load_state_dict(state["meta_explore"])
        self.controller_explore.load_state_dict(state["controller_explore"])
        load_replay_buffer_state(self.controller_buffer, state["controller_buffer"])
        load_replay_buffer_state(self.meta_buffer, state["meta_buffer"])


@dataclass
class FlatDQNAgent:
    """What :func:`make_flat_dqn` builds: ``QValueActor`` + ``EGreedyModule`` and one DQN level.

    Attributes:
        policy (TensorDictSequential): the Q-network's greedy action, then ε-greedy exploration.
        loss (DQNLoss): the DQN loss (with its target network).
        optimizer (torch.optim.Optimizer): Adam over the Q-network.
        target (SoftUpdate): the target network's update, after every step.
        buffer (ReplayBuffer): the transitions, one per frame.
        explore (EGreedyModule): the annealed ε.
        keys (list of NestedKey): the entries of a frame the buffer keeps.
    """

    policy: TensorDictSequential
    loss: DQNLoss
    optimizer: torch.optim.Optimizer
    target: SoftUpdate
    buffer: ReplayBuffer
    explore: EGreedyModule
    keys: list

    def extend(self, frames: TensorDictBase) -> int:
        self.buffer.extend(frames.select(*self.keys).reshape(-1))
        return 0

    def update(self) -> dict[str, float]:
        if len(self.buffer) < self.buffer.batch_size:
            return {}
        total = _optimizer_step(self.optimizer, self.loss(self.buffer.sample()).select("loss"))
        self.target.step()
        return {"loss": float(total.detach())}

    def exploration_step(self, frames: int) -> None:
        self.explore.step(frames)

    def epsilon(self) -> dict[str, float]:
        return {"eps": float(self.explore.eps)}

    def state_dict(self) -> dict:
        """What resuming needs: network, target, optimiser, exploration, the buffer's rows."""
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "explore": self.explore.state_dict(), "buffer": replay_buffer_state(self.buffer)}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.explore.load_state_dict(state["explore"])
        load_replay_buffer_state(self.buffer, state["buffer"])


def _buffer(size: int, batch_size: int, device) -> ReplayBuffer:
    storage = LazyTensorStorage(check_positive_int(size, "buffer_size"), device=device)
    return ReplayBuffer(storage=storage, batch_size=check_positive_int(batch_size, "batch_size"))


def make_hdqn(
    observation_spec: Composite,
    action_spec: TensorSpec,
    *,
    action_key: NestedKey = "action",
    observation_key: NestedKey = "observation",
    goal_key: NestedKey = "goal",
    reward_key: NestedKey = "reward",
    num_goals: int | None = None,
    num_cells: Sequence[int] = (64,),
    lr: float = 1e-3,
    gamma: float = 0.99,
    meta_gamma: float = 0.99,
    tau: float = 0.01,
    batch_size: int = 32,
    meta_batch_size: int = 32,
    buffer_size: int = 50_000,
    meta_buffer_size: int = 50_000,
    eps_init: float = 1.0,
    eps_end: float = 0.1,
    meta_anneal_frames: int = 50_000,
    controller_anneal_frames: int = 50_000,
    success_threshold: float = 0.9,
    device: torch.device | str = "cpu",
) -> HDQNAgent:
    """h-DQN for an env with one-hot observations and goals in observation space (e.g. the SDP).

    Args:
        observation_spec (Composite): the env's ``full_observation_spec``; the env must carry
            :func:`hdqn_transforms` (goals are one-hot states, so ``num_goals`` defaults to the
            observation size).
        action_spec (OneHot): the env's ``action_spec``.

    Keyword Args:
        action_key (NestedKey): the env's ``action_key``. Defaults to ``"action"``.
        observation_key, goal_key (NestedKey): as given to :func:`hdqn_transforms`.
        reward_key (NestedKey): the env's ``reward_key`` (the option transitions' reward).
        num_cells, lr, tau: both levels are MLPs with ``num_cells`` hidden units, trained by one
            Adam at ``lr``, with soft target updates at ``tau``.
        gamma, meta_gamma: the controller's discount per step, the meta-controller's per option.
        batch_size, meta_batch_size, buffer_size, meta_buffer_size: each level's replay buffer.
        eps_init, eps_end, meta_anneal_frames, controller_anneal_frames: ε anneals from
            ``eps_init`` to ``eps_end`` over that many frames (:meth:`HDQNAgent.exploration_step`),
            the controller's per goal as in :class:`GoalAdaptiveEGreedy` (``success_threshold``).
        device: where the networks and the replay buffers live. Defaults to the CPU.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
        >>> env = TransformedEnv(StochasticDecisionEnv(batch_size=[4]), hdqn_transforms())
        >>> agent = make_hdqn(env.full_observation_spec, env.action_spec, batch_size=4,
        ...                   meta_batch_size=2)
        >>> collector = Collector(env, agent.policy, frames_per_batch=40, total_frames=40)
        >>> for frames in collector:
        ...     options = agent.extend(frames)  # frames: [4, 10]
        >>> collector.shutdown()
        >>> sorted(agent.update())
        ['loss_controller', 'loss_meta_controller']
    """
    observation_key = check_key(observation_key, "observation_key")
    goal_key = check_key(goal_key, "goal_key")
    action_key = check_key(action_key, "action_key")
    reward_key = check_key(reward_key, "reward_key")
    obs_dim = _observation_size(observation_spec, observation_key)
    needed = ["is_init", goal_key, "goal_reached", "intrinsic_reward", "goal_refreshed",
              "option_start_observation", "option_return", "option_terminated", "option_done"]
    missing = [k for k in needed if k not in observation_spec.keys(True, True)]
    if missing:
        raise ValueError(f"the observation spec lacks {missing}: the env needs hdqn_transforms() "
                         "(InitTracker, GoalReached, OptionTracker)")
    num_goals = obs_dim if num_goals is None else check_positive_int(num_goals, "num_goals")
    num_actions = _one_hot_size(action_spec, "action_spec")
    action_spec = action_spec.to(device)
    lead = observation_spec.shape
    meta_q = make_meta_controller([observation_key], obs_dim, num_goals, goal_key=goal_key,
                                  num_cells=num_cells)
    meta_explore = EGreedyModule(
        OneHot(num_goals, shape=(*lead, num_goals), device=device), float(eps_init), float(eps_end),
        check_positive_int(meta_anneal_frames, "meta_anneal_frames"), action_key=goal_key,
        device=device,
    )
    controller_q = QValueActor(
        MLP(in_features=obs_dim + num_goals, out_features=num_actions, num_cells=list(num_cells),
            activation_class=nn.ReLU),
        in_keys=[observation_key, goal_key], spec=action_spec,
    )
    controller_explore = GoalAdaptiveEGreedy(
        action_spec, num_goals, eps_init, eps_end, controller_anneal_frames,
        success_threshold=success_threshold, goal_key=goal_key, action_key=action_key,
    )
    policy = TensorDictSequential(
        MetaControllerStep(TensorDictSequential(meta_q, meta_explore), goal_key=goal_key),
        controller_q, controller_explore,
    ).to(device)
    loss = HDQNLoss(meta_q, controller_q, gamma=gamma, meta_gamma=meta_gamma, goal_key=goal_key,
                    action_key=action_key, reward_key=reward_key,
                    controller_action_space=action_spec)
    options = OptionTransitions(observation_key=observation_key, goal_key=goal_key,
                                reward_key=reward_key)
    controller_keys = [observation_key, goal_key, action_key,
                       *[("next", k) for k in (observation_key, goal_key, "intrinsic_reward",
                                               "option_terminated", "option_done")]]
    return HDQNAgent(
        policy=policy, loss=loss, optimizer=torch.optim.Adam(loss.parameters(), lr=lr),
        controller_target=SoftUpdate(loss.controller_loss, tau=tau),
        meta_target=SoftUpdate(loss.meta_loss, tau=tau),
        controller_buffer=_buffer(buffer_size, batch_size, device),
        meta_buffer=_buffer(meta_buffer_size, meta_batch_size, device),
        option_transitions=options, meta_explore=meta_explore,
        controller_explore=controller_explore, controller_keys=controller_keys,
    )


def make_flat_dqn(
    observation_spec: Composite,
    action_spec: TensorSpec,
    *,
    action_key: NestedKey = "action",
    observation_key: NestedKey = "observation",
    reward_key: NestedKey = "reward",
    num_cells: Sequence[int] = (64,),
    lr: float = 1e-3,
    gamma: float = 0.99,
    tau: float = 0.01,
    batch_size: int = 32,
    buffer_size: int = 50_000,
    eps_init: float = 1.0,
    eps_end: float = 0.1,
    anneal_frames: int = 50_000,
    device: torch.device | str = "cpu",
) -> FlatDQNAgent:
    """The flat baseline: one DQN over the observation (the same network sizes and ε schedule).

    Takes the env's ``full_observation_spec`` and ``action_spec`` (a ``OneHot``) and its keys;
    the other arguments are :func:`make_hdqn`'s.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
        >>> env = StochasticDecisionEnv(batch_size=[4])
        >>> agent = make_flat_dqn(env.full_observation_spec, env.action_spec, batch_size=8)
        >>> collector = Collector(env, agent.policy, frames_per_batch=16, total_frames=16,
        ...                       auto_register_policy_transforms=False)  # no InitTracker needed
        >>> for frames in collector:
        ...     _ = agent.extend(frames)
        >>> collector.shutdown()
        >>> list(agent.update())
        ['loss']
    """
    observation_key = check_key(observation_key, "observation_key")
    action_key = check_key(action_key, "action_key")
    reward_key = check_key(reward_key, "reward_key")
    obs_dim = _observation_size(observation_spec, observation_key)
    num_actions = _one_hot_size(action_spec, "action_spec")
    action_spec = action_spec.to(device)
    q = QValueActor(
        MLP(in_features=obs_dim, out_features=num_actions, num_cells=list(num_cells),
            activation_class=nn.ReLU),
        in_keys=[observation_key], spec=action_spec,
    )
    explore = EGreedyModule(action_spec, float(eps_init), float(eps_end),
                            check_positive_int(anneal_frames, "anneal_frames"),
                            action_key=action_key, device=device)
    policy = TensorDictSequential(q, explore).to(device)
    loss = DQNLoss(q, delay_value=True, action_space=action_spec)
    loss.set_keys(action=action_key, reward=reward_key)
    loss.make_value_estimator(gamma=gamma)
    keys = [observation_key, action_key,
            *[("next", k) for k in (observation_key, reward_key, "done", "terminated")]]
    return FlatDQNAgent(policy=policy, loss=loss,
                        optimizer=torch.optim.Adam(loss.parameters(), lr=lr),
                        target=SoftUpdate(loss, tau=tau),
                        buffer=_buffer(buffer_size, batch_size, device), explore=explore, keys=keys)
