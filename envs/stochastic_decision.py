"""The stochastic decision process of h-DQN, batched and torch-native.

Kulkarni, Narasimhan, Saeedi, Tenenbaum, "Hierarchical Deep Reinforcement Learning:
Integrating Temporal Abstraction and Intrinsic Motivation" (NeurIPS 2016),
https://arxiv.org/abs/1604.06057, section 4.1.

A chain of states ``s1 .. s6``; every episode starts in ``s2`` and ends on reaching ``s1``.
"left" moves one state left, always; "right" moves one state right with probability
``p_right`` (0.5) and one state left otherwise (at ``s6`` a successful "right" stays there).
Reaching ``s1`` pays ``1`` if ``s6`` was visited during the episode and ``0.01`` otherwise;
every other step pays ``0``. The reward is not Markov in the state alone: an agent that sees
only the current state cannot tell the two ways of arriving at ``s1`` apart, which is what makes
the task hard for flat Q-learning.

Internally states are indexed ``0 .. num_states - 1`` (index ``i`` is ``s_{i+1}``).

Keys (TorchRL names):
    "observation"  one-hot of the current state                        [*B, num_states] float
    "visited"      whether the last state was visited this episode     [*B, 1] bool (not needed by agents)
    "action"       one-hot [*B, 2] (index 0 = left, 1 = right), or [*B] long with
                   ``categorical_action_encoding=True``
    ("next", "reward")  1 / 0.01 on reaching s1, else 0                [*B, 1]
    "done" / "terminated": reaching s1; "truncated": ``max_steps`` (off by default, as in the paper).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, OneHot, Unbounded

from torchrl_hrl._batched_env import BatchedTorchEnv

__all__ = ["LEFT", "RIGHT", "StochasticDecisionEnv", "optimal_expected_reward"]

#: Action indices.
LEFT, RIGHT = 0, 1


def _check_chain(num_states, start, p_right) -> None:
    if isinstance(num_states, bool) or not isinstance(num_states, int) or num_states < 3:
        raise ValueError(f"num_states must be an int >= 3, got {num_states!r}")
    if isinstance(start, bool) or not isinstance(start, int) or not 2 <= start <= num_states - 1:
        raise ValueError(f"start must be a state number in 2..{num_states - 1} (s1 is terminal, "
                         f"s{num_states} the far end), got {start!r}")
    if isinstance(p_right, bool) or not isinstance(p_right, (int, float)) or not 0.0 < p_right <= 1.0:
        raise ValueError(f"p_right must be a probability in (0, 1], got {p_right!r}")


def optimal_expected_reward(
    num_states: int = 6,
    start: int = 2,
    p_right: float = 0.5,
    *,
    big_reward: float = 1.0,
    small_reward: float = 0.01,
    max_steps: int | None = None,
    tol: float = 1e-12,
) -> float:
    """The best expected (undiscounted) episode reward from ``s_start``, by value iteration.

    The process is Markov in the augmented state ``(state, visited)``, where ``visited`` says
    whether ``s_num_states`` has been seen; the value iteration runs over those ``2 * num_states``
    states, with a finite horizon when ``max_steps`` is given (episodes cut there earn nothing).

    With the paper's settings and no step limit the optimum is ``P * 1 + (1 - P) * 0.01`` with
    ``P = 1/5`` the gambler's-ruin probability of reaching ``s6`` before ``s1`` from ``s2`` when
    always pressing "right" (which dominates "left" until ``s6`` is seen), i.e. ``0.208``.

    Examples:
        >>> round(optimal_expected_reward(), 6)
        0.208
        >>> round(optimal_expected_reward(max_steps=4), 6)  # too short to go to s6 and back
        0.01
    """
    _check_chain(num_states, start, p_right)
    n = num_states
    # v[visited, i]: value of being at index i (s_{i+1}); index 0 is terminal (value 0 after paying).
    v = torch.zeros(2, n, dtype=torch.float64)
    big = torch.tensor(float(big_reward), dtype=torch.float64)
    small = torch.tensor(float(small_reward), dtype=torch.float64)
    zero = torch.zeros((), dtype=torch.float64)
    idx = torch.arange(n)
    right = torch.clamp(idx + 1, max=n - 1)
    left = torch.clamp(idx - 1, min=0)

    def backup(v: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(v)
        for visited in (0, 1):
            def value_of(dest: torch.Tensor, visited: int = visited) -> torch.Tensor:
                now_visited = torch.full_like(dest, visited) | (dest == n - 1).long()
                pay = torch.where(dest == 0, torch.where(now_visited.bool(), big, small), zero)
                cont = torch.where(dest == 0, zero, v[now_visited, dest])
                return pay + cont

            q_left = value_of(left)
            q_right = p_right * value_of(right) + (1 - p_right) * value_of(left)
            out[visited] = torch.maximum(q_left, q_right)
            out[visited, 0] = 0.0
        return out

    if max_steps is not None:
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps <= 0:
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
        for _ in range(max_steps):
            v = backup(v)
    else:
        for _ in range(100_000):
            new = backup(v)
            if (new - v).abs().max() < tol:
                v = new
                break
            v = new
    return float(v[0, start - 1])


class StochasticDecisionEnv(BatchedTorchEnv):
    """h-DQN's six-state stochastic decision process, batched over ``batch_size`` envs.

    Args:
        batch_size: number of parallel chains (``[]`` for one).

    Keyword Args:
        num_states: length of the chain (the paper: 6).
        start: the start state's number, ``s_start`` (the paper: 2).
        p_right: probability that "right" succeeds (the paper: 0.5).
        big_reward / small_reward: paid on reaching ``s1`` with / without a visit to the last
            state (the paper: 1 and 0.01).
        max_steps: truncate episodes after this many steps (``None``, the default, never does:
            every policy reaches ``s1`` with probability 1).
        categorical_action_encoding: a :class:`~torchrl.data.Categorical` action (an index)
            instead of the default :class:`~torchrl.data.OneHot` (TorchRL's default for discrete
            gym spaces).
        device: torch device.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = StochasticDecisionEnv(batch_size=[3])
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["observation"][0]  # s2
        tensor([0., 1., 0., 0., 0., 0.])
        >>> td["action"] = torch.tensor([[1.0, 0.0]]).expand(3, 2)  # left: s2 -> s1, never visited s6
        >>> out = env.step(td)["next"]
        >>> out["reward"].squeeze(-1), out["terminated"].squeeze(-1)
        (tensor([0.0100, 0.0100, 0.0100]), tensor([True, True, True]))
    """

    def __init__(
        self,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        num_states: int = 6,
        start: int = 2,
        p_right: float = 0.5,
        big_reward: float = 1.0,
        small_reward: float = 0.01,
        max_steps: int | None = None,
        categorical_action_encoding: bool = False,
        device: str | torch.device = "cpu",
    ):
        super().__init__(batch_size, device)
        _check_chain(num_states, start, p_right)
        if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int)
                                      or max_steps <= 0):
            raise ValueError(f"max_steps must be a positive int or None, got {max_steps!r}")
        self.num_states = num_states
        self.start = start
        self.p_right = float(p_right)
        self.big_reward = float(big_reward)
        self.small_reward = float(small_reward)
        self.max_steps = max_steps
        self.categorical_action_encoding = bool(categorical_action_encoding)

        bs = self.batch_size
        flag = Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=self.device)
        self.observation_spec = Composite(
            observation=OneHot(num_states, shape=(*bs, num_states), dtype=torch.float32, device=self.device),
            visited=flag.clone(),
            shape=bs,
        )
        if self.categorical_action_encoding:
            self.action_spec = Categorical(2, shape=bs, device=self.device)
        else:
            self.action_spec = OneHot(2, shape=(*bs, 2), device=self.device)
        self.reward_spec = Unbounded(shape=(*bs, 1), device=self.device)
        self._state = torch.full(bs, start - 1, dtype=torch.long, device=self.device)
        self._visited = torch.zeros(bs, dtype=torch.bool, device=self.device)
        self._steps = torch.zeros(bs, dtype=torch.long, device=self.device)

    def _observe(self, reward: torch.Tensor | None = None) -> TensorDict:
        terminated = (self._state == 0).unsqueeze(-1)
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            truncated = (self._steps >= self.max_steps).unsqueeze(-1) & ~terminated
        return self._output(
            terminated,
            truncated,
            reward,
            observation=torch.nn.functional.one_hot(self._state, self.num_states).to(torch.float32),
            visited=self._visited.unsqueeze(-1).clone(),
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        self._state = torch.where(mask, torch.full_like(self._state, self.start - 1), self._state)
        self._visited = self._visited & ~mask
        self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        return self._observe()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if not self.categorical_action_encoding:
            action = action.to(torch.uint8).argmax(-1)
        action = action.reshape(self.batch_size).to(torch.long)
        success = torch.rand(self.batch_size, generator=self._generator, device=self.device) < self.p_right
        go_right = (action == RIGHT) & success
        state = torch.where(go_right, torch.clamp(self._state + 1, max=self.num_states - 1), self._state - 1)
        # A chain that already ended stays in s1 (until its reset) and is paid once.
        ended = self._state == 0
        self._state = torch.where(ended, self._state, state)
        self._visited = self._visited | (self._state == self.num_states - 1)
        self._steps = self._steps + 1
        arrived = ((self._state == 0) & ~ended).unsqueeze(-1)
        pay = torch.where(self._visited.unsqueeze(-1), self.big_reward, self.small_reward)
        reward = torch.where(arrived, pay, 0.0).to(torch.float32)
        return self._observe(reward)
