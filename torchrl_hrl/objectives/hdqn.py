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
  ``N`` steps the controller needed, bootstrapped once:
  ``target = sum f + gamma max_g' Q2(s_{t+N}, g')``.

Both are TorchRL :class:`~torchrl.objectives.DQNLoss` es (with their target networks). The
controller learns from the collected frames as they are (the env's
:class:`~torchrl_hrl.transforms.goal_reached.GoalReached` and
:class:`~torchrl_hrl.transforms.goal_reached.OptionTracker` wrote its reward and episode ends);
:class:`OptionTransitions` lays out the meta-controller's transitions from the frames that end
an option.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import DQNLoss, LossModule

from torchrl_hrl._checks import check_key

__all__ = ["HDQNLoss", "OptionTransitions"]


def _check_gamma(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a discount in [0, 1], got {value!r}")
    return float(value)


def _value_keys(network: TensorDictModuleBase) -> dict[str, NestedKey]:
    """DQNLoss's ``action_value`` / ``value`` keys where the network writes them."""
    names = {"action_value": "action_value", "chosen_action_value": "value"}
    found = {}
    for key in network.out_keys:
        key = unravel_key(key)
        last = key if isinstance(key, str) else key[-1]
        if last in names:
            found[names[last]] = key
    return found


class HDQNLoss(LossModule):
    """The two DQN losses of h-DQN: the controller on steps, the meta-controller on options.

    Args:
        meta_value_network (TensorDictModule): ``Q2(s, g)``; reads the meta-controller's inputs
            and writes ``goal_key`` (its action) and ``"action_value"``. TorchRL 0.14's
            ``QValueActor`` only accepts the action key ``"action"``, so build it as a
            ``TensorDictSequential`` of the network and a :class:`~torchrl.modules.QValueModule`
            writing ``goal_key`` (:func:`torchrl_hrl.modules.make_meta_controller` does).
        controller_value_network (TensorDictModule): ``Q1(s, a; g)``, e.g. a ``QValueActor``;
            reads the observation and the goal and writes the primitive action and
            ``"action_value"``.

    Each level's ``action_value`` and ``value`` keys (TorchRL's ``"action_value"`` and
    ``"chosen_action_value"``) are read from where its network writes them, e.g.
    ``("agents", "action_value")`` for a network of per-agent Q-values.

    Keyword Args:
        gamma (float): the controller's discount per step. Defaults to ``0.99``.
        meta_gamma (float): the meta-controller's discount per option (applied once over an
            option, as in the paper's ``L2``). Defaults to ``0.99``.
        controller_key, meta_controller_key (NestedKey): where the input holds each level's
            batch of transitions. Default to ``"controller"`` and ``"meta_controller"``.
        goal_key (NestedKey): the meta-controller's action. Defaults to ``"goal"``.
        action_key (NestedKey): the controller's action. Defaults to ``"action"``.
        intrinsic_reward_key (NestedKey): the controller's reward, under ``"next"``.
            Defaults to ``"intrinsic_reward"``.
        controller_terminated_key, controller_done_key (NestedKey): the end of the controller's
            episode (goal reached or env terminated / done), under ``"next"``, as
            :class:`~torchrl_hrl.transforms.goal_reached.OptionTracker` writes them. Default to
            ``"option_terminated"`` and ``"option_done"``.
        reward_key, done_key, terminated_key (NestedKey): the meta-controller's reward (the
            extrinsic reward summed over the option) and the env's flags at the option's end,
            under ``"next"`` (:class:`OptionTransitions` lays them out). Default to
            ``"reward"``, ``"done"`` and ``"terminated"``.
        loss_function (str): DQNLoss's ``"l2"`` (the paper's squared TD error), ``"l1"`` or
            ``"smooth_l1"``. Defaults to ``"l2"``.
        double_dqn (bool): DQNLoss's double-DQN targets on both levels. Defaults to ``False``.
        meta_action_space (str): the goal encoding, ``"one-hot"`` (default) or ``"categorical"``.
        controller_action_space (str or TensorSpec, optional): the primitive action's; by
            default read from ``controller_value_network.spec`` (a ``QValueActor``'s).

    The input tensordict holds a batch of transitions per level (either may be missing, e.g.
    before the first option has ended); the output holds ``"loss_controller"`` and/or
    ``"loss_meta_controller"``. ``controller_loss`` and ``meta_loss`` are the two
    :class:`~torchrl.objectives.DQNLoss` modules (for their ``SoftUpdate``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import OneHot
        >>> from torchrl.modules import MLP, QValueActor
        >>> from torchrl_hrl.modules import make_meta_controller
        >>> meta = make_meta_controller(["observation"], 6, 6, num_cells=(8,))  # writes "goal"
        >>> ctrl = QValueActor(MLP(in_features=12, out_features=2, num_cells=[8]),
        ...     in_keys=["observation", "goal"], spec=OneHot(2))
        >>> loss = HDQNLoss(meta, ctrl)
        >>> eye, flag = torch.eye(6), torch.zeros(4, 1, dtype=torch.bool)
        >>> step = TensorDict(observation=eye[:4], goal=eye[2:6], action=torch.eye(2)[[0, 1, 1, 0]],
        ...     next=TensorDict(observation=eye[1:5], goal=eye[2:6], option_terminated=flag,
        ...     intrinsic_reward=torch.ones(4, 1), option_done=flag, batch_size=[4]),
        ...     batch_size=[4])
        >>> option = TensorDict(observation=eye[:4], goal=eye[2:6], next=TensorDict(
        ...     observation=eye[2:6], reward=torch.zeros(4, 1), terminated=flag, done=flag,
        ...     batch_size=[4]), batch_size=[4])
        >>> out = loss(TensorDict(controller=step, meta_controller=option))
        >>> sorted(out.keys())
        ['loss_controller', 'loss_meta_controller']
        >>> loss.set_keys(controller="steps")  # the controller's batch now lives under "steps"
        >>> sorted(loss(TensorDict(steps=step)).keys())
        ['loss_controller']
    """

    @dataclass
    class _AcceptedKeys:
        """The keys of the two levels' data.

        Attributes:
            controller (NestedKey): where the input holds the controller's batch.
                Defaults to ``"controller"``.
            meta_controller (NestedKey): where the input holds the meta-controller's batch.
                Defaults to ``"meta_controller"``.
            goal (NestedKey): the meta-controller's action. Defaults to ``"goal"``.
            action (NestedKey): the controller's action. Defaults to ``"action"``.
            intrinsic_reward (NestedKey): the controller's reward.
                Defaults to ``"intrinsic_reward"``.
            controller_terminated (NestedKey): the controller's termination.
                Defaults to ``"option_terminated"``.
            controller_done (NestedKey): the controller's done flag. Defaults to ``"option_done"``.
            reward (NestedKey): the meta-controller's reward, summed over the option.
                Defaults to ``"reward"``.
            done (NestedKey): the env's done flag at the end of the option. Defaults to ``"done"``.
            terminated (NestedKey): the env's termination at the end of the option.
                Defaults to ``"terminated"``.
        """

        controller: NestedKey = "controller"
        meta_controller: NestedKey = "meta_controller"
        goal: NestedKey = "goal"
        action: NestedKey = "action"
        intrinsic_reward: NestedKey = "intrinsic_reward"
        controller_terminated: NestedKey = "option_terminated"
        controller_done: NestedKey = "option_done"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"

    default_keys = _AcceptedKeys
    out_keys = ["loss_controller", "loss_meta_controller"]

    def __init__(
        self,
        meta_value_network: TensorDictModuleBase,
        controller_value_network: TensorDictModuleBase,
        *,
        gamma: float = 0.99,
        meta_gamma: float = 0.99,
        controller_key: NestedKey = "controller",
        meta_controller_key: NestedKey = "meta_controller",
        goal_key: NestedKey = "goal",
        action_key: NestedKey = "action",
        intrinsic_reward_key: NestedKey = "intrinsic_reward",
        controller_terminated_key: NestedKey = "option_terminated",
        controller_done_key: NestedKey = "option_done",
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        loss_function: str = "l2",
        double_dqn: bool = False,
        meta_action_space: str = "one-hot",
        controller_action_space=None,
    ):
        for name, net in (("meta_value_network", meta_value_network),
                          ("controller_value_network", controller_value_network)):
            if not isinstance(net, TensorDictModuleBase):
                raise TypeError(f"{name} must be a TensorDictModule (e.g. a QValueActor), "
                                f"got {type(net).__name__}")
        given = dict(controller=controller_key, meta_controller=meta_controller_key, goal=goal_key,
                     action=action_key, intrinsic_reward=intrinsic_reward_key,
                     controller_terminated=controller_terminated_key,
                     controller_done=controller_done_key, reward=reward_key, done=done_key,
                     terminated=terminated_key)
        keys = {name: check_key(value, f"{name}_key") for name, value in given.items()}
        if keys["controller"] == keys["meta_controller"]:
            raise ValueError("controller_key and meta_controller_key must differ, got "
                             f"{keys['controller']!r} twice")
        meta_out = [unravel_key(k) for k in meta_value_network.out_keys]
        if keys["goal"] not in meta_out:
            raise ValueError(f"goal_key {keys['goal']!r} is not written by meta_value_network "
                             f"(out_keys {meta_out}); build it with "
                             "make_meta_controller(..., goal_key=goal_key)")
        ctrl_in = [unravel_key(k) for k in controller_value_network.in_keys]
        if keys["goal"] not in ctrl_in:
            raise ValueError(f"controller_value_network must read the goal {keys['goal']!r}, "
                             f"its in_keys are {ctrl_in}")
        if loss_function not in ("l2", "smooth_l1", "l1"):
            raise ValueError("loss_function must be 'l2', 'smooth_l1' or 'l1', "
                             f"got {loss_function!r}")
        super().__init__()
        self.gamma = _check_gamma(gamma, "gamma")
        self.meta_gamma = _check_gamma(meta_gamma, "meta_gamma")
        dqn = dict(loss_function=loss_function, delay_value=True, double_dqn=double_dqn)
        self.meta_loss = DQNLoss(meta_value_network, action_space=meta_action_space, **dqn)
        self.meta_loss.set_keys(**_value_keys(meta_value_network))
        self.meta_loss.make_value_estimator(gamma=self.meta_gamma)
        self.controller_loss = DQNLoss(controller_value_network,
                                       action_space=controller_action_space, **dqn)
        self.controller_loss.set_keys(**_value_keys(controller_value_network))
        self.controller_loss.make_value_estimator(gamma=self.gamma)
        self.set_keys(**keys)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if not hasattr(self, "controller_loss"):
            return
        keys = self.tensor_keys
        self.meta_loss.set_keys(action=keys.goal, reward=keys.reward, done=keys.done,
                                terminated=keys.terminated)
        self.controller_loss.set_keys(action=keys.action, reward=keys.intrinsic_reward,
                                      terminated=keys.controller_terminated,
                                      done=keys.controller_done)

    @property
    def in_keys(self) -> list[NestedKey]:
        """Each level's DQNLoss inputs, under that level's key."""
        levels = ((self.tensor_keys.controller, self.controller_loss),
                  (self.tensor_keys.meta_controller, self.meta_loss))
        return [unravel_key((level, key)) for level, loss in levels for key in loss.in_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        out = {}
        controller = tensordict.get(keys.controller, None)
        if controller is not None:
            out["loss_controller"] = self.controller_loss(controller)["loss"]
        meta = tensordict.get(keys.meta_controller, None)
        if meta is not None:
            out["loss_meta_controller"] = self.meta_loss(meta)["loss"]
        if not out:
            raise KeyError(f"HDQNLoss needs a batch of transitions under {keys.controller!r} "
                           f"and/or {keys.meta_controller!r}; the input holds "
                           f"{list(tensordict.keys())}")
        return TensorDict(out)


class OptionTransitions:
    """Lays out h-DQN's meta-controller transitions from the collected frames that end an option.

    The env's :class:`~torchrl_hrl.transforms.goal_reached.OptionTracker` keeps, in every frame,
    where the option in progress started and the extrinsic reward it has earned; a frame whose
    ``("next", option_done_key)`` is True ends its option. For each such frame (of a batch of any
    shape, e.g. a collector's ``[*B, T]``) this returns one transition, ``[K]``::

        observation_key = ("next", start_key) = s_t,     goal_key = g_t,
        ("next", observation_key) = s_{t+N},
        ("next", reward_key) = ("next", return_key),
        ("next", reached_key), ("next", done_key / terminated_key / truncated_key): at the end.

    It keeps no state: the option's bookkeeping lives in the env, so options that a collector
    batch cuts in two come out whole in the batch that ends them.

    Keyword Args:
        observation_key (NestedKey): the meta-controller's input. Defaults to ``"observation"``.
        goal_key (NestedKey): the goal. Defaults to ``"goal"``.
        start_key, return_key, option_done_key (NestedKey): OptionTracker's outputs under
            ``"next"``. Default to ``"option_start_observation"``, ``"option_return"`` and
            ``"option_done"``.
        reached_key (NestedKey): under ``"next"``, whether the goal was reached. Defaults to
            ``"goal_reached"``.
        reward_key (NestedKey): the reward of the transitions, under ``"next"``.
            Defaults to ``"reward"``.
        done_key, terminated_key, truncated_key (NestedKey): the env's flags under ``"next"``
            (one that the frames lack is left out). Default to TorchRL's names.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> eye, t, f = torch.eye(6), torch.tensor([[True]]), torch.tensor([[False]])
        >>> frames = TensorDict(observation=eye[[2, 3]], goal=eye[[3, 5]], next=TensorDict(
        ...     observation=eye[[3, 4]], option_start_observation=eye[[1, 1]],
        ...     option_return=torch.tensor([[0.5], [0.0]]), option_done=torch.cat([t, f]),
        ...     goal_reached=torch.cat([t, f]), done=torch.cat([f, f]),
        ...     terminated=torch.cat([f, f]), batch_size=[2]), batch_size=[2])
        >>> options = OptionTransitions()(frames)  # frame 0 ended an option from s2 to its goal s4
        >>> options.batch_size, options["observation"].argmax(-1)
        (torch.Size([1]), tensor([1]))
        >>> options["next", "observation"].argmax(-1)
        tensor([3])
        >>> options["next", "reward"]
        tensor([[0.5000]])
    """

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        start_key: NestedKey = "option_start_observation",
        return_key: NestedKey = "option_return",
        option_done_key: NestedKey = "option_done",
        reached_key: NestedKey = "goal_reached",
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        truncated_key: NestedKey = "truncated",
    ):
        keys = dict(observation_key=observation_key, goal_key=goal_key, start_key=start_key,
                    return_key=return_key, option_done_key=option_done_key, reached_key=reached_key,
                    reward_key=reward_key, done_key=done_key, terminated_key=terminated_key,
                    truncated_key=truncated_key)
        for name, key in keys.items():
            setattr(self, name, check_key(key, name))
        if self.observation_key == self.goal_key:
            raise ValueError("observation_key and goal_key must differ, got "
                             f"{self.observation_key!r} twice")

    def __call__(self, frames: TensorDictBase) -> TensorDict:
        flat = frames.reshape(-1)
        nxt = flat.get("next")
        end = self._get(nxt, self.option_done_key).reshape(flat.shape[0], -1).any(-1)
        count = int(end.sum())
        out_next = TensorDict(batch_size=[count], device=flat.device)
        out_next.set(self.observation_key, self._get(nxt, self.observation_key)[end])
        out_next.set(self.reward_key, self._get(nxt, self.return_key)[end])
        for key in (self.reached_key, self.done_key, self.terminated_key, self.truncated_key):
            value = nxt.get(key, None)
            if value is not None:
                out_next.set(key, value[end])
        out = TensorDict(batch_size=[count], device=flat.device)
        out.set(self.observation_key, self._get(nxt, self.start_key)[end])
        out.set(self.goal_key, self._get(flat, self.goal_key)[end])
        out.set("next", out_next)
        return out

    @staticmethod
    def _get(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"OptionTransitions: the frames hold no {key!r} entry (does the env "
                           "carry GoalReached and OptionTracker?)")
        return value
