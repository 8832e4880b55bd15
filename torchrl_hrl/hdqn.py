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
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, ReplayBuffer, TensorSpec
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor, QValueModule
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitionBuilder

__all__ = [
    "FlatDQNAgent",
    "GoalAdaptiveEGreedy",
    "HDQNAgent",
    "MetaControllerStep",
    "make_flat_dqn",
    "make_hdqn",
    "make_meta_controller",
]


class MetaControllerStep(TensorDictModuleBase):
    """Runs the meta-controller where an option has ended and keeps the current goal elsewhere.

    A new goal is chosen, per batch element, where ``init_key`` is True (first step of an episode,
    written by :class:`~torchrl.envs.InitTracker`), where ``reached_key`` is True (the previous step
    reached the goal: the :class:`~torchrl_hrl.transforms.goal_reached.GoalReached` flag that
    ``step_mdp`` carried to the root), or everywhere when the input holds no goal. The flag is
    written under ``refresh_key`` (``[*B, 1]`` bool) and the goal is cast to ``goal_dtype``.

    Args:
        meta_policy (TensorDictModuleBase): writes ``goal_key`` (e.g. :func:`make_meta_controller`
            followed by an :class:`~torchrl.modules.EGreedyModule` on ``goal_key``).

    Keyword Args:
        goal_key, reached_key, init_key, refresh_key (NestedKey): default to ``"goal"``,
            ``"goal_reached"``, ``"is_init"`` and ``"goal_refreshed"``.
        goal_dtype (torch.dtype): the goal's dtype (the controller network reads it). Defaults to float32.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> meta = TensorDictModule(lambda obs: torch.eye(3)[[2, 2]], in_keys=["observation"], out_keys=["goal"])
        >>> td = TensorDict(observation=torch.zeros(2, 3), goal=torch.eye(3)[[0, 1]],
        ...     is_init=torch.tensor([[False], [False]]), goal_reached=torch.tensor([[True], [False]]), batch_size=[2])
        >>> td = MetaControllerStep(meta)(td)
        >>> td["goal"], td["goal_refreshed"].squeeze(-1)
        (tensor([[0., 0., 1.],
                [0., 1., 0.]]), tensor([ True, False]))
    """

    def __init__(
        self,
        meta_policy: TensorDictModuleBase,
        *,
        goal_key: NestedKey = "goal",
        reached_key: NestedKey = "goal_reached",
        init_key: NestedKey = "is_init",
        refresh_key: NestedKey = "goal_refreshed",
        goal_dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        if not (hasattr(meta_policy, "in_keys") and hasattr(meta_policy, "out_keys")):
            raise TypeError(f"meta_policy must be a TensorDictModule, got {type(meta_policy).__name__}")
        self.goal_key = check_key(goal_key, "goal_key")
        self.reached_key = check_key(reached_key, "reached_key")
        self.init_key = check_key(init_key, "init_key")
        self.refresh_key = check_key(refresh_key, "refresh_key")
        keys = [self.goal_key, self.reached_key, self.init_key, self.refresh_key]
        if len(set(keys)) != 4:
            raise ValueError(f"goal_key, reached_key, init_key and refresh_key must differ, got {keys}")
        if self.goal_key not in [unravel_key(k) for k in meta_policy.out_keys]:
            raise ValueError(f"goal_key {self.goal_key!r} is not among meta_policy.out_keys {meta_policy.out_keys}")
        self.meta_policy = meta_policy
        self.goal_dtype = goal_dtype
        self._meta_in = [unravel_key(k) for k in meta_policy.in_keys if unravel_key(k) != self.goal_key]
        self.in_keys = [*self._meta_in, self.goal_key, self.reached_key, self.init_key]
        self.out_keys = [self.goal_key, self.refresh_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.batch_size
        proposal = self.meta_policy(tensordict.select(*self._meta_in)).get(self.goal_key).to(self.goal_dtype)
        old = tensordict.get(self.goal_key, None)
        refresh = torch.zeros((*lead, 1), dtype=torch.bool, device=proposal.device)
        for key in (self.init_key, self.reached_key):
            flag = tensordict.get(key, None)
            if flag is not None:
                refresh = refresh | flag.reshape(*lead, 1).bool()
        if old is None:
            refresh = torch.ones_like(refresh)
            goal = proposal
        else:
            goal = torch.where(refresh, proposal, old.to(self.goal_dtype))
        tensordict.set(self.goal_key, goal)
        tensordict.set(self.refresh_key, refresh)
        return tensordict


class GoalAdaptiveEGreedy(EGreedyModule):
    """The controller's ε-greedy exploration with ε adapted per goal, as in h-DQN's Algorithm 1.

    ε starts at ``eps_init`` and is annealed linearly to ``eps_end`` by :meth:`step` (TorchRL's
    :class:`~torchrl.modules.EGreedyModule`); for a goal whose running success rate (over the
    options that pursued it, an exponential average with rate ``success_rate_alpha``) exceeds
    ``success_threshold`` (the paper: 90 %), ε is ``eps_end`` right away. Feed the outcomes of
    finished options through :meth:`record`. The goal is read as a one-hot (or index) ``goal_key``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> explore = GoalAdaptiveEGreedy(OneHot(2), num_goals=3, eps_init=1.0, eps_end=0.0)
        >>> explore.record(torch.eye(3)[[0, 0, 0]], torch.tensor([True, True, True]))
        >>> explore.success_rate
        tensor([0.0297, 0.0000, 0.0000])
        >>> explore.epsilon(torch.eye(3)[[0, 1]])  # goal 0 has not reached 90 % yet
        tensor([1., 1.])
    """

    def __init__(
        self,
        spec: TensorSpec,
        num_goals: int,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_num_steps: int = 1000,
        *,
        success_threshold: float = 0.9,
        success_rate_alpha: float = 0.01,
        goal_key: NestedKey = "goal",
        action_key: NestedKey = "action",
    ):
        super().__init__(spec, float(eps_init), float(eps_end), check_positive_int(annealing_num_steps,
                         "annealing_num_steps"), action_key=action_key)
        self.num_goals = check_positive_int(num_goals, "num_goals")
        if not 0.0 <= success_threshold <= 1.0:
            raise ValueError(f"success_threshold must be in [0, 1], got {success_threshold!r}")
        if not 0.0 < success_rate_alpha <= 1.0:
            raise ValueError(f"success_rate_alpha must be in (0, 1], got {success_rate_alpha!r}")
        self.success_threshold = float(success_threshold)
        self.success_rate_alpha = float(success_rate_alpha)
        self.goal_key = check_key(goal_key, "goal_key")
        self.in_keys = [*self.in_keys, self.goal_key]
        self.register_buffer("success_rate", torch.zeros(self.num_goals))

    def _goal_index(self, goal: torch.Tensor) -> torch.Tensor:
        if goal.shape[-1] == self.num_goals and goal.dtype != torch.long:
            return goal.argmax(-1)
        if goal.shape[-1] == self.num_goals and goal.ndim > 1:
            return goal.argmax(-1)
        return goal.reshape(goal.shape[:-1] if goal.shape[-1:] == (1,) else goal.shape).long()

    def epsilon(self, goal: torch.Tensor) -> torch.Tensor:
        """ε per batch element for these goals."""
        mastered = self.success_rate[self._goal_index(goal)] > self.success_threshold
        return torch.where(mastered, self.eps_end, self.eps)

    @torch.no_grad()
    def record(self, goal: torch.Tensor, reached: torch.Tensor) -> None:
        """Update the success rates with finished options (goals ``[K, num_goals]``, outcomes ``[K]``)."""
        if goal.numel() == 0:
            return
        idx = self._goal_index(goal).reshape(-1)
        hit = reached.reshape(-1).to(self.success_rate.dtype)
        n = torch.zeros_like(self.success_rate).index_add_(0, idx, torch.ones_like(hit))
        total = torch.zeros_like(self.success_rate).index_add_(0, idx, hit)
        keep = (1 - self.success_rate_alpha) ** n
        mean = torch.where(n > 0, total / n.clamp(min=1), self.success_rate)
        self.success_rate.copy_(keep * self.success_rate + (1 - keep) * mean)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        eps = self.epsilon(tensordict.get(self.goal_key))
        cond = torch.rand(tensordict.shape, device=action.device) < eps.reshape(tensordict.shape)
        cond = cond.reshape(*cond.shape, *([1] * (action.ndim - cond.ndim)))
        spec = self.spec[self.action_key]
        if spec.shape != action.shape:
            spec = spec.expand(action.shape)
        tensordict.set(self.action_key, torch.where(cond, spec.rand().to(action.dtype), action))
        return tensordict


def make_meta_controller(
    in_keys: Sequence[NestedKey], in_features: int, num_goals: int, *, goal_key: NestedKey = "goal",
    num_cells: Sequence[int] = (64,),
) -> TensorDictSequential:
    """``Q2(s, g)``: an MLP over ``in_keys`` and a one-hot :class:`~torchrl.modules.QValueModule` writing ``goal_key``."""
    goal_key = check_key(goal_key, "goal_key")
    net = MLP(in_features=in_features, out_features=check_positive_int(num_goals, "num_goals"),
              num_cells=list(num_cells), activation_class=nn.ReLU)
    return TensorDictSequential(
        TensorDictModule(net, in_keys=list(in_keys), out_keys=["action_value"]),
        QValueModule(action_space="one-hot", out_keys=[goal_key, "action_value", "chosen_action_value"]),
    )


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
