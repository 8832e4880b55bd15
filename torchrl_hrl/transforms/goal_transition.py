"""HIRO's goal transition ``h(s, g, s') = s + g - s'`` as a TorchRL env transform.

Paper: Nachum, Gu, Lee, Levine, "Data-Efficient Hierarchical Reinforcement Learning"
(NeurIPS 2018), https://arxiv.org/abs/1805.08296, section 3.2.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_hrl._checks import check_goal_dims, check_key

__all__ = ["GoalTransition"]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _reset_mask(tensordict: TensorDictBase, key: NestedKey, like: torch.Tensor) -> torch.Tensor | None:
    """The reset mask that applies to the entry ``key``, broadcastable to ``like``; ``None`` if absent.

    A reset signal ``(*prefix, "_reset")`` covers every entry under ``prefix`` (TorchRL's
    convention), so the deepest one above ``key`` wins; no signal at all means a full reset.
    """
    prefix = _as_tuple(key)[:-1]
    for depth in range(len(prefix), -1, -1):
        node_key = prefix[:depth]
        mask = tensordict.get(unravel_key((*node_key, "_reset")), None)
        if mask is None:
            continue
        node = tensordict.get(unravel_key(node_key)) if node_key else tensordict
        # Reset masks carry a trailing singleton like the done flags ([*B, 1]): reduce
        # them to the node's batch dims, then pad on the right to the entry's rank.
        if mask.ndim > node.batch_dims:
            mask = mask.flatten(node.batch_dims, -1).any(-1)
        return mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim)))
    return None


def _set_spec(target: Composite, key: NestedKey, leaf: TensorSpec, layout: Composite) -> None:
    """``target[key] = leaf``, creating missing parents with the shapes they have in ``layout``.

    A group of per-agent entries has batch ``[*B, n_agents]``; a parent made implicitly by
    ``target[key] = leaf`` would get ``target``'s shape ``[*B]`` instead.
    """
    parts = _as_tuple(key)
    node = target
    for depth, name in enumerate(parts[:-1], start=1):
        if name not in node.keys():
            prefix = unravel_key(parts[:depth])
            like = layout[prefix] if prefix in layout.keys(True) else None
            shape = like.shape if isinstance(like, Composite) else node.shape
            node[name] = Composite(shape=shape, device=node.device)
        node = node[name]
    node[parts[-1]] = leaf




def _observation_leaf(transform: Transform, observation_spec: Composite) -> TensorSpec:
    """The spec of ``transform.observation_key`` in the env's ``observation_spec``.

    A missing key is a ValueError that names the transform and the keys the env has.
    """
    keys = list(observation_spec.keys(True, True))
    if transform.observation_key not in keys:
        raise ValueError(
            f"{type(transform).__name__}: observation_key={transform.observation_key!r} is not in "
            f"the env's observation spec; available keys are {keys}"
        )
    return observation_spec[transform.observation_key]

def _declare_state(
    input_spec: Composite,
    leaves: dict[NestedKey, TensorSpec],
    layout: Composite,
    *,
    replace: bool,
) -> Composite:
    """Declares ``leaves`` as state entries of ``input_spec``, parents shaped as in ``layout``.

    An entry the env reads at step time but that the policy (or the transform itself) writes
    must be in the state spec, so that batched envs forward it to their workers. With
    ``replace=False`` an entry already declared as state or action (by an earlier transform, a
    TensorDictPrimer) is left as it is.
    """
    state_spec = input_spec["full_state_spec"]
    if state_spec is None:
        state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
    declared = set()
    if not replace:
        declared = {*state_spec.keys(True, True), *input_spec["full_action_spec"].keys(True, True)}
    for key, leaf in leaves.items():
        if key not in declared:
            _set_spec(state_spec, key, leaf, layout)
    input_spec["full_state_spec"] = state_spec
    return input_spec

class _GoalConditionedTransform(Transform):
    """Shared plumbing of the transforms that compare ``s + g`` with ``s'`` on ``goal_dims``.

    It validates the arguments, resolves ``goal_dims`` against the observation size once it
    is known (from the parent's spec, or from the data in offline use), and reads the
    ``(s, g, s')`` triple of a transition.
    """

    def __init__(
        self,
        goal_dims: Sequence[int],
        *,
        observation_key: NestedKey,
        goal_key: NestedKey,
        out_keys: Sequence[NestedKey],
    ):
        dims = check_goal_dims(goal_dims)
        observation_key = check_key(observation_key, "observation_key")
        goal_key = check_key(goal_key, "goal_key")
        if observation_key == goal_key:
            raise ValueError(
                f"goal_key and observation_key must differ (both are {goal_key!r}): the goal "
                "would overwrite the observation it is computed from"
            )
        super().__init__(in_keys=[observation_key, goal_key], out_keys=list(out_keys))
        self.observation_key = observation_key
        self.goal_key = goal_key
        # Indices as given (negative allowed) and as resolved for a given observation size.
        self._goal_dims_arg = dims
        self._resolved: tuple[int, list[int]] | None = None

    @property
    def goal_dims(self) -> list[int]:
        """The observation indices the goal lives on (normalised once the observation size is known)."""
        return list(self._resolved[1]) if self._resolved is not None else list(self._goal_dims_arg)

    @property
    def goal_size(self) -> int:
        return len(self._goal_dims_arg)

    def _dims_for(self, obs_dim: int) -> list[int]:
        if self._resolved is None or self._resolved[0] != obs_dim:
            try:
                dims = check_goal_dims(self._goal_dims_arg, obs_dim)
            except ValueError as err:
                raise ValueError(
                    f"{type(self).__name__}: {err} (observation_key={self.observation_key!r})"
                ) from err
            self._resolved = (obs_dim, dims)
        return self._resolved[1]

    def _observation_leaf_spec(self, observation_spec: Composite) -> TensorSpec:
        """The observation's spec in the parent, with ``goal_dims`` checked against its size."""
        spec = _observation_leaf(self, observation_spec)
        if len(spec.shape) == 0:
            raise ValueError(
                f"{type(self).__name__}: the observation {self.observation_key!r} must have a "
                "feature dimension for goal_dims to index, got a scalar spec"
            )
        self._dims_for(spec.shape[-1])
        return spec

    def _goal_dtype(self, obs_dtype: torch.dtype) -> torch.dtype:
        # A goal is a displacement in observation space: keep the observation's float type.
        return obs_dtype if obs_dtype.is_floating_point else torch.get_default_dtype()

    def _read(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """``(s, g, s')`` on the goal dims, or ``None`` when tolerated-missing."""
        goal = tensordict.get(self.goal_key, None)
        if goal is None:
            if self.missing_tolerance:
                return None
            raise KeyError(
                f"{type(self).__name__}: no {self.goal_key!r} entry in the tensordict at step time. "
                "The goal is written by the (high-level) policy before env.step: use a policy that "
                f"writes {self.goal_key!r} (or keep the one carried over from the previous step), "
                "put a GoalTransition in the env, or prime a fixed goal with TensorDictPrimer."
            )
        obs = tensordict.get(self.observation_key)
        next_obs = next_tensordict.get(self.observation_key)
        dims = self._dims_for(obs.shape[-1])
        return obs[..., dims], goal, next_obs[..., dims]

    def _next_of(self, tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict = tensordict.get("next", None)
        if next_tensordict is None:
            raise KeyError(
                f"{type(self).__name__}.forward needs transitions: a ('next', "
                f"{self.observation_key!r}) entry beside {self.observation_key!r} and {self.goal_key!r}"
            )
        return next_tensordict

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    # Subclasses define ``_value(s, g, s')``: what they write under ``self.out_keys[0]``.

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        parts = self._read(tensordict, next_tensordict)
        if parts is not None:
            next_tensordict.set(self.out_keys[0], self._value(*parts))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes ``("next", out_key)`` on a batch of transitions (e.g. a replay-buffer sample).

        Reads ``observation_key``, ``goal_key`` and ``("next", observation_key)``.
        """
        parts = self._read(tensordict, self._next_of(tensordict))
        if parts is not None:
            tensordict.set(unravel_key(("next", self.out_keys[0])), self._value(*parts))
        return tensordict


class GoalTransition(_GoalConditionedTransform):
    """HIRO's fixed goal transition between two high-level decisions.

    In HIRO (`Nachum et al., 2018 <https://arxiv.org/abs/1805.08296>`_) the high-level policy
    emits a *relative* goal ``g_t`` every ``c`` steps: the desired change of the goal dims of
    the state. In between, the goal is carried over by ``h(s_t, g_t, s_{t+1}) = s_t + g_t -
    s_{t+1}`` so that the absolute target ``s + g`` stays put while the agent moves. This
    transform applies ``h`` at every env step; a goal-refreshing policy simply overwrites
    ``goal_key`` at refresh steps and leaves the carried-over value otherwise.

    On ``env.step`` it reads ``s = tensordict[observation_key][..., goal_dims]``, the goal
    ``g = tensordict[goal_key]`` written by the policy, ``s' = ("next", observation_key)``,
    and writes ``("next", goal_key) = s + g - s'``. Because the new goal is exactly the float
    result of ``(s + g) - s'``, ``s' + g'`` equals ``s + g`` up to rounding: at most
    ``eps * (|s| + |g| + |s'|)`` per step and per entry, with ``eps`` the machine epsilon of
    the dtype (1.2e-7 for float32).

    On reset the goal of the envs being reset is set to zeros (the ``"_reset"`` mask is
    honoured; envs not reset keep the goal they had). The zero goal is what a policy sees
    if it does not refresh at the first step of an episode: "stay where you are".

    The goal is declared twice in the specs, as TorchRL does for entries that a policy
    writes and the env carries (``RewardSum``'s episode reward, ``TensorDictPrimer``):

    * in the observation spec, since the env outputs it (at reset and in ``"next"``);
    * in the state spec, since the policy writes it *before* the step and the env reads
      it: batched envs (:class:`~torchrl.envs.ParallelEnv`, :class:`~torchrl.envs.SerialEnv`)
      only send the action and state entries to their workers, so without this a
      policy-written goal would never reach a transform that runs inside the workers.
      It is not put in the action spec: ``env.rand_action`` would then overwrite the
      carried-over goal with noise at every step, and ``env.action_key`` would stop being unique.

    Keys may be nested, and per-agent data works as TorchRL's multi-agent envs lay it out:
    with ``observation_key=("agents", "observation")`` (batch ``[*B, n_agents]``) and
    ``goal_key=("agents", "goal")`` every agent carries its own goal, the goal's specs are
    declared inside the group with the group's shape, and a root ``"_reset"`` zeroes the goals
    of every agent of the envs being reset.

    Args:
        goal_dims (sequence of int): indices into the last dim of the observation that the
            goal lives on; the goal has ``len(goal_dims)`` entries. HIRO uses the position
            dims of the agent. Negative indices count from the end.

    Keyword Args:
        observation_key (NestedKey, optional): the state entry. Defaults to ``"observation"``.
        goal_key (NestedKey, optional): the goal entry (written by the policy at the root,
            by this transform under ``"next"``). Defaults to ``"goal"``.
        goal_spec (TensorSpec, optional): the spec of the goal, e.g. the high-level action
            box as a :class:`~torchrl.data.Bounded`; its last dim must be ``len(goal_dims)``
            and its shape either ``(len(goal_dims),)`` (expanded to the env's batch shape) or
            the full ``(*batch, len(goal_dims))``. Defaults to an
            :class:`~torchrl.data.Unbounded` spec with the observation's dtype and device.
            Note that ``s + g - s'`` can leave a bounded box when the agent moves away from
            its goal; the spec describes what the policy may write.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.transforms import GoalTransition, IntrinsicReward
        >>> env = TransformedEnv(
        ...     PointNavEnv(batch_size=[2], start_noise=0.0),
        ...     Compose(StepCounter(), GoalTransition([0, 1]), IntrinsicReward([0, 1])),
        ... )
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["goal"]
        tensor([[0., 0.],
                [0., 0.]])
        >>> td["goal"] = torch.tensor([[1.0, 0.0], [0.0, -1.0]])  # what a high-level policy writes
        >>> td["action"] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])  # the first point moves 0.5 in x
        >>> td = env.step(td)
        >>> td["next", "goal"]  # s + g - s': the same target, seen from the new position
        tensor([[ 0.5000,  0.0000],
                [ 0.0000, -1.0000]])
        >>> td["next", "intrinsic_reward"]
        tensor([[-0.5000],
                [-1.0000]])

        Offline, e.g. as a replay-buffer transform, :meth:`forward` recomputes
        ``("next", goal_key)`` from a batch of transitions:

        >>> from tensordict import TensorDict
        >>> data = TensorDict(
        ...     observation=torch.tensor([[0.0, 0.0, 9.0]]),
        ...     goal=torch.tensor([[2.0, 1.0]]),
        ...     next=TensorDict(observation=torch.tensor([[0.5, 0.5, 7.0]]), batch_size=[1]),
        ...     batch_size=[1],
        ... )
        >>> GoalTransition([0, 1])(data)["next", "goal"]
        tensor([[1.5000, 0.5000]])
    """

    def __init__(
        self,
        goal_dims: Sequence[int],
        *,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        goal_spec: TensorSpec | None = None,
    ):
        super().__init__(
            goal_dims, observation_key=observation_key, goal_key=goal_key, out_keys=[goal_key]
        )
        if goal_spec is not None:
            if not isinstance(goal_spec, TensorSpec) or isinstance(goal_spec, Composite):
                raise TypeError(
                    "goal_spec must be a leaf TensorSpec (e.g. Bounded or Unbounded), "
                    f"got {type(goal_spec).__name__}"
                )
            if len(goal_spec.shape) == 0 or goal_spec.shape[-1] != self.goal_size:
                raise ValueError(
                    f"goal_spec must have last dim len(goal_dims)={self.goal_size}, "
                    f"got shape {tuple(goal_spec.shape)}"
                )
            if not goal_spec.dtype.is_floating_point:
                raise ValueError(
                    f"goal_spec must have a floating dtype (a goal is a displacement), got {goal_spec.dtype}"
                )
        self.goal_spec = goal_spec

    @staticmethod
    def transition(
        observation: torch.Tensor, goal: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """``h(s, g, s') = s + g - s'`` on tensors already restricted to the goal dims."""
        # (s + g) first: the absolute target is what h keeps fixed, so compute it once and
        # take the new position away from it.
        return observation + goal - next_observation

    # ---------------------------------------------------------------- specs
    def _goal_spec_for(self, observation_spec: Composite) -> TensorSpec:
        obs_spec = self._observation_leaf_spec(observation_spec)
        shape = torch.Size((*obs_spec.shape[:-1], self.goal_size))
        if self.goal_spec is None:
            return Unbounded(
                shape=shape, dtype=self._goal_dtype(obs_spec.dtype), device=obs_spec.device
            )
        spec = self.goal_spec.clone()
        if spec.shape != shape:
            if len(spec.shape) != 1:
                raise ValueError(
                    f"goal_spec has shape {tuple(spec.shape)}, which is neither "
                    f"({self.goal_size},) nor the env's goal shape {tuple(shape)}"
                )
            spec = spec.expand(shape)
        return spec if obs_spec.device is None else spec.to(obs_spec.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # The env outputs the goal: zeros at reset, h(s, g, s') under "next".
        observation_spec[self.goal_key] = self._goal_spec_for(observation_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # The policy writes the goal before the step and the env reads it (see the class
        # docstring).
        observation_spec = self.parent.full_observation_spec
        goal = {self.goal_key: self._goal_spec_for(observation_spec)}
        return _declare_state(input_spec, goal, observation_spec, replace=True)

    # ---------------------------------------------------------------- env hooks
    def _zero_goal(self, tensordict_reset: TensorDictBase) -> torch.Tensor:
        obs = tensordict_reset.get(self.observation_key, None)
        if obs is None:
            # Resets can run before the specs are built: let the spec path raise the
            # clear error about a missing observation_key (or build the zero goal).
            return self._goal_spec_for(self.parent.full_observation_spec).zero()
        self._dims_for(obs.shape[-1])
        dtype = self.goal_spec.dtype if self.goal_spec is not None else self._goal_dtype(obs.dtype)
        return torch.zeros((*obs.shape[:-1], self.goal_size), dtype=dtype, device=obs.device)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        goal = self._zero_goal(tensordict_reset)
        previous = tensordict.get(self.goal_key, None) if tensordict is not None else None
        if previous is not None:
            mask = _reset_mask(tensordict, self.goal_key, goal)
            if mask is not None and not mask.all():
                # Partial reset of a batched env: the others keep their goal.
                goal = torch.where(mask, goal, previous.to(goal.dtype))
        tensordict_reset.set(self.goal_key, goal)
        return tensordict_reset

    def _value(self, obs: torch.Tensor, goal: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return self.transition(obs, goal, next_obs).to(goal.dtype)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(goal_dims={self.goal_dims}, "
            f"observation_key={self.observation_key!r}, goal_key={self.goal_key!r})"
        )
