"""Hierarchical Actor-Critic (HAC) on batched TorchRL envs, stepped by a TorchRL collector.

Levy, Konidaris, Platt, Saenko (2019), "Learning Multi-Level Hierarchies with Hindsight",
https://arxiv.org/abs/1712.00948.

HAC has ``k`` levels. Level 0 picks primitive actions; level ``i > 0`` picks a subgoal state for
level ``i - 1``; the top level's goal is the task's end goal. Each level gets at most ``H`` attempts
per goal (so an episode has at most ``H**k`` env steps) and its episode ends early when its goal, or
the goal of any level above, is reached. The paper writes this as a recursion (Algorithm 2); here it
is unrolled in time so that many envs run at once and a collector can step them:

* :class:`HACLevelEpisodes`, an env transform, is the bookkeeping. Per env it carries each level's
  goal, attempt counter and the attempts of its current episode; after every step it ends the level
  episodes that are over (bottom up: a level's attempt ends when the episode of the level below
  does) and ends the env's episode when the top level's is over. It resets all of it through the
  reset mask.
* :class:`HACPolicy` is the decisions: top down, each level whose attempt is over picks its next
  action (a subgoal for the level below, or the primitive action), with HAC's exploration and
  subgoal testing.
* the frame where a level's episode ends carries that whole episode, so :meth:`HAC.extend` builds
  the hindsight action, subgoal-test and hindsight goal transitions
  (:class:`~torchrl_hrl.data.hindsight.HindsightTransitions`) of every level episode that ended in a
  collector batch in one batched call per level, and stores them in the level's TorchRL replay
  buffer.

The paper's nested subgoal testing needs no nesting here: a level's test flag is carried state, and
while it is set the levels below act without noise, exactly as inside the paper's recursive call.

Per level, :func:`make_hac` builds a deterministic actor and a critic bounded to ``[-H, 0]``
(:func:`~torchrl_hrl.objectives.hac.make_hac_critic`) trained by
:class:`~torchrl_hrl.objectives.hac.HACLoss` under an
:class:`~torchrl_hrl.objectives.off_policy_updater.OffPolicyUpdater`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import (
    Bounded,
    Categorical,
    Composite,
    LazyTensorStorage,
    ReplayBuffer,
    TensorSpec,
    Unbounded,
)
from torchrl.envs import EnvBase, Transform
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from torchrl_hrl._checks import check_goal_dims, check_key, check_positive_int
from torchrl_hrl.data.hindsight import HindsightTransitions
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.modules.networks import make_actor, spec_bounds
from torchrl_hrl.objectives.hac import HACLoss, make_hac_critic
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater

__all__ = ["HAC", "HACLevel", "HACLevelEpisodes", "HACPolicy", "make_hac"]


def _vector(value, size: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32)
    if t.ndim == 0:
        t = t.expand(size)
    if t.shape != (size,) or not torch.isfinite(t).all():
        raise ValueError(f"{name} must be a number or {size} finite numbers, got {value!r}")
    return t.clone()


def _key(prefix: NestedKey, *entries: str) -> NestedKey:
    return unravel_key((*((prefix,) if isinstance(prefix, str) else prefix), *entries))


class HACLevelEpisodes(Transform):
    """HAC's levels as env state: goals, attempt counters and the attempts of each level's episode.

    For every env of the batch it carries, under ``state_key`` (``k`` levels, level 0 first; each
    entry holds all levels at once, so that a step costs the same few tensor operations for any
    ``k``):

    * ``goal_key`` ``[*B, k, G]``: each level's goal, in its first ``G_i`` entries (``G_i`` is
      ``len(end_goal_dims)`` for the top level, ``len(subgoal_dims)`` below; ``G`` the larger). The
      top level's is the end goal, set at reset from ``end_goal_key`` or ``end_goal``; the others
      are written by the level above (:class:`HACPolicy`); :meth:`goal` reads one;
    * ``"attempts"`` ``[*B, k]``: the actions each level has taken towards its current goal
      (``<= H``);
    * ``"ended"`` ``[*B, k]``: the level's episode ended at the last step (all True after a reset:
      every level picks a new action, every level below the top gets a new goal);
    * ``"tested"`` ``[*B, k]``: the level's current subgoal is being tested (written by the policy;
      always False at level 0);
    * ``"episodes"`` ``[*B, k, H, 2 * obs + A + 1]``: the attempts of each level's current episode,
      each row the observation where the attempt started, the action (in the first ``A_i`` of ``A``
      entries), the observation where it ended and the test flag; the first ``attempts`` rows are
      filled (:meth:`unpack_episodes` splits them);
    * ``"steps"``: env steps of the HAC episode so far; ``"success"`` (under ``"next"``): the end
      goal is met.

    After each env step, bottom up: level 0's attempt is over; a level whose attempt is over records
    it, and its episode ends when it has used its ``H`` attempts, when its goal or the goal of any
    level above is met (per dimension ``|s - g| <= threshold`` on the level's goal dimensions), or
    when the env is done; that end is the end of the attempt of the level above. When the top
    level's episode ends, the env's ``done`` is set (``truncated`` unless the env terminated), so a
    collector resets it. All of it is reset through the reset mask.

    Everything is computed under ``"next"``: the root entries the policy wrote are read, never
    changed. The carried entries are declared in the observation spec and in the state spec (so
    :class:`~torchrl.envs.SerialEnv` and :class:`~torchrl.envs.ParallelEnv` forward them to workers
    that hold this transform). It has no ``forward`` on stored transitions.

    Keyword Args:
        num_levels (int): ``k >= 1``.
        horizon (int): ``H``, attempts per level per goal.
        end_goal_dims / subgoal_dims (sequence of int): the observation indices of the end-goal
            space (the top level's goal) and of the subgoal space (the other levels' goals, the
            actions of the levels above 0).
        end_threshold / subgoal_threshold (float or sequence of float): the goal tests' tolerances.
        end_goal (sequence of float, optional): a fixed end goal; or
        end_goal_key (NestedKey, optional): the observation entry that holds each episode's end
            goal.
        observation_key (NestedKey): the state ``s``. Default ``"observation"``.
        action_key (NestedKey): the env's (level 0's) action. Default ``"action"``.
        goal_key (NestedKey): the name of the levels' goal entry. Default ``"goal"``.
        state_key (NestedKey): where the levels' state lives. Default ``"hac"``.
        done_key / terminated_key / truncated_key (NestedKey): the env's done flags.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> transform = HACLevelEpisodes(num_levels=2, horizon=2, end_goal_dims=[0, 1],
        ...                              subgoal_dims=[0, 1], end_threshold=0.2,
        ...                              subgoal_threshold=0.2, end_goal_key="target")
        >>> base = PointNavEnv(batch_size=[2], target=(3.0, 0.0), start_noise=0.0)
        >>> env = TransformedEnv(base, transform)
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> transform.goal(td, 1)[0], td["hac", "ended"].all()  # the top level's goal: the target
        (tensor([3., 0.]), tensor(True))
        >>> # what level 1 proposes to level 0
        >>> td["hac", "goal"][:, 0] = torch.tensor([[0.5, 0.0], [0.0, 3.0]])
        >>> td["action"] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # both points move 0.5 in x
        >>> nxt = env.step(td)["next"]
        >>> nxt["hac", "ended"]  # env 0 reached its subgoal: level 0's episode is over there
        tensor([[ True, False],
                [False, False]])
        >>> nxt["hac", "attempts"]
        tensor([[1, 1],
                [1, 1]])
        >>> level0 = transform.unpack_episodes(nxt["hac", "episodes"], 0)
        >>> level0["next_observation"][0, 0]  # where env 0's level-0 attempt ended
        tensor([0.5000, 0.0000])
    """

    def __init__(
        self,
        *,
        num_levels: int,
        horizon: int,
        end_goal_dims: Sequence[int],
        subgoal_dims: Sequence[int],
        end_threshold: float | Sequence[float],
        subgoal_threshold: float | Sequence[float],
        end_goal: Sequence[float] | None = None,
        end_goal_key: NestedKey | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        goal_key: NestedKey = "goal",
        state_key: NestedKey = "hac",
        done_key: NestedKey = "done",
        terminated_key: NestedKey = "terminated",
        truncated_key: NestedKey = "truncated",
    ):
        self.num_levels = check_positive_int(num_levels, "num_levels")
        self.horizon = check_positive_int(horizon, "horizon")
        self.end_goal_dims = check_goal_dims(end_goal_dims, name="end_goal_dims")
        self.subgoal_dims = check_goal_dims(subgoal_dims, name="subgoal_dims")
        self.end_threshold = _vector(end_threshold, len(self.end_goal_dims), "end_threshold")
        self.subgoal_threshold = _vector(subgoal_threshold, len(self.subgoal_dims),
                                         "subgoal_threshold")
        if (self.end_threshold < 0).any() or (self.subgoal_threshold < 0).any():
            raise ValueError("end_threshold and subgoal_threshold must be >= 0")
        if (end_goal is None) == (end_goal_key is None):
            raise ValueError("give exactly one of end_goal (a fixed goal) and end_goal_key (the "
                             "goal's observation key)")
        self.end_goal = None
        if end_goal is not None:
            self.end_goal = _vector(end_goal, len(self.end_goal_dims), "end_goal")
        self.end_goal_key = None
        if end_goal_key is not None:
            self.end_goal_key = check_key(end_goal_key, "end_goal_key")
        self.observation_key = check_key(observation_key, "observation_key")
        self.action_key = check_key(action_key, "action_key")
        self.goal_key = check_key(goal_key, "goal_key")
        self.state_key = check_key(state_key, "state_key")
        self.done_key = check_key(done_key, "done_key")
        self.terminated_key = check_key(terminated_key, "terminated_key")
        self.truncated_key = check_key(truncated_key, "truncated_key")
        super().__init__(in_keys=[self.observation_key, self.action_key, self.state_key],
                         out_keys=[self.state_key, self.done_key, self.truncated_key])

    # ---------------------------------------------------------------- layout
    def key(self, entry: str) -> NestedKey:
        """The key of an entry of the levels' state (``goal_key``, ``"attempts"``, ...)."""
        return _key(self.state_key, entry)

    @property
    def goal_size(self) -> int:
        """``G``: the goal entry's last size, the larger of the two goal spaces."""
        return max(len(self.end_goal_dims), len(self.subgoal_dims))

    def goal_dims(self, level: int) -> list[int]:
        """The observation indices of level ``level``'s goal space."""
        return self.end_goal_dims if level == self.num_levels - 1 else self.subgoal_dims

    def threshold(self, level: int) -> torch.Tensor:
        return self.end_threshold if level == self.num_levels - 1 else self.subgoal_threshold

    def project(self, level: int, observation: torch.Tensor) -> torch.Tensor:
        """``observation`` in level ``level``'s goal space."""
        return observation[..., self.goal_dims(level)]

    def goal(self, tensordict: TensorDictBase, level: int) -> torch.Tensor:
        """Level ``level``'s goal ``[*B, G_i]`` in ``tensordict``'s levels' state."""
        return tensordict.get(self.key(self.goal_key))[..., level, :len(self.goal_dims(level))]

    @staticmethod
    def unpack_episodes(episodes: torch.Tensor, level: int, observation_dim: int | None = None,
                        action_dim: int | None = None) -> dict[str, torch.Tensor]:
        """Level ``level``'s attempts in the ``"episodes"`` record ``[..., k, H, 2 * obs + A + 1]``:
        its ``observation``, ``action`` (the first ``action_dim`` entries; all ``A`` when ``None``),
        ``next_observation`` and ``tested`` (bool). ``observation_dim`` defaults to what the
        record's width leaves when ``A`` equals it."""
        rows = episodes[..., level, :, :]
        width = rows.shape[-1]
        o = (width - 1) // 3 if observation_dim is None else observation_dim
        a = width - 1 - 2 * o
        if a < 1:
            raise ValueError(f"an episodes record of width {width} cannot hold observations of {o} "
                             "entries")
        return {"observation": rows[..., :o], "action": rows[..., o:o + (action_dim or a)],
                "next_observation": rows[..., o + a:2 * o + a], "tested": rows[..., -1:] > 0.5}

    def _constant(self, name, device: torch.device, make) -> torch.Tensor:
        """``make()`` on ``device``, built once: steps run thousands of times on the same ones."""
        cache = self.__dict__.setdefault("_constants", {})
        key = (name, device)
        if key not in cache:
            cache[key] = make().to(device)
        return cache[key]

    def _goal_index(self) -> torch.Tensor:
        """``[k, G]`` observation indices of each level's goal space (padded with the first one)."""
        dims = [self.goal_dims(i) for i in range(self.num_levels)]
        rows = [d + d[:1] * (self.goal_size - len(d)) for d in dims]
        return torch.tensor(rows)

    def _goal_tolerance(self) -> torch.Tensor:
        """``[k, G]`` thresholds, ``inf`` on the padding: padded entries always pass the test."""
        rows = [torch.cat([self.threshold(i),
                           torch.full((self.goal_size - len(self.goal_dims(i)),), float("inf"))])
                for i in range(self.num_levels)]
        return torch.stack(rows)

    def _action_size(self, action_dim: int) -> int:
        return action_dim if self.num_levels == 1 else max(action_dim, len(self.subgoal_dims))

    # ---------------------------------------------------------------- specs
    def _specs(self, observation_spec: Composite, action_spec: TensorSpec,
               with_success: bool) -> Composite:
        keys = list(observation_spec.keys(True, True))
        if self.observation_key not in keys:
            raise ValueError(f"observation_key {self.observation_key!r} is not in the env's "
                             f"observation spec; available keys are {keys}")
        if self.end_goal_key is not None:
            if self.end_goal_key not in keys:
                raise ValueError(f"end_goal_key {self.end_goal_key!r} is not in the env's "
                                 f"observation spec; available keys are {keys}")
            if observation_spec[self.end_goal_key].shape[-1] != len(self.end_goal_dims):
                raise ValueError(f"end_goal_key {self.end_goal_key!r} must have "
                                 f"{len(self.end_goal_dims)} entries (one per end_goal_dims)")
        obs_spec = observation_spec[self.observation_key]
        obs_dim = obs_spec.shape[-1]
        for dims, name in ((self.end_goal_dims, "end_goal_dims"),
                           (self.subgoal_dims, "subgoal_dims")):
            check_goal_dims(dims, obs_dim, name)
        batch, device, dtype = observation_spec.shape, obs_spec.device, obs_spec.dtype
        k, H = self.num_levels, self.horizon
        width = 2 * obs_dim + self._action_size(action_spec.shape[-1]) + 1
        spec = Composite(shape=batch, device=device)
        spec[self.goal_key] = Unbounded(shape=(*batch, k, self.goal_size), dtype=dtype,
                                        device=device)
        spec["attempts"] = Unbounded(shape=(*batch, k), dtype=torch.long, device=device)
        spec["ended"] = Categorical(2, shape=(*batch, k), dtype=torch.bool, device=device)
        spec["tested"] = Categorical(2, shape=(*batch, k), dtype=torch.bool, device=device)
        spec["episodes"] = Unbounded(shape=(*batch, k, H, width), dtype=dtype, device=device)
        spec["steps"] = Unbounded(shape=(*batch, 1), dtype=torch.long, device=device)
        if with_success:
            spec["success"] = Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device)
        return spec

    def _parent_action_spec(self, full_action_spec: Composite) -> TensorSpec:
        if self.action_key not in full_action_spec.keys(True, True):
            raise ValueError(f"action_key {self.action_key!r} is not in the env's action spec; "
                             f"available keys are {list(full_action_spec.keys(True, True))}")
        return full_action_spec[self.action_key]

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self._parent_action_spec(self.parent.full_action_spec)
        observation_spec[self.state_key] = self._specs(observation_spec, action_spec,
                                                       with_success=True)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # The policy writes goals and test flags before the step and this transform reads the whole
        # carried state: state entries, so that batched envs forward them to their workers.
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        action_spec = self._parent_action_spec(input_spec["full_action_spec"])
        state_spec[self.state_key] = self._specs(self.parent.full_observation_spec, action_spec,
                                                 with_success=False)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        for key in (self.done_key, self.terminated_key, self.truncated_key):
            if key not in done_spec.keys(True, True):
                raise ValueError(f"{key!r} is not in the env's done spec "
                                 f"({list(done_spec.keys(True, True))}): HAC ends episodes by "
                                 "truncation and needs done, terminated and truncated")
        return done_spec

    # ---------------------------------------------------------------- env hooks
    def _fresh(self, tensordict_reset: TensorDictBase) -> TensorDict:
        """The carried state of a new episode, for every env of the batch."""
        obs = tensordict_reset.get(self.observation_key)
        batch, device = tensordict_reset.batch_size, obs.device
        k, H = self.num_levels, self.horizon
        if self.end_goal_key is not None:
            end_goal = tensordict_reset.get(self.end_goal_key).to(obs.dtype)
        else:
            end_goal = self.end_goal.to(device=device, dtype=obs.dtype).expand(*batch, -1)
        goals = obs.new_zeros(*batch, k, self.goal_size)
        goals[..., k - 1, :end_goal.shape[-1]] = end_goal
        action_dim = self._parent_action_spec(self.parent.full_action_spec).shape[-1]
        width = 2 * obs.shape[-1] + self._action_size(action_dim) + 1
        return TensorDict(
            {self.goal_key: goals,
             "attempts": torch.zeros(*batch, k, dtype=torch.long, device=device),
             "ended": torch.ones(*batch, k, dtype=torch.bool, device=device),
             "tested": torch.zeros(*batch, k, dtype=torch.bool, device=device),
             "episodes": obs.new_zeros(*batch, k, H, width),
             "steps": torch.zeros(*batch, 1, dtype=torch.long, device=device),
             "success": torch.zeros(*batch, 1, dtype=torch.bool, device=device)},
            batch_size=batch, device=device)

    def _reset(self, tensordict: TensorDictBase,
               tensordict_reset: TensorDictBase) -> TensorDictBase:
        fresh = self._fresh(tensordict_reset)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        old = None if tensordict is None else tensordict.get(self.state_key, None)
        if mask is not None and old is not None and not mask.all():
            # A partial reset: the envs not reset keep their state.
            mask = mask.reshape(tensordict_reset.batch_size)
            for key in fresh.keys(True, True):
                if key in old.keys(True, True):
                    new = fresh.get(key)
                    m = mask.reshape(*mask.shape, *([1] * (new.ndim - mask.ndim)))
                    fresh.set(key, torch.where(m, new, old.get(key)))
        tensordict_reset.set(self.state_key, fresh)
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        k, H = self.num_levels, self.horizon
        state = tensordict.get(self.state_key)
        s = tensordict.get(self.observation_key)
        s_next = next_tensordict.get(self.observation_key)
        terminated = next_tensordict.get(self.terminated_key)
        env_done = next_tensordict.get(self.done_key)
        device = s.device
        goals = state.get(self.goal_key)  # [*B, k, G]
        index = self._constant("goal_index", device, self._goal_index)
        tolerance = self._constant("goal_tolerance", device, self._goal_tolerance)
        reached = ((s_next[..., index] - goals).abs() <= tolerance).all(-1)  # [*B, k]
        # above[i]: the goal of level i or of a level above it is met.
        above = reached.flip(-1).cumsum(-1).flip(-1) > 0
        ended_before, tested = state.get("ended"), state.get("tested")
        first = torch.ones_like(env_done)
        # Level i acted where the episode of level i-1 had ended.
        acted = torch.cat([first, ended_before[..., :-1]], dim=-1)
        attempts = torch.where(ended_before, 0, state.get("attempts")) + acted.long()
        over = (attempts >= H) | above | env_done
        # A level's episode can end only where the level below's did.
        ended = over.long().cumprod(-1).bool()
        attempt_over = torch.cat([first, ended[..., :-1]], dim=-1)
        # Each level's attempt as a record row: its start, action, end and test flag ([*B, k, D]).
        record = state.get("episodes")  # [*B, k, H, D]
        obs_dim, width = s.shape[-1], record.shape[-1]
        action_size = width - 1 - 2 * obs_dim
        action = tensordict.get(self.action_key)
        actions = [torch.nn.functional.pad(action, (0, action_size - action.shape[-1]))]
        if k > 1:  # level i's action is level i-1's goal
            actions.append(torch.nn.functional.pad(goals[..., :k - 1, :len(self.subgoal_dims)],
                                                   (0, action_size - len(self.subgoal_dims))))
        actions = torch.cat([actions[0].unsqueeze(-2), *actions[1:]], dim=-2)
        shape = (*s.shape[:-1], k, obs_dim)
        row = torch.cat([s.unsqueeze(-2).expand(shape), actions, s_next.unsqueeze(-2).expand(shape),
                         tested.unsqueeze(-1).to(s.dtype)], dim=-1)
        # Written when the level acts: where the attempt starts, the action and the test flag; when
        # its attempt is over: where it ended. Both into the row of the attempt.
        starts = self._constant(("starts", width), device, lambda: torch.cat([
            torch.ones(obs_dim + action_size, dtype=torch.bool),
            torch.zeros(obs_dim, dtype=torch.bool),
            torch.ones(1, dtype=torch.bool)]))
        # [*B, k, D]
        columns = (acted.unsqueeze(-1) & starts) | (attempt_over.unsqueeze(-1) & ~starts)
        slots = self._constant("slots", device, lambda: torch.arange(H))
        at = slots == (attempts - 1).unsqueeze(-1)  # [*B, k, H]
        write = at.unsqueeze(-1) & columns.unsqueeze(-2)  # [*B, k, H, D]
        out = TensorDict(
            {self.goal_key: goals, "attempts": attempts, "ended": ended, "tested": tested,
             "episodes": torch.where(write, row.unsqueeze(-2), record),
             "steps": state.get("steps") + 1,
             "success": reached[..., -1:]},
            batch_size=state.batch_size, device=state.device)
        next_tensordict.set(self.state_key, out)
        truncated = next_tensordict.get(self.truncated_key) | (ended[..., -1:] & ~terminated)
        next_tensordict.set(self.truncated_key, truncated)
        next_tensordict.set(self.done_key, env_done | truncated)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("HACLevelEpisodes runs inside an env (it carries state from step to "
                           "step); it has no forward on stored transitions: use HAC.extend on "
                           "collected frames")


class HACPolicy(TensorDictModuleBase):
    """HAC's acting policy over the levels' state that :class:`HACLevelEpisodes` carries.

    Top down, at every env step: level ``i > 0`` acts where the episode of level ``i - 1`` ended
    (its attempt is over); its action is the new goal of level ``i - 1``. Level 0 acts at every step
    and writes the env's action. A level's goal is the top level's end goal or the subgoal the level
    above wrote.

    Exploration is on under ``ExplorationType.RANDOM`` or with no exploration type set (as TorchRL's
    exploration modules; collectors set RANDOM), off under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)``. When on, a level that is not under a
    subgoal test takes a uniform random action in its box with probability ``random_action_prob``,
    else the actor's action plus Gaussian noise (std ``noise``), clipped to the box; a new subgoal
    is tested with probability ``subgoal_test_prob``; the levels below a tested subgoal act without
    noise (and a subgoal proposed under a tested one is tested too), as in the paper.

    Args:
        actors (sequence of TensorDictModule): per level, level 0 first, a deterministic actor whose
            ``module`` maps ``(observation, goal)`` to the level's action.
        low / high / noise (sequence of Tensor): per level, the action box and the noise std (above
            level 0 the box is the subgoal space).

    Keyword Args:
        end_goal_size (int): the size of the top level's goal.
        random_action_prob (float): probability of a uniform random action while exploring.
        subgoal_test_prob (float): ``lambda``, probability of testing a new subgoal.
        generator (torch.Generator, optional): the source of the exploration draws.
        observation_key, action_key, goal_key, state_key (NestedKey): as in
            :class:`HACLevelEpisodes`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_hrl.modules.networks import make_actor
        >>> box = Bounded(-1.0, 1.0, shape=(2,))
        >>> actors = [make_actor(["observation", "goal"], "action", box, 4, num_cells=(8,))
        ...           for _ in range(2)]
        >>> policy = HACPolicy(actors, [box.low] * 2, [box.high] * 2, [torch.full((2,), 0.1)] * 2,
        ...                    end_goal_size=2)
        >>> td = TensorDict(observation=torch.zeros(3, 2), hac=TensorDict(
        ...     goal=torch.zeros(3, 2, 2), ended=torch.tensor([[True, False]] * 3),
        ...     tested=torch.zeros(3, 2, dtype=torch.bool), batch_size=[3]), batch_size=[3])
        >>> out = policy(td)  # level 0's episode ended: level 1 proposes new subgoals, level 0 acts
        >>> out["action"].shape, bool((out["hac", "goal"][:, 0] != 0).all())
        (torch.Size([3, 2]), True)
    """

    def __init__(
        self,
        actors: Sequence[TensorDictModule],
        low: Sequence[torch.Tensor],
        high: Sequence[torch.Tensor],
        noise: Sequence[torch.Tensor],
        *,
        end_goal_size: int,
        random_action_prob: float = 0.2,
        subgoal_test_prob: float = 0.3,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        goal_key: NestedKey = "goal",
        state_key: NestedKey = "hac",
    ):
        super().__init__()
        k = len(actors)
        if k == 0 or not (len(low) == len(high) == len(noise) == k):
            raise ValueError(f"actors, low, high and noise must be non-empty and of one length, "
                             f"got {len(actors)}, {len(low)}, {len(high)} and {len(noise)}")
        for name, p in (("random_action_prob", random_action_prob),
                        ("subgoal_test_prob", subgoal_test_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        self.actors = nn.ModuleList(actors)
        for i in range(k):
            self.register_buffer(f"low{i}", torch.as_tensor(low[i], dtype=torch.float32).clone())
            self.register_buffer(f"high{i}", torch.as_tensor(high[i], dtype=torch.float32).clone())
            self.register_buffer(f"noise{i}",
                                 torch.as_tensor(noise[i], dtype=torch.float32).clone())
        self.end_goal_size = check_positive_int(end_goal_size, "end_goal_size")
        self.action_dims = [int(torch.as_tensor(b).shape[-1]) for b in low]
        self.random_action_prob = float(random_action_prob)
        self.subgoal_test_prob = float(subgoal_test_prob)
        self.generator = generator if generator is not None else torch.Generator()
        self.observation_key = check_key(observation_key, "observation_key")
        self.action_key = check_key(action_key, "action_key")
        self.goal_key = check_key(goal_key, "goal_key")
        self.state_key = check_key(state_key, "state_key")
        goals, ended, tested = (_key(self.state_key, name)
                                for name in (self.goal_key, "ended", "tested"))
        self.in_keys = [self.observation_key, goals, ended, tested]
        self.out_keys = [self.action_key, goals, tested]

    @property
    def num_levels(self) -> int:
        return len(self.actors)

    def _rand(self, shape, device) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator, device=self.generator.device).to(device)

    def act(self, level: int, observation: torch.Tensor, goal: torch.Tensor,
            explore: torch.Tensor | None = None) -> torch.Tensor:
        """Level ``level``'s action; exploratory where the mask ``explore`` ``[*B, 1]`` is True."""
        with torch.no_grad():
            action = self.actors[level].module(observation, goal)
        if explore is None:
            return action
        low, high = getattr(self, f"low{level}"), getattr(self, f"high{level}")
        noise = getattr(self, f"noise{level}")
        shape, device = action.shape, action.device
        uniform = low + (high - low) * self._rand(shape, device)
        gaussian = torch.randn(shape, generator=self.generator,
                               device=self.generator.device).to(device)
        noisy = torch.maximum(torch.minimum(action + gaussian * noise, high), low)
        random_action = self._rand((*shape[:-1], 1), device) < self.random_action_prob
        return torch.where(explore, torch.where(random_action, uniform, noisy), action)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        explore = exploration_type() in (None, ExplorationType.RANDOM)
        k = self.num_levels
        obs = tensordict.get(self.observation_key)
        goals_key, tested_key = _key(self.state_key, self.goal_key), _key(self.state_key, "tested")
        goals, tested = tensordict.get(goals_key), tensordict.get(tested_key)
        ended = tensordict.get(_key(self.state_key, "ended"))
        goal = goals[..., k - 1, :self.end_goal_size]
        testing = torch.zeros_like(ended[..., :1])  # the top level is never under a test
        changed = False
        for i in range(k - 1, 0, -1):
            size = self.action_dims[i]
            subgoal, test = goals[..., i - 1, :size], tested[..., i:i + 1]
            acts = ended[..., i - 1:i]  # level i-1's episode ended: level i's attempt is over
            if acts.any():
                action = self.act(i, obs, goal, ~testing if explore else None)
                new_test = testing
                if explore:
                    draw = self._rand(testing.shape, obs.device)
                    new_test = testing | (draw < self.subgoal_test_prob)
                if not changed:  # never write into the tensors the env handed over
                    goals, tested, changed = goals.clone(), tested.clone(), True
                subgoal = torch.where(acts, action, subgoal)
                test = torch.where(acts, new_test, test)
                goals[..., i - 1, :size] = subgoal
                tested[..., i:i + 1] = test
            goal, testing = subgoal, test
        if changed:
            tensordict.set(goals_key, goals)
            tensordict.set(tested_key, tested)
        tensordict.set(self.action_key, self.act(0, obs, goal, ~testing if explore else None))
        return tensordict


@dataclass
class HACLevel:
    """One level of the hierarchy.

    Attributes:
        actor: the level's deterministic policy ``(observation, goal) -> action``.
        loss: its :class:`~torchrl_hrl.objectives.hac.HACLoss`.
        updater: the :class:`~torchrl_hrl.objectives.off_policy_updater.OffPolicyUpdater` that
            trains it.
        buffer: its TorchRL replay buffer of HAC transitions.
        builder: the :class:`~torchrl_hrl.data.hindsight.HindsightTransitions` that turns its
            episodes into those transitions.
    """

    actor: TensorDictModule
    loss: HACLoss
    updater: OffPolicyUpdater
    buffer: ReplayBuffer
    builder: HindsightTransitions


@dataclass
class HAC:
    """The assembled ``k``-level agent; build it with :func:`make_hac`.

    Attributes:
        policy: the :class:`HACPolicy` a collector runs (explores under ``ExplorationType.RANDOM``).
        levels: the :class:`HACLevel` s, level 0 (primitive actions) first.
        transform: a template :class:`HACLevelEpisodes`; append :meth:`make_transform` (a fresh
            copy) to each env the policy acts in.
        generator: the torch.Generator behind exploration, subgoal-test draws and hindsight goals.
        observation_dim: the size of the observation (to read the levels' episode records).
        episodes: HAC episodes (top-level episodes) stored so far.
    """

    policy: HACPolicy
    levels: list[HACLevel]
    transform: HACLevelEpisodes
    generator: torch.Generator
    observation_dim: int
    episodes: int = field(default=0)

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    @property
    def horizon(self) -> int:
        return self.transform.horizon

    def make_transform(self) -> HACLevelEpisodes:
        """A fresh :class:`HACLevelEpisodes` for one env (train or eval)."""
        return self.transform.clone()

    def level_episodes(self, level: int, frames: TensorDictBase) -> TensorDict | None:
        """The episodes of ``level`` that ended in ``frames``, as its builder's ``[N, H]`` input
        (``None`` if none did)."""
        t = self.transform
        ended = frames.get(("next", *t.key("ended")))[..., level]
        if not ended.any():
            return None
        nxt = frames.get("next")[ended]
        record = t.unpack_episodes(nxt.get(t.key("episodes")), level, self.observation_dim,
                                   self.policy.action_dims[level])
        n, H = record["observation"].shape[:2]
        b = self.levels[level].builder
        episodes = TensorDict(batch_size=[n, H], device=nxt.device)
        episodes.set(b.observation_key, record["observation"])
        episodes.set(b.goal_key, t.goal(nxt, level).unsqueeze(-2).expand(n, H, -1))
        episodes.set(b.action_key, record["action"])
        episodes.set(b.next_observation_key, record["next_observation"])
        episodes.set(b.achieved_goal_key, t.project(level, record["next_observation"]))
        if level > 0:
            episodes.set(b.achieved_action_key, t.project(level - 1, record["next_observation"]))
            episodes.set(b.tested_key, record["tested"])
        attempts = nxt.get(t.key("attempts"))[:, level:level + 1]
        episodes.set(b.mask_key, torch.arange(H, device=nxt.device) < attempts)
        return episodes

    def extend(self, frames: TensorDictBase) -> dict[str, torch.Tensor]:
        """Store the transitions of the level episodes that ended in ``frames`` (a collector batch).

        Returns the HAC episodes that ended there: their ``success`` and ``steps``, one entry each.
        """
        frames = frames.reshape(-1)
        for i, lv in enumerate(self.levels):
            episodes = self.level_episodes(i, frames)
            if episodes is not None:
                lv.buffer.extend(lv.builder(episodes, generator=self.generator))
        t = self.transform
        ended = frames.get(("next", *t.key("ended")))[..., -1]
        self.episodes += int(ended.sum())
        return {"success": frames.get(("next", *t.key("success")))[ended].squeeze(-1),
                "steps": frames.get(("next", *t.key("steps")))[ended].squeeze(-1)}

    def update(self, num_updates: int) -> dict[str, float]:
        """``num_updates`` minibatch updates per level with data; the mean losses per level."""
        metrics: dict[str, float] = {}
        for i, lv in enumerate(self.levels):
            if len(lv.buffer) == 0 or num_updates == 0:
                continue
            sums: dict[str, float] = {}
            for _ in range(num_updates):
                out = lv.updater.step(lv.buffer.sample())
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
            metrics.update({f"level{i}/{k}": v / num_updates for k, v in sums.items()})
        return metrics

    def evaluate(self, env: EnvBase, *, max_steps: int | None = None) -> dict[str, torch.Tensor]:
        """A deterministic HAC episode in each env of ``env`` (no noise, no tests, nothing stored).

        ``env`` holds a :meth:`make_transform`; it is reset first (seed it before for fixed starts).
        Returns ``success`` and ``steps`` per env of the batch, on the env's device.
        """
        t = self.transform
        max_steps = max_steps or self.horizon ** self.num_levels
        device = self.generator.device
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.reset()
            finished = torch.zeros(td.batch_size.numel(), dtype=torch.bool, device=td.device)
            success = torch.zeros_like(finished)
            steps = torch.zeros(finished.shape, dtype=torch.long, device=td.device)
            for _ in range(max_steps):
                acted = self.policy(td.to(device)).to(td.device)
                td, td_next = env.step_and_maybe_reset(acted)
                nxt = td.get("next")
                ended = nxt.get(t.key("ended"))[..., -1].reshape(-1)
                new = ended & ~finished
                success = torch.where(new, nxt.get(t.key("success")).reshape(-1), success)
                steps = torch.where(new, nxt.get(t.key("steps")).reshape(-1), steps)
                finished = finished | ended
                if finished.all():
                    break
                td = td_next
        return {"success": success, "steps": steps}

    def state_dict(self) -> dict:
        return {
            "levels": [{"updater": lv.updater.state_dict(),
                        "buffer": replay_buffer_state(lv.buffer)}
                       for lv in self.levels],
            "generator": self.generator.get_state(),
            "episodes": self.episodes,
        }

    def load_state_dict(self, state: dict) -> None:
        for lv, s in zip(self.levels, state["levels"], strict=True):
            lv.updater.load_state_dict(s["updater"])
            load_replay_buffer_state(lv.buffer, s["buffer"])
        self.generator.set_state(state["generator"])
        self.episodes = int(state["episodes"])


def make_hac(
    observation_spec: Composite,
    action_spec: TensorSpec,
    *,
    num_levels: int = 2,
    horizon: int = 10,
    end_goal_dims: Sequence[int],
    subgoal_dims: Sequence[int],
    end_threshold: float | Sequence[float],
    subgoal_threshold: float | Sequence[float],
    subgoal_low: float | Sequence[float],
    subgoal_high: float | Sequence[float],
    end_goal: Sequence[float] | None = None,
    end_goal_key: NestedKey | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    goal_key: NestedKey = "goal",
    state_key: NestedKey = "hac",
    num_cells: Sequence[int] = (64, 64, 64),
    actor_lr: float = 1e-3,
    critic_lr: float = 1e-3,
    gamma: float = 0.98,
    tau: float = 0.05,
    batch_size: int = 256,
    buffer_size: int = 200_000,
    action_noise: float = 0.1,
    subgoal_noise: float = 0.1,
    random_action_prob: float = 0.2,
    subgoal_test_prob: float = 0.3,
    num_hindsight_goals: int = 3,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> HAC:
    """Build a ``num_levels``-level HAC agent from an env's specs.

    Args:
        observation_spec (Composite): the env's observation spec (any batch size); its
            ``observation_key`` holds the state ``s``.
        action_spec (TensorSpec): the env's Bounded action spec, or a Composite holding it under
            ``action_key`` (``env.full_action_spec``).

    Keyword Args:
        num_levels (int): ``k >= 1`` (1 is goal-conditioned DDPG with HER).
        horizon (int): ``H``, attempts per level per goal; Q-values lie in ``[-H, 0]``.
        end_goal_dims / subgoal_dims: the state indices that form the end-goal space (the top
            level's goal) and the subgoal space (the other levels' goals, the actions of levels
            above 0).
        end_threshold / subgoal_threshold: per-dimension tolerances of the goal tests.
        subgoal_low / subgoal_high: the box the subgoals are drawn from.
        end_goal: a fixed end goal; or ``end_goal_key``: the observation key holding each episode's
            goal.
        observation_key, action_key: the env's state and action entries.
        goal_key (NestedKey): the goals' entry: all levels' goals under ``state_key`` in the env,
            each level's goal in its stored transitions.
        state_key (NestedKey): where the env carries the levels' state (:class:`HACLevelEpisodes`).
        num_cells, actor_lr, critic_lr, gamma, tau, batch_size, buffer_size: the DDPG settings per
            level (``tau``: SoftUpdate of the target critic; ``1.0`` means none, as in the paper).
        action_noise / subgoal_noise: Gaussian exploration std, as a fraction of the box's
            half-width.
        random_action_prob: probability of a uniform random action while exploring.
        subgoal_test_prob: ``lambda``, the probability of testing a subgoal.
        num_hindsight_goals: hindsight goals per level episode (HER).
        seed: seeds the exploration generator (networks take torch's global seed).
        device: where the networks, the replay buffers and the exploration draws live.

    Examples:
        >>> import torch
        >>> from torchrl.collectors import Collector
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> base = PointNavEnv(batch_size=[4], max_steps=16, target=(1.0, 1.0))
        >>> agent = make_hac(base.observation_spec, base.action_spec, num_levels=2, horizon=4,
        ...                  end_goal_dims=[0, 1], subgoal_dims=[0, 1], end_threshold=0.5,
        ...                  subgoal_threshold=0.3, subgoal_low=-10.0, subgoal_high=10.0,
        ...                  end_goal_key="target", num_cells=(16,), batch_size=8)
        >>> env = TransformedEnv(base, agent.make_transform())
        >>> collector = Collector(env, agent.policy, frames_per_batch=64, total_frames=64,
        ...                       auto_register_policy_transforms=False)
        >>> for frames in collector:
        ...     episodes = agent.extend(frames)
        >>> collector.shutdown()
        >>> bool((episodes["steps"] <= 16).all()), len(agent.levels[0].buffer) > 0
        (True, True)
        >>> sorted(agent.update(2))[:2]
        ['level0/loss_actor', 'level0/loss_value']
    """
    k = check_positive_int(num_levels, "num_levels")
    H = check_positive_int(horizon, "horizon")
    observation_key = check_key(observation_key, "observation_key")
    action_key = check_key(action_key, "action_key")
    goal_key = check_key(goal_key, "goal_key")
    if not isinstance(observation_spec, Composite):
        raise TypeError(f"observation_spec must be a Composite spec (env.observation_spec), got "
                        f"{type(observation_spec).__name__}")
    if observation_key not in observation_spec.keys(True, True):
        raise ValueError(f"observation_key {observation_key!r} is not in observation_spec; "
                         f"available keys are {list(observation_spec.keys(True, True))}")
    if isinstance(action_spec, Composite):
        if action_key not in action_spec.keys(True, True):
            raise ValueError(f"action_key {action_key!r} is not in action_spec; available keys are "
                             f"{list(action_spec.keys(True, True))}")
        action_spec = action_spec[action_key]
    if goal_key in (observation_key, action_key):
        raise ValueError(f"goal_key {goal_key!r} must differ from observation_key and action_key: "
                         "stored transitions hold all three")
    obs_dim = int(observation_spec[observation_key].shape[-1])
    end_dims = check_goal_dims(end_goal_dims, obs_dim, "end_goal_dims")
    sub_dims = check_goal_dims(subgoal_dims, obs_dim, "subgoal_dims")
    sub_thr = _vector(subgoal_threshold, len(sub_dims), "subgoal_threshold")
    sub_low = _vector(subgoal_low, len(sub_dims), "subgoal_low")
    sub_high = _vector(subgoal_high, len(sub_dims), "subgoal_high")
    if not (sub_low < sub_high).all():
        raise ValueError(f"subgoal_low must be < subgoal_high, got {sub_low.tolist()} and "
                         f"{sub_high.tolist()}")
    if end_goal_key is not None:
        end_goal_key = check_key(end_goal_key, "end_goal_key")
        if end_goal_key not in observation_spec.keys(True, True):
            raise ValueError(f"end_goal_key {end_goal_key!r} is not in observation_spec")
        if observation_spec[end_goal_key].shape[-1] != len(end_dims):
            raise ValueError(f"end_goal_key {end_goal_key!r} must have {len(end_dims)} dims "
                             "(end_goal_dims)")
    for name, v in (("action_noise", action_noise), ("subgoal_noise", subgoal_noise)):
        if v < 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
    check_positive_int(batch_size, "batch_size")
    check_positive_int(buffer_size, "buffer_size")
    transform = HACLevelEpisodes(
        num_levels=k, horizon=H, end_goal_dims=end_dims, subgoal_dims=sub_dims,
        end_threshold=end_threshold, subgoal_threshold=sub_thr, end_goal=end_goal,
        end_goal_key=end_goal_key, observation_key=observation_key, action_key=action_key,
        goal_key=goal_key, state_key=state_key)
    device = torch.device(device)
    generator = torch.Generator(device=device).manual_seed(int(seed))

    act_low, act_high = spec_bounds(action_spec)
    levels, lows, highs, noises = [], [], [], []
    for i in range(k):
        goal_dim = len(end_dims) if i == k - 1 else len(sub_dims)
        if i == 0:
            low, high, frac, spec = act_low.float(), act_high.float(), action_noise, action_spec
        else:
            low, high, frac = sub_low, sub_high, subgoal_noise
            spec = Bounded(sub_low, sub_high, shape=sub_low.shape)
        a_dim = low.shape[-1]
        actor = make_actor([observation_key, goal_key], action_key, spec, obs_dim + goal_dim,
                           num_cells=num_cells).to(device)
        critic = make_hac_critic([observation_key, goal_key, action_key],
                                 obs_dim + goal_dim + a_dim, H,
                                 num_cells=num_cells).to(device)
        loss = HACLoss(actor, critic, horizon=H)
        updater = OffPolicyUpdater(loss, actor_lr=actor_lr, critic_lr=critic_lr, gamma=gamma,
                                   tau=tau, policy_delay=1, name=f"level{i}")
        buffer = ReplayBuffer(storage=LazyTensorStorage(buffer_size, device=device),
                              batch_size=batch_size)
        builder = HindsightTransitions(H, transform.threshold(i),
                                       action_threshold=None if i == 0 else sub_thr,
                                       num_goals=num_hindsight_goals,
                                       observation_key=observation_key, action_key=action_key,
                                       goal_key=goal_key)
        levels.append(HACLevel(actor, loss, updater, buffer, builder))
        lows.append(low)
        highs.append(high)
        noises.append(frac * (high - low) / 2)
    policy = HACPolicy([lv.actor for lv in levels], lows, highs, noises,
                       end_goal_size=len(end_dims), random_action_prob=random_action_prob,
                       subgoal_test_prob=subgoal_test_prob, generator=generator,
                       observation_key=observation_key, action_key=action_key, goal_key=goal_key,
                       state_key=state_key).to(device)
    return HAC(policy, levels, transform, generator, obs_dim)
