"""Hindsight goal relabeling: a sparse goal-reached reward, batched relabeling of stored
trajectories (for GCSL) and the glue that runs TorchRL's ``HERReplayBuffer`` on this
project's keys.

Goal-conditioned RL with hindsight relabeling (Andrychowicz et al., 2017, "Hindsight
Experience Replay", https://arxiv.org/abs/1707.01495; Ghosh et al., 2019, "Learning to Reach
Goals via Iterated Supervised Learning", https://arxiv.org/abs/1912.06088): a trajectory
that missed its goal is an optimal demonstration for reaching the states it did reach, so
each transition ``(s_t, a_t, s_{t+1}, g)`` is stored again with ``g`` replaced by a state
the same episode reached (its *achieved goal*, by default ``("next", "observation")``) and
the reward recomputed for that goal.

Strategies (the names of TorchRL's ``HindsightStrategy``), for the transition at step ``t``
of an episode that ends at step ``T_end``:

- ``"final"``: the goal the episode achieved at its last step, ``achieved[T_end]``;
- ``"future"``: ``achieved[j]`` with ``j`` uniform in ``[t, T_end]``: a state reached later
  (``achieved[t]`` is ``s_{t+1}``, the state the action itself led to);
- ``"episode"``: ``achieved[j]`` with ``j`` uniform over the whole episode.

Episodes are delimited by the end key (``("next", "done")``) and by the end of the stored
window: a window cut by a collector batch is treated as ending there.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import HERReplayBuffer, LazyTensorStorage

from torchrl_hrl._checks import check_key, check_positive_int

__all__ = [
    "STRATEGIES",
    "GoalReachedReward",
    "HindsightRelabel",
    "flatten_trajectories",
    "hindsight_goal_indices",
    "make_her_replay_buffer",
    "mark_trajectory_ends",
]

#: The relabeling strategies of :class:`HindsightRelabel` (HERReplayBuffer adds ``"random"``).
STRATEGIES = ("final", "future", "episode")


def _check_strategy(strategy: str, allowed=STRATEGIES) -> str:
    if strategy not in allowed:
        raise ValueError(f"strategy must be one of {list(allowed)}, got {strategy!r}")
    return strategy


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", key) if isinstance(key, str) else ("next", *key)


class GoalReachedReward:
    """Sparse goal reward: ``reached_value`` when the achieved goal is within ``success_radius``
    of the goal (Euclidean distance ``< success_radius``, the rule of PointNavEnv's
    ``"success"``), ``missed_value`` otherwise.

    It is the ``reward_fn`` of ``HERReplayBuffer`` and of :class:`HindsightRelabel`, and it
    rewrites the reward of collected frames so that relabeled and original transitions carry
    the same reward.

    Args:
        success_radius: distance under which the goal counts as reached (> 0).

    Keyword Args:
        goal_key: the desired goal. Default ``"goal"``.
        achieved_goal_key: the goal the transition achieved. Default ``("next", "observation")``.
        reached_value / missed_value: the two reward values. Default 0 and -1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> reward_fn = GoalReachedReward(1.0, goal_key="target")
        >>> td = TensorDict(target=torch.zeros(3, 2),
        ...                 next=TensorDict(observation=torch.tensor([[0.5, 0.0], [1.0, 0.0], [3.0, 4.0]]),
        ...                                 batch_size=[3]), batch_size=[3])
        >>> reward_fn(td).squeeze(-1)
        tensor([ 0., -1., -1.])
        >>> reward_fn.reached(td).squeeze(-1)
        tensor([ True, False, False])
    """

    def __init__(self, success_radius: float, *, goal_key: NestedKey = "goal",
                 achieved_goal_key: NestedKey = ("next", "observation"), reached_value: float = 0.0,
                 missed_value: float = -1.0):
        if isinstance(success_radius, bool) or not isinstance(success_radius, int | float) or success_radius <= 0:
            raise ValueError(f"success_radius must be a number > 0, got {success_radius!r}")
        self.success_radius = float(success_radius)
        self.goal_key = check_key(goal_key, "goal_key")
        self.achieved_goal_key = check_key(achieved_goal_key, "achieved_goal_key")
        self.reached_value = float(reached_value)
        self.missed_value = float(missed_value)

    def reached(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[*B, 1]`` bool: whether the achieved goal is within the radius of the goal."""
        goal = tensordict.get(self.goal_key)
        achieved = tensordict.get(self.achieved_goal_key)
        if goal.shape != achieved.shape:
            raise ValueError(f"goal {self.goal_key!r} {tuple(goal.shape)} and achieved goal "
                             f"{self.achieved_goal_key!r} {tuple(achieved.shape)} must have the same shape")
        return (achieved - goal).norm(dim=-1, keepdim=True) < self.success_radius

    def __call__(self, tensordict: TensorDictBase) -> torch.Tensor:
        reached = self.reached(tensordict)
        return torch.where(reached, self.reached_value, self.missed_value).to(tensordict.get(self.goal_key).dtype)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(success_radius={self.success_radius}, goal_key={self.goal_key!r}, "
                f"achieved_goal_key={self.achieved_goal_key!r})")


def hindsight_goal_indices(ends: torch.Tensor, strategy: str = "future", *,
                           generator: torch.Generator | None = None) -> torch.Tensor:
    """For each step of ``[*B, T]`` trajectories, the time index its hindsight goal comes from.

    ``ends[..., t]`` is True where an episode ends at step ``t``; the last step of the window
    always ends one. The result ``[*B, T]`` (long) lies in the same episode as its step: for
    ``"final"`` the episode's last step, for ``"future"`` uniform in ``[t, end]``, for
    ``"episode"`` uniform over the episode. One batched pass, no loop over steps.

    Examples:
        >>> ends = torch.tensor([[False, True, False, False, True, False]])
        >>> hindsight_goal_indices(ends, "final")
        tensor([[1, 1, 4, 4, 4, 5]])
    """
    _check_strategy(strategy)
    if ends.dtype != torch.bool or ends.ndim < 1 or ends.shape[-1] == 0:
        raise ValueError(f"ends must be a bool tensor [*B, T] with T >= 1, got {ends.dtype} {tuple(ends.shape)}")
    T = ends.shape[-1]
    steps = torch.arange(T, device=ends.device).expand(ends.shape)
    closing = ends.clone()
    closing[..., -1] = True
    # End of the episode of step t: the first closing step >= t (a reverse running minimum).
    end = torch.where(closing, steps, T).flip(-1).cummin(-1).values.flip(-1)
    if strategy == "final":
        return end
    u = torch.rand(ends.shape, generator=generator, device=ends.device)
    if strategy == "future":
        return (steps + (u * (end - steps + 1)).long()).minimum(end)
    # Start of the episode: one past the last end strictly before t (a running maximum).
    after_end = torch.where(ends, steps + 1, 0)
    start = torch.cat([torch.zeros_like(after_end[..., :1]), after_end[..., :-1]], -1).cummax(-1).values
    return (start + (u * (end - start + 1)).long()).minimum(end)


class HindsightRelabel:
    """Relabel the goals of ``[*B, T]`` trajectories with goals their episodes achieved.

    GCSL's data step (relabel each trajectory with states it reached later, then behaviour
    clone) with ``strategy="future"``. Usable on collector batches directly or as the
    ``transform`` of a ReplayBuffer that stores whole trajectories (a sample ``[B, T]``).

    The goal at ``goal_key`` (and at ``("next", goal_key)`` when present) is replaced by the
    achieved goal of the chosen step; with ``reward_fn`` the reward at ``reward_key`` is
    recomputed for the new goal. The input is not modified.

    Keyword Args:
        strategy: ``"final"``, ``"future"`` (default) or ``"episode"``.
        goal_key: the goal the policy conditions on. Default ``"goal"``.
        achieved_goal_key: what each step achieved. Default ``("next", "observation")``.
        end_key: marks the last step of an episode. Default ``("next", "done")``.
        reward_fn: optional ``td -> reward`` (e.g. :class:`GoalReachedReward`).
        reward_key: where the recomputed reward goes. Default ``("next", "reward")``.
        index_key: if given, the source time index of each new goal is written there.
        generator: a torch.Generator for the draws (the global RNG if None).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> T = 4
        >>> traj = TensorDict(goal=torch.full((1, T, 1), 9.0), next=TensorDict(
        ...     observation=torch.arange(1.0, T + 1).reshape(1, T, 1),
        ...     done=torch.tensor([[[False], [True], [False], [True]]]), batch_size=[1, T]), batch_size=[1, T])
        >>> HindsightRelabel(strategy="final")(traj)["goal"].squeeze(-1)
        tensor([[2., 2., 4., 4.]])
    """

    def __init__(self, *, strategy: str = "future", goal_key: NestedKey = "goal",
                 achieved_goal_key: NestedKey = ("next", "observation"),
                 end_key: NestedKey = ("next", "done"),
                 reward_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
                 reward_key: NestedKey = ("next", "reward"), index_key: NestedKey | None = None,
                 generator: torch.Generator | None = None):
        self.strategy = _check_strategy(strategy)
        self.goal_key = check_key(goal_key, "goal_key")
        self.achieved_goal_key = check_key(achieved_goal_key, "achieved_goal_key")
        self.end_key = check_key(end_key, "end_key")
        self.reward_key = check_key(reward_key, "reward_key")
        self.index_key = None if index_key is None else check_key(index_key, "index_key")
        if reward_fn is not None and not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable, got {type(reward_fn).__name__}")
        self.reward_fn = reward_fn
        self.generator = generator

    def __call__(self, trajectories: TensorDictBase) -> TensorDictBase:
        if trajectories.batch_dims < 1:
            raise ValueError("trajectories must have a time dimension: batch_size [*B, T]")
        goal = trajectories.get(self.goal_key)
        achieved = trajectories.get(self.achieved_goal_key)
        if achieved.shape != goal.shape:
            raise ValueError(f"achieved goal {self.achieved_goal_key!r} {tuple(achieved.shape)} must have the "
                             f"shape of the goal {self.goal_key!r} {tuple(goal.shape)}")
        ends = trajectories.get(self.end_key).reshape(trajectories.batch_size).bool()
        idx = hindsight_goal_indices(ends, self.strategy, generator=self.generator)
        tdim = trajectories.batch_dims - 1
        flat_idx = idx.reshape(*idx.shape, *([1] * (goal.ndim - idx.ndim))).expand_as(achieved)
        new_goal = achieved.gather(tdim, flat_idx)
        out = trajectories.copy()
        out.set(self.goal_key, new_goal)
        next_goal = _next(self.goal_key)
        if next_goal in trajectories.keys(True):
            out.set(next_goal, new_goal.clone())
        if self.reward_fn is not None:
            reward = self.reward_fn(out)
            out.set(self.reward_key, reward.reshape(trajectories.get(self.reward_key, reward).shape))
        if self.index_key is not None:
            out.set(self.index_key, idx)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(strategy={self.strategy!r}, goal_key={self.goal_key!r})"


def mark_trajectory_ends(frames: TensorDictBase, *, done_key: NestedKey = ("next", "done"),
                         out_key: NestedKey = ("next", "trajectory_end")) -> TensorDictBase:
    """Write ``out_key = done | last step of the window`` on ``[*B, T]`` frames (in place).

    ``HERReplayBuffer`` finds episodes from an end flag in a flat storage; a collector batch
    that cuts an episode would otherwise run into the next env's episode once flattened.
    """
    done = frames.get(done_key).bool()
    last = torch.zeros_like(done)
    last[(slice(None),) * (frames.batch_dims - 1) + (-1,)] = True
    frames.set(out_key, done | last)
    return frames


def flatten_trajectories(frames: TensorDictBase, *, done_key: NestedKey = ("next", "done"),
                         end_key: NestedKey = ("next", "trajectory_end")) -> TensorDictBase:
    """``[*B, T]`` collector frames as one flat ``[B*T]`` batch, each env's steps contiguous,
    with the trajectory-end flag of :func:`mark_trajectory_ends`: what HERReplayBuffer stores."""
    if frames.batch_dims < 1:
        raise ValueError("frames must have a time dimension: batch_size [*B, T]")
    return mark_trajectory_ends(frames.clone(False), done_key=done_key, out_key=end_key).reshape(-1)


def make_her_replay_buffer(reward_fn: Callable[[TensorDictBase], torch.Tensor], *, capacity: int,
                           batch_size: int, strategy: str = "future", her_ratio: float = 0.8,
                           goal_key: NestedKey = "goal",
                           achieved_goal_key: NestedKey = ("next", "observation"),
                           end_key: NestedKey = ("next", "trajectory_end"),
                           reward_key: NestedKey = ("next", "reward"),
                           device: str | torch.device = "cpu") -> HERReplayBuffer:
    """TorchRL's ``HERReplayBuffer`` on a ``LazyTensorStorage``, keyed for this project.

    Extend it with :func:`flatten_trajectories` of collector frames (which writes ``end_key``).
    The achieved goal of a transition is read at ``achieved_goal_key`` of the goal's source
    transition, so with ``("next", "observation")`` a relabeled goal is a state the episode
    reached (``"future"``: at or after ``s_{t+1}``). The storage lives on ``device``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> reward_fn = GoalReachedReward(0.5, goal_key="target")
        >>> rb = make_her_replay_buffer(reward_fn, capacity=100, batch_size=8, strategy="final",
        ...                             her_ratio=1.0, goal_key="target")
        >>> frames = TensorDict(observation=torch.zeros(2, 3, 2), target=torch.full((2, 3, 2), 5.0),
        ...     next=TensorDict(observation=torch.arange(12.0).reshape(2, 3, 2), reward=torch.zeros(2, 3, 1),
        ...     done=torch.zeros(2, 3, 1, dtype=torch.bool), batch_size=[2, 3]), batch_size=[2, 3])
        >>> _ = rb.extend(flatten_trajectories(frames))
        >>> sorted({tuple(g) for g in rb.sample()["target"].tolist()})
        [(4.0, 5.0), (10.0, 11.0)]
    """
    check_positive_int(capacity, "capacity")
    check_positive_int(batch_size, "batch_size")
    _check_strategy(strategy, (*STRATEGIES, "random"))
    if not 0.0 <= her_ratio <= 1.0:
        raise ValueError(f"her_ratio must be in [0, 1], got {her_ratio}")
    return HERReplayBuffer(reward_fn, her_ratio=her_ratio, strategy=strategy,
                           goal_key=check_key(goal_key, "goal_key"),
                           achieved_goal_key=check_key(achieved_goal_key, "achieved_goal_key"),
                           reward_key=check_key(reward_key, "reward_key"), end_key=check_key(end_key, "end_key"),
                           storage=LazyTensorStorage(capacity, device=device),
                           batch_size=batch_size)
