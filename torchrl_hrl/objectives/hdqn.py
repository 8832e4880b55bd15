"""h-DQN's two Q-learning levels: a meta-controller over goals and a goal-conditioned controller.

Paper: Kulkarni, Narasimhan, Saeedi, Tenenbaum, "Hierarchical Deep Reinforcement Learning:
Integrating Temporal Abstraction and Intrinsic Motivation" (NeurIPS 2016),
https://arxiv.org/abs/1604.06057, section 3.

* Controller: ``Q1(s, a; g)`` learns from every environment step ``(s, g, a, r, s')`` with the
  internal critic's reward ``r`` (1 when ``g`` is reached, see
  :class:`~torchrl_hrl.transforms.goal_reached.GoalReached`); its episode, the option, ends when
  ``g`` is reached or the environment terminates.
* Meta-controller: ``Q2(s, g)`` learns from one transition per option,
  ``(s_t, g_t, sum_{t'=t}^{t+N} f_{t'}, s_{t+N})``, the extrinsic rewards ``f`` summed over the
  ``N`` steps the controller needed, bootstrapped once: ``target = sum f + gamma max_g' Q2(s_{t+N}, g')``.

Both are TorchRL :class:`~torchrl.objectives.DQNLoss` es (with their target networks);
:class:`OptionTransitionBuilder` turns the stream of environment steps into the two kinds of
transitions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import DQNLoss, LossModule

from torchrl_hrl._checks import check_key

__all__ = ["HDQNLoss", "OptionTransitionBuilder"]


def _check_gamma(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a discount in [0, 1], got {value!r}")
    return float(value)


class HDQNLoss(LossModule):
    """The two DQN losses of h-DQN: the controller on steps, the meta-controller on options.

    Args:
        meta_value_network (TensorDictModule): ``Q2(s, g)``; reads the meta-controller's inputs and
            writes ``goal_key`` (its action) and ``"action_value"``. TorchRL 0.14's ``QValueActor``
            only accepts the action key ``"action"``, so build it as a ``TensorDictSequential`` of the
            network and a :class:`~torchrl.modules.QValueModule` writing ``goal_key``
            (:func:`torchrl_hrl.modules.make_meta_controller` does).
        controller_value_network (QValueActor): ``Q1(s, a; g)``; reads the observation and the
            goal and writes the primitive action and ``"action_value"``.

    Keyword Args:
        gamma (float): the controller's discount per step. Defaults to ``0.99``.
        meta_gamma (float): the meta-controller's discount per option (applied once over an
            option, as in the paper's ``L2``). Defaults to ``0.99``.
        goal_key (NestedKey): the meta-controller's action. Defaults to ``"goal"``.
        intrinsic_reward_key (NestedKey): the controller's reward, under ``"next"``.
            Defaults to ``"intrinsic_reward"``.
        controller_terminated_key / controller_done_key (NestedKey): the end of the controller's
            episode (goal reached or env terminated), under ``"next"``, as written by
            :meth:`OptionTransitionBuilder.controller_transitions`. Default to
            ``"option_terminated"`` and ``"option_done"``.
        loss_function (str): DQNLoss's ``"l2"`` (the paper's squared TD error) or ``"smooth_l1"``.
        double_dqn (bool): DQNLoss's double-DQN targets on both levels. Defaults to ``False``.
        meta_action_space (str): the goal encoding, ``"one-hot"`` (default) or ``"categorical"``.
        controller_action_space (str or TensorSpec, optional): the primitive action's; by default
            read from ``controller_value_network.spec`` (a ``QValueActor``'s).

    The input tensordict holds one batch of transitions per level, under ``"controller"`` and
    ``"meta_controller"`` (either may be missing, e.g. before the first option has ended), and the
    output holds ``"loss_controller"`` and/or ``"loss_meta_controller"``. ``controller_loss`` and
    ``meta_loss`` are the two :class:`~torchrl.objectives.DQNLoss` modules (for ``SoftUpdate``
    and for ``set_keys``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor, QValueModule
        >>> meta = TensorDictSequential(  # QValueActor only writes "action": an MLP + QValueModule
        ...     TensorDictModule(MLP(in_features=6, out_features=6, num_cells=[8]), ["observation"], ["action_value"]),
        ...     QValueModule(action_space="one-hot", out_keys=["goal", "action_value", "chosen_action_value"]))
        >>> ctrl = QValueActor(MLP(in_features=12, out_features=2, num_cells=[8]),
        ...     in_keys=["observation", "goal"], spec=OneHot(2))
        >>> loss = HDQNLoss(meta, ctrl)
        >>> eye, flag = torch.eye(6), torch.zeros(4, 1, dtype=torch.bool)
        >>> step = TensorDict(observation=eye[:4], goal=eye[2:6], action=torch.eye(2)[[0, 1, 1, 0]],
        ...     next=TensorDict(observation=eye[1:5], goal=eye[2:6], intrinsic_reward=torch.ones(4, 1),
        ...     option_terminated=flag, option_done=flag, batch_size=[4]), batch_size=[4])
        >>> option = TensorDict(observation=eye[:4], goal=eye[2:6], next=TensorDict(observation=eye[2:6],
        ...     reward=torch.zeros(4, 1), terminated=flag, done=flag, batch_size=[4]), batch_size=[4])
        >>> out = loss(TensorDict(controller=step, meta_controller=option))
        >>> sorted(out.keys())
        ['loss_controller', 'loss_meta_controller']
    """

    @dataclass
    class _AcceptedKeys:
        """The keys of the two levels' data.

        Attributes:
            goal (NestedKey): the meta-controller's action. Defaults to ``"goal"``.
            intrinsic_reward (NestedKey): the controller's reward. Defaults to ``"intrinsic_reward"``.
            controller_terminated (NestedKey): the controller's termination. Defaults to ``"option_terminated"``.
            controller_done (NestedKey): the controller's done flag. Defaults to ``"option_done"``.
        """

        goal: NestedKey = "goal"
        intrinsic_reward: NestedKey = "intrinsic_reward"
        controller_terminated: NestedKey = "option_terminated"
        controller_done: NestedKey = "option_done"

    default_keys = _AcceptedKeys
    out_keys = ["loss_controller", "loss_meta_controller"]

    def __init__(
        self,
        meta_value_network: TensorDictModuleBase,
        controller_value_network: TensorDictModuleBase,
        *,
        gamma: float = 0.99,
        meta_gamma: float = 0.99,
        goal_key: NestedKey = "goal",
        intrinsic_reward_key: NestedKey = "intrinsic_reward",
        controller_terminated_key: NestedKey = "option_terminated",
        controller_done_key: NestedKey = "option_done",
        loss_function: str = "l2",
        double_dqn: bool = False,
        meta_action_space: str = "one-hot",
        controller_action_space=None,
    ):
        for name, net in (("meta_value_network", meta_value_network),
                          ("controller_value_network", controller_value_network)):
            if not isinstance(net, TensorDictModuleBase):
                raise TypeError(f"{name} must be a TensorDictModule (e.g. a QValueActor), got {type(net).__name__}")
        goal_key = check_key(goal_key, "goal_key")
        meta_out = [unravel_key(k) for k in meta_value_network.out_keys]
        if goal_key not in meta_out:
            raise ValueError(f"goal_key {goal_key!r} is not written by meta_value_network (out_keys {meta_out}); "
                             "build it with QValueActor(..., action_key=goal_key)")
        ctrl_in = [unravel_key(k) for k in controller_value_network.in_keys]
        if goal_key not in ctrl_in:
            raise ValueError(f"controller_value_network must read the goal {goal_key!r}, its in_keys are {ctrl_in}")
        if loss_function not in ("l2", "smooth_l1", "l1"):
            raise ValueError(f"loss_function must be 'l2', 'smooth_l1' or 'l1', got {loss_function!r}")
        super().__init__()
        self.gamma = _check_gamma(gamma, "gamma")
        self.meta_gamma = _check_gamma(meta_gamma, "meta_gamma")
        self.meta_loss = DQNLoss(meta_value_network, loss_function=loss_function, delay_value=True,
                                 double_dqn=double_dqn, action_space=meta_action_space)
        self.meta_loss.set_keys(action=goal_key)
        self.meta_loss.make_value_estimator(gamma=self.meta_gamma)
        self.controller_loss = DQNLoss(controller_value_network, loss_function=loss_function, delay_value=True,
                                       double_dqn=double_dqn, action_space=controller_action_space)
        self.set_keys(goal=goal_key, intrinsic_reward=check_key(intrinsic_reward_key, "intrinsic_reward_key"),
                      controller_terminated=check_key(controller_terminated_key, "controller_terminated_key"),
                      controller_done=check_key(controller_done_key, "controller_done_key"))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if not hasattr(self, "controller_loss"):
            return
        self.meta_loss.set_keys(action=self.tensor_keys.goal)
        self.controller_loss.set_keys(reward=self.tensor_keys.intrinsic_reward,
                                      terminated=self.tensor_keys.controller_terminated,
                                      done=self.tensor_keys.controller_done)
        self.controller_loss.make_value_estimator(gamma=self.gamma)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = {}
        controller = tensordict.get("controller", None)
        if controller is not None:
            out["loss_controller"] = self.controller_loss(controller)["loss"]
        meta = tensordict.get("meta_controller", None)
        if meta is not None:
            out["loss_meta_controller"] = self.meta_loss(meta)["loss"]
        if not out:
            raise KeyError("HDQNLoss needs a batch of transitions under 'controller' and/or 'meta_controller'")
        return TensorDict(out)


class OptionTransitionBuilder:
    """Turns environment steps into h-DQN's controller transitions and meta-controller (option) transitions.

    Call :meth:`step` on every tensordict that ``env.step`` returned (shape ``[*B]``, with the root
    entries the policy read and wrote and the ``"next"`` entries of the step). An *option* starts
    at a step whose ``refresh_key`` is True (the meta-controller chose ``goal_key`` there) and ends
    at the first step whose ``("next", reached_key)`` or ``("next", done_key)`` is True. The builder
    keeps, per batch element, the option's first observation, its goal and the running sum of the
    extrinsic reward, and returns one meta transition for each option that ended at this step::

        observation_key = s_t, goal_key = g_t,
        ("next", observation_key) = s_{t+N}, ("next", reward_key) = sum_{t'=t}^{t+N} f_{t'},
        ("next", "terminated" / "done" / "truncated") = the env's flags at the end of the option,
        ("next", reached_key) = whether the option ended by reaching its goal.

    Everything is batched (masks and ``torch.where``); there is no Python loop over the batch.
    Steps of a batch element seen before its first refresh cannot be attributed to a goal and
    are ignored.

    Keyword Args:
        observation_key (NestedKey): the meta-controller's input. Defaults to ``"observation"``.
        goal_key (NestedKey): the goal. Defaults to ``"goal"``.
        refresh_key (NestedKey): True where a new goal was chosen. Defaults to ``"goal_refreshed"``.
        reached_key (NestedKey): under ``"next"``, True where the goal was reached. Defaults to
            ``"goal_reached"``.
        reward_key (NestedKey): the extrinsic reward under ``"next"``. Defaults to ``"reward"``.
        done_key / terminated_key / truncated_key (NestedKey): the env's flags under ``"next"``.
        controller_terminated_key / controller_done_key (NestedKey): what
            :meth:`controller_transitions` writes under ``"next"``. Default to ``"option_terminated"``
            and ``"option_done"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> builder = OptionTransitionBuilder()
        >>> def frame(obs, refresh, next_obs, reached, reward, done):
        ...     b = torch.tensor
        ...     return TensorDict(observation=b(obs).float(), goal=torch.full((2, 1), 5.0),
        ...         goal_refreshed=b(refresh).unsqueeze(-1), next=TensorDict(observation=b(next_obs).float(),
        ...         goal_reached=b(reached).unsqueeze(-1), reward=b(reward).unsqueeze(-1),
        ...         done=b(done).unsqueeze(-1), terminated=b(done).unsqueeze(-1), batch_size=[2]), batch_size=[2])
        >>> builder.step(frame([[1], [1]], [True, True], [[2], [0]], [False, False], [0.5, 0.0], [False, False])).batch_size
        torch.Size([0])
        >>> options = builder.step(frame([[2], [0]], [False, False], [[3], [1]], [True, False], [1.0, 0.0], [False, False]))
        >>> options["observation"], options["next", "observation"], options["next", "reward"]
        (tensor([[1.]]), tensor([[3.]]), tensor([[1.5000]]))
    """

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        refresh_key: NestedKey = "goal_refreshed",
        reached_key: NestedKey = "goal_reached",
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        truncated_key: NestedKey = "truncated",
        controller_terminated_key: NestedKey = "option_terminated",
        controller_done_key: NestedKey = "option_done",
    ):
        keys = dict(observation_key=observation_key, goal_key=goal_key, refresh_key=refresh_key,
                    reached_key=reached_key, reward_key=reward_key, done_key=done_key,
                    terminated_key=terminated_key, truncated_key=truncated_key,
                    controller_terminated_key=controller_terminated_key, controller_done_key=controller_done_key)
        for name, key in keys.items():
            setattr(self, name, check_key(key, name))
        if len({observation_key, goal_key, refresh_key}) != 3:
            raise ValueError("observation_key, goal_key and refresh_key must differ")
        self.reset()

    def reset(self) -> None:
        """Forget the options in progress (e.g. after the env was reset from outside)."""
        self._start_obs = self._goal = self._sum = self._active = None

    def state_dict(self) -> dict[str, torch.Tensor]:
        if self._active is None:
            return {}
        return {"start_obs": self._start_obs, "goal": self._goal, "sum": self._sum, "active": self._active}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if not state:
            self.reset()
            return
        self._start_obs, self._goal = state["start_obs"].clone(), state["goal"].clone()
        self._sum, self._active = state["sum"].clone(), state["active"].clone()

    def _flag(self, td: TensorDictBase, key: NestedKey, lead: torch.Size) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"OptionTransitionBuilder: the step holds no {key!r} entry")
        return value.reshape(*lead, -1).any(-1)

    def option_end(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[*B]`` bool: the step ends the option (goal reached or env done)."""
        lead = tensordict.batch_size
        return (self._flag(tensordict, ("next", *_tuple(self.reached_key)), lead)
                | self._flag(tensordict, ("next", *_tuple(self.done_key)), lead))

    def controller_transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the controller's episode end under ``"next"`` and returns ``tensordict``.

        ``("next", controller_terminated_key) = goal reached | env terminated`` (no bootstrap from
        there) and ``("next", controller_done_key) = goal reached | env done``.
        """
        lead = tensordict.batch_size
        reached = self._flag(tensordict, ("next", *_tuple(self.reached_key)), lead).unsqueeze(-1)
        terminated = self._flag(tensordict, ("next", *_tuple(self.terminated_key)), lead).unsqueeze(-1)
        done = self._flag(tensordict, ("next", *_tuple(self.done_key)), lead).unsqueeze(-1)
        nxt = tensordict.get("next")
        nxt.set(self.controller_terminated_key, reached | terminated)
        nxt.set(self.controller_done_key, reached | done)
        return tensordict

    def step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Consumes one env step ``[*B]``; returns the meta transitions of the options it ended, ``[K]``."""
        lead = tensordict.batch_size
        obs = tensordict.get(self.observation_key)
        goal = tensordict.get(self.goal_key)
        refresh = self._flag(tensordict, self.refresh_key, lead)
        nxt = tensordict.get("next")
        reward = nxt.get(self.reward_key)
        if self._active is None or self._active.shape != lead:
            self._start_obs = torch.zeros_like(obs)
            self._goal = torch.zeros_like(goal)
            self._sum = torch.zeros_like(reward)
            self._active = torch.zeros(lead, dtype=torch.bool, device=obs.device)
        r = refresh.unsqueeze(-1)
        self._start_obs = torch.where(r, obs, self._start_obs)
        self._goal = torch.where(r, goal.to(self._goal.dtype), self._goal)
        self._sum = torch.where(r, torch.zeros_like(self._sum), self._sum) + reward
        self._active = self._active | refresh
        end = self.option_end(tensordict) & self._active
        done_td = nxt.select(*(k for k in (self.done_key, self.terminated_key, self.truncated_key)
                               if k in nxt.keys(True)))
        out = TensorDict(
            {self.observation_key: self._start_obs[end], self.goal_key: self._goal[end],
             "next": TensorDict({self.observation_key: nxt.get(self.observation_key)[end],
                                 self.reward_key: self._sum[end], self.reached_key: nxt.get(self.reached_key)[end],
                                 **{k: v[end] for k, v in done_td.items(True, True)}},
                                batch_size=[int(end.sum())])},
            batch_size=[int(end.sum())],
        )
        self._active = self._active & ~end
        return out


def _tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
