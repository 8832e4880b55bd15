"""h-DQN's internal critic and options: intrinsic reward 1 and an option's end at its goal.

:class:`GoalReached` is the termination predicate; :class:`OptionTracker` keeps the option in
progress (its start and its extrinsic return) in the env, so that each frame that ends an option
holds the meta-controller's transition.

Paper: Kulkarni, Narasimhan, Saeedi, Tenenbaum, "Hierarchical Deep Reinforcement Learning:
Integrating Temporal Abstraction and Intrinsic Motivation" (NeurIPS 2016),
https://arxiv.org/abs/1604.06057, section 3 ("the internal critic").
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_hrl._checks import check_key
from torchrl_hrl.transforms.goal_transition import (
    _declare_state,
    _observation_leaf,
    _reset_mask,
    _set_spec,
)

__all__ = ["GoalReached", "OptionTracker", "goal_equals"]


def _set_reset_entries(tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase,
                       fresh: dict[NestedKey, torch.Tensor]) -> TensorDictBase:
    """Writes the ``fresh`` values of a reset; on a partial reset the others keep their entries."""
    for key, value in fresh.items():
        previous = tensordict.get(key, None) if tensordict is not None else None
        if previous is not None:
            mask = _reset_mask(tensordict, key, value)
            if mask is not None and not mask.all():
                value = torch.where(mask, value, previous.to(value.dtype))
        tensordict_reset.set(key, value)
    return tensordict_reset


def goal_equals(observation: torch.Tensor, goal: torch.Tensor, atol: float = 0.0) -> torch.Tensor:
    """``|observation - goal| <= atol`` on every entry of the last dim (exact equality for ``atol=0``), ``[*B, 1]``."""
    if atol == 0.0:
        return (observation == goal).all(-1, keepdim=True)
    return ((observation - goal).abs() <= atol).all(-1, keepdim=True)


class GoalReached(Transform):
    """The internal critic of h-DQN: a termination predicate turned into a reward and an option-end flag.

    In h-DQN (`Kulkarni et al., 2016 <https://arxiv.org/abs/1604.06057>`_) the controller is
    rewarded by an internal critic: ``r = 1`` on the step where its current goal is reached and
    ``0`` otherwise, and reaching the goal ends the option (the meta-controller picks the next
    goal). On ``env.step`` this transform reads the goal at the root (written by the policy before
    the step) and the new observation under ``"next"``, and writes

    * ``("next", reached_key)``: ``predicate(("next", observation_key), goal_key)``, bool ``[*B, 1]``;
    * ``("next", reward_key)``: ``reward`` where the goal was reached and ``0`` elsewhere, ``[*B, 1]``.

    The predicate is either a callable ``predicate(next_observation, goal) -> bool tensor``
    (shape ``[*B]`` or ``[*B, 1]``), or, by default, the equality of the observation and the
    goal on every entry of their last dim (:func:`goal_equals`, with tolerance ``atol``): with
    one-hot states and one-hot goals, "the agent is in the goal state".

    Both outputs are observation entries, not rewards or done flags: ``env.reward_key`` stays the
    task (extrinsic) reward and the env does not end when a goal is reached; the controller's
    loss reads them instead (e.g. ``DQNLoss.set_keys(reward="intrinsic_reward")``). After a reset
    both are zero / False (the ``"_reset"`` mask is honoured). The goal is declared in the state
    spec when no earlier transform has done so (as ``goal_spec``, by default the observation's own
    spec), so that batched envs forward a policy-written goal to their workers; on a replay-buffer
    sample, :meth:`forward` writes the same two entries.

    Args:
        predicate (callable, optional): ``(next_observation, goal) -> bool``. Defaults to the
            equality of the two (see ``atol``).

    Keyword Args:
        observation_key (NestedKey, optional): read under ``"next"``. Defaults to ``"observation"``.
        goal_key (NestedKey, optional): read at the root. Defaults to ``"goal"``.
        reward_key (NestedKey, optional): the intrinsic reward, written under ``"next"``.
            Defaults to ``"intrinsic_reward"``.
        reached_key (NestedKey, optional): the termination flag, written under ``"next"``.
            Defaults to ``"goal_reached"``.
        reward (float, optional): the reward for reaching the goal. Defaults to ``1.0``.
        atol (float, optional): tolerance of the default equality predicate. Defaults to ``0.0``.
        goal_spec (TensorSpec, optional): the goal's spec in the state (and observation) spec,
            e.g. a :class:`~torchrl.data.Bounded` box. Defaults to an :class:`~torchrl.data.Unbounded`
            float spec of the observation's shape (a one-hot goal is a float vector, and the zero goal
            of a reset is not a valid one-hot).
        carry_goal (bool, optional): also output the goal: zeros after a reset ("no goal yet",
            which the equality predicate never matches for one-hot states) and
            ``("next", goal_key) = goal`` after a step, so that ``step_mdp`` carries it to the next
            step until the policy overwrites it. Set it to ``False`` when another transform (a
            goal transition) already outputs the goal. Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
        >>> env = TransformedEnv(StochasticDecisionEnv(batch_size=[2]), GoalReached())
        >>> check_env_specs(env)
        >>> env.reward_key  # still the extrinsic reward
        'reward'
        >>> td = env.reset()
        >>> td["goal"] = torch.eye(6)[[0, 5]]  # goals s1 and s6
        >>> td["action"] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # both go left, to s1
        >>> out = env.step(td)["next"]
        >>> out["goal_reached"].squeeze(-1), out["intrinsic_reward"].squeeze(-1)
        (tensor([ True, False]), tensor([1., 0.]))

        Any predicate, here "within 0.5 of the goal", also offline on a batch of transitions:

        >>> from tensordict import TensorDict
        >>> near = GoalReached(lambda obs, goal: (obs - goal).norm(dim=-1) < 0.5)
        >>> data = TensorDict(goal=torch.tensor([[1.0, 1.0], [3.0, 0.0]]),
        ...     next=TensorDict(observation=torch.tensor([[1.0, 1.2], [0.0, 0.0]]), batch_size=[2]),
        ...     batch_size=[2])
        >>> near(data)["next", "intrinsic_reward"].squeeze(-1)
        tensor([1., 0.])
    """

    def __init__(
        self,
        predicate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        reward_key: NestedKey = "intrinsic_reward",
        reached_key: NestedKey = "goal_reached",
        reward: float = 1.0,
        atol: float = 0.0,
        goal_spec: TensorSpec | None = None,
        carry_goal: bool = True,
    ):
        if predicate is not None and not callable(predicate):
            raise TypeError(f"predicate must be a callable (next_observation, goal) -> bool tensor or None, "
                            f"got {type(predicate).__name__}")
        keys = {
            "observation_key": check_key(observation_key, "observation_key"),
            "goal_key": check_key(goal_key, "goal_key"),
            "reward_key": check_key(reward_key, "reward_key"),
            "reached_key": check_key(reached_key, "reached_key"),
        }
        if len(set(keys.values())) != len(keys):
            raise ValueError(f"observation_key, goal_key, reward_key and reached_key must differ, got {keys}")
        for name, value in (("reward", reward), ("atol", atol)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite float, got {value!r}")
        if atol < 0:
            raise ValueError(f"atol must be >= 0, got {atol!r}")
        if goal_spec is not None and (not isinstance(goal_spec, TensorSpec) or isinstance(goal_spec, Composite)):
            raise TypeError(f"goal_spec must be a leaf TensorSpec, got {type(goal_spec).__name__}")
        out_keys = [keys["reward_key"], keys["reached_key"]]
        super().__init__(
            in_keys=[keys["observation_key"], keys["goal_key"]],
            out_keys=[*out_keys, keys["goal_key"]] if carry_goal else out_keys,
        )
        self.observation_key = keys["observation_key"]
        self.goal_key = keys["goal_key"]
        self.reward_key = keys["reward_key"]
        self.reached_key = keys["reached_key"]
        self.predicate = predicate
        self.reward = float(reward)
        self.atol = float(atol)
        self.goal_spec = goal_spec
        self.carry_goal = bool(carry_goal)

    # ---------------------------------------------------------------- the predicate
    def reached(self, next_observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The termination predicate as a bool tensor of shape ``[*B, 1]``."""
        if self.predicate is None:
            if next_observation.shape != goal.shape:
                raise ValueError(
                    f"GoalReached: the goal {self.goal_key!r} has shape {tuple(goal.shape)} but the "
                    f"observation {self.observation_key!r} has shape {tuple(next_observation.shape)}; "
                    "the default equality predicate needs them equal (or pass a predicate)"
                )
            return goal_equals(next_observation, goal.to(next_observation.dtype), self.atol)
        out = torch.as_tensor(self.predicate(next_observation, goal))
        lead = next_observation.shape[:-1]
        if out.shape == lead:
            out = out.unsqueeze(-1)
        if out.shape != (*lead, 1):
            raise ValueError(
                f"GoalReached: the predicate returned shape {tuple(out.shape)}, expected {tuple(lead)} "
                f"or {(*lead, 1)} (one flag per batch element)"
            )
        return out.bool()

    def _write(self, next_tensordict: TensorDictBase, goal: torch.Tensor) -> TensorDictBase:
        next_obs = next_tensordict.get(self.observation_key)
        flag = self.reached(next_obs, goal)
        dtype = next_obs.dtype if next_obs.dtype.is_floating_point else torch.get_default_dtype()
        next_tensordict.set(self.reached_key, flag)
        next_tensordict.set(self.reward_key, flag.to(dtype) * self.reward)
        if self.carry_goal:
            next_tensordict.set(self.goal_key, goal)
        return next_tensordict

    def _goal(self, tensordict: TensorDictBase) -> torch.Tensor:
        goal = tensordict.get(self.goal_key, None)
        if goal is None:
            raise KeyError(
                f"GoalReached: no {self.goal_key!r} entry in the tensordict at step time; the "
                f"(meta-controller) policy must write {self.goal_key!r} before env.step"
            )
        return goal

    # ---------------------------------------------------------------- env hooks
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict, self._goal(tensordict))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``("next", reward_key)`` and ``("next", reached_key)`` on a batch of transitions.

        Reads ``goal_key`` and ``("next", observation_key)``.
        """
        next_tensordict = tensordict.get("next", None)
        if next_tensordict is None:
            raise KeyError(f"GoalReached.forward needs transitions: a ('next', {self.observation_key!r}) entry")
        self._write(next_tensordict, self._goal(tensordict))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get(self.observation_key)
        dtype = obs.dtype if obs.dtype.is_floating_point else torch.get_default_dtype()
        fresh = {
            self.reached_key: torch.zeros((*obs.shape[:-1], 1), dtype=torch.bool, device=obs.device),
            self.reward_key: torch.zeros((*obs.shape[:-1], 1), dtype=dtype, device=obs.device),
        }
        if self.carry_goal:
            fresh[self.goal_key] = self._goal_spec_for(self.parent.full_observation_spec).zero()
        return _set_reset_entries(tensordict, tensordict_reset, fresh)

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    # ---------------------------------------------------------------- specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        if parent is not None:
            taken = set(parent.reward_keys) | set(parent.done_keys)
            clash = [k for k in (self.reward_key, self.reached_key) if k in taken]
            if clash:
                raise ValueError(
                    f"GoalReached: {clash} are reward or done keys of the env {sorted(map(str, taken))}; "
                    "the task reward and done flags must stay untouched, pick other keys"
                )
        obs_spec = _observation_leaf(self, observation_spec)
        lead = obs_spec.shape[:-1]
        dtype = obs_spec.dtype if obs_spec.dtype.is_floating_point else torch.get_default_dtype()
        observation_spec[self.reward_key] = Unbounded(shape=(*lead, 1), dtype=dtype, device=obs_spec.device)
        observation_spec[self.reached_key] = Categorical(2, shape=(*lead, 1), dtype=torch.bool,
                                                         device=obs_spec.device)
        if self.carry_goal:
            observation_spec[self.goal_key] = self._goal_spec_for(observation_spec)
        return observation_spec

    def _goal_spec_for(self, observation_spec: Composite) -> TensorSpec:
        obs_spec = _observation_leaf(self, observation_spec)
        if self.goal_spec is None:
            dtype = obs_spec.dtype if obs_spec.dtype.is_floating_point else torch.get_default_dtype()
            return Unbounded(shape=obs_spec.shape, dtype=dtype, device=obs_spec.device)
        spec = self.goal_spec.clone()
        if spec.shape[: len(obs_spec.shape) - 1] != obs_spec.shape[:-1]:
            spec = spec.expand(*obs_spec.shape[:-1], *spec.shape)
        return spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        declared = set(state_spec.keys(True, True)) | set(input_spec["full_action_spec"].keys(True, True))
        if self.goal_key not in declared:
            observation_spec = self.parent.full_observation_spec
            _set_spec(state_spec, self.goal_key, self._goal_spec_for(observation_spec), observation_spec)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def __repr__(self) -> str:
        pred = "equality" if self.predicate is None else getattr(self.predicate, "__name__", repr(self.predicate))
        return (f"{type(self).__name__}(predicate={pred}, observation_key={self.observation_key!r}, "
                f"goal_key={self.goal_key!r}, reward_key={self.reward_key!r}, reached_key={self.reached_key!r})")


class OptionTracker(Transform):
    """Keeps h-DQN's option in progress in the env: where it started and the reward it earned.

    An option starts at a step whose ``refresh_key`` is True (the meta-controller chose a new goal
    there: :class:`~torchrl_hrl.modules.MetaControllerStep` writes the flag) and ends at the first
    step whose ``("next", reached_key)`` (:class:`GoalReached`, which must come earlier in the
    transforms) or ``("next", done_key)`` is True. On every step this transform writes under
    ``"next"``:

    * ``start_key``: the observation the option started from, ``s_t``;
    * ``return_key``: the extrinsic reward summed over the option up to this step included,
      ``sum_{t'=t}^{t+N} f_{t'}``;
    * ``option_terminated_key`` (goal reached or env terminated) and ``option_done_key`` (goal
      reached or env done): the end of the controller's episode, read by its loss;
    * ``refresh_key`` = False: the goal that ``step_mdp`` carries to the next step was not chosen
      there (the policy sets it where it chooses one).

    A frame whose ``("next", option_done_key)`` is True therefore holds the whole
    meta-controller transition of the option it ends, ``(("next", start_key), goal,
    ("next", return_key), ("next", observation_key))``
    (:class:`~torchrl_hrl.objectives.hdqn.OptionTransitions` lays it out). The start and the
    running return are carried from step to step by ``step_mdp`` and declared in the state spec,
    as :class:`~torchrl.envs.RewardSum` does with its episode reward, so batched envs forward them
    to their workers; a reset sets them to the reset observation and zero, through the reset mask.

    Per-agent data works as TorchRL's multi-agent envs lay it out: with a group observation
    (``[*B, n_agents, d]``) every agent has its own option; flags and rewards of the shared root
    (``[*B, 1]``) are broadcast to the agents.

    Keyword Args:
        observation_key (NestedKey): the meta-controller's input. Defaults to ``"observation"``.
        refresh_key (NestedKey): True where the policy chose a new goal. Defaults to
            ``"goal_refreshed"``.
        reached_key (NestedKey): under ``"next"``, True where the goal was reached. Defaults to
            ``"goal_reached"``.
        reward_key (NestedKey, optional): the extrinsic reward under ``"next"``. Defaults to the
            env's ``reward_key``.
        done_key / terminated_key (NestedKey): the env's flags under ``"next"``. Default to
            ``"done"`` and ``"terminated"``.
        start_key, return_key, option_terminated_key, option_done_key (NestedKey): the outputs.
            Default to ``"option_start_observation"``, ``"option_return"``,
            ``"option_terminated"`` and ``"option_done"``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs, step_mdp
        >>> from torchrl_hrl.envs.stochastic_decision import StochasticDecisionEnv
        >>> env = TransformedEnv(StochasticDecisionEnv(batch_size=[2], start=4),
        ...                      Compose(GoalReached(), OptionTracker()))
        >>> check_env_specs(env)
        >>> td = env.reset()  # both chains in s4
        >>> td["goal"] = torch.eye(6)[[1, 0]]  # goals s2 and s1, chosen now:
        >>> td["goal_refreshed"] = torch.ones(2, 1, dtype=torch.bool)
        >>> td["action"] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # "left", always
        >>> td = step_mdp(env.step(td), exclude_action=False)  # s3; goal_refreshed is False now
        >>> td = step_mdp(env.step(td), exclude_action=False)  # s2: chain 0 reached its goal
        >>> td["option_start_observation"].argmax(-1), td["option_done"].squeeze(-1)
        (tensor([3, 3]), tensor([ True, False]))
        >>> out = env.step(td)["next"]  # s1: the env is done, s1 pays 0.01
        >>> out["option_return"].squeeze(-1), out["option_done"].squeeze(-1)
        (tensor([0.0100, 0.0100]), tensor([True, True]))
    """

    def __init__(
        self,
        *,
        observation_key: NestedKey = "observation",
        refresh_key: NestedKey = "goal_refreshed",
        reached_key: NestedKey = "goal_reached",
        reward_key: NestedKey | None = None,
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        start_key: NestedKey = "option_start_observation",
        return_key: NestedKey = "option_return",
        option_terminated_key: NestedKey = "option_terminated",
        option_done_key: NestedKey = "option_done",
    ):
        given = dict(observation_key=observation_key, refresh_key=refresh_key,
                     reached_key=reached_key, done_key=done_key, terminated_key=terminated_key,
                     start_key=start_key, return_key=return_key,
                     option_terminated_key=option_terminated_key, option_done_key=option_done_key)
        keys = {name: check_key(value, name) for name, value in given.items()}
        self._given_reward_key = None if reward_key is None else check_key(reward_key, "reward_key")
        outputs = [keys[k] for k in ("start_key", "return_key", "option_terminated_key",
                                     "option_done_key")]
        inputs = [keys[k] for k in ("observation_key", "refresh_key", "reached_key", "done_key",
                                    "terminated_key")]
        if len(set(outputs)) != len(outputs) or set(outputs) & {*inputs, self._given_reward_key}:
            raise ValueError(f"OptionTracker: the output keys {outputs} must differ from each "
                             f"other and from the inputs {inputs + [self._given_reward_key]}")
        super().__init__(in_keys=inputs, out_keys=[*outputs, keys["refresh_key"]])
        for name, key in keys.items():
            setattr(self, name, key)

    @property
    def reward_key(self) -> NestedKey:
        """The extrinsic reward: the one given, else the env's ``reward_key``."""
        if self._given_reward_key is not None:
            return self._given_reward_key
        return self.parent.reward_key if self.parent is not None else "reward"

    # ---------------------------------------------------------------- env hooks
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        lead = obs.shape[:-1]
        refresh = _to_lead(self._entry(tensordict, self.refresh_key), lead, self.refresh_key).bool()
        start = self._entry(tensordict, self.start_key)
        earned = self._entry(tensordict, self.return_key)
        nxt = {key: _to_lead(next_tensordict.get(key), lead, key)
               for key in (self.reward_key, self.reached_key, self.done_key, self.terminated_key)}
        reached = nxt[self.reached_key]
        earned = torch.where(refresh, torch.zeros_like(earned), earned) + nxt[self.reward_key]
        next_tensordict.set(self.start_key, torch.where(refresh, obs, start))
        next_tensordict.set(self.return_key, earned)
        next_tensordict.set(self.option_terminated_key, reached | nxt[self.terminated_key])
        next_tensordict.set(self.option_done_key, reached | nxt[self.done_key])
        next_tensordict.set(self.refresh_key, torch.zeros_like(refresh))
        return next_tensordict

    def _entry(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            what = ("the policy must write it before env.step (MetaControllerStep does)"
                    if key == self.refresh_key
                    else "it is carried from the reset: reset the env first")
            raise KeyError(f"OptionTracker: no {key!r} entry at step time; {what}")
        return value

    def _reset(self, tensordict: TensorDictBase,
               tensordict_reset: TensorDictBase) -> TensorDictBase:
        obs = tensordict_reset.get(self.observation_key)
        flag = torch.zeros((*obs.shape[:-1], 1), dtype=torch.bool, device=obs.device)
        dtype = self.parent.full_reward_spec[self.reward_key].dtype
        fresh = {self.start_key: obs,
                 self.return_key: torch.zeros(flag.shape, dtype=dtype, device=obs.device),
                 self.option_terminated_key: flag, self.option_done_key: flag,
                 self.refresh_key: flag}
        return _set_reset_entries(tensordict, tensordict_reset, fresh)

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "OptionTracker carries the option in progress from step to step: it runs inside an env "
            "(TransformedEnv, a collector's env), not on stored transitions"
        )

    # ---------------------------------------------------------------- specs
    def _leaves(self, observation_spec: Composite) -> dict[NestedKey, TensorSpec]:
        """The specs of the outputs, from the observation and reward specs they derive from."""
        keys = list(observation_spec.keys(True, True))
        for name in ("observation_key", "reached_key"):
            if getattr(self, name) not in keys:
                hint = "; put GoalReached before OptionTracker" if name == "reached_key" else ""
                raise ValueError(f"OptionTracker: {name}={getattr(self, name)!r} is not in the "
                                 f"env's observation spec{hint}; available keys are {keys}")
        reward_specs = self.parent.full_reward_spec
        if self.reward_key not in reward_specs.keys(True, True):
            raise ValueError(f"OptionTracker: reward_key={self.reward_key!r} is not a reward of "
                             f"the env; its rewards are {list(reward_specs.keys(True, True))}")
        obs_spec = observation_spec[self.observation_key]
        shape, device = (*obs_spec.shape[:-1], 1), obs_spec.device
        flag = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        dtype = reward_specs[self.reward_key].dtype
        return {self.start_key: obs_spec.clone(),
                self.return_key: Unbounded(shape=shape, dtype=dtype, device=device),
                self.option_terminated_key: flag, self.option_done_key: flag.clone(),
                self.refresh_key: flag.clone()}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, leaf in self._leaves(observation_spec).items():
            _set_spec(observation_spec, key, leaf, observation_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        observation_spec = self.parent.full_observation_spec
        leaves = self._leaves(observation_spec)
        carried = {key: leaves[key] for key in (self.start_key, self.return_key, self.refresh_key)}
        return _declare_state(input_spec, carried, observation_spec, replace=False)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(observation_key={self.observation_key!r}, "
                f"refresh_key={self.refresh_key!r}, reached_key={self.reached_key!r}, "
                f"start_key={self.start_key!r}, return_key={self.return_key!r})")


def _to_lead(value: torch.Tensor, lead: torch.Size, key: NestedKey) -> torch.Tensor:
    """A ``[*P, 1]`` flag or reward as ``[*lead, 1]``, ``P`` a leading part of ``lead``: a root
    entry (shared done flags, an episode start) next to per-agent ones."""
    prefix = value.shape[:-1]
    if value.shape[-1:] != (1,) or tuple(lead[: len(prefix)]) != tuple(prefix):
        raise ValueError(f"{key!r} has shape {tuple(value.shape)}; expected [*B, 1] with [*B] a "
                         f"leading part of the batch {tuple(lead)}")
    return value.reshape(*prefix, *([1] * (len(lead) - len(prefix))), 1).expand(*lead, 1)
