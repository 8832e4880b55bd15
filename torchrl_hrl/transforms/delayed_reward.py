"""Delayed rewards: the reward is summed and paid every ``k`` steps and at the episode's end.

The delayed MuJoCo tasks of Guo, Oh, Singh, Lee, "Generative Adversarial Self-Imitation Learning"
(2018), https://arxiv.org/abs/1812.00950 (after Oh et al.'s self-imitation learning): the agent sees
``0`` except every ``k = 20`` steps, when it receives what it earned since the last payment.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.transforms.goal_transition import _set_spec

__all__ = ["DelayedReward"]


class DelayedReward(Transform):
    """Accumulates ``("next", reward_key)`` and releases the sum every ``delay`` steps and when done.

    At step ``t`` of an episode (counted from 1 after each reset) the reward written is
    ``sum of the raw rewards since the last release`` if ``t % delay == 0`` or the step is done
    (terminated *or* truncated), and ``0`` otherwise. Each episode's total reward is kept exactly
    (up to float summation order): what is accumulated is always paid out at the episode's end.

    The running sum and the step counter live in the tensordict (``accumulator_key`` and
    ``counter_key``, declared in the state and observation specs like :class:`~torchrl.envs.RewardSum`),
    so the transform works on batched envs with partial resets, SerialEnv and ParallelEnv; a
    reset clears them for the reset entries only. Put time-limit transforms such as
    :class:`~torchrl.envs.StepCounter` (``max_steps``) *before* this one so that it sees their
    truncation. A collector batch that ends inside an episode releases nothing: the sum carries
    over to the next batch.

    Args:
        delay (int, optional): ``k``, the release period in steps. Defaults to ``20``.

    Keyword Args:
        reward_key (NestedKey, optional): the reward under ``"next"``. Defaults to ``"reward"``.
        done_key (NestedKey, optional): the done flag under ``"next"``. Defaults to ``"done"``.
        accumulator_key (NestedKey, optional): the running sum. Defaults to ``"delayed_reward_sum"``.
        counter_key (NestedKey, optional): steps since the episode's start.
            Defaults to ``"delayed_reward_step"``.
        original_key (NestedKey, optional): if given, the undelayed reward is also written under
            ``"next"`` (registered in the observation spec). Defaults to ``None``.
        reset_key (NestedKey, optional): the reset mask to honour. Defaults to the env's reset key.

    Examples:
        >>> import torch
        >>> from torchrl.envs import StepCounter, TransformedEnv, Compose
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> env = TransformedEnv(PointNavEnv(batch_size=[2], max_steps=7),
        ...     DelayedReward(3, original_key="undelayed_reward"))
        >>> check_env_specs(env)
        >>> td = env.rollout(7, break_when_any_done=False)
        >>> (td["next", "reward"][0, :, 0] != 0).tolist()  # paid at steps 3, 6 and at the end (7)
        [False, False, True, False, False, True, True]
        >>> bool(torch.allclose(td["next", "reward"].sum(1), td["next", "undelayed_reward"].sum(1)))
        True
    """

    def __init__(
        self,
        delay: int = 20,
        *,
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        accumulator_key: NestedKey = "delayed_reward_sum",
        counter_key: NestedKey = "delayed_reward_step",
        original_key: NestedKey | None = None,
        reset_key: NestedKey | None = None,
    ):
        self.delay = check_positive_int(delay, "delay")
        self.reward_key = check_key(reward_key, "reward_key")
        self.done_key = check_key(done_key, "done_key")
        self.accumulator_key = check_key(accumulator_key, "accumulator_key")
        self.counter_key = check_key(counter_key, "counter_key")
        self.original_key = None if original_key is None else check_key(original_key, "original_key")
        self._reset_key = None if reset_key is None else check_key(reset_key, "reset_key")
        new = [self.accumulator_key, self.counter_key] + ([self.original_key] if self.original_key else [])
        if len(set(new)) != len(new) or self.reward_key in new or self.done_key in new:
            raise ValueError(
                f"accumulator_key, counter_key and original_key must differ from each other and from "
                f"reward_key / done_key, got {new} with reward_key={self.reward_key!r}, done_key={self.done_key!r}"
            )
        super().__init__(in_keys=[self.reward_key], out_keys=[self.reward_key])

    # ---------------------------------------------------------------- helpers
    @property
    def reset_key(self) -> NestedKey:
        if self._reset_key is not None:
            return self._reset_key
        parent = self.parent
        keys = list(parent.reset_keys) if parent is not None else ["_reset"]
        prefix = self.reward_key[:-1] if isinstance(self.reward_key, tuple) else ()
        for key in keys:  # the reset entry next to the reward (per-group resets), else the first
            if isinstance(key, tuple) and key[:-1] == prefix:
                return key
        return keys[0] if keys else "_reset"

    @staticmethod
    def _like(mask: torch.Tensor, target: torch.Tensor, batch_dims: int) -> torch.Tensor:
        """A boolean mask broadcast to ``target``'s shape (root flags for per-group rewards too)."""
        if mask.shape == target.shape:
            return mask
        if mask.ndim > batch_dims:  # e.g. [*B, 1] -> [*B]
            mask = mask.reshape(*mask.shape[:batch_dims], -1).any(-1)
        return mask.reshape(*mask.shape, *([1] * (target.ndim - mask.ndim))).expand_as(target)

    def _state_specs(self) -> dict:
        leaf = self.parent.full_reward_spec[self.reward_key]
        return {
            self.accumulator_key: Unbounded(shape=leaf.shape, dtype=leaf.dtype, device=leaf.device),
            self.counter_key: Unbounded(shape=leaf.shape, dtype=torch.int64, device=leaf.device),
        }

    # ---------------------------------------------------------------- env hooks
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.reward_key)
        acc = tensordict.get(self.accumulator_key, None)
        count = tensordict.get(self.counter_key, None)
        acc = torch.zeros_like(reward) if acc is None else acc
        count = torch.zeros(reward.shape, dtype=torch.int64, device=reward.device) if count is None else count
        acc = acc + reward
        count = count + 1
        done = self._like(next_tensordict.get(self.done_key), reward, next_tensordict.batch_dims)
        release = done | (count % self.delay == 0)
        zero = torch.zeros_like(acc)
        if self.original_key is not None:
            next_tensordict.set(self.original_key, reward)
        next_tensordict.set(self.reward_key, torch.where(release, acc, zero))
        next_tensordict.set(self.accumulator_key, torch.where(release, zero, acc))
        next_tensordict.set(self.counter_key, count)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        specs = self._state_specs()
        reset = tensordict.get(self.reset_key, None) if tensordict is not None else None
        for key, spec in specs.items():
            zero = spec.zero()
            value = None if tensordict is None else tensordict.get(key, None)
            if value is None or reset is None:
                value = zero  # a full reset
            else:
                mask = self._like(reset, value, tensordict.batch_dims)
                value = torch.where(mask, zero, value)
            tensordict_reset.set(key, value)
        if self.original_key is not None and self.original_key not in tensordict_reset.keys(True):
            tensordict_reset.set(self.original_key, self.parent.full_reward_spec[self.reward_key].zero())
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "DelayedReward is an env transform (it keeps a running sum across steps); put it in a TransformedEnv"
        )

    # ---------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        if self.reward_key not in parent.full_reward_spec.keys(True, True):
            raise ValueError(
                f"reward_key={self.reward_key!r} is not a reward of the env "
                f"(rewards: {list(parent.full_reward_spec.keys(True, True))})"
            )
        if self.done_key not in parent.full_done_spec.keys(True, True):
            raise ValueError(
                f"done_key={self.done_key!r} is not a done entry of the env "
                f"(done keys: {list(parent.full_done_spec.keys(True, True))})"
            )
        for key, spec in self._state_specs().items():
            observation_spec[key] = spec
        if self.original_key is not None:
            observation_spec[self.original_key] = self._state_specs()[self.accumulator_key].clone()
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        observation_spec = input_spec.get("full_observation_spec", None) if self.parent is None else \
            self.parent.full_observation_spec
        for key, spec in self._state_specs().items():
            # A group's entries need the group's [*B, n_agents] shape, not the root's.
            _set_spec(state_spec, key, spec, observation_spec if observation_spec is not None else state_spec)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(delay={self.delay}, reward_key={self.reward_key!r})"
