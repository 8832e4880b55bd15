"""h-DQN's meta-controller pieces: option-aware goal refresh, goal-adaptive exploration, the goal Q-network.

Kulkarni et al., "Hierarchical Deep Reinforcement Learning: Integrating Temporal Abstraction and
Intrinsic Motivation" (NeurIPS 2016), Algorithm 1. :func:`torchrl_hrl.hdqn.make_hdqn` assembles them.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueModule

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.transforms.goal_reached import _to_lead

__all__ = ["GoalAdaptiveEGreedy", "MetaControllerStep", "make_meta_controller"]


class MetaControllerStep(TensorDictModuleBase):
    """Runs the meta-controller where an option has ended and keeps the current goal elsewhere.

    A new goal is chosen, per batch element, where ``init_key`` is True (first step of an episode,
    written by :class:`~torchrl.envs.InitTracker`), where ``reached_key`` is True (the previous step
    reached the goal: the :class:`~torchrl_hrl.transforms.goal_reached.GoalReached` flag that
    ``step_mdp`` carried to the root), or everywhere when the input holds no goal. The flag is
    written under ``refresh_key`` (``[*B, 1]`` bool) and the goal is cast to ``goal_dtype``.
    Per-agent goals (``goal_key=("agents", "goal")``, batch ``[*B, n_agents]``) are refreshed per
    agent: a root flag such as InitTracker's ``"is_init"`` (``[*B, 1]``) applies to every agent of
    its env, a group flag to its agent, and the refresh flag has the goals' batch.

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
        proposal = self.meta_policy(tensordict.select(*self._meta_in)).get(self.goal_key)
        proposal = proposal.to(self.goal_dtype)
        lead = proposal.shape[:-1]  # per agent for a group's goals
        old = tensordict.get(self.goal_key, None)
        refresh = torch.zeros((*lead, 1), dtype=torch.bool, device=proposal.device)
        for key in (self.init_key, self.reached_key):
            flag = tensordict.get(key, None)
            if flag is not None:
                refresh = refresh | _to_lead(flag, lead, key).bool()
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
    finished options through :meth:`record`. The goal is read as a one-hot (or index) ``goal_key``;
    exploration is drawn once per goal, i.e. per agent for a group's goals.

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
        cond = torch.rand(eps.shape, device=action.device) < eps  # one draw per goal (per agent)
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
    """``Q2(s, g)``: an MLP over ``in_keys`` and a one-hot :class:`~torchrl.modules.QValueModule`
    writing ``goal_key``.

    The Q-values go next to the goal: ``"action_value"`` and ``"chosen_action_value"`` in the
    goal's sub-tensordict (``("agents", "action_value")`` for ``goal_key=("agents", "goal")``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = make_meta_controller([("agents", "observation")], 3, 4, goal_key=("agents", "goal"),
        ...                          num_cells=(8,))
        >>> agents = TensorDict(observation=torch.zeros(2, 5, 3), batch_size=[2, 5])
        >>> td = q(TensorDict(agents=agents, batch_size=[2]))
        >>> td["agents", "goal"].shape, td["agents", "action_value"].shape
        (torch.Size([2, 5, 4]), torch.Size([2, 5, 4]))
    """
    goal_key = check_key(goal_key, "goal_key")
    group = () if isinstance(goal_key, str) else goal_key[:-1]
    action_value, chosen = (unravel_key((*group, name))
                            for name in ("action_value", "chosen_action_value"))
    net = MLP(in_features=in_features, out_features=check_positive_int(num_goals, "num_goals"),
              num_cells=list(num_cells), activation_class=nn.ReLU)
    return TensorDictSequential(
        TensorDictModule(net, in_keys=list(in_keys), out_keys=[action_value]),
        QValueModule(action_space="one-hot", action_value_key=action_value,
                     out_keys=[goal_key, action_value, chosen]),
    )
