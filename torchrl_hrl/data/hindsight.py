"""HAC's replay transitions built from one level's episode: hindsight action, hindsight goal, subgoal test.

Levy, Konidaris, Platt, Saenko (2019), "Learning Multi-Level Hierarchies with Hindsight",
https://arxiv.org/abs/1712.00948.

A level's *episode* is the sequence of at most ``H`` attempts the level makes towards one goal ``g``:
at ``s_t`` it picks ``a_t`` (a primitive action at level 0, a subgoal state for the level below
otherwise), the levels below run, and ``s'_t`` is where the agent ends up. From that episode HAC stores

* **hindsight action transitions** ``[s_t, ã_t, r_t, s'_t, g]``: above level 0, a subgoal ``a_t`` that the
  level below missed is replaced by the subgoal it did reach, ``ã_t = proj(s'_t)``, so the level learns as if
  the level below were already optimal; ``r_t = 0`` and no bootstrap when ``s'_t`` reaches ``g``, else -1;
* **subgoal-test transitions** ``[s_t, a_t, -H, s'_t, g]`` with no bootstrap, for a tested subgoal that was
  missed (the original action, not the hindsight one);
* **hindsight goal transitions**: copies of the hindsight action transitions with ``g`` replaced by a
  state achieved later in the episode (HER), the reward recomputed.

All three are built with batched tensor ops over the episode's ``T`` attempts; the hindsight goal
transitions over ``[K, T]`` at once.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = ["HindsightTransitions", "goal_reached"]


def goal_reached(achieved: torch.Tensor, goal: torch.Tensor, threshold: torch.Tensor | float) -> torch.Tensor:
    """HAC's success test: ``|achieved - goal| <= threshold`` in every dimension, as ``[..., 1]`` bool.

    Examples:
        >>> import torch
        >>> goal_reached(torch.tensor([[0.0, 0.0], [0.5, 0.0]]), torch.zeros(2, 2), torch.tensor([0.1, 0.1]))
        tensor([[ True],
                [False]])
    """
    return ((achieved - goal).abs() <= threshold).all(-1, keepdim=True)


def _check_threshold(value, name: str) -> torch.Tensor | None:
    if value is None:
        return None
    t = torch.as_tensor(value, dtype=torch.float32)
    if t.ndim > 1 or t.numel() == 0 or not torch.isfinite(t).all() or (t < 0).any():
        raise ValueError(f"{name} must be a non-negative number or a 1-D sequence of them, got {value!r}")
    return t


class HindsightTransitions:
    """Builds HAC's replay transitions for one level from that level's episode.

    The episode is a TensorDict of batch ``[T]`` (``T <= H`` attempts) with:

    * ``observation_key`` ``s_t``, ``goal_key`` ``g`` (the level's goal), ``action_key`` ``a_t`` (as proposed);
    * ``("next", observation_key)`` ``s'_t``;
    * ``achieved_goal_key`` ``s'_t`` projected onto the level's goal space;
    * above level 0: ``achieved_action_key`` ``s'_t`` projected onto the subgoal space (the level's action
      space) and ``tested_key``, True where ``a_t`` was a tested subgoal.

    Each output row has the input keys of a TorchRL off-policy loss: ``observation``, ``goal``,
    ``action``, ``("next", observation)``, ``("next", goal)``, ``("next", reward)``, ``("next", done)`` and
    ``("next", terminated)``; ``terminated`` marks the rows whose target must not bootstrap (goal reached,
    subgoal-test penalty). ``done`` equals ``terminated``.

    Args:
        horizon (int): ``H``, the level's attempts per goal; the subgoal-test penalty is ``-H``.
        goal_threshold (float or sequence of float): per-dimension tolerance of the level's goal test.

    Keyword Args:
        action_threshold (float or sequence of float, optional): per-dimension tolerance of the subgoal
            test for levels above 0 (their actions are subgoals). ``None`` (level 0): actions are primitive,
            there is no hindsight action and no subgoal testing.
        num_goals (int): hindsight goals per episode (HER): ``num_goals - 1`` achieved states at random
            attempts plus the last one; each relabels the transitions up to its attempt. Default 3.
        observation_key, goal_key, action_key, achieved_goal_key, achieved_action_key, tested_key,
        reward_key, done_key, terminated_key (NestedKey): the keys above (``reward``, ``done`` and
            ``terminated`` are written under ``"next"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> builder = HindsightTransitions(4, 0.1, action_threshold=0.1, num_goals=2)
        >>> s = torch.tensor([[0.0], [1.0], [2.0]])            # three attempts of a level above 0
        >>> episode = TensorDict(observation=s, goal=torch.full((3, 1), 2.0),
        ...     action=torch.tensor([[1.0], [3.0], [2.0]]), tested=torch.tensor([[False], [True], [False]]),
        ...     next=TensorDict(observation=s + 1, achieved_goal=s + 1, achieved_action=s + 1, batch_size=[3]),
        ...     batch_size=[3])
        >>> hat = builder.hindsight_action(episode)
        >>> hat["action"].squeeze(-1), hat["next", "reward"].squeeze(-1)   # the missed 3.0 becomes 2.0
        (tensor([1., 2., 3.]), tensor([-1.,  0., -1.]))
        >>> test = builder.subgoal_test(episode)
        >>> test["action"].squeeze(-1), test["next", "reward"].squeeze(-1), test["next", "terminated"].squeeze(-1)
        (tensor([3.]), tensor([-4.]), tensor([True]))
        >>> builder(episode, generator=torch.Generator().manual_seed(0)).batch_size
        torch.Size([10])
    """

    def __init__(
        self,
        horizon: int,
        goal_threshold: float | Sequence[float],
        *,
        action_threshold: float | Sequence[float] | None = None,
        num_goals: int = 3,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        action_key: NestedKey = "action",
        achieved_goal_key: NestedKey = ("next", "achieved_goal"),
        achieved_action_key: NestedKey = ("next", "achieved_action"),
        tested_key: NestedKey = "tested",
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
    ):
        self.horizon = check_positive_int(horizon, "horizon")
        self.goal_threshold = _check_threshold(goal_threshold, "goal_threshold")
        if self.goal_threshold is None:
            raise ValueError("goal_threshold must be given")
        self.action_threshold = _check_threshold(action_threshold, "action_threshold")
        self.num_goals = check_positive_int(num_goals, "num_goals")
        self.observation_key = check_key(observation_key, "observation_key")
        self.goal_key = check_key(goal_key, "goal_key")
        self.action_key = check_key(action_key, "action_key")
        self.achieved_goal_key = check_key(achieved_goal_key, "achieved_goal_key")
        self.achieved_action_key = check_key(achieved_action_key, "achieved_action_key")
        self.tested_key = check_key(tested_key, "tested_key")
        self.reward_key = unravel_key(("next", check_key(reward_key, "reward_key")))
        self.done_key = unravel_key(("next", check_key(done_key, "done_key")))
        self.terminated_key = unravel_key(("next", check_key(terminated_key, "terminated_key")))
        self.next_observation_key = unravel_key(("next", self.observation_key))
        self.next_goal_key = unravel_key(("next", self.goal_key))

    @property
    def subgoal_level(self) -> bool:
        """True when the level's actions are subgoals (an ``action_threshold`` was given)."""
        return self.action_threshold is not None

    def _check(self, episode: TensorDictBase) -> None:
        if episode.batch_dims != 1:
            raise ValueError(f"episode must have one batch dim (attempts), got batch_size {episode.batch_size}")
        needed = [self.observation_key, self.goal_key, self.action_key, self.next_observation_key,
                  self.achieved_goal_key]
        if self.subgoal_level:
            needed += [self.achieved_action_key, self.tested_key]
        missing = [k for k in needed if k not in episode.keys(True)]
        if missing:
            raise KeyError(f"episode lacks the keys {missing}")

    def subgoal_reached(self, episode: TensorDictBase) -> torch.Tensor:
        """``[T, 1]`` bool: the level below reached the subgoal ``a_t`` (all True at level 0)."""
        if not self.subgoal_level:
            return torch.ones(*episode.batch_size, 1, dtype=torch.bool, device=episode.device)
        return goal_reached(episode.get(self.achieved_action_key), episode.get(self.action_key),
                            self.action_threshold.to(episode.device))

    def _rows(self, episode, action, goal, reward, terminated) -> TensorDict:
        n = reward.shape[0]
        out = TensorDict(batch_size=[n], device=episode.device)
        out.set(self.observation_key, episode.get(self.observation_key))
        out.set(self.goal_key, goal)
        out.set(self.action_key, action)
        out.set(self.next_observation_key, episode.get(self.next_observation_key))
        out.set(self.next_goal_key, goal)
        out.set(self.reward_key, reward)
        out.set(self.done_key, terminated.clone())
        out.set(self.terminated_key, terminated)
        return out

    def hindsight_actions(self, episode: TensorDictBase) -> torch.Tensor:
        """``[T, A]``: ``a_t`` where the level below reached it, else the subgoal it reached."""
        action = episode.get(self.action_key)
        if not self.subgoal_level:
            return action
        return torch.where(self.subgoal_reached(episode), action, episode.get(self.achieved_action_key))

    def hindsight_action(self, episode: TensorDictBase) -> TensorDict:
        """The ``T`` hindsight action transitions, against the level's own goal."""
        self._check(episode)
        goal = episode.get(self.goal_key)
        reached = goal_reached(episode.get(self.achieved_goal_key), goal, self.goal_threshold.to(episode.device))
        reward = torch.where(reached, 0.0, -1.0).to(torch.float32)
        return self._rows(episode, self.hindsight_actions(episode), goal, reward, reached)

    def subgoal_test(self, episode: TensorDictBase) -> TensorDict:
        """One penalty transition ``(-H, no bootstrap, original action)`` per tested, missed subgoal."""
        self._check(episode)
        if not self.subgoal_level:
            return self._rows(episode[:0], episode.get(self.action_key)[:0], episode.get(self.goal_key)[:0],
                              torch.zeros(0, 1), torch.zeros(0, 1, dtype=torch.bool))
        missed = episode.get(self.tested_key).reshape(-1) & ~self.subgoal_reached(episode).reshape(-1)
        sub = episode[missed]
        n = sub.batch_size[0]
        reward = torch.full((n, 1), -float(self.horizon), device=episode.device)
        terminated = torch.ones(n, 1, dtype=torch.bool, device=episode.device)
        return self._rows(sub, sub.get(self.action_key), sub.get(self.goal_key), reward, terminated)

    def hindsight_goal(self, episode: TensorDictBase, generator: torch.Generator | None = None) -> TensorDict:
        """HER over the episode: ``num_goals`` achieved states as goals (the last attempt's always one).

        Goal ``k`` is the achieved goal at attempt ``j_k``; it relabels attempts ``t <= j_k``, with reward 0
        and no bootstrap exactly where ``s'_t`` reaches it (so always at ``t = j_k``).
        """
        self._check(episode)
        T = episode.batch_size[0]
        device = episode.device
        if T == 0:
            return self.hindsight_action(episode)
        extra = torch.randint(T, (self.num_goals - 1,), generator=generator, device=generator.device
                              if generator is not None else None).to(device)
        index = torch.cat([extra, torch.tensor([T - 1], device=device)])  # [K]
        achieved = episode.get(self.achieved_goal_key)  # [T, G]
        goals = achieved[index]  # [K, G]
        keep = torch.arange(T, device=device).unsqueeze(0) <= index.unsqueeze(1)  # [K, T]
        reached = goal_reached(achieved.unsqueeze(0), goals.unsqueeze(1), self.goal_threshold.to(device))
        K = index.shape[0]
        rep = episode.unsqueeze(0).expand(K, T)
        action = self.hindsight_actions(episode).unsqueeze(0).expand(K, T, -1)
        goal = goals.unsqueeze(1).expand(K, T, -1)
        reward = torch.where(reached, 0.0, -1.0).to(torch.float32)
        rows = self._rows(rep.reshape(-1), action.reshape(K * T, -1), goal.reshape(K * T, -1),
                          reward.reshape(K * T, 1), reached.reshape(K * T, 1))
        return rows[keep.reshape(-1)]

    def __call__(self, episode: TensorDictBase, generator: torch.Generator | None = None) -> TensorDict:
        """All of the level's transitions: hindsight action, subgoal test, then hindsight goal rows."""
        return torch.cat([self.hindsight_action(episode), self.subgoal_test(episode),
                          self.hindsight_goal(episode, generator)])
