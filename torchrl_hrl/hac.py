"""Hierarchical Actor-Critic (HAC) assembled from this library's components and TorchRL's pieces.

Levy, Konidaris, Platt, Saenko (2019), "Learning Multi-Level Hierarchies with Hindsight",
https://arxiv.org/abs/1712.00948.

``make_hac`` builds ``k`` levels. Level 0 picks primitive actions; level ``i > 0`` picks a subgoal state
for level ``i - 1``; the top level's goal is the task's end goal. Each level gets at most ``H`` attempts
per goal (so an episode has at most ``H**k`` env steps) and stops early when its goal or the goal of any
level above is reached. Per level: a deterministic actor and a critic bounded to ``[-H, 0]``
(:func:`~torchrl_hrl.objectives.hac.make_hac_critic`), :class:`~torchrl_hrl.objectives.hac.HACLoss` under an
:class:`~torchrl_hrl.objectives.off_policy_updater.OffPolicyUpdater`, a TorchRL replay buffer, and a
:class:`~torchrl_hrl.data.hindsight.HindsightTransitions` builder that turns each of the level's episodes
into hindsight action, subgoal-test and hindsight goal transitions.

The rollout is HAC's recursion (Algorithm 2 of the paper) and runs one env step at a time; what is
batched is what can be: the transitions of a level's episode are built in one go and the updates
sample minibatches.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import EnvBase

from torchrl_hrl._checks import check_goal_dims, check_key, check_positive_int
from torchrl_hrl.data.hindsight import HindsightTransitions, goal_reached
from torchrl_hrl.modules.networks import make_actor, spec_bounds
from torchrl_hrl.objectives.hac import HACLoss, make_hac_critic
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater

__all__ = ["HAC", "HACLevel", "make_hac"]


@dataclass
class HACLevel:
    """One level of the hierarchy: its actor, loss, updater, replay buffer and transition builder.

    ``low``/``high`` bound its actions (primitive at level 0, subgoals above); ``noise`` is the std of
    the Gaussian exploration noise in action units.
    """

    actor: TensorDictModule
    loss: HACLoss
    updater: OffPolicyUpdater
    buffer: ReplayBuffer
    builder: HindsightTransitions
    low: torch.Tensor
    high: torch.Tensor
    noise: torch.Tensor


def _vector(value, size: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32)
    if t.ndim == 0:
        t = t.expand(size)
    if t.shape != (size,) or not torch.isfinite(t).all():
        raise ValueError(f"{name} must be a number or {size} finite numbers, got {value!r}")
    return t.clone()


class HAC:
    """The assembled ``k``-level agent; build it with :func:`make_hac`.

    Attributes:
        env: the training env (unbatched TorchRL EnvBase).
        levels: the :class:`HACLevel` s, level 0 (primitive actions) first.
        horizon: ``H``, attempts per level per goal.
        generator: the torch.Generator behind exploration, subgoal-test draws and hindsight goals.
    """

    def __init__(self, env: EnvBase, levels: Sequence[HACLevel], *, horizon: int, end_goal_dims: Sequence[int],
                 subgoal_dims: Sequence[int], end_threshold: torch.Tensor, subgoal_threshold: torch.Tensor,
                 end_goal: torch.Tensor | None, end_goal_key: NestedKey | None, observation_key: NestedKey,
                 action_key: NestedKey, subgoal_test_prob: float, random_action_prob: float, seed: int):
        self.env = env
        self.levels = list(levels)
        self.horizon = horizon
        self.end_goal_dims = torch.as_tensor(end_goal_dims, dtype=torch.long)
        self.subgoal_dims = torch.as_tensor(subgoal_dims, dtype=torch.long)
        self.end_threshold = end_threshold
        self.subgoal_threshold = subgoal_threshold
        self.end_goal = end_goal
        self.end_goal_key = end_goal_key
        self.observation_key = observation_key
        self.action_key = action_key
        self.subgoal_test_prob = subgoal_test_prob
        self.random_action_prob = random_action_prob
        self.generator = torch.Generator().manual_seed(int(seed))
        self.episodes = 0
        self.env_steps = 0

    @property
    def num_levels(self) -> int:
        return len(self.levels)

    # -- goal spaces -------------------------------------------------------------------------------
    def _project(self, level: int, state: torch.Tensor) -> torch.Tensor:
        """The state in level ``level``'s goal space (the end-goal space at the top, else the subgoal space)."""
        dims = self.end_goal_dims if level == self.num_levels - 1 else self.subgoal_dims
        return state.index_select(-1, dims)

    def _threshold(self, level: int) -> torch.Tensor:
        return self.end_threshold if level == self.num_levels - 1 else self.subgoal_threshold

    def reached(self, level: int, state: torch.Tensor, goal: torch.Tensor) -> bool:
        """Whether ``state`` meets level ``level``'s goal ``goal``."""
        return bool(goal_reached(self._project(level, state), goal, self._threshold(level)).all())

    # -- acting ------------------------------------------------------------------------------------
    def _rand(self, *shape) -> torch.Tensor:
        return torch.rand(shape, generator=self.generator)

    def act(self, level: int, state: torch.Tensor, goal: torch.Tensor, *, explore: bool) -> torch.Tensor:
        """Level ``level``'s action at ``(state, goal)``; with ``explore`` a uniform random action with
        probability ``random_action_prob``, else the actor's plus Gaussian noise, clipped to the box."""
        lv = self.levels[level]
        with torch.no_grad():
            action = lv.actor.module(state, goal)
        if explore:
            if self._rand(1).item() < self.random_action_prob:
                action = lv.low + (lv.high - lv.low) * self._rand(*lv.low.shape)
            else:
                noise = torch.randn(lv.low.shape, generator=self.generator) * lv.noise
                action = torch.maximum(torch.minimum(action + noise, lv.high), lv.low)
        return action

    def _env_step(self, action: torch.Tensor) -> torch.Tensor:
        self._td.set(self.action_key, action)
        nxt = self.env.step(self._td).get("next")
        self._td = nxt
        self._steps += 1
        self._over = bool(nxt.get("done").any())
        if self._trajectory is not None:
            self._trajectory.append(nxt.get(self.observation_key))
        return nxt.get(self.observation_key)

    def _run_level(self, i: int, state: torch.Tensor, goals: list[torch.Tensor], testing: bool,
                   explore: bool, store: bool) -> torch.Tensor:
        """HAC's TRAIN-LEVEL: up to ``H`` attempts of level ``i`` at ``goals[0]``; ``goals[j]`` is level
        ``i + j``'s goal. ``testing``: a level above tests a subgoal, so act without noise."""
        goal = goals[0]
        rows: list[tuple] = []
        for _ in range(self.horizon):
            action = self.act(i, state, goal, explore=explore and not testing)
            tested = False
            if i > 0:
                tested = testing or (explore and self._rand(1).item() < self.subgoal_test_prob)
                if self._subgoals is not None:
                    self._subgoals[i].append(action)
                next_state = self._run_level(i - 1, state, [action, *goals], tested, explore, store)
            else:
                next_state = self._env_step(action)
            rows.append((state, action, next_state, tested))
            state = next_state
            if self._over or any(self.reached(i + j, state, g) for j, g in enumerate(goals)):
                break
        if store:
            self._store(i, goal, rows)
        return state

    def _store(self, i: int, goal: torch.Tensor, rows: list[tuple]) -> None:
        s, a, s_next, tested = zip(*rows, strict=True)
        s, a, s_next = torch.stack(s), torch.stack(a), torch.stack(s_next)
        T = s.shape[0]
        lv = self.levels[i]
        b = lv.builder
        episode = TensorDict(batch_size=[T])
        episode.set(b.observation_key, s)
        episode.set(b.goal_key, goal.expand(T, -1))
        episode.set(b.action_key, a)
        episode.set(b.next_observation_key, s_next)
        episode.set(b.achieved_goal_key, self._project(i, s_next))
        if i > 0:
            episode.set(b.achieved_action_key, self._project(i - 1, s_next))
            episode.set(b.tested_key, torch.tensor(tested).unsqueeze(-1))
        lv.buffer.extend(b(episode, generator=self.generator))

    def _end_goal_of(self, td: TensorDictBase) -> torch.Tensor:
        if self.end_goal_key is not None:
            return td.get(self.end_goal_key).clone()
        return self.end_goal.clone()

    def run_episode(self, *, explore: bool = True, store: bool = True, record: bool = False) -> dict:
        """One episode from ``env.reset()``. ``explore``: noise, random actions and subgoal testing (training);
        ``store``: push the levels' transitions into their buffers. Returns ``success`` (the end goal was
        reached), ``steps`` and, with ``record``, the ``trajectory`` ``[T+1, obs]``, the ``end_goal`` and
        each level's ``subgoals`` (level ``i > 0`` -> ``[N_i, d]``)."""
        td = self.env.reset()
        self._td, self._steps, self._over = td, 0, False
        self._trajectory = [td.get(self.observation_key)] if record else None
        self._subgoals = {i: [] for i in range(1, self.num_levels)} if record else None
        end_goal = self._end_goal_of(td)
        final = self._run_level(self.num_levels - 1, td.get(self.observation_key), [end_goal], False,
                                explore, store)
        out = {"success": self.reached(self.num_levels - 1, final, end_goal), "steps": self._steps}
        if record:
            out["trajectory"] = torch.stack(self._trajectory)
            out["end_goal"] = end_goal
            out["subgoals"] = {i: torch.stack(v) if v else torch.zeros(0, len(self.subgoal_dims))
                               for i, v in self._subgoals.items()}
        if store:
            self.episodes += 1
            self.env_steps += self._steps
        self._td = self._trajectory = self._subgoals = None
        return out

    # -- learning ----------------------------------------------------------------------------------
    def update(self, num_updates: int) -> dict[str, float]:
        """``num_updates`` minibatch updates per level whose buffer holds data; mean losses per level."""
        metrics: dict[str, float] = {}
        for i, lv in enumerate(self.levels):
            if len(lv.buffer) == 0:
                continue
            sums: dict[str, float] = {}
            for _ in range(num_updates):
                out = lv.updater.step(lv.buffer.sample())
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
            metrics.update({f"level{i}/{k}": v / num_updates for k, v in sums.items()})
        return metrics

    def state_dict(self) -> dict:
        return {
            "levels": [{"updater": lv.updater.state_dict(), "buffer": lv.buffer.state_dict()} for lv in self.levels],
            "generator": self.generator.get_state(),
            "episodes": self.episodes,
            "env_steps": self.env_steps,
        }

    def load_state_dict(self, state: dict) -> None:
        for lv, s in zip(self.levels, state["levels"], strict=True):
            lv.updater.load_state_dict(s["updater"])
            lv.buffer.load_state_dict(s["buffer"])
        self.generator.set_state(state["generator"])
        self.episodes = int(state["episodes"])
        self.env_steps = int(state["env_steps"])


def make_hac(
    env: EnvBase,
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
) -> HAC:
    """Build a ``num_levels``-level HAC agent for an unbatched TorchRL env with a Bounded action spec.

    Args:
        env: the env; its ``observation_key`` holds the state ``s``.

    Keyword Args:
        num_levels (int): ``k >= 1`` (1 is goal-conditioned DDPG with HER).
        horizon (int): ``H``, attempts per level per goal; Q-values lie in ``[-H, 0]``.
        end_goal_dims / subgoal_dims: the state indices that form the end-goal space (the top level's
            goal) and the subgoal space (the other levels' goals, the actions of levels above 0).
        end_threshold / subgoal_threshold: per-dimension tolerances of the goal tests.
        subgoal_low / subgoal_high: the box the subgoals are drawn from.
        end_goal: a fixed end goal; or ``end_goal_key``: the observation key holding each episode's goal.
        num_cells, actor_lr, critic_lr, gamma, tau, batch_size, buffer_size: the DDPG settings per level
            (``tau``: SoftUpdate of the target critic; ``1.0`` means none, as in the paper).
        action_noise / subgoal_noise: Gaussian exploration std, as a fraction of the box's half-width.
        random_action_prob: probability of a uniform random action while exploring.
        subgoal_test_prob: ``lambda``, the probability of testing a subgoal.
        num_hindsight_goals: hindsight goals per level episode (HER).
        seed: seeds the exploration generator (networks take torch's global seed).

    Examples:
        >>> import torch
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> env = PointNavEnv(max_steps=16, target=(1.0, 1.0))
        >>> agent = make_hac(env, num_levels=2, horizon=4, end_goal_dims=[0, 1], subgoal_dims=[0, 1],
        ...                  end_threshold=0.5, subgoal_threshold=0.3, subgoal_low=-10.0, subgoal_high=10.0,
        ...                  end_goal_key="target", num_cells=(16,), batch_size=8)
        >>> episode = agent.run_episode(record=True)
        >>> episode["trajectory"].shape[0] == episode["steps"] + 1 <= 17
        True
        >>> sorted(agent.update(2))[:2]
        ['level0/loss_actor', 'level0/loss_value']
    """
    k = check_positive_int(num_levels, "num_levels")
    H = check_positive_int(horizon, "horizon")
    observation_key = check_key(observation_key, "observation_key")
    action_key = check_key(action_key, "action_key")
    if observation_key not in env.full_observation_spec.keys(True):
        raise ValueError(f"observation_key {observation_key!r} is not in the env's observation spec")
    if env.batch_size != torch.Size([]):
        raise ValueError(f"env must be unbatched (batch_size []), got {tuple(env.batch_size)}")
    obs_dim = int(env.full_observation_spec[observation_key].shape[-1])
    end_dims = check_goal_dims(end_goal_dims, obs_dim, "end_goal_dims")
    sub_dims = check_goal_dims(subgoal_dims, obs_dim, "subgoal_dims")
    end_thr = _vector(end_threshold, len(end_dims), "end_threshold")
    sub_thr = _vector(subgoal_threshold, len(sub_dims), "subgoal_threshold")
    if (end_thr < 0).any() or (sub_thr < 0).any():
        raise ValueError("end_threshold and subgoal_threshold must be >= 0")
    sub_low = _vector(subgoal_low, len(sub_dims), "subgoal_low")
    sub_high = _vector(subgoal_high, len(sub_dims), "subgoal_high")
    if not (sub_low < sub_high).all():
        raise ValueError(f"subgoal_low must be < subgoal_high, got {sub_low.tolist()} and {sub_high.tolist()}")
    if (end_goal is None) == (end_goal_key is None):
        raise ValueError("give exactly one of end_goal (a fixed goal) and end_goal_key (the goal's observation key)")
    if end_goal is not None:
        end_goal = _vector(end_goal, len(end_dims), "end_goal")
    else:
        end_goal_key = check_key(end_goal_key, "end_goal_key")
        if end_goal_key not in env.full_observation_spec.keys(True):
            raise ValueError(f"end_goal_key {end_goal_key!r} is not in the env's observation spec")
        if env.full_observation_spec[end_goal_key].shape[-1] != len(end_dims):
            raise ValueError(f"end_goal_key {end_goal_key!r} must have {len(end_dims)} dims (end_goal_dims)")
    for name, p in (("random_action_prob", random_action_prob), ("subgoal_test_prob", subgoal_test_prob)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {p}")
    for name, v in (("action_noise", action_noise), ("subgoal_noise", subgoal_noise)):
        if v < 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
    check_positive_int(batch_size, "batch_size")
    check_positive_int(buffer_size, "buffer_size")

    from torchrl.data import Bounded

    act_low, act_high = spec_bounds(env.full_action_spec[action_key])
    levels = []
    for i in range(k):
        goal_dim = len(end_dims) if i == k - 1 else len(sub_dims)
        if i == 0:
            low, high, frac = act_low.float(), act_high.float(), action_noise
            spec = env.full_action_spec[action_key]
        else:
            low, high, frac = sub_low, sub_high, subgoal_noise
            spec = Bounded(sub_low, sub_high, shape=sub_low.shape)
        a_dim = low.shape[-1]
        actor = make_actor([observation_key, "goal"], action_key, spec, obs_dim + goal_dim, num_cells=num_cells)
        critic = make_hac_critic([observation_key, "goal", action_key], obs_dim + goal_dim + a_dim, H,
                                 num_cells=num_cells)
        loss = HACLoss(actor, critic, horizon=H)
        updater = OffPolicyUpdater(loss, actor_lr=actor_lr, critic_lr=critic_lr, gamma=gamma, tau=tau,
                                   policy_delay=1, name=f"level{i}")
        buffer = ReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size)
        builder = HindsightTransitions(H, end_thr if i == k - 1 else sub_thr,
                                       action_threshold=None if i == 0 else sub_thr, num_goals=num_hindsight_goals,
                                       observation_key=observation_key, action_key=action_key)
        levels.append(HACLevel(actor, loss, updater, buffer, builder, low, high, frac * (high - low) / 2))
    return HAC(env, levels, horizon=H, end_goal_dims=end_dims, subgoal_dims=sub_dims, end_threshold=end_thr,
               subgoal_threshold=sub_thr, end_goal=end_goal, end_goal_key=end_goal_key,
               observation_key=observation_key, action_key=action_key, subgoal_test_prob=subgoal_test_prob,
               random_action_prob=random_action_prob, seed=seed)
