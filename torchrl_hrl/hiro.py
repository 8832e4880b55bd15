"""HIRO assembled from this library's components and TorchRL's losses.

Nachum, Gu, Lee, Levine (2018), "Data-Efficient Hierarchical Reinforcement Learning",
https://arxiv.org/abs/1805.08296.

:func:`make_hiro` takes the task's specs and wires: the env transforms (StepCounter,
GoalTransition, IntrinsicReward), the hierarchical policy (GoalRefresh around a noisy
high-level actor, then a noisy low-level actor), one replay buffer per level (the high one
relabels goals with OffPolicyGoalCorrection on every sample), the SegmentBuilder that turns
collected frames into high-level transitions, and one OffPolicyUpdater (TD3Loss by default) per
level. Either level's actor may instead be stochastic (``"tanh_normal"``), for losses that
need a distribution such as SACLoss (:func:`sac_loss_factory`). It returns a :class:`HIRO`; the
caller builds the envs (``HIRO.wrap_env`` or ``HIRO.make_transforms``), so that one env factory
serves training, workers and evaluation.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Bounded, Composite, LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.modules import AdditiveGaussianModule, ProbabilisticActor, TanhNormal
from torchrl.objectives import LossModule, SACLoss, TD3Loss

from torchrl_hrl._checks import check_goal_dims, check_key, check_positive_int
from torchrl_hrl.data import SegmentBuilder
from torchrl_hrl.experiment import load_replay_buffer_state, replay_buffer_state
from torchrl_hrl.modules import GoalRefresh, make_goal_exploration
from torchrl_hrl.modules.networks import (
    BoundedMLP,
    group_of,
    in_group,
    make_actor,
    make_critic,
    spec_bounds,
)
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater
from torchrl_hrl.transforms import GoalTransition, IntrinsicReward, OffPolicyGoalCorrection

LossFactory = Callable[[TensorDictModule, TensorDictModule, Bounded], LossModule]
ActorKind = Literal["deterministic", "tanh_normal"]
#: What a level's actor may be: a network squashed into the action box (TD3, DDPG), or a
#: TanhNormal distribution over the box (SAC and the other losses that read a log-probability).
ACTOR_KINDS: tuple[str, ...] = ("deterministic", "tanh_normal")


@dataclass(frozen=True)
class GoalSpace:
    """The high level's relative goals: the observation dims they move, and their box.

    Args:
        dims (sequence of int): observation dims the goals speak about (negative from the end).
        low (sequence of float): lower bound of the relative goal, one per dim.
        high (sequence of float): upper bound, one per dim, ``> low``.

    Examples:
        >>> goal = GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5])
        >>> goal.dims, goal.spec.space.high
        ((0, 1), tensor([5., 5.]))
    """

    dims: Sequence[int]
    low: Sequence[float]
    high: Sequence[float]

    def __post_init__(self):
        dims = check_goal_dims(self.dims)
        low = torch.as_tensor(self.low, dtype=torch.float32)
        high = torch.as_tensor(self.high, dtype=torch.float32)
        if low.shape != (len(dims),) or high.shape != (len(dims),):
            raise ValueError(
                f"goal low and high must hold one bound per goal dim ({len(dims)}), "
                f"got shapes {tuple(low.shape)} and {tuple(high.shape)}"
            )
        if not (low < high).all():
            raise ValueError(
                f"goal low must be < high on every goal dim, got {self.low} and {self.high}"
            )
        object.__setattr__(self, "dims", tuple(dims))
        object.__setattr__(self, "low", tuple(low.tolist()))
        object.__setattr__(self, "high", tuple(high.tolist()))

    @property
    def spec(self) -> Bounded:
        """The goal box as a TorchRL spec of shape ``[len(dims)]``."""
        return Bounded(torch.tensor(self.low), torch.tensor(self.high), shape=(len(self.dims),))


@dataclass(frozen=True)
class TD3Settings:
    """TD3's settings, shared by both levels (defaults: HIRO's).

    A level trained with another loss (``make_hiro(low_loss=...)``) uses the networks',
    optimisers', discount, target-update and replay settings too; ``policy_noise`` and
    ``noise_clip`` belong to the default TD3 loss alone.

    Args:
        num_cells: hidden sizes of every actor and critic (HIRO: 300-300).
        actor_lr / critic_lr: Adam learning rates.
        gamma: discount.
        tau: SoftUpdate rate of the target networks.
        policy_delay: actor and target updates every this many critic updates.
        policy_noise / noise_clip: TD3's target policy smoothing (the default loss factory).
        batch_size: transitions per update, per level.
        buffer_size: replay capacity, per level.
        compile: ``torch.compile`` both levels' update steps and the goal correction's scoring
            forward (the policy is the collector's to compile: ``compile_policy``).
        cudagraphs: replay both levels' update steps from CUDA graphs (networks and buffers on
            a CUDA ``device``; see :class:`OffPolicyUpdater`).
    """

    num_cells: tuple[int, ...] = (300, 300)
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    batch_size: int = 100
    buffer_size: int = 200_000
    compile: bool = False
    cudagraphs: bool = False

    def __post_init__(self):
        for name in ("policy_delay", "batch_size", "buffer_size"):
            check_positive_int(getattr(self, name), name)
        cells = tuple(self.num_cells)
        if any(isinstance(n, bool) or not isinstance(n, int) or n <= 0 for n in cells):
            raise ValueError(f"num_cells must be positive ints, got {self.num_cells!r}")
        object.__setattr__(self, "num_cells", cells)
        for name in ("actor_lr", "critic_lr"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite float > 0, got {value!r}")


def td3_loss_factory(policy_noise: float = 0.2, noise_clip: float = 0.5) -> LossFactory:
    """TorchRL's TD3Loss with a Huber critic loss (HIRO's choice) and the given target noise."""

    def build(actor, critic, spec):
        return TD3Loss(actor, critic, action_spec=spec, policy_noise=policy_noise,
                       noise_clip=noise_clip, loss_function="smooth_l1")

    return build


def sac_loss_factory(alpha_init: float = 1.0, target_entropy: float | None = None) -> LossFactory:
    """TorchRL's SACLoss (two Q-nets, no state-value net, Huber critic loss, learned alpha).

    Its level needs a stochastic actor: pass ``low_actor_kind="tanh_normal"`` (or
    ``high_actor_kind``) to :func:`make_hiro`.

    Args:
        alpha_init (float): the entropy coefficient's start value.
        target_entropy (float, optional): the entropy alpha is tuned towards; ``None``: minus
            the action dim, per action vector (also per agent for grouped actions).

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> base = PointNavEnv(batch_size=[2])
        >>> agent = make_hiro(base.full_observation_spec, base.full_action_spec,
        ...                   GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5]), c=5,
        ...                   high_keys=("observation", "target"),
        ...                   td3=TD3Settings(num_cells=(16,), batch_size=8),
        ...                   low_actor_kind="tanh_normal", low_loss=sac_loss_factory(0.1))
        >>> type(agent.low_updater.loss).__name__
        'SACLoss'
    """

    def build(actor, critic, spec):
        entropy = -float(spec.shape[-1]) if target_entropy is None else float(target_entropy)
        return SACLoss(actor, critic, action_spec=spec, alpha_init=alpha_init,
                       target_entropy=entropy, loss_function="smooth_l1")

    return build


class _LocScale(nn.Module):
    """A :class:`BoundedMLP` whose output is split into a location and a positive scale."""

    def __init__(self, net: BoundedMLP):
        super().__init__()
        self.net = net
        self.split = NormalParamExtractor()

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.split(self.net(*inputs))


def _make_level_actor(kind: str, in_keys: Sequence[NestedKey], out_key: NestedKey,
                      spec: Bounded, in_features: int, *, num_cells: Sequence[int],
                      observation_dims: Sequence[int] | None = None) -> TensorDictModule:
    """A level's actor ``in_keys -> out_key`` inside ``spec``'s box (one env element's spec).

    ``"tanh_normal"`` writes ``loc`` and ``scale`` beside ``out_key`` too; it samples under
    ``ExplorationType.RANDOM`` (collectors) and gives its deterministic sample otherwise.
    """
    if kind == "deterministic":
        return make_actor(in_keys, out_key, spec, in_features, num_cells=num_cells,
                          observation_dims=observation_dims, batch_dims=0)
    low, high = spec_bounds(spec, batch_dims=0)
    group = group_of([out_key])
    loc_key, scale_key = in_group(group, "loc"), in_group(group, "scale")
    net = BoundedMLP(in_features, 2 * low.shape[-1], num_cells=num_cells,
                     observation_dims=observation_dims)
    module = TensorDictModule(_LocScale(net), in_keys=list(in_keys), out_keys=[loc_key, scale_key])
    return ProbabilisticActor(module, in_keys={"loc": loc_key, "scale": scale_key},
                              out_keys=[out_key], spec=spec, distribution_class=TanhNormal,
                              distribution_kwargs={"low": low, "high": high})


def _check_actor_kind(kind: str, name: str) -> str:
    if kind not in ACTOR_KINDS:
        raise ValueError(f"{name} must be one of {ACTOR_KINDS}, got {kind!r}")
    return kind


def _build_loss(factory: LossFactory, actor: TensorDictModule, critic: TensorDictModule,
                spec: Bounded, kind: str, level: str) -> LossModule:
    """``factory(actor, critic, spec)``, refusing a loss that needs a distribution on a
    deterministic actor. Such losses (SAC, REDQ, CrossQ, IQL, CQL read a log-probability) fail
    inside TorchRL, in their constructor or at their first call; say what to change instead."""
    hint = f"pass {level}_actor_kind='tanh_normal' if it needs the actor's distribution"
    try:
        loss = factory(actor, critic, spec)
    except Exception as err:
        if kind != "deterministic":
            raise
        raise ValueError(
            f"the {level} level's loss factory failed on the deterministic actor make_hiro "
            f"built ({type(err).__name__}: {err}); {hint}"
        ) from err
    # "log_prob" (SAC, CrossQ, CQL, IQL) or "sample_log_prob" (REDQ) among its keys.
    reads_log_prob = any(f.name.endswith("log_prob") for f in dataclasses.fields(loss.tensor_keys))
    if reads_log_prob and kind == "deterministic":
        raise ValueError(
            f"the {level} level's loss {type(loss).__name__} reads the actor's log-probability, "
            f"but {level}_actor_kind is 'deterministic': pass {level}_actor_kind='tanh_normal'"
        )
    return loss


def hiro_transforms(goal_dims: Sequence[int], *, intrinsic_scale: float = 1.0,
                    observation_key: NestedKey = "observation", goal_key: NestedKey = "goal") -> Compose:
    """The env side of HIRO: StepCounter, GoalTransition and IntrinsicReward.

    A top-level function so that ``functools.partial`` of it pickles: multi-process and Ray
    collectors build their envs in the workers.
    """
    return Compose(
        StepCounter(),
        # No goal_spec: the transitioned goal s + g - s' may leave the goal box.
        GoalTransition(goal_dims, observation_key=observation_key, goal_key=goal_key),
        IntrinsicReward(goal_dims, scale=intrinsic_scale, observation_key=observation_key,
                        goal_key=goal_key),
    )


def _point_loss_at(loss: LossModule, level: str, *, reward: NestedKey,
                   action: NestedKey, value: NestedKey, done: NestedKey = "done",
                   terminated: NestedKey = "terminated") -> None:
    """Point a loss at the hierarchy's keys with its public ``set_keys``.

    The reward key is required: a low-level loss that cannot read it would train on the env's
    reward instead of the intrinsic one.
    The other keys are optional: a loss without an action key (DDPGLoss) reads the action
    through its critic's in_keys, which already name it; one without a ``state_action_value``
    or done key reads its critic's output or the root flags directly.
    """
    try:
        loss.set_keys(reward=reward)
    except ValueError as err:
        raise ValueError(
            f"the {level} level's loss {type(loss).__name__} has no 'reward' key to point at "
            f"{reward!r}: it would train on another reward; use a loss whose set_keys accepts "
            "reward="
        ) from err
    optional = {"action": action, "state_action_value": value, "done": done,
                "terminated": terminated}
    for name, key in optional.items():
        try:
            loss.set_keys(**{name: key})
        except ValueError:
            pass


def _feature_size(spec: Composite, key: NestedKey, name: str) -> int:
    if key not in spec.keys(True, True):
        keys = list(spec.keys(True, True))
        raise ValueError(f"{name} {key!r} is not in the observation spec {keys}")
    shape = spec[key].shape
    if len(shape) <= spec.ndim:
        raise ValueError(
            f"{name} {key!r} must have a feature dim, got a spec of shape {tuple(shape)}"
        )
    return int(shape[-1])


@dataclass
class HIRO:
    """The assembled two-level agent; build it with :func:`make_hiro`.

    It holds no env: :meth:`wrap_env` (or :attr:`make_transforms` in a worker's env factory)
    adds HIRO's transforms to an env built from the same specs.
    """

    #: The hierarchical exploration policy, GoalRefresh(noisy high actor) then the noisy low
    #: actor (a ``"tanh_normal"`` actor samples instead of getting noise); deterministic under
    #: ``set_exploration_type(ExplorationType.DETERMINISTIC)``.
    policy: TensorDictSequential
    #: The low-level actor ``(observation, goal) -> action`` (a ProbabilisticActor for
    #: ``"tanh_normal"``; the goal correction scores its deterministic action).
    low_actor: TensorDictModule
    #: The high-level actor ``high_keys -> goal`` (a ProbabilisticActor for ``"tanh_normal"``).
    high_actor: TensorDictModule
    #: Optimiser step of the low level's loss (reads the intrinsic reward).
    low_updater: OffPolicyUpdater
    #: Optimiser step of the high level's loss (its action is the goal).
    high_updater: OffPolicyUpdater
    #: Every collected frame, restricted to ``low_keys``.
    low_buffer: ReplayBuffer
    #: Completed high-level segments; its transform corrects their goals on every sample.
    high_buffer: ReplayBuffer
    #: Turns the stream of frames into high-level segments (carries unfinished ones).
    segments: SegmentBuilder
    #: Picklable factory of the env transforms (StepCounter, GoalTransition, IntrinsicReward).
    make_transforms: Callable[[], Compose]
    #: The entries of a frame the low level trains on.
    low_keys: list[NestedKey]
    #: The goal box (the high level's action spec).
    goal_spec: Bounded
    #: The low level's action box, one per agent for grouped actions.
    action_spec: Bounded
    #: The observation dims the goals speak about.
    goal_dims: list[int]
    #: The high level's period.
    c: int
    #: Transitions per update, per level (no update before a buffer holds that many).
    batch_size: int
    #: Where the correction writes its chosen candidate's index (``None`` without correction).
    correction_index_key: NestedKey | None = None
    #: The group of the low level's per-agent entries (``()``: flat data); the env's shared
    #: ``("next", "done")`` / ``"terminated"`` are copied into it for the low level's loss.
    low_group: tuple[str, ...] = ()
    #: Each level's actor kind (one of :data:`ACTOR_KINDS`), what a rebuilt copy needs.
    low_actor_kind: str = "deterministic"
    high_actor_kind: str = "deterministic"

    def wrap_env(self, env: EnvBase) -> TransformedEnv:
        """``env`` with HIRO's transforms (training, evaluation)."""
        return TransformedEnv(env, self.make_transforms())

    def extend(self, frames: TensorDictBase) -> int:
        """Store collected frames: all of them for the low level, completed segments for the high one.

        Returns the number of high-level transitions added.
        """
        frames = frames.detach()  # frames from a rollout outside a collector may carry a graph
        if self.low_group:
            self._share_done_with_agents(frames)
        self.low_buffer.extend(frames.select(*self.low_keys, strict=True).reshape(-1))
        segments = self.segments(frames)
        if segments.numel():
            self.high_buffer.extend(segments)
        return segments.numel()

    def _share_done_with_agents(self, frames: TensorDictBase) -> None:
        """``("next", *group, flag) = ("next", flag)`` broadcast over the agents (TorchRL's layout:
        a loss on per-agent rewards needs per-agent done flags of the same shape)."""
        group = frames.get(("next", *self.low_group))
        for name in ("done", "terminated"):
            flag = frames.get(("next", name))
            agent_dims = group.batch_dims - (flag.ndim - 1)
            flag = flag.reshape(*flag.shape[:-1], *([1] * agent_dims), flag.shape[-1])
            group.set(name, flag.expand(*group.batch_size, flag.shape[-1]))

    def training_step(self, *, warmup_frames: int, low_updates_per_frame: float,
                      high_updates_per_segment: float):
        """The step of :func:`torchrl_hrl.training.train`: store a batch, then, once
        ``warmup_frames`` have been collected, update the low level ``low_updates_per_frame``
        times per frame and the high level ``high_updates_per_segment`` times per new segment."""

        def step(batch: TensorDictBase, state) -> dict[str, float]:
            added = self.extend(batch)
            if state.frames < warmup_frames:
                return {}
            return self.update(low_updates=round(batch.numel() * low_updates_per_frame),
                               high_updates=round(added * high_updates_per_segment))

        return step

    def update(self, low_updates: int, high_updates: int) -> dict[str, float]:
        """Run the given numbers of updates per level; returns averaged metrics."""
        metrics: dict[str, list[float]] = {}

        def record(prefix, out):
            for k, v in out.items():
                metrics.setdefault(f"train/{prefix}_{k}", []).append(v.item())

        if len(self.low_buffer) >= self.batch_size:
            for _ in range(low_updates):
                record("low", self.low_updater.step(self.low_buffer.sample()))
        if len(self.high_buffer) >= self.batch_size:
            for _ in range(high_updates):
                batch = self.high_buffer.sample()
                record("high", self.high_updater.step(batch))
                if self.correction_index_key is not None:
                    metrics.setdefault("train/high_relabel_fraction", []).append(
                        (batch[self.correction_index_key] != 0).float().mean().item()
                    )
        return {k: sum(v) / len(v) for k, v in metrics.items()}

    def state_dict(self) -> dict:
        """What resuming needs: both updaters, the buffers' stored rows, the segment carry."""
        return {
            "low_updater": self.low_updater.state_dict(),
            "high_updater": self.high_updater.state_dict(),
            "low_buffer": replay_buffer_state(self.low_buffer),
            "high_buffer": replay_buffer_state(self.high_buffer),
            "segments": self.segments.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.low_updater.load_state_dict(state["low_updater"])
        self.high_updater.load_state_dict(state["high_updater"])
        load_replay_buffer_state(self.low_buffer, state["low_buffer"])
        load_replay_buffer_state(self.high_buffer, state["high_buffer"])
        self.segments.load_state_dict(state["segments"])


def make_hiro(
    observation_spec: Composite,
    action_spec: Composite,
    goal: GoalSpace,
    *,
    c: int = 10,
    high_keys: Sequence[NestedKey] = ("observation",),
    low_observation_dims: Sequence[int] | None = None,
    td3: TD3Settings = TD3Settings(),
    low_sigma: float | Sequence[float] = 1.0,
    high_sigma: float | Sequence[float] = 1.0,
    high_reward_scale: float = 0.1,
    intrinsic_scale: float = 1.0,
    num_candidates: int = 8,
    correction: bool = True,
    correction_dtype: torch.dtype | None = None,
    low_loss: LossFactory | None = None,
    high_loss: LossFactory | None = None,
    low_actor_kind: ActorKind = "deterministic",
    high_actor_kind: ActorKind = "deterministic",
    observation_key: NestedKey = "observation",
    goal_key: NestedKey = "goal",
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    device: torch.device | str | None = None,
) -> HIRO:
    """Assemble HIRO for a task with these specs (defaults: the paper's agent settings).

    Args:
        observation_spec (Composite): the task env's ``full_observation_spec`` (before HIRO's
            transforms); it must hold ``observation_key`` and the ``high_keys``.
        action_spec (Composite): the task env's ``full_action_spec``; it must hold a Bounded
            ``action_key``.
        goal (GoalSpace): the relative goals' dims and box.

    Keyword Args:
        c (int): the high level's period.
        high_keys (sequence of NestedKey): what the high level observes (e.g.
            ``("observation", "target")``).
        low_observation_dims (sequence of int, optional): observation dims the low level sees
            (``None``: all). HIRO hides x, y.
        td3 (TD3Settings): networks, optimisers, replay and TD3's settings, shared by both levels.
        low_sigma / high_sigma (float or sequence of float): std of the Gaussian exploration
            noise, raw units (scalar or per dim); unused at a ``"tanh_normal"`` level, which
            explores by sampling.
        high_reward_scale (float): the high level's reward is this times the segment's summed
            env reward.
        intrinsic_scale (float): the low level's reward is ``-intrinsic_scale * ||s + g - s'||``.
        num_candidates (int): Gaussian candidates of the goal correction (plus the original and
            the difference).
        correction (bool): ``False`` disables the off-policy correction (the ablation).
        correction_dtype (torch.dtype, optional): the correction's candidate scoring under
            ``torch.autocast`` in this dtype (``torch.bfloat16``: several times faster where the
            CPU has AMX, or on a GPU); see :class:`~torchrl_hrl.transforms.OffPolicyGoalCorrection`'s
            ``autocast_dtype``. Defaults to ``None`` (float32).
        low_loss / high_loss: factories ``(actor, critic, action_spec) -> LossModule``;
            default :func:`td3_loss_factory` with ``td3``'s target noise. Any TorchRL
            actor-critic loss whose inputs match works, for example ``lambda a, q, spec:
            DDPGLoss(a, q)`` or, with a ``"tanh_normal"`` actor, :func:`sac_loss_factory`;
            the low level's must accept a ``reward`` key. The updaters use ``td3``'s learning
            rates, ``tau`` and ``policy_delay`` whatever the loss.
        low_actor_kind / high_actor_kind (str): ``"deterministic"`` (a network squashed into
            the box, for TD3 and DDPG) or ``"tanh_normal"`` (a TanhNormal distribution over the
            box, for losses that read a log-probability: SACLoss, REDQLoss, ...).
        observation_key / goal_key / action_key (NestedKey): the low level's entries.
        reward_key (NestedKey): the env's reward (``env.reward_key``), summed into the high
            level's reward.
        device (torch.device, optional): where the networks, losses and replay buffers live
            (the env stays where it is; collectors move the data). Defaults to the CPU.

    Per-agent data works as TorchRL's multi-agent envs lay it out: with
    ``observation_key=("agents", "observation")`` (and the goal, action and reward keys in the
    same group) the networks are shared by the agents, each agent keeps its own action bounds,
    the low level trains on ``[N, n_agents]`` frames (the shared done flags are copied into the
    group) and the high level on one segment per agent.

    Raises:
        ValueError: for a goal dim outside the observation, a missing key, an unknown actor
            kind, a loss that has no ``reward`` key to point at the level's reward, a loss that
            reads a log-probability on a deterministic actor, or the goal correction with
            action bounds that differ per agent.
        TypeError: if a spec is not a Composite, ``goal`` not a GoalSpace or ``td3`` not a
            TD3Settings.

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> base = PointNavEnv(batch_size=[2])
        >>> agent = make_hiro(base.full_observation_spec, base.full_action_spec,
        ...                   GoalSpace(dims=[0, 1], low=[-5, -5], high=[5, 5]), c=5,
        ...                   high_keys=("observation", "target"),
        ...                   td3=TD3Settings(num_cells=(16,), batch_size=8))
        >>> env = agent.wrap_env(base)
        >>> frames = env.rollout(20, agent.policy, break_when_any_done=False)
        >>> agent.extend(frames)
        8
        >>> sorted(agent.update(low_updates=2, high_updates=1))[:2]
        ['train/high_loss_actor', 'train/high_loss_qvalue']
    """
    for name, spec in (("observation_spec", observation_spec), ("action_spec", action_spec)):
        if not isinstance(spec, Composite):
            raise TypeError(
                f"{name} must be a Composite (the env's full_{name}), got {type(spec).__name__}"
            )
    if not isinstance(goal, GoalSpace):
        raise TypeError(f"goal must be a GoalSpace, got {type(goal).__name__}")
    if not isinstance(td3, TD3Settings):
        raise TypeError(f"td3 must be a TD3Settings, got {type(td3).__name__}")
    c = check_positive_int(c, "c")
    low_actor_kind = _check_actor_kind(low_actor_kind, "low_actor_kind")
    high_actor_kind = _check_actor_kind(high_actor_kind, "high_actor_kind")
    observation_key = check_key(observation_key, "observation_key")
    goal_key = check_key(goal_key, "goal_key")
    action_key = check_key(action_key, "action_key")
    reward_key = check_key(reward_key, "reward_key")
    device = torch.device("cpu") if device is None else torch.device(device)

    obs_dim = _feature_size(observation_spec, observation_key, "observation_key")
    goal_dims = check_goal_dims(goal.dims, obs_dim)
    if low_observation_dims is not None:
        low_observation_dims = check_goal_dims(low_observation_dims, obs_dim, "low_observation_dims")
    high_keys = [check_key(k, "high_keys") for k in high_keys]
    high_in = sum(_feature_size(observation_spec, k, "high_keys") for k in high_keys)
    if action_key not in action_spec.keys(True, True):
        keys = list(action_spec.keys(True, True))
        raise ValueError(f"action_key {action_key!r} is not in the action spec {keys}")

    goal_spec = goal.spec.to(device)
    # Bounds of one env element, kept per agent for grouped actions ([n_agents, act_dim]).
    act_low, act_high = spec_bounds(action_spec[action_key], batch_dims=action_spec.ndim)
    act_low, act_high = act_low.to(device), act_high.to(device)
    low_action_spec = Bounded(act_low, act_high, shape=act_low.shape, device=device)
    act_dim = act_low.shape[-1]
    goal_dim = len(goal_dims)
    goal_low, goal_high = goal_spec.space.low, goal_spec.space.high

    make_transforms = functools.partial(hiro_transforms, goal_dims, intrinsic_scale=intrinsic_scale,
                                        observation_key=observation_key, goal_key=goal_key)
    # Where IntrinsicReward writes by default: beside the observation. Per-agent observations
    # give per-agent rewards, which the low level's loss pairs with per-agent done flags.
    low_group = group_of([observation_key])
    intrinsic_key = in_group(low_group, "intrinsic_reward")
    low_done_key = in_group(low_group, "done")
    low_terminated_key = in_group(low_group, "terminated")

    cells = td3.num_cells
    low_in = len(low_observation_dims) if low_observation_dims is not None else obs_dim
    # Both specs are already those of one env element (per agent for groups).
    low_actor = _make_level_actor(low_actor_kind, [observation_key, goal_key], action_key,
                                  low_action_spec, low_in + goal_dim, num_cells=cells,
                                  observation_dims=low_observation_dims).to(device)
    low_critic = make_critic([observation_key, goal_key, action_key], low_in + goal_dim + act_dim,
                             num_cells=cells, observation_dims=low_observation_dims).to(device)
    high_actor = _make_level_actor(high_actor_kind, high_keys, goal_key, goal_spec, high_in,
                                   num_cells=cells).to(device)
    high_critic = make_critic([*high_keys, goal_key], high_in + goal_dim,
                              num_cells=cells).to(device)

    default_loss = td3_loss_factory(td3.policy_noise, td3.noise_clip)
    low_loss_module = _build_loss(low_loss or default_loss, low_actor, low_critic,
                                  low_action_spec, low_actor_kind, "low")
    _point_loss_at(low_loss_module, "low", reward=intrinsic_key, action=action_key,
                   value=low_critic.out_keys[0], done=low_done_key, terminated=low_terminated_key)
    high_loss_module = _build_loss(high_loss or default_loss, high_actor, high_critic, goal_spec,
                                   high_actor_kind, "high")
    _point_loss_at(high_loss_module, "high", reward=reward_key, action=goal_key,
                   value=high_critic.out_keys[0])
    updater_kwargs = dict(actor_lr=td3.actor_lr, critic_lr=td3.critic_lr, gamma=td3.gamma,
                          tau=td3.tau, policy_delay=td3.policy_delay, compile=td3.compile,
                          cudagraphs=td3.cudagraphs)

    # A stochastic actor explores by sampling; a deterministic one gets Gaussian noise.
    high_policy = high_actor
    if high_actor_kind == "deterministic":
        high_policy = make_goal_exploration(high_actor, goal_spec, high_sigma, goal_key=goal_key)
    low_policy = [low_actor]
    if low_actor_kind == "deterministic":
        low_sigma_t = torch.as_tensor(low_sigma, dtype=torch.float32).expand(act_dim).clone()
        low_policy.append(AdditiveGaussianModule(spec=low_action_spec, sigma_init=1.0,
                                                 sigma_end=1.0, std=low_sigma_t.tolist(),
                                                 action_key=action_key, device=device))
    policy = TensorDictSequential(GoalRefresh(high_policy, c, goal_key=goal_key), *low_policy)

    correction_transform = None
    if correction:
        try:
            # The correction scores segments of any agent: one action box for all of them.
            corr_low, corr_high = spec_bounds(low_action_spec)
        except ValueError as err:
            raise ValueError(
                f"the goal correction needs the same action bounds for every agent, got a "
                f"{action_key!r} spec whose bounds differ per agent (pass correction=False)"
            ) from err
        correction_transform = OffPolicyGoalCorrection(
            low_actor, goal_dims, goal_low, goal_high, corr_low, corr_high,
            num_candidates=num_candidates, observation_key=observation_key, goal_key=goal_key,
            action_key=action_key, autocast_dtype=correction_dtype, compile=td3.compile,
        )
    low_keys = [observation_key, goal_key, action_key,
                ("next", observation_key), ("next", goal_key), ("next", intrinsic_key),
                ("next", low_done_key), ("next", low_terminated_key)]
    return HIRO(
        policy=policy,
        low_actor=low_actor,
        high_actor=high_actor,
        low_updater=OffPolicyUpdater(low_loss_module, name="low level", **updater_kwargs),
        high_updater=OffPolicyUpdater(high_loss_module, name="high level", **updater_kwargs),
        low_buffer=ReplayBuffer(storage=LazyTensorStorage(td3.buffer_size, device=device),
                                batch_size=td3.batch_size),
        high_buffer=ReplayBuffer(storage=LazyTensorStorage(td3.buffer_size, device=device),
                                 batch_size=td3.batch_size, transform=correction_transform),
        segments=SegmentBuilder(c, hi_keys=tuple(high_keys), goal_key=goal_key,
                                action_key=action_key, reward_key=("next", reward_key),
                                reward_scale=high_reward_scale),
        make_transforms=make_transforms,
        low_keys=[unravel_key(k) for k in low_keys],
        goal_spec=goal_spec,
        action_spec=low_action_spec,
        goal_dims=goal_dims,
        c=c,
        batch_size=td3.batch_size,
        correction_index_key=getattr(correction_transform, "index_key", None),
        low_group=low_group,
        low_actor_kind=low_actor_kind,
        high_actor_kind=high_actor_kind,
    )


__all__ = ["ACTOR_KINDS", "HIRO", "GoalSpace", "TD3Settings", "hiro_transforms", "make_hiro",
           "sac_loss_factory", "td3_loss_factory"]
