"""Hierarchical policy gradient on ship steering: subtasks, state mapping, the two learners.

Thesis chapters 4-5 (after Ghavamzadeh & Mahadevan, "Hierarchical Policy Gradient
Algorithms", ICML 2003): a top level chooses, by epsilon-greedy Q-learning over a 20 x 20
tiling of the field, one of two parametrised subtasks, the *diagonal* ((40, 40) -> (140, 140))
and the *horizontal* ((40, 75) -> (100, 75)) move on a 150 x 150 field, rotated by 0, 90, 180
or 270 degrees and (region task) started at one of five distances from its subtarget. Each
subtask is a Gaussian linear policy over CMAC tiles learned by REINFORCE with the optimal
baseline. Calling a subtask maps the ship's state into the subtask's frame (eqs. 4.12-4.14)::

    s = R(alpha) s' + o,   s' = t'_sub + l (s'_sub - t'_sub) / ||s'_sub - t'_sub||,
    o = s - R(alpha) s'

and its course by ``theta' = theta + alpha`` (the turning rate is unchanged).

Both learners collect by stepping :class:`~torchrl_hrl.envs.ship_steering.ShipSteeringEnv`
with :class:`~torchrl_hrl.transforms.tile_coding.TileCoding` as an env transform
(:func:`rollout_episodes`). The flat learner steps the top-level task; the hierarchical one
steps every ship in its subtask's own frame (one env for all subtasks: each ship carries its
subtarget), with :class:`TopLevelFrame` ending a call when the top-level episode ends. Build
them with :func:`make_flat_ship_learner` and :func:`make_hierarchical_ship_learner`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.envs.ship_steering import (
    MAX_TURN_RATE,
    TASKS,
    ShipSteeringEnv,
    ShipTask,
    wrap_angle,
)
from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy
from torchrl_hrl.objectives.reinforce_baseline import ReinforceOptimalBaselineLoss
from torchrl_hrl.objectives.tabular_q import TileQLearning
from torchrl_hrl.transforms.tile_coding import TileCoder, TileCoding

__all__ = [
    "ROTATIONS",
    "SUBTASKS",
    "FlatShipLearner",
    "HierarchicalShipLearner",
    "SubtaskPolicies",
    "TopLevelFrame",
    "from_subtask",
    "make_flat_ship_learner",
    "make_hierarchical_ship_learner",
    "rollout_episodes",
    "rotation_matrix",
    "subtask_frame",
    "to_subtask",
]

#: The thesis's two subtasks (section 4.5), on their 150 x 150 field.
SUBTASKS: dict[str, ShipTask] = {"diagonal": TASKS["diagonal"], "horizontal": TASKS["horizontal"]}
#: The rotation parameter of a subtask call, in radians.
ROTATIONS: tuple[float, ...] = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)
#: What an episode keeps of each step for REINFORCE: tiles, raw action, the mean it came from.
EPISODE_KEYS = ("features", "action", "loc")


def rotation_matrix(alpha: torch.Tensor) -> torch.Tensor:
    """``[..., 2, 2]`` counter-clockwise rotations ``R(alpha)``."""
    c, s = torch.cos(alpha), torch.sin(alpha)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def _rotate(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (m @ v.unsqueeze(-1)).squeeze(-1)


def subtask_frame(
    xy: torch.Tensor,
    alpha: torch.Tensor,
    start: torch.Tensor,
    target: torch.Tensor,
    distance: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 4.13-4.14: the substate position ``s'`` and the offset ``o`` of a subtask call.

    Args:
        xy: ``[..., 2]`` the ship's position in the top-level frame.
        alpha: ``[...]`` the rotation.
        start / target: ``[..., 2]`` the subtask's ``s'_sub`` and ``t'_sub`` (its own frame).
        distance: ``[...]`` ``l``, how far from ``t'_sub`` towards ``s'_sub`` the ship is placed.

    Returns:
        ``(s', o)`` with ``xy == R(alpha) s' + o``.

    Examples:
        >>> import math, torch
        >>> s_local, o = subtask_frame(torch.tensor([500.0, 500.0]), torch.tensor(math.pi / 2),
        ...     torch.tensor([40.0, 75.0]), torch.tensor([100.0, 75.0]), torch.tensor(30.0))
        >>> s_local, o
        (tensor([70., 75.]), tensor([575., 430.]))
    """
    d = start - target
    s_local = target + distance.unsqueeze(-1) * d / d.norm(dim=-1, keepdim=True)
    return s_local, xy - _rotate(rotation_matrix(alpha), s_local)


def to_subtask(state: torch.Tensor, alpha: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Top-level state ``[..., 4]`` to the subtask frame.

    ``s' = R(alpha)^T (s - o)`` and ``theta' = theta + alpha``; the turning rate is kept.
    """
    xy = _rotate(rotation_matrix(alpha).transpose(-1, -2), state[..., :2] - offset)
    return torch.cat((xy, wrap_angle(state[..., 2:3] + alpha.unsqueeze(-1)), state[..., 3:]), -1)


def from_subtask(state: torch.Tensor, alpha: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_subtask` (eq. 4.12)."""
    xy = _rotate(rotation_matrix(alpha), state[..., :2]) + offset
    return torch.cat((xy, wrap_angle(state[..., 2:3] - alpha.unsqueeze(-1)), state[..., 3:]), -1)


@torch.no_grad()
def rollout_episodes(
    env: EnvBase,
    policy: TensorDictModuleBase,
    tensordict: TensorDictBase,
    *,
    max_steps: int,
    keys: Sequence[NestedKey] = (),
    done_key: NestedKey = "done",
) -> TensorDict:
    """Steps ``env`` from the reset ``tensordict`` ``[n]`` until each of its ``n`` episodes ended.

    The env must not be batch-locked (like :class:`ShipSteeringEnv` built without a batch size):
    a ship whose episode ended is dropped from the tensordict, so only the ships still sailing
    are stepped. A TorchRL collector does not fit this episode structure (a round is ``n``
    whole episodes started together from one policy; a collector resets the finished ships and
    cuts episodes at batch boundaries), and ``env.rollout(break_when_all_done=True)`` keeps the
    finished ships in the batch, re-indexing and refilling the whole tensordict at every step
    (measured 3x slower per step than this loop on 1000 ships, ``benchmarks/hpg_throughput.py``).

    Args:
        env: the env to step (its transforms included).
        policy: writes the action (and whatever else it writes) from the tensordict.
        tensordict: ``[n]``, the output of ``env.reset``.

    Keyword Args:
        max_steps: a bound on the episodes' length (the env's own truncation should end them first).
        keys: the entries of each step to keep, besides ``("next", done_key)``.
        done_key: the flag that ends an episode. Defaults to ``"done"``.

    Returns:
        ``[n, T]`` (``T`` the longest episode) with the ``keys``, the done flag and ``"mask"``
        (the steps each episode really took); the steps after an episode's end are zeros.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hrl.envs.ship_steering import ShipSteeringEnv
        >>> env = ShipSteeringEnv(task="gate", max_steps=4)
        >>> start = TensorDict(
        ...     observation=torch.tensor([[500.0, 1.0, math.pi, 0.0], [500.0, 500.0, 0.0, 0.0]]),
        ...     batch_size=[2])
        >>> straight = lambda td: td.set("action", torch.zeros(*td.shape, 1))
        >>> episodes = rollout_episodes(env, straight, env.reset(start, set_state=True),
        ...                             max_steps=4, keys=[("next", "terminated")])
        >>> episodes["mask"]  # the first ship leaves the field after 2 steps
        tensor([[ True,  True, False, False],
                [ True,  True,  True,  True]])
    """
    if tensordict.batch_dims != 1:
        raise ValueError(f"tensordict must have batch size [n], got {tuple(tensordict.batch_size)}")
    check_positive_int(max_steps, "max_steps")
    done_key = check_key(done_key, "done_key")
    done_key = ("next", done_key) if isinstance(done_key, str) else ("next", *done_key)
    keys = list(dict.fromkeys([check_key(k, "keys") for k in keys] + [done_key]))
    n = tensordict.shape[0]
    rows = torch.arange(n, device=tensordict.device)
    logged, sailing = [], []
    td = tensordict
    while rows.numel() and len(logged) < max_steps:
        td = env.step(policy(td))
        logged.append(td.select(*keys))
        sailing.append(rows)
        nxt = env.step_mdp(td)
        keep = ~td.get(done_key).reshape(rows.shape)
        if not keep.all():
            rows, nxt = rows[keep], nxt[keep]
        td = nxt
    steps = torch.repeat_interleave(
        torch.arange(len(logged), device=rows.device),
        torch.tensor([r.numel() for r in sailing], device=rows.device),
    )
    frames = torch.cat(logged)
    episodes = frames.new_zeros(n, len(logged))
    episodes[torch.cat(sailing), steps] = frames
    mask = torch.zeros(n, len(logged), dtype=torch.bool, device=rows.device)
    mask[torch.cat(sailing), steps] = True
    episodes.set("mask", mask)
    return episodes


def _episode_returns(episodes: TensorDictBase) -> torch.Tensor:
    """``[n]`` sums of the valid steps' ``("next", "reward")``: eq. 4.11's finite-horizon return."""
    reward = episodes.get(("next", "reward")).squeeze(-1).double()
    return (reward * episodes.get("mask")).sum(-1)


def _reinforce_batch(episodes: TensorDictBase, returns: torch.Tensor) -> TensorDict:
    """What :class:`ReinforceOptimalBaselineLoss` reads, from a :func:`rollout_episodes` output."""
    n, t = episodes.shape
    return TensorDict(
        features=episodes.get("features"),
        action=episodes.get("action"),
        loc=episodes.get("loc"),
        mask=episodes.get("mask"),
        episode_return=returns.float().unsqueeze(-1).expand(n, t),
        batch_size=[n, t],
    )


def _final(episodes: TensorDictBase, key: NestedKey) -> torch.Tensor:
    """Each episode's ``key`` at its last valid step."""
    last = episodes.get("mask").sum(-1).clamp_min(1) - 1
    return episodes.get(key)[torch.arange(episodes.shape[0], device=last.device), last]


def _state_box(field: float) -> tuple[list[float], list[float]]:
    """The box a ship's state lives in on a ``field`` x ``field`` field (what its tiles cover)."""
    return [0.0, 0.0, -math.pi, -MAX_TURN_RATE], [field, field, math.pi, MAX_TURN_RATE]


class TopLevelFrame(Transform):
    """A subtask call seen from the top-level frame: where the ship is, and when the call must end.

    For an env stepping ships in their subtasks' frames, reads each call's parameters, given
    with the reset tensordict and carried along as state: the rotation ``alpha`` and offset ``o``
    (eq. 4.12: the top-level position is ``R(alpha) s' + o``) and the subtask's index. At every
    step it writes:

    - ``("next", "top_position")``: the ship's ``(x, y)`` in the top-level frame (also at reset);
    - ``("next", "top_success")``: the move reached the top-level goal (``task.success`` in the
      top-level frame);
    - ``("next", "out_of_world")``: the ship left the top-level field.

    Leaving the top-level field ends the call (``terminated``), and so does the top-level goal
    when ``stop_on_success`` (the thesis's region task; the gate task lets the call finish). A
    call ended so early is punished as eq. 4.11 punishes any early end: its last reward is paid
    once more for each of the ``max_steps - step_count`` steps left.

    Args:
        task: the top-level :class:`ShipTask`.

    Keyword Args:
        max_steps: the subtask episode's length ``T_max`` (for the punishment of an early end).
        stop_on_success: whether reaching the top-level goal ends the call.
        num_subtasks: how many subtasks the index ranges over. Defaults to 1.
        rotation_key / offset_key / subtask_key: the call's ``[*B, 1]`` rotation, ``[*B, 2]``
            offset and ``[*B, 1]`` int64 subtask index. Defaults to ``"rotation"``,
            ``"offset"`` and ``"subtask"``; absent at reset, they are zeros (the frames coincide).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs.ship_steering import TASKS, ShipSteeringEnv
        >>> frame = TopLevelFrame(TASKS["region"], max_steps=600, stop_on_success=True)
        >>> env = TransformedEnv(ShipSteeringEnv(task="horizontal"), frame)
        >>> check_env_specs(env)
        >>> # a ship 15 m south of (600, 600), heading north: 9 steps of 0.6 m into the 10 m region
        >>> call = TensorDict(observation=torch.tensor([[40.0, 75.0, 0.0, 0.0]]),
        ...                   rotation=torch.zeros(1, 1), offset=torch.tensor([[560.0, 510.0]]),
        ...                   batch_size=[1])
        >>> td = env.reset(call, set_state=True)
        >>> td["action"] = torch.zeros(1, 1)
        >>> for _ in range(9):
        ...     td = env.step_mdp(env.step(td))
        >>> td["top_success"], td["terminated"], td["step_count"]
        (tensor([[True]]), tensor([[True]]), tensor([[9]]))
    """

    def __init__(
        self,
        task: ShipTask,
        *,
        max_steps: int,
        stop_on_success: bool,
        num_subtasks: int = 1,
        rotation_key: NestedKey = "rotation",
        offset_key: NestedKey = "offset",
        subtask_key: NestedKey = "subtask",
    ):
        if not isinstance(task, ShipTask):
            raise TypeError(f"task must be a ShipTask, got {type(task).__name__}")
        self.call_keys = [
            check_key(k, name)
            for k, name in (
                (rotation_key, "rotation_key"),
                (offset_key, "offset_key"),
                (subtask_key, "subtask_key"),
            )
        ]
        if len(set(self.call_keys)) < 3:
            raise ValueError(
                f"rotation_key, offset_key and subtask_key must differ, got {self.call_keys}"
            )
        super().__init__(
            in_keys=["observation", *self.call_keys],
            out_keys=["top_position", "top_success", "out_of_world"],
        )
        self.task = task
        self.max_steps = check_positive_int(max_steps, "max_steps")
        self.num_subtasks = check_positive_int(num_subtasks, "num_subtasks")
        self.stop_on_success = bool(stop_on_success)
        self.rotation_key, self.offset_key, self.subtask_key = self.call_keys

    def _top_position(self, tensordict: TensorDictBase, local: torch.Tensor) -> torch.Tensor:
        """``R(alpha) s' + o`` (eq. 4.12) of ``[*B, 4]`` local states (written out: every step)."""
        alpha = tensordict.get(self.rotation_key)
        c, s = alpha.cos(), alpha.sin()
        x, y = local[..., :1], local[..., 1:2]
        return torch.cat((c * x - s * y, s * x + c * y), -1) + tensordict.get(self.offset_key)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        obs = tensordict_reset.get("observation")
        lead, device = obs.shape[:-1], obs.device
        given = tensordict if tensordict is not None else TensorDict()
        for key, size, dtype in (
            (self.rotation_key, 1, obs.dtype),
            (self.offset_key, 2, obs.dtype),
            (self.subtask_key, 1, torch.int64),
        ):
            value = given.get(key, None)
            value = (
                torch.zeros(*lead, size, dtype=dtype, device=device)
                if value is None
                else value.to(device, dtype).reshape(*lead, size)
            )
            tensordict_reset.set(key, value)
        tensordict_reset.set("top_position", self._top_position(tensordict_reset, obs))
        false = torch.zeros(*lead, 1, dtype=torch.bool, device=device)
        tensordict_reset.set("top_success", false)
        tensordict_reset.set("out_of_world", false.clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        before = tensordict.get("top_position")
        after = self._top_position(tensordict, next_tensordict.get("observation"))
        hit = self.task.success(before, after).unsqueeze(-1)
        out = self.task.out_of_bounds(after).unsqueeze(-1)
        ends = out | hit if self.stop_on_success else out
        terminated = next_tensordict.get("terminated")
        early = ends & ~terminated
        steps_left = (self.max_steps - next_tensordict.get("step_count")).clamp_min(0)
        reward = next_tensordict.get("reward")
        next_tensordict.set(
            "reward", torch.where(early, reward * (1 + steps_left.to(reward.dtype)), reward)
        )
        terminated = terminated | ends
        next_tensordict.set("terminated", terminated)
        next_tensordict.set("truncated", next_tensordict.get("truncated") & ~terminated)
        next_tensordict.set("done", next_tensordict.get("done") | terminated)
        for key in self.call_keys:
            next_tensordict.set(key, tensordict.get(key))
        next_tensordict.set("top_position", after)
        next_tensordict.set("top_success", hit)
        next_tensordict.set("out_of_world", out)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "TopLevelFrame ends episodes while the env steps; it has no replay-buffer use"
        )

    def _add_call(self, spec: Composite, lead: torch.Size) -> Composite:
        spec[self.rotation_key] = Unbounded(shape=(*lead, 1), device=spec.device)
        spec[self.offset_key] = Unbounded(shape=(*lead, 2), device=spec.device)
        spec[self.subtask_key] = Bounded(
            0, self.num_subtasks - 1, shape=(*lead, 1), dtype=torch.int64, device=spec.device
        )
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead = observation_spec["observation"].shape[:-1]
        self._add_call(observation_spec, lead)
        observation_spec["top_position"] = Unbounded(
            shape=(*lead, 2), device=observation_spec.device
        )
        for key in ("top_success", "out_of_world"):
            observation_spec[key] = Categorical(
                2, shape=(*lead, 1), dtype=torch.bool, device=observation_spec.device
            )
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        # The call's parameters are state: a reset reads them, every step carries them on.
        return self._add_call(state_spec, state_spec["observation"].shape[:-1])


class SubtaskPolicies(TensorDictModuleBase):
    """Each ship acts with the Gaussian linear policy of the subtask it is calling.

    The weights and ``sigma`` of ``policies`` are read once, at construction: build one per wave
    of calls (the policies do not change while the calls run).

    Args:
        policies: one :class:`GaussianLinearPolicy` per subtask, over the same tiles.

    Keyword Args:
        features_key / subtask_key: the ``[*B, K]`` tile indices and the ``[*B, 1]`` subtask index.
        generator: the noise's ``torch.Generator``.

    Under ``ExplorationType.DETERMINISTIC`` (or ``MODE``/``MEAN``) the action is the mean. Writes
    ``"loc"``, ``"scale"`` and ``"action"`` (``[*B, 1]`` each), as one policy would.
    """

    def __init__(
        self,
        policies: Sequence[GaussianLinearPolicy],
        *,
        features_key: NestedKey = "features",
        subtask_key: NestedKey = "subtask",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        sizes = {p.num_features for p in policies}
        if not policies or len(sizes) != 1:
            raise ValueError(
                f"need policies over the same tiles, got feature counts {sorted(sizes)}"
            )
        self.in_keys = [
            check_key(features_key, "features_key"),
            check_key(subtask_key, "subtask_key"),
        ]
        self.out_keys = ["loc", "scale", "action"]
        self.num_features = sizes.pop()
        self.weights = torch.cat([p.weight.detach() for p in policies])
        self.std = torch.stack([p.std.detach() for p in policies])
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.in_keys[0])
        sub = tensordict.get(self.in_keys[1])
        mu = self.weights[index + sub * self.num_features].sum(-1, keepdim=True)
        std = self.std[sub]
        deterministic = exploration_type() in (
            ExplorationType.DETERMINISTIC,
            ExplorationType.MODE,
            ExplorationType.MEAN,
        )
        action = (
            mu
            if deterministic
            else mu
            + std
            * torch.randn(mu.shape, generator=self.generator, device=mu.device, dtype=mu.dtype)
        )
        tensordict.set("loc", mu)
        tensordict.set("scale", std)
        return tensordict.set("action", action)


def _generator(generator: torch.Generator | None, device: torch.device) -> torch.Generator:
    if generator is None:
        return torch.Generator(device=device)
    if torch.device(generator.device).type != device.type:
        raise ValueError(f"generator is on {generator.device}, the learner on {device}")
    return generator


@dataclass
class FlatShipLearner:
    """Flat REINFORCE on the whole field (thesis 5.1.1); :func:`make_flat_ship_learner` builds it.

    Attributes:
        env (TransformedEnv): ``ShipSteeringEnv`` on the task (not batch-locked: a round of
            ``n`` episodes is a tensordict of ``n`` ships) with ``TileCoding`` writing the
            ``"features"`` tile indices.
        policy (GaussianLinearPolicy): the Gaussian linear policy over those tiles.
        loss (ReinforceOptimalBaselineLoss): the normalised gradient with the optimal baseline.
        generator (torch.Generator): draws the starts (the env's) and the policy's noise.
        lr / lr_decay (float): the step ``alpha_t = lr * lr_decay ** t`` of update ``t``.
        num_updates (int): gradient steps taken so far.
    """

    env: TransformedEnv
    policy: GaussianLinearPolicy
    loss: ReinforceOptimalBaselineLoss
    generator: torch.Generator
    lr: float
    lr_decay: float
    num_updates: int = 0

    @property
    def task(self) -> ShipTask:
        return self.env.base_env.task

    @torch.no_grad()
    def rollout(
        self, n: int, *, deterministic: bool = False
    ) -> tuple[TensorDict, dict[str, float]]:
        """``n`` episodes at once: the ``[n, T]`` episodes (REINFORCE's input) and statistics."""
        start = self.env.reset(
            TensorDict(batch_size=[check_positive_int(n, "n")], device=self.env.device)
        )
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            episodes = rollout_episodes(
                self.env,
                self.policy,
                start,
                max_steps=self.task.max_steps,
                keys=[*EPISODE_KEYS, ("next", "reward"), ("next", "success")],
            )
        returns = _episode_returns(episodes)
        success = _final(episodes, ("next", "success")).squeeze(-1)
        stats = {
            "success": success.float().mean().item(),
            "return_mean": returns.mean().item(),
            "steps": float(episodes.get("mask").sum()),
        }
        return _reinforce_batch(episodes, returns), stats

    def update(self, episodes: TensorDict) -> dict[str, float]:
        """One normalised gradient step with ``alpha_t = lr * lr_decay ** t``."""
        stats = self.loss.estimate(episodes)
        alpha = self.lr * self.lr_decay**self.num_updates
        with torch.no_grad():
            g = stats["gradient"]
            self.policy.weight += alpha * g[: self.policy.num_features]
            if self.policy.learn_std:
                self.policy.std += alpha * g[-1]
            self.policy.project_()
        self.num_updates += 1
        return {"grad_norm": stats["grad_norm"].item(), "lr": alpha}

    def run(self, n: int, *, learn: bool = True, deterministic: bool = False) -> dict[str, float]:
        """Play ``n`` episodes and (``learn``) take one gradient step on them."""
        episodes, stats = self.rollout(n, deterministic=deterministic)
        if learn:
            stats.update(self.update(episodes))
        return stats

    def state_dict(self) -> dict:
        return {"policy": _cloned(self.policy.state_dict()), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.num_updates = int(state["num_updates"])


def make_flat_ship_learner(
    task: str | ShipTask,
    *,
    tiles: Sequence[int] = (10, 10, 10, 5),
    num_tilings: int = 1,
    lr: float = 10.0,
    lr_decay: float = 0.9,
    init_std: float = 1.0,
    min_std: float = 0.05,
    learn_std: bool = True,
    reward_scale: float | None = None,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
) -> FlatShipLearner:
    """The flat learner of thesis 5.1.1: a Gaussian linear policy over a tiling of the whole state.

    Args:
        task: the top-level task, a name in :data:`~torchrl_hrl.envs.ship_steering.TASKS`
            (``"gate"``, ``"region"``) or a :class:`ShipTask`.

    Keyword Args:
        tiles: tiles per dimension of (x, y, theta, theta_dot). Thesis: ``(10, 10, 10, 5)``.
        num_tilings: number of offset tilings. Thesis: 1.
        lr / lr_decay: ``alpha_t = lr * lr_decay ** t`` at update ``t``. Thesis: ``10 * 0.9 ** t``.
        init_std / min_std / learn_std: the Gaussian's ``sigma``.
        reward_scale: factor on the squared distances of eq. 4.11 (default ``1 / field_size**2``).
        generator: ``torch.Generator`` for starts and exploration (on ``device``).
        device: where the env steps and the policy lives.

    Examples:
        >>> import torch
        >>> from torchrl_hrl.envs.ship_steering import ShipTask
        >>> flat = make_flat_ship_learner(ShipTask(goal="gate", max_steps=50),
        ...                               generator=torch.Generator().manual_seed(0))
        >>> stats = flat.run(8)
        >>> sorted(stats), flat.num_updates
        (['grad_norm', 'lr', 'return_mean', 'steps', 'success'], 1)
    """
    task = _task(task)
    if not lr > 0 or not 0 < lr_decay <= 1:
        raise ValueError(f"need lr > 0 and 0 < lr_decay <= 1, got lr={lr}, lr_decay={lr_decay}")
    device = torch.device(device)
    generator = _generator(generator, device)
    scale = 1.0 / task.field_size**2 if reward_scale is None else float(reward_scale)
    base = ShipSteeringEnv(task=task, reward_scale=scale, generator=generator, device=device)
    coder = TileCoder(*_state_box(task.field_size), list(tiles), num_tilings=num_tilings).to(device)
    env = TransformedEnv(base, TileCoding(coder, as_index=True))
    policy = GaussianLinearPolicy(
        coder.num_features,
        init_std=init_std,
        min_std=min_std,
        learn_std=learn_std,
        generator=generator,
    ).to(device)
    return FlatShipLearner(
        env=env,
        policy=policy,
        loss=ReinforceOptimalBaselineLoss(policy),
        generator=generator,
        lr=float(lr),
        lr_decay=float(lr_decay),
    )


@dataclass
class HierarchicalShipLearner:
    """The thesis's hierarchical learner (5.1.2, 5.2); :func:`make_hierarchical_ship_learner`.

    The top level is a semi-MDP over subtask calls: :meth:`run` plays ``n`` top-level episodes
    at once in synchronous waves of calls, and a wave's calls (every subtask at once) are one
    :func:`rollout_episodes` of ``call_env``. The top level itself is not stepped as an env: a
    step of it is a whole batch of subtask episodes.

    Attributes:
        task (ShipTask): the top-level task.
        subtask_names (list of str): the subtasks, in action order (names in :data:`SUBTASKS`).
        call_env (TransformedEnv): ``ShipSteeringEnv`` on the subtasks' 150 x 150 field (each
            ship's subtarget under ``"subtarget"``, ``low_max_steps``, squared distances scaled
            by ``1 / 150**2``) with :class:`TopLevelFrame` and ``TileCoding`` (``"features"``).
        policies (torch.nn.ModuleList): one :class:`GaussianLinearPolicy` per subtask.
        losses (list of ReinforceOptimalBaselineLoss) / optimizers (list of torch.optim.SGD):
            per subtask, the normalised REINFORCE gradient and its constant step ``low_lr``.
        q (TileQLearning): the top level's epsilon-greedy Q-learning over ``top_coder``'s tiles.
        top_coder (TileCoder): the tiling of the top-level (x, y).
        num_distances (int): start distances per subtask call (``l = L * k / num_distances``).
        max_calls (int): subtask calls per top-level episode.
        low_batch (int): episodes per subtask gradient (at least; all buffered ones are used).
        generator (torch.Generator): starts, exploration and subtask noise.
        buffers (list of list of TensorDict): per subtask, the episodes waiting for a gradient step.
        low_updates (list of int): per subtask, gradient steps taken so far.
    """

    task: ShipTask
    subtask_names: list[str]
    call_env: TransformedEnv
    policies: torch.nn.ModuleList
    losses: list[ReinforceOptimalBaselineLoss]
    optimizers: list[torch.optim.Optimizer]
    q: TileQLearning
    top_coder: TileCoder
    num_distances: int
    max_calls: int
    low_batch: int
    generator: torch.Generator
    buffers: list[list[TensorDict]] = field(default_factory=list)
    low_updates: list[int] = field(default_factory=list)

    def __post_init__(self):
        k = len(self.subtask_names)
        if not (len(self.policies) == len(self.losses) == len(self.optimizers) == k):
            raise ValueError("need one policy, loss and optimizer per subtask")
        self.buffers = self.buffers or [[] for _ in range(k)]
        self.low_updates = self.low_updates or [0] * k

    @property
    def num_actions(self) -> int:
        return len(self.subtask_names) * len(ROTATIONS) * self.num_distances

    @property
    def device(self) -> torch.device:
        return self.q.table.device

    def top_features(self, xy: torch.Tensor) -> torch.Tensor:
        """The top level's active tiles ``[n, K]`` for positions ``[n, 2]``."""
        return self.top_coder(xy)

    def decode(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Top-level action -> (subtask index, rotation index, distance index ``0`` = farthest)."""
        nd, nr = self.num_distances, len(ROTATIONS)
        return action // (nr * nd), (action // nd) % nr, action % nd

    def _buffer(self, k: int, episodes: TensorDict) -> dict[str, float]:
        """Store subtask ``k``'s episodes; one gradient step once ``low_batch`` are buffered.

        All buffered episodes come from the current weights (the buffer empties at each step).
        """
        if episodes.shape[0]:
            self.buffers[k].append(episodes)
        if sum(e.shape[0] for e in self.buffers[k]) < self.low_batch:
            return {}
        t = max(e.shape[1] for e in self.buffers[k])
        batch = torch.cat([_pad(e, t) for e in self.buffers[k]], 0)
        self.buffers[k] = []
        opt, policy = self.optimizers[k], self.policies[k]
        with torch.enable_grad():
            opt.zero_grad(set_to_none=True)
            out = self.losses[k](batch)
            out["loss_reinforce"].backward()
            opt.step()
        policy.project_()
        self.low_updates[k] += 1
        return {f"low_return_{self.subtask_names[k]}": out["return_mean"].item()}

    @torch.no_grad()
    def call_subtasks(
        self,
        state: torch.Tensor,
        subtask: torch.Tensor,
        rotation: torch.Tensor,
        distance: torch.Tensor,
        *,
        explore: bool,
    ) -> tuple[torch.Tensor, TensorDict, TensorDict]:
        """``m`` ships from top-level ``state`` ``[m, 4]`` each make one call, all at once.

        Each ship is placed in its subtask's frame by eqs. 4.12-4.14 (subtask, rotation and
        distance index per ship) and sails there. Returns the top-level states after the calls,
        the calls' REINFORCE episodes ``[m, T]`` and what each call ended with
        (``top_success``: the top-level goal reached during the call; ``out_of_world``;
        ``reached``: the subtarget).
        """
        device = state.device
        tasks = [SUBTASKS[name] for name in self.subtask_names]
        starts = torch.tensor([t.start for t in tasks], device=device)[subtask]
        targets = torch.tensor([t.target for t in tasks], device=device)[subtask]
        alpha = torch.tensor(ROTATIONS, device=device)[rotation]
        length = (
            (starts - targets).norm(dim=-1)
            * (self.num_distances - distance).float()
            / self.num_distances
        )
        s_local, offset = subtask_frame(state[:, :2], alpha, starts, targets, length)
        local = torch.cat(
            (s_local, to_subtask(state, alpha, offset)[:, 2:]), -1
        )  # the exact position
        call = TensorDict(
            observation=local,
            subtarget=targets,
            rotation=alpha.unsqueeze(-1),
            offset=offset,
            subtask=subtask.unsqueeze(-1),
            batch_size=[state.shape[0]],
            device=device,
        )
        env = self.call_env
        policy = SubtaskPolicies(self.policies, generator=self.generator)
        mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        with set_exploration_type(mode):
            episodes = rollout_episodes(
                env,
                policy,
                env.reset(call, set_state=True),
                max_steps=env.base_env.task.max_steps,
                keys=[
                    *EPISODE_KEYS,
                    ("next", "reward"),
                    ("next", "observation"),
                    ("next", "success"),
                    ("next", "top_success"),
                    ("next", "out_of_world"),
                ],
            )
        mask = episodes.get("mask")
        ended = TensorDict(
            top_success=(episodes.get(("next", "top_success")).squeeze(-1) & mask).any(-1),
            out_of_world=_final(episodes, ("next", "out_of_world")).squeeze(-1),
            reached=_final(episodes, ("next", "success")).squeeze(-1),
            batch_size=[state.shape[0]],
        )
        new_state = from_subtask(_final(episodes, ("next", "observation")), alpha, offset)
        return new_state, _reinforce_batch(episodes, _episode_returns(episodes)), ended

    def run(self, n: int, *, learn: bool = True, explore: bool = True) -> dict[str, float]:
        """Play ``n`` top-level episodes at once, in synchronous waves of subtask calls.

        With ``learn``, after each wave the top level takes one batched Q-learning step on the
        wave's transitions and each subtask takes a REINFORCE step once ``low_batch`` of its
        episodes are buffered. Returns the episodes' statistics.
        """
        n = check_positive_int(n, "n")
        device = self.device
        state = self.task.sample_start(n, self.generator, device)
        active = torch.ones(n, dtype=torch.bool, device=device)
        success = torch.zeros(n, dtype=torch.bool, device=device)
        calls = torch.zeros(n, device=device)
        ret = torch.zeros(n, dtype=torch.float64, device=device)
        num_sub = len(self.subtask_names)
        low_calls = torch.zeros(num_sub, device=device)
        low_reached = torch.zeros(num_sub, device=device)
        stats: dict[str, float] = {}
        steps = 0
        top_scale = 1.0 / self.task.field_size**2
        for c in range(self.max_calls):
            if not active.any():
                break
            top_idx = self.top_features(state[:, :2])
            action = self.q.act(top_idx, None if explore else 0.0)
            sub, rot, dist = self.decode(action)
            rows = active.nonzero().squeeze(-1)
            new_state, episodes, ended = self.call_subtasks(
                state[rows], sub[rows], rot[rows], dist[rows], explore=explore
            )
            state = state.clone()
            state[rows] = new_state
            hit = torch.zeros(n, dtype=torch.bool, device=device)
            world_out = torch.zeros(n, dtype=torch.bool, device=device)
            hit[rows], world_out[rows] = ended["top_success"], ended["out_of_world"]
            steps += int(episodes.get("mask").sum())
            for k in range(num_sub):
                mine = sub[rows] == k
                low_calls[k] += mine.sum()
                low_reached[k] += (ended["reached"] & mine).sum()
                if learn:
                    stats.update(self._buffer(k, episodes[mine]))
            calls += active.float()
            term = (hit | world_out) & active
            d2 = self.task.sq_distance(state[:, :2]).double() * top_scale
            # eq. 4.11 at the top level: an early end repeats the last distance for the calls left
            reward = -d2 * (1 + torch.where(term, float(self.max_calls - c - 1), 0.0).double())
            ret += torch.where(active, reward, torch.zeros_like(reward))
            if learn:
                m = int(active.sum())
                last = c == self.max_calls - 1
                self.q(
                    TensorDict(
                        features=top_idx[active],
                        action=action[active],
                        next=TensorDict(
                            reward=reward[active].float(),
                            features=self.top_features(state[active, :2]),
                            terminated=term[active] | last,
                            batch_size=[m],
                        ),
                        batch_size=[m],
                    )
                )
            success |= hit & active
            active &= ~term
        out = {
            "success": success.float().mean().item(),
            "calls": calls.mean().item(),
            "return_mean": ret.mean().item(),
            "steps": float(steps),
        }
        for k, name in enumerate(self.subtask_names):
            out[f"low_success_{name}"] = (low_reached[k] / low_calls[k].clamp_min(1)).item()
            out[f"low_updates_{name}"] = float(self.low_updates[k])
        out.update(stats)
        return out

    def state_dict(self) -> dict:
        return {
            "q": _cloned(self.q.state_dict()),
            "policies": _cloned(self.policies.state_dict()),
            "low_updates": list(self.low_updates),
            "buffers": [[e.to_dict() for e in b] for b in self.buffers],
        }

    def load_state_dict(self, state: dict) -> None:
        self.q.load_state_dict(state["q"])
        self.policies.load_state_dict(state["policies"])
        self.low_updates = [int(u) for u in state["low_updates"]]
        self.buffers = [
            [TensorDict(e, batch_size=e["mask"].shape, device=self.device) for e in b]
            for b in state["buffers"]
        ]


def make_hierarchical_ship_learner(
    task: str | ShipTask,
    *,
    subtasks: Sequence[str] = ("diagonal", "horizontal"),
    num_distances: int = 1,
    stop_low_on_success: bool | None = None,
    max_calls: int = 10,
    top_tiles: Sequence[int] = (20, 20),
    top_tilings: int = 1,
    epsilon: float = 0.2,
    q_lr: float = 0.2,
    gamma: float = 1.0,
    low_tiles: Sequence[int] = (5, 5, 10, 5),
    low_tilings: int = 3,
    low_batch: int = 500,
    low_lr: float = 1.0,
    low_max_steps: int = 600,
    init_std: float = 1.0,
    min_std: float = 0.05,
    learn_std: bool = True,
    generator: torch.Generator | None = None,
    device: str | torch.device = "cpu",
) -> HierarchicalShipLearner:
    """The thesis's hierarchical learner (5.1.2, 5.2): Q-learning over calls, REINFORCE in them.

    Args:
        task: the top-level task, a name in :data:`~torchrl_hrl.envs.ship_steering.TASKS`
            (``"gate"``, ``"region"``) or a :class:`ShipTask`.

    Keyword Args:
        subtasks: names in :data:`SUBTASKS`, in action order (on one field, one radius, one goal).
        num_distances: start distances per subtask call (``l = L * k / num_distances``,
            ``k = num_distances .. 1``); thesis: 1 for the gate, 5 for the region task.
        stop_low_on_success: end the running subtask as soon as the top-level goal is reached
            (default: the region task does, the gate task lets the subtask finish: the thesis).
        max_calls: subtask calls per top-level episode. Thesis: 10.
        top_tiles: tiling of (x, y) for Q-learning. Thesis: ``(20, 20)``.
        top_tilings: offset tilings at the top level (linear Q over all of them). Thesis: 1.
        epsilon / q_lr / gamma: the top level's exploration (thesis: 0.2), step size and discount.
        low_tiles / low_tilings: the subtasks' tiling of (x', y', theta', theta_dot).
            Thesis: ``(5, 5, 10, 5)`` with 3 offsets.
        low_batch: episodes per subtask gradient (thesis: 500); all buffered episodes,
            at least this many, are used at once.
        low_lr: the subtasks' constant normalised step (thesis: 1).
        low_max_steps: a subtask call ends after this many steps (thesis: 600), within its
            subtarget's radius or on leaving its 150 x 150 field or the top-level field.
        init_std / min_std / learn_std: the subtasks' Gaussian ``sigma``.
        generator: ``torch.Generator`` for starts, exploration and subtask noise (on ``device``).
        device: where the env steps and the policies and Q-table live.

    Examples:
        >>> import torch
        >>> h = make_hierarchical_ship_learner("region", num_distances=5, low_batch=4,
        ...                                    low_max_steps=20, max_calls=2,
        ...                                    generator=torch.Generator().manual_seed(0))
        >>> h.num_actions
        40
        >>> stats = h.run(6)
        >>> 0.0 <= stats["success"] <= 1.0, stats["calls"] <= 2.0
        (True, True)
    """
    task = _task(task)
    unknown = [s for s in subtasks if s not in SUBTASKS]
    if unknown or not subtasks:
        raise ValueError(f"subtasks must name some of {sorted(SUBTASKS)}, got {list(subtasks)}")
    if not low_lr > 0:
        raise ValueError(f"low_lr must be > 0, got {low_lr}")
    num_distances = check_positive_int(num_distances, "num_distances")
    low_max_steps = check_positive_int(low_max_steps, "low_max_steps")
    first = SUBTASKS[subtasks[0]]
    shared = (first.field_size, first.radius, first.goal)
    if any(
        (SUBTASKS[s].field_size, SUBTASKS[s].radius, SUBTASKS[s].goal) != shared for s in subtasks
    ):
        raise ValueError("all subtasks must share one field size, radius and goal")
    device = torch.device(device)
    generator = _generator(generator, device)
    stop = task.goal == "region" if stop_low_on_success is None else bool(stop_low_on_success)
    num_actions = len(subtasks) * len(ROTATIONS) * num_distances
    top_coder = TileCoder(
        [0.0, 0.0], [task.field_size] * 2, list(top_tiles), num_tilings=top_tilings
    ).to(device)
    q = TileQLearning(
        top_coder.num_features,
        num_actions,
        lr=q_lr,
        gamma=gamma,
        epsilon=epsilon,
        generator=generator,
    ).to(device)
    low_coder = TileCoder(
        *_state_box(first.field_size), list(low_tiles), num_tilings=low_tilings
    ).to(device)
    # one env for every subtask: they differ only in the subtarget, which each ship carries
    base = ShipSteeringEnv(
        task=dataclasses.replace(first, max_steps=low_max_steps),
        reward_scale=1.0 / first.field_size**2,
        target_key="subtarget",
        generator=generator,
        device=device,
    )
    call_env = TransformedEnv(
        base,
        Compose(
            TopLevelFrame(
                task, max_steps=low_max_steps, stop_on_success=stop, num_subtasks=len(subtasks)
            ),
            TileCoding(low_coder, as_index=True),
        ),
    )
    policies = torch.nn.ModuleList(
        GaussianLinearPolicy(
            low_coder.num_features,
            init_std=init_std,
            min_std=min_std,
            learn_std=learn_std,
            generator=generator,
        )
        for _ in subtasks
    ).to(device)
    return HierarchicalShipLearner(
        task=task,
        subtask_names=list(subtasks),
        call_env=call_env,
        policies=policies,
        losses=[ReinforceOptimalBaselineLoss(p) for p in policies],
        optimizers=[torch.optim.SGD(p.parameters(), lr=float(low_lr)) for p in policies],
        q=q,
        top_coder=top_coder,
        num_distances=num_distances,
        max_calls=check_positive_int(max_calls, "max_calls"),
        low_batch=check_positive_int(low_batch, "low_batch"),
        generator=generator,
    )


def _task(task: str | ShipTask) -> ShipTask:
    if isinstance(task, str):
        if task not in TASKS:
            raise ValueError(f"task must be one of {sorted(TASKS)} or a ShipTask, got {task!r}")
        return TASKS[task]
    if not isinstance(task, ShipTask):
        raise TypeError(f"task must be a ShipTask or a name in TASKS, got {type(task).__name__}")
    return task


def _cloned(state: dict) -> dict:
    """A snapshot of a module's state dict (its tensors keep changing in place while training)."""
    return {k: v.detach().clone() for k, v in state.items()}


def _pad(episodes: TensorDict, t: int) -> TensorDict:
    """Pad a ``[n, T0]`` batch of episodes to ``[n, t]`` with masked-out steps."""
    n, t0 = episodes.shape
    if t0 == t:
        return episodes
    extra = episodes[:, :1].expand(n, t - t0).clone()
    extra.set("mask", torch.zeros(n, t - t0, dtype=torch.bool, device=episodes.device))
    return torch.cat([episodes, extra], 1)
