"""A delayed-reward choice: the action at the first step decides a reward paid only at the end.

Modelled on the artificial tasks of RUDDER (Arjona-Medina et al., "RUDDER: Return Decomposition
for Delayed Rewards", NeurIPS 2019, https://arxiv.org/abs/1806.07857), where an early decision
determines a reward that arrives many steps later, and nothing in between says whether it was
right.

Each episode lasts ``episode_length`` steps. At its start a cue ``c`` in ``{-1, +1}`` is drawn at
random and shown in the first observation only; the first entry of the agent's first action,
``a_0`` in ``[-1, 1]``, is its choice. At the last step the reward is

    wrong_reward + (correct_reward - wrong_reward) * (1 + a_0 c) / 2,

``correct_reward`` for a decisive right choice (``a_0 = c``), ``wrong_reward`` for a decisive
wrong one and their mean for a hesitant ``a_0 = 0``; every other step pays ``0``, and every action
after the first changes nothing. The reward is smooth in the choice on purpose: a return
predictor then has a smooth function to learn (a sign would make it a step, on which integrated
gradients cannot be complete). Since the cue is hidden after step 0, neither a value function nor
a memoryless policy can carry the outcome forward: learning must relate the final reward to the
first action across the whole episode, which is the temporal credit assignment problem and
nothing else. A random policy scores ``(1 + a_0 c) / 2 = 0.5`` on average; a solved task near 1.

Keys (TorchRL names):
    "observation"  ``[cue shown at step 0 (else 0), steps taken / episode_length]``  [*B, 2]
    "action"       ``[*B, action_dim]`` in ``[-1, 1]`` (only entry 0 at step 0 matters)
    ("next", "reward")  paid at the last step only                                 [*B, 1]
    "done" / "terminated": the last step; "truncated": never
    "cue" / "choice": the episode's cue and its choice ``a_0`` (0 before it), ``[*B, 1]``, for
    evaluation (agents should read "observation" only)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_hrl._batched_env import BatchedTorchEnv
from torchrl_hrl._checks import check_positive_int

__all__ = ["DelayedChoiceEnv"]


class DelayedChoiceEnv(BatchedTorchEnv):
    """The delayed choice, batched over ``batch_size`` envs.

    Args:
        batch_size: number of envs stepped together (``[]`` for one).

    Keyword Args:
        episode_length (int, optional): steps per episode, ``>= 2``; the reward comes after the
            last. Defaults to ``50``.
        action_dim (int, optional): the action's width (entries past the first are ignored,
            like every action after the first step). Defaults to ``1``.
        correct_reward / wrong_reward (float, optional): paid at the end for a decisive right /
            wrong first choice (``a_0 = c`` / ``a_0 = -c``). Default to ``1.0`` and ``0.0``.
        device: torch device.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = DelayedChoiceEnv(batch_size=[4], episode_length=3)
        >>> check_env_specs(env)
        >>> policy = lambda td: td.set("action", td["observation"][:, :1])  # the cue at step 0
        >>> env.rollout(3, policy)["next", "reward"].squeeze(-1)
        tensor([[0., 0., 1.],
                [0., 0., 1.],
                [0., 0., 1.],
                [0., 0., 1.]])
        >>> half = lambda td: td.set("action", 0.5 * td["observation"][:, :1])  # a hesitant choice
        >>> env.rollout(3, half)["next", "reward"][:, -1].squeeze(-1)
        tensor([0.7500, 0.7500, 0.7500, 0.7500])
    """

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        episode_length: int = 50,
        action_dim: int = 1,
        correct_reward: float = 1.0,
        wrong_reward: float = 0.0,
        device: str | torch.device = "cpu",
    ):
        super().__init__(batch_size, device)
        self.episode_length = check_positive_int(episode_length, "episode_length")
        if episode_length < 2:
            raise ValueError(f"episode_length must be >= 2 (a delay), got {episode_length}")
        self.action_dim = check_positive_int(action_dim, "action_dim")
        self.correct_reward, self.wrong_reward = float(correct_reward), float(wrong_reward)
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(-1.0, 1.0, shape=(*bs, 2), device=self.device),
            cue=Bounded(-1.0, 1.0, shape=(*bs, 1), device=self.device),
            choice=Bounded(-1.0, 1.0, shape=(*bs, 1), device=self.device),
            shape=bs,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*bs, self.action_dim), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self._cue = torch.ones(bs, device=self.device)
        self._choice = torch.zeros(bs, device=self.device)
        self._steps = torch.zeros(bs, dtype=torch.long, device=self.device)
        self._set_seed(0)

    def _set_seed(self, seed: int | None) -> None:
        # Mixed so that the cues do not replay the global RNG's stream when both get the same
        # seed (a uniform random first action would then always be wrong).
        mixed = (int(seed or 0) * 6364136223846793005 + 1442695040888963407) % 2**63
        self._generator.manual_seed(mixed)

    def _observe(self, reward: torch.Tensor | None = None) -> TensorDict:
        first = self._steps == 0
        obs = torch.stack([torch.where(first, self._cue, torch.zeros_like(self._cue)),
                           self._steps.float() / self.episode_length], -1)
        ended = (self._steps >= self.episode_length).unsqueeze(-1)
        return self._output(ended, torch.zeros_like(ended), reward, observation=obs,
                            cue=self._cue.unsqueeze(-1).clone(),
                            choice=self._choice.unsqueeze(-1).clone())

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        coin = torch.rand(self.batch_size, generator=self._generator, device=self.device) < 0.5
        self._cue = torch.where(mask, coin.float() * 2 - 1, self._cue)
        self._choice = torch.where(mask, torch.zeros_like(self._choice), self._choice)
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        return self._observe()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(*self.batch_size, self.action_dim)[..., 0]
        first = self._steps == 0
        choice = action.clamp(-1.0, 1.0).to(self._choice.dtype)
        self._choice = torch.where(first, choice, self._choice)
        self._steps = torch.clamp(self._steps + 1, max=self.episode_length)
        last = self._steps == self.episode_length
        agreement = (1 + self._choice * self._cue) / 2
        pay = self.wrong_reward + (self.correct_reward - self.wrong_reward) * agreement
        reward = torch.where(last, pay, 0.0).to(torch.float32).unsqueeze(-1)
        return self._observe(reward)
