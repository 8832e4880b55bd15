"""PPO for continuous actions from TorchRL's ClipPPOLoss, GAE and a ReplayBuffer of minibatches.

Schulman, Wolski, Dhariwal, Radford, Klimov (2017), "Proximal Policy Optimization Algorithms",
https://arxiv.org/abs/1707.06347. The policy for MuJoCo follows the paper's: a Gaussian with a
learned state-independent std (here squashed by tanh into the action bounds).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import (
    Bounded,
    Composite,
    LazyTensorStorage,
    ReplayBuffer,
    SamplerWithoutReplacement,
)
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl._state import PartsState

__all__ = ["PPO", "make_ppo", "ppo_update", "spec_leaf"]


def spec_leaf(spec: Composite, key: NestedKey, name: str):
    """The spec of ``key`` in ``spec`` without the env's batch dims (the Composite's own shape).

    The env's copies share one spec, so the first one stands for all; per-agent dims, which
    belong to a group's Composite below the root, are kept.

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> spec_leaf(PointNavEnv(batch_size=[4]).full_action_spec, "action", "action_spec").shape
        torch.Size([2])
    """
    if not isinstance(spec, Composite):
        raise TypeError(
            f"{name} must be a Composite spec holding {key!r} (e.g. env.full_observation_spec or "
            f"env.full_action_spec), got {type(spec).__name__}"
        )
    if key not in spec.keys(True, True):
        raise ValueError(f"{name} has no entry {key!r}; it holds {list(spec.keys(True, True))}")
    leaf = spec[key]
    for _ in range(spec.ndim):
        leaf = leaf[0]
    return leaf


def _beside(key: NestedKey, name: str) -> NestedKey:
    """``name`` in the group of ``key``: ``("agents", "loc")`` beside ``("agents", "action")``."""
    return (*key[:-1], name) if isinstance(key, tuple) else name


class _StateIndependentScale(nn.Module):
    """``loc -> (loc, exp(log_std))`` with a learned, state-independent log std (PPO for MuJoCo)."""

    def __init__(self, action_dim: int, init_log_std: float = 0.0, device=None):
        super().__init__()
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std), device=device))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return loc, self.log_std.exp().expand_as(loc)


@dataclass
class PPO(PartsState):
    """PPO's parts, as :func:`make_ppo` builds them; :func:`ppo_update` trains them on a batch.

    GAE and the loss read the reward at ``("next", shaped_reward_key)``: plain PPO writes it with
    :meth:`scale_reward`; an imitation reward (GASIL, GAIL, see :mod:`torchrl_hrl.gasil`) writes
    it instead.

    Attributes:
        actor (ProbabilisticActor): the policy, a TanhNormal over the action bounds; its module
            writes ``"loc"`` and ``"scale"`` beside the action (in the action's group).
        critic (ValueOperator): the state value, written at ``"state_value"``.
        loss (ClipPPOLoss): the clipped surrogate with normalised advantages, the critic's L2 loss
            and, with ``entropy_coeff > 0``, the entropy bonus.
        gae (GAE): the advantage estimator, run on each batch before the epochs.
        optimizer (torch.optim.Optimizer): Adam over the loss's parameters (actor and critic).
        observation_key (NestedKey): what the actor and critic read.
        action_key (NestedKey): what the actor writes.
        reward_key (NestedKey): the env reward, under ``"next"``.
        shaped_reward_key (NestedKey): the reward GAE and the loss read, under ``"next"``.
        reward_scale (float): :meth:`scale_reward` writes ``reward_scale * r``.
    """

    actor: ProbabilisticActor
    critic: ValueOperator
    loss: ClipPPOLoss
    gae: GAE
    optimizer: torch.optim.Optimizer
    observation_key: NestedKey = "observation"
    action_key: NestedKey = "action"
    reward_key: NestedKey = "reward"
    shaped_reward_key: NestedKey = "shaped_reward"
    reward_scale: float = 1.0

    state_parts = {"loss": "loss", "optimizer": "optimizer"}

    @property
    def device(self) -> torch.device:
        """Where the networks live."""
        return next(self.actor.parameters()).device

    def scale_reward(self, batch: TensorDictBase) -> TensorDictBase:
        """Writes ``("next", shaped_reward_key) = reward_scale * ("next", reward_key)`` in place."""
        nxt = batch.get("next")
        nxt.set(self.shaped_reward_key, self.reward_scale * nxt.get(self.reward_key))
        return batch


def make_ppo(
    observation_spec: Composite,
    action_spec: Composite,
    *,
    num_cells: Sequence[int] = (64, 64),
    lr: float = 3e-4,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    clip_epsilon: float = 0.2,
    entropy_coeff: float = 0.0,
    critic_coeff: float = 0.5,
    reward_scale: float = 1.0,
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    reward_key: NestedKey = "reward",
    shaped_reward_key: NestedKey = "shaped_reward",
    device: torch.device | str | None = None,
) -> PPO:
    """PPO for a continuous-action task: TanhNormal actor with state-independent std, MLP critic,
    TorchRL's ClipPPOLoss (normalised advantages) and GAE on ``("next", shaped_reward_key)``.

    Args:
        observation_spec (Composite): holds ``observation_key`` (e.g. ``env.observation_spec``).
        action_spec (Composite): holds ``action_key``, a Bounded spec (e.g.
            ``env.full_action_spec``).
            The Composites' own batch dims (the env's) are dropped.

    Keyword Args:
        num_cells (sequence of int, optional): hidden sizes of the actor and the critic.
            Defaults to ``(64, 64)``.
        lr (float, optional): Adam's learning rate. Defaults to ``3e-4``.
        gamma (float, optional): discount. Defaults to ``0.99``.
        lmbda (float, optional): GAE's lambda. Defaults to ``0.95``.
        clip_epsilon (float, optional): the ratio clip. Defaults to ``0.2``.
        entropy_coeff (float, optional): the entropy bonus's weight (``0``: none).
            Defaults to ``0.0``.
        critic_coeff (float, optional): the critic loss's weight. Defaults to ``0.5``.
        reward_scale (float, optional): see :meth:`PPO.scale_reward`. Defaults to ``1.0``.
        observation_key, action_key (NestedKey, optional): default to ``"observation"`` and
            ``"action"``.
        reward_key, shaped_reward_key (NestedKey, optional): under ``"next"``; default to
            ``"reward"``, ``"shaped_reward"``.
        device (torch.device, optional): where the networks live. Defaults to the CPU.

    Examples:
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> env = PointNavEnv(batch_size=[1])
        >>> ppo = make_ppo(env.observation_spec, env.full_action_spec, num_cells=(8,))
        >>> td = ppo.actor(env.reset())
        >>> td["action"].shape, "action_log_prob" in td.keys()
        (torch.Size([1, 2]), True)
    """
    observation_key = check_key(observation_key, "observation_key")
    action_key = check_key(action_key, "action_key")
    obs_leaf = spec_leaf(observation_spec, observation_key, "observation_spec")
    act_leaf = spec_leaf(action_spec, action_key, "action_spec")
    if not isinstance(act_leaf, Bounded):
        raise TypeError(
            f"make_ppo needs a Bounded action spec at {action_key!r}, got {type(act_leaf).__name__}"
        )
    obs_dim, act_dim = obs_leaf.shape[-1], act_leaf.shape[-1]
    act_leaf = act_leaf.to(device) if device is not None else act_leaf
    low, high = act_leaf.space.low, act_leaf.space.high  # per agent when the action is a group's
    loc_key, scale_key = _beside(action_key, "loc"), _beside(action_key, "scale")
    actor_net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=act_dim,
            num_cells=list(num_cells),
            activation_class=nn.Tanh,
            device=device,
        ),
        _StateIndependentScale(act_dim, device=device),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[observation_key], out_keys=[loc_key, scale_key]),
        in_keys={"loc": loc_key, "scale": scale_key},
        out_keys=[action_key],
        spec=act_leaf.clone(),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(
            in_features=obs_dim,
            out_features=1,
            num_cells=list(num_cells),
            activation_class=nn.Tanh,
            device=device,
        ),
        in_keys=[observation_key],
    )
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=clip_epsilon,
        entropy_bonus=entropy_coeff > 0,
        entropy_coeff=entropy_coeff if entropy_coeff > 0 else None,
        critic_coeff=critic_coeff,
        loss_critic_type="l2",
        normalize_advantage=True,
    )
    shaped_reward_key = check_key(shaped_reward_key, "shaped_reward_key")
    gae = GAE(gamma=gamma, lmbda=lmbda, value_network=critic, average_gae=False)
    gae.set_keys(reward=shaped_reward_key)
    loss.set_keys(reward=shaped_reward_key, action=action_key)
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr, eps=1e-5)
    return PPO(
        actor=actor,
        critic=critic,
        loss=loss,
        gae=gae,
        optimizer=optimizer,
        observation_key=observation_key,
        action_key=action_key,
        reward_key=check_key(reward_key, "reward_key"),
        shaped_reward_key=shaped_reward_key,
        reward_scale=float(reward_scale),
    )


def ppo_update(
    ppo: PPO,
    batch: TensorDictBase,
    *,
    epochs: int = 10,
    minibatch_size: int = 64,
    max_grad_norm: float = 0.5,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """GAE on the (shaped) batch, then ``epochs`` passes over it in minibatches of ClipPPOLoss.

    The minibatches come from a TorchRL :class:`~torchrl.data.ReplayBuffer` over the flattened
    batch with :class:`~torchrl.data.SamplerWithoutReplacement` (``drop_last=True``): each epoch
    is a fresh permutation of the frames cut into ``numel // minibatch_size`` minibatches.

    Args:
        ppo (PPO): what :func:`make_ppo` built.
        batch (TensorDictBase): collected frames with ``("next", ppo.shaped_reward_key)``;
            GAE writes its advantage and value target into it.

    Keyword Args:
        epochs (int, optional): passes over the batch. Defaults to ``10``.
        minibatch_size (int, optional): frames per Adam step. Defaults to ``64``.
        max_grad_norm (float, optional): the gradient norm clip. Defaults to ``0.5``.
        generator (torch.Generator, optional): for the permutations; the global RNG by default.

    Returns:
        the mean over the minibatches of each ``train/loss_*`` term, ``train/entropy``,
        ``train/kl_approx`` and ``train/clip_fraction``.

    Raises:
        ValueError: if the batch holds fewer frames than ``minibatch_size`` (no minibatch could
            be drawn, so nothing would be trained).
    """
    check_positive_int(epochs, "epochs")
    check_positive_int(minibatch_size, "minibatch_size")
    n = batch.numel()
    if n < minibatch_size:
        raise ValueError(
            f"ppo_update: the batch holds {n} frames, fewer than minibatch_size={minibatch_size}; "
            f"collect more frames per batch or lower minibatch_size"
        )
    with torch.no_grad():
        ppo.gae(batch)
    minibatches = ReplayBuffer(
        storage=LazyTensorStorage(n, device=ppo.device),
        sampler=SamplerWithoutReplacement(drop_last=True),
        batch_size=minibatch_size,
        generator=generator,
    )
    minibatches.extend(batch.reshape(-1))
    sums: dict[str, float] = {}
    steps = 0
    for _ in range(epochs):
        for mb in minibatches:
            out = ppo.loss(mb)
            loss = sum(v for k, v in out.items() if k.startswith("loss_"))
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"PPO loss is {loss.item()} (not finite) at minibatch {steps}"
                )
            ppo.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(ppo.loss.parameters(), max_grad_norm)
            ppo.optimizer.step()
            for k, v in out.items():
                if k.startswith("loss_") or k in ("entropy", "kl_approx", "clip_fraction"):
                    sums[k] = sums.get(k, 0.0) + float(v.detach().mean())
            steps += 1
    return {f"train/{k}": v / steps for k, v in sums.items()}
