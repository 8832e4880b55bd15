"""HIRO assembled from this library's components and TorchRL's losses.

Nachum, Gu, Lee, Levine (2018), "Data-Efficient Hierarchical Reinforcement Learning",
https://arxiv.org/abs/1805.08296.

``make_hiro`` wires: the env transforms (StepCounter, GoalTransition, IntrinsicReward), the
hierarchical policy (GoalRefresh around a noisy high-level actor, then a noisy low-level
actor), one replay buffer per level (the high one relabels goals with
OffPolicyGoalCorrection on every sample), the SegmentBuilder that turns collected frames
into high-level transitions, and one OffPolicyUpdater (TD3Loss by default) per level.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import Bounded, LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import LossModule, TD3Loss

from torchrl_hrl._checks import check_goal_dims, check_positive_int
from torchrl_hrl.data import SegmentBuilder
from torchrl_hrl.modules import GoalRefresh, make_goal_exploration
from torchrl_hrl.modules.networks import make_actor, make_critic, spec_bounds
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater
from torchrl_hrl.transforms import GoalTransition, IntrinsicReward, OffPolicyGoalCorrection

LossFactory = Callable[[TensorDictModule, TensorDictModule, Bounded], LossModule]


def td3_loss_factory(policy_noise: float = 0.2, noise_clip: float = 0.5) -> LossFactory:
    """TorchRL's TD3Loss with a Huber critic loss (HIRO's choice) and the given target noise."""

    def build(actor, critic, spec):
        return TD3Loss(actor, critic, action_spec=spec, policy_noise=policy_noise,
                       noise_clip=noise_clip, loss_function="smooth_l1")

    return build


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


def _set_keys(loss: LossModule, **keys) -> None:
    # Only the keys a loss accepts: DDPGLoss, for instance, has no "action" key (it reads
    # the actor's output key directly).
    accepted = loss._AcceptedKeys.__dataclass_fields__
    loss.set_keys(**{k: v for k, v in keys.items() if k in accepted})


def _feature_size(env: EnvBase, key: NestedKey) -> int:
    return int(env.full_observation_spec[key].shape[-1])


class HIRO:
    """The assembled two-level agent; build it with :func:`make_hiro`.

    Attributes:
        env: the training env with HIRO's transforms appended.
        policy: the hierarchical exploration policy (deterministic under
            ``set_exploration_type(ExplorationType.DETERMINISTIC)``).
        low_actor / high_actor: the deterministic actors.
        low_updater / high_updater: one OffPolicyUpdater per level.
        low_buffer / high_buffer: replay buffers (the high one corrects goals on sample).
        segments: the SegmentBuilder.
    """

    def __init__(self, **parts):
        self.__dict__.update(parts)

    def wrap_env(self, env: EnvBase) -> TransformedEnv:
        """The same transforms on another env (for example an evaluation env)."""
        return TransformedEnv(env, self.make_transforms())

    def extend(self, frames: TensorDictBase) -> int:
        """Store collected frames: all of them for the low level, completed segments for the high one.

        Returns the number of high-level transitions added.
        """
        frames = frames.detach()  # frames from a rollout outside a collector may carry a graph
        self.low_buffer.extend(frames.select(*self.low_keys, strict=True).reshape(-1))
        segments = self.segments(frames)
        if segments.numel():
            self.high_buffer.extend(segments)
        return segments.numel()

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
                if ("correction", "index") in batch.keys(True):
                    metrics.setdefault("train/high_relabel_fraction", []).append(
                        (batch["correction", "index"] != 0).float().mean().item()
                    )
        return {k: sum(v) / len(v) for k, v in metrics.items()}

    def state_dict(self) -> dict:
        return {
            "low_updater": self.low_updater.state_dict(),
            "high_updater": self.high_updater.state_dict(),
            "low_buffer": self.low_buffer.state_dict(),
            "high_buffer": self.high_buffer.state_dict(),
            "segments": self.segments.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.low_updater.load_state_dict(state["low_updater"])
        self.high_updater.load_state_dict(state["high_updater"])
        self.low_buffer.load_state_dict(state["low_buffer"])
        self.high_buffer.load_state_dict(state["high_buffer"])
        self.segments.load_state_dict(state["segments"])


def make_hiro(
    env: EnvBase,
    goal_dims: Sequence[int],
    goal_low: Sequence[float],
    goal_high: Sequence[float],
    *,
    c: int = 10,
    high_keys: Sequence[NestedKey] = ("observation",),
    low_observation_dims: Sequence[int] | None = None,
    num_cells: Sequence[int] = (300, 300),
    gamma: float = 0.99,
    tau: float = 0.005,
    actor_lr: float = 1e-4,
    critic_lr: float = 1e-3,
    policy_delay: int = 2,
    low_sigma: float | Sequence[float] = 1.0,
    high_sigma: float | Sequence[float] = 1.0,
    high_reward_scale: float = 0.1,
    intrinsic_scale: float = 1.0,
    buffer_size: int = 200_000,
    batch_size: int = 100,
    num_candidates: int = 8,
    correction: bool = True,
    low_loss: LossFactory | None = None,
    high_loss: LossFactory | None = None,
    compile: bool = False,
    observation_key: NestedKey = "observation",
    goal_key: NestedKey = "goal",
    action_key: NestedKey = "action",
) -> HIRO:
    """Assemble HIRO on ``env`` (defaults: the paper's agent settings).

    Args:
        env: the task env; it must emit ``observation_key`` and the ``high_keys``.
        goal_dims: observation dims the relative goals speak about.
        goal_low / goal_high: bounds of the relative goal, one per goal dim.

    Keyword Args:
        c: the high level's period.
        high_keys: what the high level observes (e.g. ``("observation", "target")``).
        low_observation_dims: observation dims the low level sees (``None``: all). HIRO hides x, y.
        num_cells: hidden sizes of every actor and critic (HIRO: 300-300).
        gamma, tau, actor_lr, critic_lr, policy_delay: TD3's settings, shared by both levels.
        low_sigma / high_sigma: std of the Gaussian exploration noise, raw units (scalar or per dim).
        high_reward_scale: the high level's reward is this times the segment's summed env reward.
        intrinsic_scale: the low level's reward is ``-intrinsic_scale * ||s + g - s'||``.
        buffer_size / batch_size: per level.
        num_candidates: Gaussian candidates of the goal correction (plus the original and the difference).
        correction: ``False`` disables the off-policy correction (the ablation).
        low_loss / high_loss: factories ``(actor, critic, action_spec) -> LossModule``;
            default :func:`td3_loss_factory`. Any TorchRL actor-critic loss whose inputs match works,
            for example ``lambda a, q, spec: DDPGLoss(a, q)``.
        compile: ``torch.compile`` both levels' update steps.

    Examples:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> agent = make_hiro(PointNavEnv(batch_size=[2]), goal_dims=[0, 1], goal_low=[-5, -5],
        ...                   goal_high=[5, 5], c=5, high_keys=("observation", "target"),
        ...                   num_cells=(16,), batch_size=8)
        >>> frames = agent.env.rollout(20, agent.policy, break_when_any_done=False)
        >>> agent.extend(frames)
        8
        >>> sorted(agent.update(low_updates=2, high_updates=1))[:2]
        ['train/high_loss_actor', 'train/high_loss_qvalue']
    """
    c = check_positive_int(c, "c")
    check_positive_int(batch_size, "batch_size")
    check_positive_int(buffer_size, "buffer_size")
    obs_dim = _feature_size(env, observation_key)
    goal_dims = check_goal_dims(goal_dims, obs_dim)
    goal_low_t = torch.as_tensor(goal_low, dtype=torch.float32)
    goal_high_t = torch.as_tensor(goal_high, dtype=torch.float32)
    if goal_low_t.shape != (len(goal_dims),) or goal_high_t.shape != (len(goal_dims),):
        raise ValueError(
            f"goal_low and goal_high must hold one bound per goal dim ({len(goal_dims)}), "
            f"got shapes {tuple(goal_low_t.shape)} and {tuple(goal_high_t.shape)}"
        )
    if not (goal_low_t < goal_high_t).all():
        raise ValueError("goal_low must be < goal_high on every goal dim")
    if low_observation_dims is not None:
        low_observation_dims = check_goal_dims(low_observation_dims, obs_dim, "low_observation_dims")
    missing = [k for k in high_keys if k not in env.full_observation_spec.keys(True)]
    if missing:
        raise ValueError(f"high_keys {missing} are not in the env's observation spec "
                         f"{list(env.full_observation_spec.keys(True, True))}")

    goal_spec = Bounded(goal_low_t, goal_high_t, shape=(len(goal_dims),))
    act_low, act_high = spec_bounds(env.full_action_spec[action_key])
    action_spec = Bounded(act_low, act_high, shape=act_low.shape)
    act_dim = act_low.shape[-1]
    goal_dim = len(goal_dims)

    make_transforms = functools.partial(hiro_transforms, goal_dims, intrinsic_scale=intrinsic_scale,
                                        observation_key=observation_key, goal_key=goal_key)
    train_env = TransformedEnv(env, make_transforms())

    low_in = len(low_observation_dims) if low_observation_dims is not None else obs_dim
    low_actor = make_actor([observation_key, goal_key], action_key, action_spec, low_in + goal_dim,
                           num_cells=num_cells, observation_dims=low_observation_dims)
    low_critic = make_critic([observation_key, goal_key, action_key], low_in + goal_dim + act_dim,
                             num_cells=num_cells, observation_dims=low_observation_dims)
    high_in = sum(_feature_size(env, k) for k in high_keys)
    high_actor = make_actor(list(high_keys), goal_key, goal_spec, high_in, num_cells=num_cells)
    high_critic = make_critic([*high_keys, goal_key], high_in + goal_dim, num_cells=num_cells)

    low_loss_module = (low_loss or td3_loss_factory())(low_actor, low_critic, action_spec)
    _set_keys(low_loss_module, reward="intrinsic_reward", action=action_key)
    high_loss_module = (high_loss or td3_loss_factory())(high_actor, high_critic, goal_spec)
    _set_keys(high_loss_module, action=goal_key)
    updater_kwargs = dict(actor_lr=actor_lr, critic_lr=critic_lr, gamma=gamma, tau=tau,
                          policy_delay=policy_delay, compile=compile)

    low_sigma_t = torch.as_tensor(low_sigma, dtype=torch.float32).expand(act_dim).clone()
    policy = TensorDictSequential(
        GoalRefresh(make_goal_exploration(high_actor, goal_spec, high_sigma), c, goal_key=goal_key),
        low_actor,
        AdditiveGaussianModule(spec=action_spec, sigma_init=1.0, sigma_end=1.0, std=low_sigma_t.tolist(),
                               action_key=action_key),
    )

    correction_transform = None
    if correction:
        correction_transform = OffPolicyGoalCorrection(
            low_actor, goal_dims, goal_low_t, goal_high_t, act_low, act_high,
            num_candidates=num_candidates, observation_key=observation_key, goal_key=goal_key,
            action_key=action_key,
        )
    low_keys = [observation_key, goal_key, action_key,
                ("next", observation_key), ("next", goal_key), ("next", "intrinsic_reward"),
                ("next", "done"), ("next", "terminated")]
    return HIRO(
        env=train_env,
        make_transforms=make_transforms,
        policy=policy,
        low_actor=low_actor,
        high_actor=high_actor,
        low_updater=OffPolicyUpdater(low_loss_module, name="low level", **updater_kwargs),
        high_updater=OffPolicyUpdater(high_loss_module, name="high level", **updater_kwargs),
        low_buffer=ReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size),
        high_buffer=ReplayBuffer(storage=LazyTensorStorage(buffer_size), batch_size=batch_size,
                                 transform=correction_transform),
        segments=SegmentBuilder(c, hi_keys=tuple(high_keys), goal_key=goal_key,
                                action_key=action_key, reward_scale=high_reward_scale),
        low_keys=low_keys,
        goal_spec=goal_spec,
        action_spec=action_spec,
        goal_dims=goal_dims,
        c=c,
        batch_size=batch_size,
    )


__all__ = ["HIRO", "hiro_transforms", "make_hiro", "td3_loss_factory"]
