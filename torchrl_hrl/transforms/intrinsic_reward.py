"""HIRO's low-level intrinsic reward ``r = -||s + g - s'||_2`` as a TorchRL env transform.

Paper: Nachum, Gu, Lee, Levine, "Data-Efficient Hierarchical Reinforcement Learning"
(NeurIPS 2018), https://arxiv.org/abs/1805.08296, section 3.2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded

from torchrl_hrl._checks import check_key
from torchrl_hrl.transforms.goal_transition import (
    GoalTransition,
    _as_tuple,
    _declare_state,
    _GoalConditionedTransform,
)

__all__ = ["IntrinsicReward"]


class IntrinsicReward(_GoalConditionedTransform):
    """HIRO's goal-reaching reward for the low-level policy.

    `Nachum et al. (2018) <https://arxiv.org/abs/1805.08296>`_ reward the low level for
    landing where the relative goal points: ``r(s_t, g_t, a_t, s_{t+1}) = -||s_t + g_t -
    s_{t+1}||_2`` over the goal dims. On ``env.step`` this transform reads ``s`` and ``g``
    at time ``t`` (after the policy wrote the goal) and ``s'`` from ``"next"``, and writes
    ``("next", out_key) = -scale * ||s + g - s'||_2`` with shape ``[*B, 1]``.

    ``s + g - s'`` is computed exactly as :class:`GoalTransition` computes the next goal,
    so the reward is ``-scale * ||("next", goal_key)||`` to the bit when both transforms
    are in the env, and it is ``0`` exactly when ``s'`` equals the float sum ``s + g`` on the
    goal dims, negative otherwise.

    The env's own ``"reward"`` is left untouched, so the same collected frames carry the
    task reward for the high level and the intrinsic reward for the low level. The new
    entry is registered in the observation spec, *not* the reward spec: ``env.reward_key``
    stays unique and losses and value estimators keep reading the task reward unless told
    otherwise (point their ``reward`` key at ``out_key``, e.g.
    ``TD3Loss.set_keys(reward="intrinsic_reward")``). It is zero after a reset.

    The goal must be at the root of the tensordict at step time. With
    :class:`GoalTransition` in the same env it is always there (zeros after a reset, then
    carried over); otherwise the policy must write it, or a
    :class:`~torchrl.envs.TensorDictPrimer` can provide a fixed one. The goal is declared in
    the state spec when no earlier transform has done so, so that batched envs forward a
    policy-written goal to their workers.

    Args:
        goal_dims (sequence of int): indices into the last dim of the observation that the
            goal lives on (as in :class:`GoalTransition`).

    Keyword Args:
        scale (float, optional): a positive factor on the distance. Defaults to ``1.0``.
        observation_key (NestedKey, optional): the state entry. Defaults to ``"observation"``.
        goal_key (NestedKey, optional): the goal entry. Defaults to ``"goal"``.
        out_key (NestedKey, optional): where the reward is written (under ``"next"``).
            Defaults to ``"intrinsic_reward"`` beside ``observation_key`` (``(group,
            "intrinsic_reward")`` for per-agent observations ``(group, "observation")``); it may
            not be one of the env's reward or done keys.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, StepCounter, TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.transforms import GoalTransition, IntrinsicReward
        >>> env = TransformedEnv(
        ...     PointNavEnv(batch_size=[2], start_noise=0.0),
        ...     Compose(StepCounter(), GoalTransition([0, 1]), IntrinsicReward([0, 1], scale=2.0)),
        ... )
        >>> check_env_specs(env)
        >>> env.reward_key  # still the task reward alone
        'reward'
        >>> td = env.reset()
        >>> td["goal"] = torch.tensor([[0.5, 0.0], [3.0, 4.0]])
        >>> td["action"] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
        >>> td = env.step(td)
        >>> td["next", "intrinsic_reward"]  # the first point reached its goal, the second did not move
        tensor([[  0.],
                [-10.]])

        Offline, :meth:`forward` writes ``("next", out_key)`` on a batch of transitions:

        >>> from tensordict import TensorDict
        >>> data = TensorDict(
        ...     observation=torch.tensor([[0.0, 0.0]]),
        ...     goal=torch.tensor([[3.0, 4.0]]),
        ...     next=TensorDict(observation=torch.tensor([[0.0, 0.0]]), batch_size=[1]),
        ...     batch_size=[1],
        ... )
        >>> IntrinsicReward([0, 1])(data)["next", "intrinsic_reward"]
        tensor([[-5.]])
    """

    def __init__(
        self,
        goal_dims: Sequence[int],
        *,
        scale: float = 1.0,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        out_key: NestedKey | None = None,
    ):
        if out_key is None:
            # Beside the observation: per-agent observations get per-agent rewards in their group.
            out_key = unravel_key((*_as_tuple(check_key(observation_key, "observation_key"))[:-1],
                                   "intrinsic_reward"))
        out_key = check_key(out_key, "out_key")
        super().__init__(
            goal_dims, observation_key=observation_key, goal_key=goal_key, out_keys=[out_key]
        )
        if out_key in (self.observation_key, self.goal_key):
            raise ValueError(
                f"out_key={out_key!r} must differ from observation_key and goal_key"
            )
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise ValueError(f"scale must be a positive finite float, got {scale!r}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite float, got {scale!r}")
        self.scale = float(scale)
        self.out_key = out_key

    def reward(
        self, observation: torch.Tensor, goal: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor:
        """``-scale * ||s + g - s'||_2`` (shape ``[*B, 1]``) on tensors restricted to the goal dims."""
        # The same expression as the goal transition, so r == -scale * ||next goal||.
        residual = GoalTransition.transition(observation, goal, next_observation).to(goal.dtype)
        # 0 - x rather than -x: the same value, but +0.0 (not -0.0) when the goal is reached.
        return 0.0 - self.scale * torch.linalg.vector_norm(residual, dim=-1, keepdim=True)

    # ---------------------------------------------------------------- specs
    def _reward_spec_for(self, observation_spec: Composite) -> Unbounded:
        obs_spec = self._observation_leaf_spec(observation_spec)
        return Unbounded(
            shape=(*obs_spec.shape[:-1], 1),
            dtype=self._goal_dtype(obs_spec.dtype),
            device=obs_spec.device,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        if parent is not None:
            taken = set(parent.reward_keys) | set(parent.done_keys)
            if self.out_key in taken:
                raise ValueError(
                    f"IntrinsicReward: out_key={self.out_key!r} is one of the env's reward or done "
                    f"keys {sorted(map(str, taken))}; the task reward must stay untouched, pick another key"
                )
        # An observation entry rather than a reward: env.reward_key stays the task reward.
        observation_spec[self.out_key] = self._reward_spec_for(observation_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # The goal is read at step time; declare it as a state entry unless an earlier
        # transform (GoalTransition, a TensorDictPrimer) already did, so that batched envs
        # forward a policy-written goal to their workers.
        observation_spec = self.parent.full_observation_spec
        obs_spec = self._observation_leaf_spec(observation_spec)
        goal_spec = Unbounded(
            shape=(*obs_spec.shape[:-1], self.goal_size),
            dtype=self._goal_dtype(obs_spec.dtype),
            device=obs_spec.device,
        )
        return _declare_state(input_spec, {self.goal_key: goal_spec}, observation_spec,
                              replace=False)

    # ---------------------------------------------------------------- env hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # No reward before the first step; zeros keep the reset data matching the spec.
        obs = tensordict_reset.get(self.observation_key, None)
        if obs is None:
            # Resets can run before the specs are built: the spec path raises the clear error.
            zero = self._reward_spec_for(self.parent.full_observation_spec).zero()
        else:
            self._dims_for(obs.shape[-1])
            zero = torch.zeros(
                (*obs.shape[:-1], 1), dtype=self._goal_dtype(obs.dtype), device=obs.device
            )
        tensordict_reset.set(self.out_key, zero)
        return tensordict_reset

    def _value(self, obs: torch.Tensor, goal: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return self.reward(obs, goal, next_obs)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(goal_dims={self.goal_dims}, scale={self.scale}, "
            f"observation_key={self.observation_key!r}, goal_key={self.goal_key!r}, "
            f"out_key={self.out_key!r})"
        )
