"""The base of the torch-native envs: a batch of tensor states, one generator, resets by mask."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase

__all__ = ["BatchedTorchEnv"]


class BatchedTorchEnv(EnvBase):
    """An :class:`~torchrl.envs.EnvBase` whose state is a batch of tensors stepped together.

    It declares the done flags (``done``, ``terminated`` and ``truncated``, ``[*B, 1]`` bool),
    owns the generator of the env's randomness (seeded with 0 until :meth:`set_seed`) and gives a
    subclass what each of its resets and steps needs: :meth:`_reset_mask`, the envs a reset call
    resets, and :meth:`_output`, the TensorDict a reset or a step returns.

    Args:
        batch_size (sequence of int): the envs stepped together (``()`` for one).
        device (torch.device): where the state lives.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hrl.envs import StochasticDecisionEnv
        >>> env = StochasticDecisionEnv(batch_size=[3])  # one of them
        >>> isinstance(env, BatchedTorchEnv)
        True
        >>> env._reset_mask(TensorDict(_reset=torch.tensor([[True], [False], [True]]),
        ...                            batch_size=[3]))
        tensor([ True, False,  True])
        >>> ended = torch.tensor([[True], [False], [False]])
        >>> out = env._output(ended, torch.zeros_like(ended), reward=torch.ones(3, 1))
        >>> out["done"].squeeze(-1), sorted(out.keys())
        (tensor([ True, False, False]), ['done', 'reward', 'terminated', 'truncated'])
    """

    def __init__(
        self, batch_size: Sequence[int] | torch.Size = (), device: str | torch.device = "cpu"
    ):
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        flag = Categorical(2, shape=(*self.batch_size, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=self.batch_size
        )
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(0)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) if seed is not None else 0)

    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor:
        """``[*B]`` bool: the envs a reset call resets (its ``"_reset"`` entry; all without one)."""
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            return torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        return mask.reshape(self.batch_size)

    def _output(
        self,
        terminated: torch.Tensor,
        truncated: torch.Tensor,
        reward: torch.Tensor | None = None,
        **entries: torch.Tensor,
    ) -> TensorDict:
        """What a reset (no ``reward``) or a step returns: ``entries``, the done flags
        (``done = terminated | truncated``) and the reward."""
        flags = {"done": terminated | truncated, "terminated": terminated, "truncated": truncated}
        out = TensorDict({**entries, **flags}, batch_size=self.batch_size, device=self.device)
        if reward is not None:
            out["reward"] = reward
        return out
