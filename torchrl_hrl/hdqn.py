"""Assembly of h-DQN (and of the flat DQN baseline) from TorchRL pieces.

Kulkarni, Narasimhan, Saeedi, Tenenbaum, "Hierarchical Deep Reinforcement Learning:
Integrating Temporal Abstraction and Intrinsic Motivation" (NeurIPS 2016),
https://arxiv.org/abs/1604.06057, Algorithm 1.

The policy a loop runs on an env with :class:`~torchrl.envs.InitTracker` and
:class:`~torchrl_hrl.transforms.goal_reached.GoalReached` is
``TensorDictSequential(MetaControllerStep(meta Q + EGreedyModule), controller Q, GoalAdaptiveEGreedy)``:
the meta-controller picks a goal at the start of an episode and whenever the previous goal was
reached; the controller acts on ``(observation, goal)``. :meth:`HDQNAgent.extend` files every step
into the controller's replay buffer and every finished option into the meta-controller's, and
:meth:`HDQNAgent.update` takes one DQN step on each level.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, ReplayBuffer, TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.modules.meta_controller import (
    GoalAdaptiveEGreedy,
    MetaControllerStep,
    make_meta_controller,
)
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitionBuilder

__all__ = ["FlatDQNAgent", "HDQNAgent", "make_flat_dqn", "make_hdqn"]


def _spec_size(spec: TensorSpec) -> int:
    if not isinstance(spec, OneHot):
        raise TypeError(f"h-DQN here needs a OneHot action spec, got {type(spec).__name__}")
    return spec.shape[-1]


class _DQNLevel:
    """One DQN level: loss, Adam, soft target update, replay buffer."""

    def __init__(self, loss: DQNLoss, *, lr: float, tau: float, buffer_size: int, batch_size: int):
        self.loss = loss
        self.optim = torch.optim.Adam(loss.value_network_params.values(True, True), lr=lr)
        self.target = SoftUpdate(loss, tau=tau)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size)
        self.batch_size = batch_size

    def update(self) -> float | None:
        if len(self.buffer) < self.batch_size:
            return None
        value = self.loss(self.buffer.sample())["loss"]
        if not torch.isfinite(value):
            raise FloatingPointError(f"DQN loss is {value.item()} (not finite)")
        self.optim.zero_grad(set_to_none=True)
        value.backward()
        self.optim.step()
        self.target.step()
        return float(value.detach())

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])


class HDQNAgent:
    """What :func:`make_hdqn` builds: the hierarchical policy, the two DQN levels and their data path."""

    def __init__(self, *, policy, meta_explore, controller_explore, loss: HDQNLoss, controller: _DQNLevel,
                 meta: _DQNLevel, builder: OptionTransitionBuilder, controller_keys: list):
        self.policy = policy
        self.meta_explore = meta_explore
        self.controller_explore = controller_explore
        self.loss = loss
        self.controller = controller
        self.meta = meta
        self.builder = builder
        self._controller_keys = controller_keys

    def extend(self, tensordict: TensorDictBase) -> int:
        """Files one env step ``[*B]`` (the output of ``env.step``); returns the number of options it ended."""
        td = self.builder.controller_transitions(tensordict)
        self.controller.buffer.extend(td.select(*self._controller_keys).reshape(-1))
        options = self.builder.step(tensordict)
        if options.batch_size[0]:
            self.meta.buffer.extend(options)
            self.controller_explore.record(options.get(self.builder.goal_key),
                                           options.get(("next", self.builder.reached_key)))
        return int(options.batch_size[0])

    def update(self) -> dict[str, float]:
        out = {}
        c = self.controller.update()
        if c is not None:
            out["loss_controller"] = c
        m = self.meta.update()
        if m is not None:
            out["loss_meta_controller"] = m
        return out

    def exploration_step(self, frames: int) -> None:
        self.meta_explore.step(frames)
        self.controller_explore.step(frames)

    def epsilon(self) -> dict[str, float]:
        return {"eps_meta": float(self.meta_explore.eps), "eps_controller": float(self.controller_explore.eps)}

    def state_dict(self) -> dict:
        return {"controller": self.controller.state_dict(), "meta": self.meta.state_dict(),
                "meta_explore": self.meta_explore.state_dict(),
                "controller_explore": self.controller_explore.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.controller.load_state_dict(state["controller"])
        self.meta.load_state_dict(state["meta"])
        self.meta_explore.load_state_dict(state["meta_explore"])
        self.controller_explore.load_state_dict(state["controller_explore"])


class FlatDQNAgent:
    """What :func:`make_flat_dqn` builds: ``QValueActor`` + ``EGreedyModule`` and one DQN level."""

    def __init__(self, *, policy, explore, level: _DQNLevel, keys: list):
        self.policy = policy
        self.explore = explore
        self.level = level
        self._keys = keys

    def extend(self, tensordict: TensorDictBase) -> int:
        self.level.buffer.extend(tensordict.select(*self._keys).reshape(-1))
        return 0

    def update(self) -> dict[str, float]:
        v = self.level.update()
        return {} if v is None else {"loss": v}

    def exploration_step(self, frames: int) -> None:
        self.explore.step(frames)

    def epsilon(self) -> dict[str, float]:
        return {"eps": float(self.explore.eps)}

    def state_dict(self) -> dict:
        return {"level": self.level.state_dict(), "explore": self.explore.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.level.load_state_dict(state["level"])
        self.explore.load_state_dict(state["explore"])


def make_hdqn(
    env: EnvBase,
    *,
    num_goals: int | None = None,
    observation_key: NestedKey = "observation",
    goal_key: NestedKey = "goal",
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
) -> HDQNAgent:
    """h-DQN for an env with one-hot observations and goals in observation space (e.g. the SDP).

    The env must carry :class:`~torchrl.envs.InitTracker` and
    :class:`~torchrl_hrl.transforms.goal_reached.GoalReached` (goals are one-hot states, so
    ``num_goals`` defaults to the observation size). Both levels are MLPs with ``num_cells``
    hidden units, trained with Adam at ``lr`` and soft target updates at ``tau``; ε anneals from
    ``eps_init`` to ``eps_end`` over the given numbers of frames (per call of
    :meth:`HDQNAgent.exploration_step`), the controller's per goal as in
    :class:`GoalAdaptiveEGreedy`.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, InitTracker, TransformedEnv
        >>> from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
        >>> from torchrl_hrl.transforms.goal_reached import GoalReached
        >>> env = TransformedEnv(StochasticDecisionEnv(batch_size=[4]), Compose(InitTracker(), GoalReached()))
        >>> agent = make_hdqn(env, batch_size=4, meta_batch_size=2)
        >>> td = env.reset()
        >>> for _ in range(10):
        ...     td, td_next = env.step_and_maybe_reset(agent.policy(td))
        ...     _ = agent.extend(td)
        ...     td = td_next
        >>> sorted(agent.update())
        ['loss_controller', 'loss_meta_controller']
    """
    observation_key = check_key(observation_key, "observation_key")
    goal_key = check_key(goal_key, "goal_key")
    obs_spec = env.full_observation_spec
    if observation_key not in obs_spec.keys(True, True):
        raise ValueError(f"observation_key {observation_key!r} is not in the env's observation spec")
    obs_dim = obs_spec[observation_key].shape[-1]
    num_goals = obs_dim if num_goals is None else check_positive_int(num_goals, "num_goals")
    num_actions = _spec_size(env.action_spec)
    lead = env.batch_size
    meta_q = make_meta_controller([observation_key], obs_dim, num_goals, goal_key=goal_key, num_cells=num_cells)
    meta_explore = EGreedyModule(OneHot(num_goals, shape=(*lead, num_goals)), float(eps_init), float(eps_end),
                                 check_positive_int(meta_anneal_frames, "meta_anneal_frames"), action_key=goal_key)
    controller_q = QValueActor(
        MLP(in_features=obs_dim + num_goals, out_features=num_actions, num_cells=list(num_cells),
            activation_class=nn.ReLU),
        in_keys=[observation_key, goal_key], spec=env.action_spec,
    )
    controller_explore = GoalAdaptiveEGreedy(
        env.action_spec, num_goals, eps_init, eps_end, controller_anneal_frames,
        success_threshold=success_threshold, goal_key=goal_key, action_key=env.action_key,
    )
    policy = TensorDictSequential(
        MetaControllerStep(TensorDictSequential(meta_q, meta_explore), goal_key=goal_key),
        controller_q, controller_explore,
    )
    loss = HDQNLoss(meta_q, controller_q, gamma=gamma, meta_gamma=meta_gamma, goal_key=goal_key,
                    controller_action_space=env.action_spec)
    builder = OptionTransitionBuilder(observation_key=observation_key, goal_key=goal_key)
    controller_keys = [observation_key, goal_key, env.action_key,
                       *[("next", k) for k in (observation_key, goal_key, "intrinsic_reward",
                                               "option_terminated", "option_done")]]
    return HDQNAgent(
        policy=policy, meta_explore=meta_explore, controller_explore=controller_explore, loss=loss,
        controller=_DQNLevel(loss.controller_loss, lr=lr, tau=tau, buffer_size=buffer_size, batch_size=batch_size),
        meta=_DQNLevel(loss.meta_loss, lr=lr, tau=tau, buffer_size=meta_buffer_size, batch_size=meta_batch_size),
        builder=builder, controller_keys=controller_keys,
    )


def make_flat_dqn(
    env: EnvBase,
    *,
    observation_key: NestedKey = "observation",
    num_cells: Sequence[int] = (64,),
    lr: float = 1e-3,
    gamma: float = 0.99,
    tau: float = 0.01,
    batch_size: int = 32,
    buffer_size: int = 50_000,
    eps_init: float = 1.0,
    eps_end: float = 0.1,
    anneal_frames: int = 50_000,
) -> FlatDQNAgent:
    """The flat baseline: one DQN over the observation (the same network sizes and ε schedule)."""
    observation_key = check_key(observation_key, "observation_key")
    obs_dim = env.full_observation_spec[observation_key].shape[-1]
    q = QValueActor(
        MLP(in_features=obs_dim, out_features=_spec_size(env.action_spec), num_cells=list(num_cells),
            activation_class=nn.ReLU),
        in_keys=[observation_key], spec=env.action_spec,
    )
    explore = EGreedyModule(env.action_spec, float(eps_init), float(eps_end),
                            check_positive_int(anneal_frames, "anneal_frames"), action_key=env.action_key)
    loss = DQNLoss(q, delay_value=True, action_space=env.action_spec)
    loss.make_value_estimator(gamma=gamma)
    keys = [observation_key, env.action_key,
            *[("next", k) for k in (observation_key, "reward", "done", "terminated")]]
    return FlatDQNAgent(policy=TensorDictSequential(q, explore), explore=explore,
                        level=_DQNLevel(loss, lr=lr, tau=tau, buffer_size=buffer_size, batch_size=batch_size),
                        keys=keys)
