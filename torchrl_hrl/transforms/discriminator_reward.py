"""A shaped reward from a discriminator: GAIL's, GASIL's ``r - alpha log D`` and IGASIL's logit.

Ho and Ermon (2016), https://arxiv.org/abs/1606.03476; Guo, Oh, Singh, Lee (2018),
https://arxiv.org/abs/1812.00950 (GASIL, reward shaping ``r^alpha = r - alpha log D``); Hao et al.,
"Independent Generative Adversarial Self-Imitation Learning in Cooperative Multiagent Systems"
(AAMAS 2019), https://arxiv.org/abs/1909.11468 (``r' = r + lambda (log D - log(1 - D))``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_hrl._checks import check_key

__all__ = ["DiscriminatorReward", "imitation_reward", "REWARD_FORMS"]

#: The imitation-reward forms, named by what ``D`` is the probability of.
REWARD_FORMS = ("neg_log_policy_prob", "neg_log_one_minus_expert_prob", "log_expert_prob", "logit")


def imitation_reward(expert_logit: torch.Tensor, form: str) -> torch.Tensor:
    """The imitation reward of one form, from ``z = log D_e - log(1 - D_e)``, ``D_e = P(expert)``.

    ``P(policy) = 1 - D_e = sigmoid(-z)``. Computed with ``softplus`` so that a saturated
    discriminator gives a large finite reward rather than ``inf``:

    ==================================  =====================================  ====================
    form                                value                                  sign
    ==================================  =====================================  ====================
    ``"neg_log_policy_prob"``           ``-log D_p`` (GASIL's ``-log D``)       >= 0
    ``"neg_log_one_minus_expert_prob"`` ``-log(1 - D_e)`` (GAIL survival bonus) >= 0
    ``"log_expert_prob"``               ``log D_e`` (a per-step penalty)        <= 0
    ``"logit"``                         ``log D_e - log(1 - D_e)`` (IGASIL)     either, 0 at D = 0.5
    ==================================  =====================================  ====================

    The first two are the same number (``D_p = 1 - D_e``): they are the source's two ways of
    writing it, one with ``D`` the probability of the policy (GASIL), one of the expert (IGASIL's
    slide). The logit is the sum of the second and third: ``log D_e + (-log(1 - D_e))``.

    Examples:
        >>> import torch
        >>> z = torch.tensor([0.0])  # D = 0.5
        >>> [round(imitation_reward(z, f).item(), 4) for f in REWARD_FORMS]
        [0.6931, 0.6931, -0.6931, 0.0]
    """
    if form == "neg_log_policy_prob" or form == "neg_log_one_minus_expert_prob":
        return F.softplus(expert_logit)
    if form == "log_expert_prob":
        return -F.softplus(-expert_logit)
    if form == "logit":
        return expert_logit
    raise ValueError(f"form must be one of {REWARD_FORMS}, got {form!r}")


class DiscriminatorReward(Transform):
    """Writes ``("next", out_key) = reward_coef * r + coef * clip(r_imit)`` from a discriminator.

    ``r_imit`` is one of :data:`REWARD_FORMS` (see :func:`imitation_reward`), computed from the
    discriminator's score of each transition's pair ``(s_t, a_t)`` (the entries outside ``"next"``):

    * GAIL (pure imitation): ``form="neg_log_policy_prob"``, ``reward_coef=0``;
    * GASIL's shaping ``r - alpha log D_p``: ``form="neg_log_policy_prob"``, ``coef=alpha``;
    * IGASIL's ``r + lambda (log D_e - log(1 - D_e))``: ``form="logit"``, ``coef=lambda``.

    The discriminator is run under :func:`torch.no_grad`: the shaped reward never carries a
    graph, so no gradient reaches the discriminator through the policy's loss (it is trained
    only by its own :class:`~torchrl.objectives.GAILLoss`).

    It works as an env transform (the reward is computed with the discriminator as it is at
    collection time) and, through :meth:`forward`, on a batch of transitions such as a replay-buffer
    sample or a collected batch (GASIL recomputes it after each discriminator update). With
    ``out_key`` equal to ``reward_key`` the env's reward is replaced in place; otherwise the
    shaped reward is a new entry registered in the observation spec (``env.reward_key`` stays the
    task reward; point the value estimator's ``reward`` key at ``out_key``).

    Per-agent data: with a discriminator over a group's entries (``(group, "observation")`` of
    shape ``[*B, n_agents, obs_dim]``, one score per agent; see
    :class:`~torchrl_hrl.modules.discriminator.Discriminator` for a network per agent or one
    shared with an agent index), the default ``reward_key`` and ``out_key`` are in the same group,
    ``(group, "reward")`` and ``(group, "shaped_reward")``. A team reward at the root (shape
    ``[*B, 1]``) is given to every agent: ``reward_key="reward"`` with a per-agent score writes
    ``[*B, n_agents, 1]`` under ``out_key``. Keys passed explicitly are used as given.

    Args:
        discriminator (TensorDictModuleBase): reads its ``in_keys`` and writes a logit
            (``logit_key``) or a probability (``probability_key``), e.g.
            :class:`~torchrl_hrl.modules.discriminator.Discriminator`.

    Keyword Args:
        form (str, optional): one of :data:`REWARD_FORMS`. Defaults to ``"neg_log_policy_prob"``.
        coef (float, optional): ``lambda`` / ``alpha`` on the imitation reward. Defaults to ``1.0``.
        reward_coef (float, optional): factor on the env reward (``0`` for pure GAIL). Defaults to ``1.0``.
        clip (tuple of float, optional): ``(low, high)`` bounds on ``r_imit`` before ``coef``.
        discriminator_output (str, optional): what the discriminator's probability is the
            probability *of*: ``"expert"`` (TorchRL's GAILLoss convention, the default) or ``"policy"``.
        logit_key (NestedKey, optional): the discriminator's logit entry; defaults to its
            ``logit_key`` attribute when it has one. When ``None`` the probability is read instead.
        probability_key (NestedKey, optional): the probability entry, used without a logit.
            Defaults to the discriminator's ``out_key`` attribute, else ``"d_logits"``.
        reward_key (NestedKey, optional): the env reward under ``"next"``. Defaults to ``"reward"``
            in the group of the discriminator's first input key.
        out_key (NestedKey, optional): the shaped reward under ``"next"``. Defaults to
            ``"shaped_reward"`` in that group.
        imitation_key (NestedKey, optional): if given, ``r_imit`` (after clipping and centering,
            before ``coef``) is also written under ``"next"``. Defaults to ``None``.
        center (bool, optional): subtract the mean of ``r_imit`` over the batch of transitions
            passed to :meth:`forward` (for each agent apart, with per-agent scores), so that the
            imitation reward has no per-step offset. The ``>= 0`` forms are a survival bonus on
            tasks that end on failure, the ``<= 0`` one a reward for ending early (Kostrikov et
            al. 2019, https://arxiv.org/abs/1809.02925, call these reward biases); centered,
            neither remains on average, and on tasks that never end early a per-step constant
            changes nothing. Batch transforms only: on an env the mean over one step's envs is
            refused. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> # A stand-in discriminator whose logit is the first observation entry.
        >>> disc = TensorDictModule(lambda s: s[..., :1], in_keys=["observation"], out_keys=["d_logit"])
        >>> t = DiscriminatorReward(disc, form="logit", coef=0.5, logit_key="d_logit")
        >>> data = TensorDict(observation=torch.tensor([[0.0], [2.0]]),
        ...     next=TensorDict(reward=torch.tensor([[1.0], [1.0]]), batch_size=[2]), batch_size=[2])
        >>> t(data)["next", "shaped_reward"]  # 1 + 0.5 * logit; D = 0.5 gives 0
        tensor([[1.],
                [2.]])

        On an env, GASIL's ``r - alpha log D_p`` (here with a freshly built discriminator):

        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_hrl.envs import PointNavEnv
        >>> from torchrl_hrl.modules.discriminator import Discriminator
        >>> env = TransformedEnv(PointNavEnv(batch_size=[2]), DiscriminatorReward(
        ...     Discriminator(2, 2, num_cells=(8,)), coef=0.1, imitation_key="imitation_reward"))
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> bool((td["next", "imitation_reward"] > 0).all())  # -log D_p > 0
        True
    """

    def __init__(
        self,
        discriminator: TensorDictModuleBase,
        *,
        form: str = "neg_log_policy_prob",
        coef: float = 1.0,
        reward_coef: float = 1.0,
        clip: Sequence[float] | None = None,
        discriminator_output: str = "expert",
        logit_key: NestedKey | None = "__from_discriminator__",
        probability_key: NestedKey | None = None,
        reward_key: NestedKey | None = None,
        out_key: NestedKey | None = None,
        imitation_key: NestedKey | None = None,
        center: bool = False,
    ):
        if not isinstance(discriminator, torch.nn.Module) or not hasattr(discriminator, "in_keys"):
            raise TypeError(
                f"discriminator must be a TensorDictModuleBase with in_keys, got {type(discriminator).__name__}"
            )
        if form not in REWARD_FORMS:
            raise ValueError(f"form must be one of {REWARD_FORMS}, got {form!r}")
        if discriminator_output not in ("expert", "policy"):
            raise ValueError(f"discriminator_output must be 'expert' or 'policy', got {discriminator_output!r}")
        coef = _finite(coef, "coef")
        reward_coef = _finite(reward_coef, "reward_coef")
        if clip is not None:
            if isinstance(clip, (str, bytes)) or len(clip) != 2:
                raise ValueError(f"clip must be None or a (low, high) pair, got {clip!r}")
            lo, hi = (_finite(c, "clip") for c in clip)
            if not lo < hi:
                raise ValueError(f"clip must have low < high, got {clip!r}")
            clip = (lo, hi)
        if logit_key == "__from_discriminator__":
            logit_key = getattr(discriminator, "logit_key", None)
        if probability_key is None:
            probability_key = getattr(discriminator, "out_key", "d_logits")
        group = _group(discriminator.in_keys[0]) if discriminator.in_keys else ()
        reward_key = (*group, "reward") if reward_key is None else reward_key
        out_key = (*group, "shaped_reward") if out_key is None else out_key
        reward_key, out_key = check_key(reward_key, "reward_key"), check_key(out_key, "out_key")
        if imitation_key is not None:
            imitation_key = check_key(imitation_key, "imitation_key")
            if imitation_key in (out_key, reward_key):
                raise ValueError(f"imitation_key={imitation_key!r} must differ from out_key and reward_key")
        out_keys = [out_key] if imitation_key is None else [out_key, imitation_key]
        super().__init__(in_keys=list(discriminator.in_keys), out_keys=out_keys)
        self.discriminator = discriminator
        self.form = form
        self.coef = coef
        self.reward_coef = reward_coef
        self.clip = clip
        self.discriminator_output = discriminator_output
        self.logit_key = None if logit_key is None else check_key(logit_key, "logit_key")
        self.probability_key = check_key(probability_key, "probability_key")
        self.reward_key = reward_key
        self.out_key = out_key
        self.imitation_key = imitation_key
        self.center = bool(center)

    # ---------------------------------------------------------------- computation
    @torch.no_grad()
    def expert_logit(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log D_e - log(1 - D_e)`` for the pairs at the root of ``tensordict`` (no graph)."""
        missing = [k for k in self.discriminator.in_keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"DiscriminatorReward: the discriminator reads {missing}, absent from the data")
        out = self.discriminator(tensordict.select(*self.discriminator.in_keys).copy())
        if self.logit_key is not None and self.logit_key in out.keys(True):
            z = out.get(self.logit_key)
        else:
            p = out.get(self.probability_key).clamp(1e-6, 1 - 1e-6)
            z = torch.log(p) - torch.log1p(-p)
        z = z.detach()
        return z if self.discriminator_output == "expert" else -z

    def shaped(self, tensordict: TensorDictBase, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(shaped reward, r_imit)`` for the pairs of ``tensordict`` and the env ``reward``.

        ``r_imit`` has one entry per discriminator score; the shaped reward has the agent dim if
        either has it.
        """
        r_imit = imitation_reward(self.expert_logit(tensordict), self.form)
        if self.clip is not None:
            r_imit = r_imit.clamp(*self.clip)
        if self.center:  # over the transitions, for each agent apart
            dims = tuple(range(tensordict.batch_dims))
            r_imit = r_imit - (r_imit.mean(dims, keepdim=True) if dims else r_imit)
        r_imit = r_imit.to(reward.dtype)
        shape = r_imit.shape if r_imit.ndim > reward.ndim else reward.shape
        try:
            shaped = self.reward_coef * _align(reward, shape) + self.coef * _align(r_imit, shape)
        except RuntimeError:
            raise ValueError(
                f"DiscriminatorReward: the discriminator gave shape {tuple(r_imit.shape)}, the "
                f"reward {self.reward_key!r} has shape {tuple(reward.shape)}"
            ) from None
        return shaped, r_imit

    def _write(self, source: TensorDictBase, next_td: TensorDictBase) -> None:
        shaped, r_imit = self.shaped(source, next_td.get(self.reward_key))
        next_td.set(self.out_key, shaped)
        if self.imitation_key is not None:
            next_td.set(self.imitation_key, r_imit)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On transitions (replay-buffer samples, a collected batch): reads ``("next", reward_key)``."""
        self._write(tensordict, tensordict.get("next"))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.center:
            raise RuntimeError(
                "DiscriminatorReward(center=True) centers over a batch of transitions: call it on collected "
                "batches (forward), not as an env transform, where a step holds one transition per env"
            )
        self._write(tensordict, next_tensordict)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # No reward before the first step: zeros keep the spec.
        specs = self._new_specs()
        for key, spec in specs.items():
            if key not in tensordict_reset.keys(True):
                tensordict_reset.set(key, spec.zero())
        return tensordict_reset

    # ---------------------------------------------------------------- specs
    def _new_specs(self) -> dict[NestedKey, Unbounded]:
        """The entries this transform adds to the env, with their specs.

        The imitation reward has one entry per discriminator score: the shape of its first input
        without the features (``[*B, n_agents]`` for a group's observation), plus a trailing 1.
        The shaped reward is that shape or the reward's, whichever has the agent dim.
        """
        parent = self.parent
        reward_spec = parent.full_reward_spec
        if self.reward_key not in reward_spec.keys(True, True):
            raise ValueError(
                f"reward_key={self.reward_key!r} is not a reward of the env (rewards: "
                f"{list(reward_spec.keys(True, True))})"
            )
        reward = reward_spec[self.reward_key]
        observations = parent.full_observation_spec
        first = self.discriminator.in_keys[0]
        if first in observations.keys(True, True):
            score = (*observations[first].shape[:-1], 1)
        else:
            score = reward.shape
        shaped = torch.Size(score if len(score) > len(reward.shape) else reward.shape)

        def spec(shape):
            return Unbounded(shape=shape, dtype=reward.dtype, device=reward.device)

        specs = {} if self.out_key == self.reward_key else {self.out_key: spec(shaped)}
        if self.imitation_key is not None:
            specs[self.imitation_key] = spec(torch.Size(score))
        return specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        if parent is None:
            raise ValueError("DiscriminatorReward: its specs need the env it transforms")
        specs = self._new_specs()
        taken = set(parent.done_keys) | (set(parent.reward_keys) - {self.reward_key})
        for key, spec in specs.items():
            if key in taken:
                raise ValueError(f"DiscriminatorReward: {key!r} is one of the env's reward or done keys")
            observation_spec[key] = spec
        return observation_spec

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(form={self.form!r}, coef={self.coef}, reward_coef={self.reward_coef}, "
            f"clip={self.clip}, center={self.center}, reward_key={self.reward_key!r}, out_key={self.out_key!r})"
        )


def _group(key: NestedKey) -> tuple:
    """``(group,)`` for ``(group, "observation")``, ``()`` for a root key."""
    return tuple(key[:-1]) if isinstance(key, tuple) else ()


def _align(value: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """``value`` broadcast to ``shape``; a root ``[*B, 1]`` goes to each agent of ``[*B, n, 1]``."""
    if value.shape == shape:
        return value
    if value.ndim == len(shape) - 1:
        value = value.unsqueeze(-2)
    return value.expand(shape)


def _finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite float, got {value!r}")
    return float(value)
