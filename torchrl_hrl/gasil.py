"""GASIL and GAIL: PPO composed with an imitation-reward component.

Guo, Oh, Singh, Lee (2018), "Generative Adversarial Self-Imitation Learning",
https://arxiv.org/abs/1812.00950; Ho and Ermon (2016), "Generative Adversarial Imitation
Learning", https://arxiv.org/abs/1606.03476.

The imitation-reward component (:class:`ImitationReward`) is a discriminator, its updater
(TorchRL's GAILLoss), the reward it shapes
(:class:`~torchrl_hrl.transforms.discriminator_reward.DiscriminatorReward`) and the source of the
expert side: for GASIL the policy's own best episodes
(:class:`~torchrl_hrl.data.trajectory_buffer.TopKTrajectoryBuffer`), for GAIL fixed expert pairs
(:class:`ExpertPairs`). :func:`make_gasil` and :func:`make_gail` put one beside a
:class:`~torchrl_hrl.ppo.PPO` (:class:`ImitationPPO`).

One iteration (Algorithm 1 of GASIL): collect a batch with the policy;
``imitation.update(batch)`` puts its complete episodes into the good-trajectory buffer and trains
the discriminator on the batch's pairs against pairs from the buffer (GAILLoss, expert label =
good trajectory); ``imitation.shape_reward(batch)`` writes the shaped reward ``r - alpha log D_p``;
then :func:`~torchrl_hrl.ppo.ppo_update` runs the PPO epochs on it. GAIL is the same loop with
fixed expert pairs and no env reward (``env_reward_coef = 0``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.objectives import GAILLoss

from torchrl_hrl._checks import check_positive_int
from torchrl_hrl._state import PartsState
from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer
from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.ppo import PPO, spec_leaf
from torchrl_hrl.transforms.discriminator_reward import DiscriminatorReward

__all__ = [
    "DiscriminatorSettings",
    "DiscriminatorUpdater",
    "ExpertPairs",
    "ImitationPPO",
    "ImitationReward",
    "make_gail",
    "make_gasil",
    "make_imitation_reward",
]


# ------------------------------------------------------------------------------ discriminator step
class _WithActionInput(TensorDictModuleBase):
    """An observation-only discriminator seen by GAILLoss as one over (s, a).

    GAILLoss's gradient penalty differentiates with respect to the action as well; the action is
    wired in with weight zero so that its gradient exists and is exactly zero.
    """

    def __init__(self, discriminator: Discriminator, action_key: NestedKey):
        super().__init__()
        self.discriminator = discriminator
        self.action_key = action_key
        self.in_keys = [discriminator.observation_key, action_key]
        self.out_keys = list(discriminator.out_keys)

    @property
    def device(self) -> torch.device:
        return self.discriminator.device

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        d = self.discriminator
        logit = d.logit(tensordict.get(d.observation_key))
        logit = logit + 0.0 * tensordict.get(self.action_key).sum(-1, keepdim=True)
        tensordict.set(d.logit_key, logit)
        tensordict.set(d.out_key, torch.sigmoid(logit))
        return tensordict


class DiscriminatorUpdater(PartsState):
    """Trains a :class:`~torchrl_hrl.modules.discriminator.Discriminator` with TorchRL's GAILLoss.

    GAILLoss labels the ``expert`` side 1 and the ``policy`` side 0; in GASIL the expert side is
    the good-trajectory buffer. Each :meth:`step` takes ``num_updates`` Adam steps on minibatches
    of ``batch_size`` pairs from each side. Per-agent pairs ``(group, "observation")`` of shape
    ``[*B, n_agents, obs_dim]``: for a discriminator without ``n_agents`` the agents are
    flattened into the batch (every agent's pair is one more sample of one shared model); with
    ``n_agents`` the agent dim is kept, so that each agent's score is trained on its own pairs.

    Args:
        discriminator (Discriminator): the module to train.

    Keyword Args:
        lr (float, optional): Adam learning rate. Defaults to ``3e-4``.
        use_grad_penalty (bool, optional): GAILLoss's gradient penalty. Defaults to ``False``.
            TorchRL applies it to the *probability* ``D`` on interpolated pairs, pulling its
            gradient norm to 1 (WGAN-GP's target); with a large ``gp_lambda`` that limits how
            sharply ``D`` separates.
        gp_lambda (float, optional): its weight. Defaults to ``10.0``.
        num_updates (int, optional): minibatch steps per :meth:`step`. Defaults to ``10``.
        batch_size (int, optional): pairs per side per minibatch. Defaults to ``256``.
        generator (torch.Generator, optional): for the minibatch draws; the global RNG by default.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> _ = torch.manual_seed(0)
        >>> disc = Discriminator(2, 1, num_cells=(16,))
        >>> upd = DiscriminatorUpdater(disc, lr=1e-2, num_updates=50, batch_size=64)
        >>> expert = TensorDict(observation=torch.randn(256, 2) + 2.0, action=torch.ones(256, 1),
        ...                     batch_size=[256])
        >>> policy = TensorDict(observation=torch.randn(256, 2) - 2.0, action=-torch.ones(256, 1),
        ...                     batch_size=[256])
        >>> metrics = upd.step(policy, expert)
        >>> sorted(metrics)
        ['train/d_accuracy', 'train/d_expert', 'train/d_loss', 'train/d_policy']
        >>> metrics["train/d_accuracy"] > 0.95
        True
    """

    state_parts = {"discriminator": "discriminator", "optimizer": "optimizer"}

    def __init__(
        self,
        discriminator: Discriminator,
        *,
        lr: float = 3e-4,
        use_grad_penalty: bool = False,
        gp_lambda: float = 10.0,
        num_updates: int = 10,
        batch_size: int = 256,
        generator: torch.Generator | None = None,
    ):
        if not isinstance(discriminator, Discriminator):
            raise TypeError(
                f"discriminator must be a Discriminator, got {type(discriminator).__name__}"
            )
        if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a positive float, got {lr!r}")
        if not (
            isinstance(gp_lambda, (int, float)) and math.isfinite(gp_lambda) and gp_lambda >= 0
        ):
            raise ValueError(f"gp_lambda must be a non-negative float, got {gp_lambda!r}")
        self.discriminator = discriminator
        self.num_updates = check_positive_int(num_updates, "num_updates")
        self.batch_size = check_positive_int(batch_size, "batch_size")
        self.generator = generator
        self.use_grad_penalty = bool(use_grad_penalty)
        obs_key = discriminator.observation_key
        act_key = discriminator.action_key
        net = (
            discriminator if discriminator.uses_action else _WithActionInput(discriminator, act_key)
        )
        self.loss = GAILLoss(
            net, use_grad_penalty=self.use_grad_penalty, gp_lambda=float(gp_lambda)
        )
        self.loss.set_keys(
            expert_observation=obs_key,
            expert_action=act_key,
            collector_observation="collector_observation",
            collector_action="collector_action",
            discriminator_pred=discriminator.out_key,
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=lr)

    def _pairs(self, data: TensorDictBase, side: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Observations and actions ``[N, dim]``, or ``[N, n_agents, dim]`` with ``n_agents``."""
        d = self.discriminator
        if d.observation_key not in data.keys(True):
            raise KeyError(f"the {side} data lack {d.observation_key!r}")
        kept = 1 if d.n_agents is None else 2  # the feature dim, and the agent dim if scored apart
        obs = data.get(d.observation_key)
        obs = obs.reshape(-1, *obs.shape[obs.ndim - kept :])
        if d.action_key in data.keys(True):
            act = data.get(d.action_key)
            act = act.reshape(-1, *act.shape[act.ndim - kept :]).to(obs.dtype)
        elif d.uses_action:
            raise KeyError(f"the {side} data lack {d.action_key!r}")
        else:
            act = obs.new_zeros(*obs.shape[:-1], 1)
        return obs, act

    def step(self, policy_data: TensorDictBase, expert_data: TensorDictBase) -> dict[str, float]:
        """``num_updates`` GAILLoss steps; returns mean loss, D on each side and accuracy."""
        p_obs, p_act = self._pairs(policy_data, "policy")
        e_obs, e_act = self._pairs(expert_data, "expert")
        d = self.discriminator
        agent_dims = [] if d.n_agents is None else [d.n_agents]
        sums = {"train/d_loss": 0.0, "train/gp_loss": 0.0}
        for _ in range(self.num_updates):
            ip = torch.randint(p_obs.shape[0], (self.batch_size,), generator=self.generator)
            ie = torch.randint(e_obs.shape[0], (self.batch_size,), generator=self.generator)
            td = TensorDict(
                {
                    d.observation_key: e_obs[ie],
                    d.action_key: e_act[ie],
                    "collector_observation": p_obs[ip],
                    "collector_action": p_act[ip],
                },
                batch_size=[self.batch_size, *agent_dims],
            )
            out = self.loss(td)
            loss = out["loss"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"discriminator loss is {loss.item()} (not finite)")
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            sums["train/d_loss"] += loss.item()
            if self.use_grad_penalty:
                sums["train/gp_loss"] += out["gp_loss"].item()
        metrics = {k: v / self.num_updates for k, v in sums.items()}
        if not self.use_grad_penalty:
            metrics.pop("train/gp_loss")
        with torch.no_grad():
            d_e = torch.sigmoid(d.logit(e_obs, e_act if d.uses_action else None))
            d_p = torch.sigmoid(d.logit(p_obs, p_act if d.uses_action else None))
        metrics["train/d_expert"] = d_e.mean().item()
        metrics["train/d_policy"] = d_p.mean().item()
        metrics["train/d_accuracy"] = (
            0.5 * ((d_e > 0.5).float().mean() + (d_p < 0.5).float().mean()).item()
        )
        return metrics


# ------------------------------------------------------------------------------ demonstrations
class ExpertPairs(PartsState):
    """GAIL's demonstration source: a fixed set of expert pairs, sampled uniformly.

    It has the interface :class:`ImitationReward` uses, as
    :class:`~torchrl_hrl.data.trajectory_buffer.TopKTrajectoryBuffer` does: :meth:`update` and
    :meth:`clear_pending` do nothing (the policy's episodes are not demonstrations), and its
    checkpoint state is empty (the pairs come from the demonstration file).

    Args:
        pairs (TensorDictBase): ``[N]`` entries, e.g. ``observation`` and ``action``.

    Keyword Args:
        generator (torch.Generator, optional): for :meth:`sample`; the global RNG by default.
        device (torch.device, optional): where the pairs are kept. Defaults to where they are.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> pairs = ExpertPairs(TensorDict(observation=torch.arange(5.0).unsqueeze(-1),
        ...                                batch_size=[5]))
        >>> len(pairs), pairs.sample(3).shape
        (5, torch.Size([3]))
    """

    def __init__(
        self,
        pairs: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ):
        if not isinstance(pairs, TensorDictBase):
            raise TypeError(f"pairs must be a TensorDict, got {type(pairs).__name__}")
        if pairs.batch_dims != 1 or pairs.shape[0] == 0:
            raise ValueError(
                f"pairs must be a non-empty [N] TensorDict, got batch_size "
                f"{tuple(pairs.batch_size)}"
            )
        self.pairs = pairs if device is None else pairs.to(device)
        self.generator = generator

    def __len__(self) -> int:
        return self.pairs.shape[0]

    def update(self, frames: TensorDictBase) -> None:
        """Nothing: the expert pairs are fixed."""

    def clear_pending(self) -> None:
        """Nothing: no episode is being assembled."""

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` pairs drawn uniformly with replacement."""
        check_positive_int(batch_size, "batch_size")
        return self.pairs[torch.randint(len(self), (batch_size,), generator=self.generator)]


# ------------------------------------------------------------------------------ the component
@dataclass
class ImitationReward(PartsState):
    """The imitation-reward component that GASIL and GAIL add to PPO.

    Attributes:
        discriminator (Discriminator): scores pairs, ``D = P(expert)``.
        updater (DiscriminatorUpdater): trains it (GAILLoss + Adam).
        reward (DiscriminatorReward): writes ``("next", reward.out_key) = reward_coef * r + coef *
            r_imit`` on a batch (and ``r_imit`` under ``reward.imitation_key``).
        demonstrations (TopKTrajectoryBuffer or ExpertPairs): the expert side: the policy's best
            episodes (GASIL) or fixed expert pairs (GAIL).
    """

    discriminator: Discriminator
    updater: DiscriminatorUpdater
    reward: DiscriminatorReward
    demonstrations: TopKTrajectoryBuffer | ExpertPairs

    state_parts = {"discriminator": "updater", "demonstrations": "demonstrations"}

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """The demonstrations see the batch, then the discriminator is trained on it against them.

        Returns the updater's metrics; none while there is no demonstration yet.
        """
        self.demonstrations.update(batch)
        if len(self.demonstrations) == 0:
            return {}
        return self.updater.step(batch, self.demonstrations.sample(batch.numel()))

    def shape_reward(self, batch: TensorDictBase, imitate: bool = True) -> TensorDictBase:
        """Writes the shaped reward on ``batch``, in place.

        With ``imitate=False``, or while there is no demonstration yet, the imitation reward is
        off: the shaped reward is ``reward_coef * r`` and ``r_imit`` is written as zeros.
        """
        if imitate and len(self.demonstrations) > 0:
            return self.reward(batch)
        t = self.reward
        nxt = batch.get("next")
        reward = nxt.get(t.reward_key)
        nxt.set(t.out_key, t.reward_coef * reward)
        if t.imitation_key is not None:
            nxt.set(t.imitation_key, torch.zeros_like(reward))
        return batch


@dataclass
class ImitationPPO(PartsState):
    """PPO composed with an imitation reward: what :func:`make_gasil` and :func:`make_gail` return.

    Attributes:
        ppo (PPO): the policy, critic, loss and optimiser; it trains on
            ``("next", ppo.shaped_reward_key)``, which ``imitation`` writes.
        imitation (ImitationReward): the discriminator, its updater, the reward and the
            demonstrations.
    """

    ppo: PPO
    imitation: ImitationReward

    state_parts = {"ppo": "ppo", "imitation": "imitation"}


@dataclass(frozen=True)
class DiscriminatorSettings:
    """How :func:`make_imitation_reward` builds and trains the discriminator.

    Attributes:
        num_cells (tuple of int): hidden sizes. Defaults to ``(64, 64)``.
        lr (float): Adam's learning rate. Defaults to ``3e-4``.
        use_action (bool): ``D(s, a)`` (``True``) or ``D(s)``. Defaults to ``True``.
        use_grad_penalty (bool): GAILLoss's gradient penalty. Defaults to ``False``.
        gp_lambda (float): its weight. Defaults to ``10.0``.
        num_updates (int): Adam steps per :meth:`ImitationReward.update`. Defaults to ``10``.
        batch_size (int): pairs per side per step. Defaults to ``256``.
        n_agents (int or None): score per agent (see
            :class:`~torchrl_hrl.modules.discriminator.Discriminator`). Defaults to ``None``.
        share_params (bool): with ``n_agents``, one network with an agent index (``True``) or one
            per agent. Defaults to ``True``.
    """

    num_cells: tuple[int, ...] = (64, 64)
    lr: float = 3e-4
    use_action: bool = True
    use_grad_penalty: bool = False
    gp_lambda: float = 10.0
    num_updates: int = 10
    batch_size: int = 256
    n_agents: int | None = None
    share_params: bool = True


def make_imitation_reward(
    observation_spec: Composite,
    action_spec: Composite,
    demonstrations: TopKTrajectoryBuffer | ExpertPairs,
    *,
    alpha: float = 1.0,
    reward_coef: float = 1.0,
    form: str = "neg_log_policy_prob",
    clip: Sequence[float] | None = None,
    center: bool = False,
    discriminator: DiscriminatorSettings | None = None,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    out_key: NestedKey = "shaped_reward",
    imitation_key: NestedKey | None = "imitation_reward",
    device: torch.device | str | None = None,
) -> ImitationReward:
    """An :class:`ImitationReward` over ``demonstrations``: ``reward_coef * r + alpha * r_imit``.

    Args:
        observation_spec (Composite): holds ``observation_key`` (e.g. ``env.observation_spec``).
        action_spec (Composite): holds ``action_key`` (e.g. ``env.full_action_spec``).
        demonstrations (TopKTrajectoryBuffer or ExpertPairs): the expert side.

    Keyword Args:
        alpha (float, optional): the imitation reward's weight. Defaults to ``1.0``.
        reward_coef (float, optional): the env reward's. Defaults to ``1.0``.
        form, clip, center: see
            :class:`~torchrl_hrl.transforms.discriminator_reward.DiscriminatorReward`.
        discriminator (DiscriminatorSettings, optional): defaults to ``DiscriminatorSettings()``.
        observation_key, action_key (NestedKey, optional): the pairs the discriminator scores.
        reward_key, out_key, imitation_key (NestedKey, optional): under ``"next"``: the env
            reward, the shaped reward and ``r_imit`` (``None``: not written).
        device (torch.device, optional): where the discriminator lives. Defaults to the CPU.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> env = PointNavEnv(batch_size=[1])
        >>> pairs = ExpertPairs(TensorDict(observation=torch.zeros(8, 2), action=torch.zeros(8, 2),
        ...                                batch_size=[8]))
        >>> imitation = make_imitation_reward(env.observation_spec, env.full_action_spec, pairs,
        ...                                   discriminator=DiscriminatorSettings(num_cells=(8,)))
        >>> batch = env.rollout(4)
        >>> sorted(imitation.update(batch))
        ['train/d_accuracy', 'train/d_expert', 'train/d_loss', 'train/d_policy']
        >>> imitation.shape_reward(batch)["next", "shaped_reward"].shape
        torch.Size([1, 4, 1])
    """
    settings = DiscriminatorSettings() if discriminator is None else discriminator
    if not isinstance(settings, DiscriminatorSettings):
        raise TypeError(
            f"discriminator must be a DiscriminatorSettings, got {type(settings).__name__}"
        )
    obs_dim = spec_leaf(observation_spec, observation_key, "observation_spec").shape[-1]
    act_dim = (
        spec_leaf(action_spec, action_key, "action_spec").shape[-1] if settings.use_action else None
    )
    disc = Discriminator(
        obs_dim,
        act_dim,
        num_cells=settings.num_cells,
        n_agents=settings.n_agents,
        share_params=settings.share_params,
        observation_key=observation_key,
        action_key=action_key,
        device=device,
    )
    updater = DiscriminatorUpdater(
        disc,
        lr=settings.lr,
        use_grad_penalty=settings.use_grad_penalty,
        gp_lambda=settings.gp_lambda,
        num_updates=settings.num_updates,
        batch_size=settings.batch_size,
    )
    reward = DiscriminatorReward(
        disc,
        form=form,
        coef=alpha,
        reward_coef=reward_coef,
        clip=clip,
        reward_key=reward_key,
        out_key=out_key,
        imitation_key=imitation_key,
        center=center,
    )
    return ImitationReward(
        discriminator=disc, updater=updater, reward=reward, demonstrations=demonstrations
    )


def make_gasil(
    ppo: PPO,
    observation_spec: Composite,
    action_spec: Composite,
    *,
    capacity: int = 10,
    max_episode_length: int = 1000,
    return_decay: float = 1.0,
    alpha: float = 1.0,
    form: str = "neg_log_policy_prob",
    clip: Sequence[float] | None = None,
    center: bool = False,
    discriminator: DiscriminatorSettings | None = None,
    imitation_key: NestedKey | None = "imitation_reward",
) -> ImitationPPO:
    """PPO + GASIL: PPO on ``reward_scale * r + alpha * (-log D_p)``, the top-K episodes as experts.

    The good-trajectory buffer keeps the ``capacity`` best episodes by the return of
    ``ppo.reward_key`` and stores ``ppo``'s observation and action; the discriminator reads the
    same keys and the reward writes ``ppo.shaped_reward_key``, with the env reward weighted by
    ``ppo.reward_scale``. Before the buffer holds an episode the reward is the scaled env reward.

    Args:
        ppo (PPO): from :func:`~torchrl_hrl.ppo.make_ppo`; its keys and device are used.
        observation_spec, action_spec (Composite): as given to ``make_ppo``.

    Keyword Args:
        capacity (int, optional): ``K``, the good trajectories kept. Defaults to ``10``.
        max_episode_length (int, optional): the longest episode stored. Defaults to ``1000``.
        return_decay (float, optional): see
            :class:`~torchrl_hrl.data.trajectory_buffer.TopKTrajectoryBuffer`. Defaults to ``1.0``.
        alpha, form, clip, center, discriminator, imitation_key: see :func:`make_imitation_reward`.

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.ppo import make_ppo
        >>> env = PointNavEnv(batch_size=[1])
        >>> specs = env.observation_spec, env.full_action_spec
        >>> agent = make_gasil(make_ppo(*specs, num_cells=(8,)), *specs, capacity=2,
        ...                    max_episode_length=50,
        ...                    discriminator=DiscriminatorSettings(num_cells=(8,)))
        >>> agent.imitation.demonstrations.capacity, agent.imitation.reward.form
        (2, 'neg_log_policy_prob')
    """
    buffer = TopKTrajectoryBuffer(
        capacity,
        max_episode_length,
        keys=[ppo.observation_key, ppo.action_key],
        reward_key=ppo.reward_key,
        return_decay=return_decay,
        device=ppo.device,
    )
    settings = dict(alpha=alpha, form=form, clip=clip, center=center, discriminator=discriminator,
                    imitation_key=imitation_key)
    return _beside(ppo, observation_spec, action_spec, buffer, ppo.reward_scale, **settings)


def make_gail(
    ppo: PPO,
    observation_spec: Composite,
    action_spec: Composite,
    expert_pairs: TensorDictBase,
    *,
    alpha: float = 1.0,
    env_reward_coef: float = 0.0,
    form: str = "neg_log_policy_prob",
    clip: Sequence[float] | None = None,
    center: bool = False,
    discriminator: DiscriminatorSettings | None = None,
    imitation_key: NestedKey | None = "imitation_reward",
) -> ImitationPPO:
    """GAIL: PPO on ``alpha * (-log D_p)`` (plus ``env_reward_coef * r``) against fixed pairs.

    Args:
        ppo (PPO): from :func:`~torchrl_hrl.ppo.make_ppo`; its keys and device are used (its
            ``reward_scale`` is not: the env reward's weight is ``env_reward_coef``).
        observation_spec, action_spec (Composite): as given to ``make_ppo``.
        expert_pairs (TensorDictBase): ``[N]`` pairs with ``ppo``'s observation and action keys.

    Keyword Args:
        env_reward_coef (float, optional): the env reward's weight. Defaults to ``0.0`` (pure GAIL).
        alpha, form, clip, center, discriminator, imitation_key: see :func:`make_imitation_reward`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.ppo import make_ppo
        >>> env = PointNavEnv(batch_size=[1])
        >>> specs = env.observation_spec, env.full_action_spec
        >>> demos = TensorDict(observation=torch.randn(10, 2), action=torch.rand(10, 2),
        ...                    batch_size=[10])
        >>> agent = make_gail(make_ppo(*specs, num_cells=(8,)), *specs, demos,
        ...                   discriminator=DiscriminatorSettings(num_cells=(8,)))
        >>> len(agent.imitation.demonstrations), agent.imitation.reward.reward_coef
        (10, 0.0)
    """
    if not isinstance(expert_pairs, TensorDictBase):
        raise TypeError(f"expert_pairs must be a TensorDict, got {type(expert_pairs).__name__}")
    missing = [k for k in (ppo.observation_key, ppo.action_key) if k not in expert_pairs.keys(True)]
    if missing:
        raise ValueError(
            f"expert_pairs lack {missing}: they must hold the policy's observation and action"
        )
    demonstrations = ExpertPairs(expert_pairs, device=ppo.device)
    settings = dict(alpha=alpha, form=form, clip=clip, center=center, discriminator=discriminator,
                    imitation_key=imitation_key)
    return _beside(ppo, observation_spec, action_spec, demonstrations, env_reward_coef, **settings)


def _beside(ppo: PPO, observation_spec: Composite, action_spec: Composite,
            demonstrations: TopKTrajectoryBuffer | ExpertPairs, reward_coef: float,
            **settings) -> ImitationPPO:
    """``ppo`` and an imitation reward over its keys, on its device, writing its shaped reward."""
    imitation = make_imitation_reward(
        observation_spec, action_spec, demonstrations, reward_coef=reward_coef,
        observation_key=ppo.observation_key, action_key=ppo.action_key, reward_key=ppo.reward_key,
        out_key=ppo.shaped_reward_key, device=ppo.device, **settings,
    )
    return ImitationPPO(ppo=ppo, imitation=imitation)
