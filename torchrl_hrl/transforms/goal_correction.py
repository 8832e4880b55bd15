"""HIRO's off-policy correction of high-level goals, applied to replay-buffer samples.

The high-level transitions of HIRO (Nachum et al., 2018, https://arxiv.org/abs/1805.08296)
store the goal ``g_t`` the high level chose ``c`` steps ago, but the low-level policy has
been trained since, and under the current low level ``g_t`` may no longer produce the
actions that were taken. HIRO relabels ``g_t`` at training time with the candidate goal
under which the *current* low-level policy most likely produced the stored actions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_hrl._checks import check_goal_dims, check_key

__all__ = ["OffPolicyGoalCorrection"]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _bounds(value, size: int | None, name: str) -> torch.Tensor:
    """A 1-D float tensor of bounds (a scalar is kept 0-d when ``size`` is unknown)."""
    t = torch.as_tensor(value, dtype=torch.float32)
    if t.ndim > 1 or (size is not None and t.ndim == 1 and t.numel() != size):
        expected = "a scalar" + (f" or {size} values" if size is not None else " or a 1-D sequence")
        raise ValueError(f"{name} must be {expected}, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    if size is not None:
        t = t.expand(size).clone()
    return t


class OffPolicyGoalCorrection(Transform):
    """Relabels a high-level transition's goal with the candidate the current low level explains best.

    A replay-buffer transform (``ReplayBuffer(..., transform=OffPolicyGoalCorrection(...))``)
    implementing the off-policy correction of HIRO
    (`Nachum et al., 2018 <https://arxiv.org/abs/1805.08296>`_, Sec. 3.3). Each sampled
    high-level transition holds the state ``s_t``, the stored goal ``g_t``, the state
    ``s_{t+c}`` and the segment of the ``c`` low-level states ``s_t .. s_{t+c-1}`` and
    actions ``a_t .. a_{t+c-1}`` that followed. Candidate goals ``g~`` are

    - ``g_t`` itself (candidate 0, kept as is),
    - the achieved displacement ``s_{t+c} - s_t`` on ``goal_dims`` (candidate 1),
    - ``num_candidates`` draws from ``N(s_{t+c} - s_t, sigma^2)`` (candidates 2..K-1),

    all but the first clipped to ``[goal_low, goal_high]``. Each is scored by the
    log-likelihood of the stored actions under the current deterministic low-level actor
    ``mu_lo`` with a unit Gaussian on the action range scaled to ``[-1, 1]``:

    .. math::

        \\log p(g~) = -\\frac{1}{2} \\sum_i m_i
            \\left\\| \\frac{a_i - \\mu_{lo}(s_i, \\tilde g_i)}{(a_{high} - a_{low})/2} \\right\\|^2,
        \\qquad \\tilde g_i = s_t[\\mathrm{goal\\_dims}] + \\tilde g - s_i[\\mathrm{goal\\_dims}],

    i.e. the candidate is rolled forward along the segment by the goal transition
    ``h(s, g, s') = s + g - s'``, and ``m_i`` masks steps past the segment's end (padding
    never influences the choice, whatever it holds). The highest-scoring candidate
    replaces ``goal_key``; ties go to the lowest index, so the original goal is kept
    unless another explains the actions strictly better.

    All ``N x K x c`` (transition, candidate, step) rows are scored in one batched
    forward of ``low_actor`` on a TensorDict of batch ``[N, K, c]``, under
    ``torch.no_grad()`` and ``ExplorationType.DETERMINISTIC`` (exploration noise modules
    of the low-level policy are off, a stochastic actor gives its deterministic action).

    ``low_actor`` is held by reference and deliberately *not* registered as a submodule:
    the correction always uses the current low-level weights, the replay buffer's
    ``transform.eval()`` (done at buffer construction) does not flip the training actor
    to eval mode, and the buffer's ``state_dict`` does not duplicate the actor. With a
    prefetching buffer (``prefetch > 0``) the sample is corrected in a background thread
    while the optimiser may be updating the actor; use ``prefetch=None`` for exact
    reproducibility.

    Per-agent keys (``observation_key=("agents", "observation")``, ``goal_key=("agents", "goal")``,
    ``action_key=("agents", "action")``) work as they are: the segment and ``"next"`` keys
    default to the same names under ``"segment"`` and ``"next"``, the diagnostics go to the
    goal's group, and the low actor scores every row of the group's batch.

    Besides ``goal_key`` it writes, under ``correction_key``:

    - ``(correction_key, "index")`` ``[*B]`` int64: the winning candidate, 0 when the
      stored goal was kept (``(index != 0).float().mean()`` is the relabelling rate);
    - ``(correction_key, "log_prob_gain")`` ``[*B]``: score(chosen) - score(original) >= 0.

    Args:
        low_actor (TensorDictModuleBase): the low-level actor; reads only
            ``observation_key`` and ``goal_key`` and writes ``action_key``.
        goal_dims (sequence of int): the observation indices a goal refers to.
        goal_low, goal_high (float or sequence of float): the goal box, a scalar or one
            value per goal dim, ``goal_low < goal_high``. Candidates are clipped into it.
        action_low, action_high (float or sequence of float): the low-level action box, a
            scalar or one value per action dim; it scales the action error.

    Keyword Args:
        num_candidates (int): Gaussian candidates per transition (HIRO: 8), >= 0; with the
            original and the displacement the actor scores ``K = num_candidates + 2``.
        sigma (float or sequence of float, optional): std of the Gaussian candidates per
            goal dim. Defaults to ``0.5 * (goal_high - goal_low) / 2``, i.e. half the goal
            half-range as in HIRO.
        observation_key (NestedKey): ``s_t``. Defaults to ``"observation"``.
        goal_key (NestedKey): ``g_t``, relabelled in place; also the key the low actor
            reads its goal from. Defaults to ``"goal"``.
        action_key (NestedKey): the key the low actor writes. Defaults to ``"action"``.
        next_observation_key (NestedKey): ``s_{t+c}``. Defaults to ``("next", *observation_key)``.
        segment_observation_key (NestedKey): ``[*B, c, obs_dim]`` states ``s_t .. s_{t+c-1}``.
            Defaults to ``("segment", *observation_key)`` (where :class:`SegmentBuilder` puts them).
        segment_action_key (NestedKey): ``[*B, c, act_dim]`` low-level actions.
            Defaults to ``("segment", *action_key)``.
        segment_mask_key (NestedKey): ``[*B, c]`` (or ``[*B, c, 1]``) validity of each step.
            Defaults to ``("segment", "mask")``.
        correction_key (NestedKey): namespace of the diagnostics. Defaults to ``"correction"``
            beside ``goal_key`` (``(group, "correction")`` for a goal ``(group, "goal")``).
        generator (torch.Generator, optional): source of the Gaussian candidates; the
            global RNG if ``None``.
        autocast_dtype (torch.dtype, optional): run the low actor's one big forward (``N x K x
            c`` rows, the correction's whole cost) under ``torch.autocast`` in this dtype, e.g.
            ``torch.bfloat16``, which CPUs with AMX and GPUs run several times faster; the error
            and the scores stay in float32. The choice among candidates can then differ from
            float32's where two candidates score within bfloat16's rounding of each other.
            Defaults to ``None`` (the actor's own dtype).
        compile (bool): score with ``torch.compile(low_actor)`` (the same parameters): the
            forward's bias and activation passes fused over its ``N x K x c`` rows. Defaults to
            ``False``.

    Raises:
        ValueError: at construction for bad goal dims, bound shapes, empty boxes,
            ``num_candidates`` or ``sigma``, or a ``low_actor`` that reads other keys or
            does not write ``action_key``; at call time for inconsistent shapes.
        KeyError: at call time, when an input key is missing (the message names it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(
        ...     lambda observation, goal: goal / 10, in_keys=["observation", "goal"], out_keys=["action"]
        ... )
        >>> correction = OffPolicyGoalCorrection(
        ...     actor, goal_dims=[0, 1], goal_low=-5.0, goal_high=5.0, action_low=-1.0, action_high=1.0,
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> N, c = 4, 3
        >>> # The point stood still with zero actions, but the stored goal asked for (3, 3):
        >>> # the zero displacement s_{t+c} - s_t (candidate 1) explains the actions exactly.
        >>> td = TensorDict(
        ...     observation=torch.ones(N, 2),
        ...     goal=torch.full((N, 2), 3.0),
        ...     next=TensorDict(observation=torch.ones(N, 2), batch_size=[N]),
        ...     segment=TensorDict(
        ...         observation=torch.ones(N, c, 2),
        ...         action=torch.zeros(N, c, 2),
        ...         mask=torch.ones(N, c, dtype=torch.bool),
        ...         batch_size=[N, c],
        ...     ),
        ...     batch_size=[N],
        ... )
        >>> td = correction(td)
        >>> td["goal"]
        tensor([[0., 0.],
                [0., 0.],
                [0., 0.],
                [0., 0.]])
        >>> td["correction", "index"]
        tensor([1, 1, 1, 1])
        >>> td["correction", "log_prob_gain"]
        tensor([0.2700, 0.2700, 0.2700, 0.2700])
    """

    def __init__(
        self,
        low_actor: TensorDictModuleBase,
        goal_dims: Sequence[int],
        goal_low: float | Sequence[float],
        goal_high: float | Sequence[float],
        action_low: float | Sequence[float],
        action_high: float | Sequence[float],
        *,
        num_candidates: int = 8,
        sigma: float | Sequence[float] | None = None,
        observation_key: NestedKey = "observation",
        goal_key: NestedKey = "goal",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey | None = None,
        segment_observation_key: NestedKey | None = None,
        segment_action_key: NestedKey | None = None,
        segment_mask_key: NestedKey = ("segment", "mask"),
        correction_key: NestedKey | None = None,
        generator: torch.Generator | None = None,
        autocast_dtype: torch.dtype | None = None,
        compile: bool = False,
    ):
        if autocast_dtype is not None and not (isinstance(autocast_dtype, torch.dtype)
                                               and autocast_dtype.is_floating_point):
            raise TypeError(f"autocast_dtype must be a floating torch.dtype or None, got "
                            f"{autocast_dtype!r}")
        self.autocast_dtype = autocast_dtype
        self.observation_key = check_key(observation_key, "observation_key")
        self.goal_key = check_key(goal_key, "goal_key")
        self.action_key = check_key(action_key, "action_key")
        # The defaults follow the keys they derive from (SegmentBuilder's layout), so per-agent
        # keys such as ("agents", "observation") need no other argument.
        obs, act, goal = map(_as_tuple, (self.observation_key, self.action_key, self.goal_key))
        defaults = {
            "next_observation_key": ("next", *obs),
            "segment_observation_key": ("segment", *obs),
            "segment_action_key": ("segment", *act),
            "correction_key": (*goal[:-1], "correction"),
        }
        given = {
            "next_observation_key": next_observation_key,
            "segment_observation_key": segment_observation_key,
            "segment_action_key": segment_action_key,
            "correction_key": correction_key,
        }
        keys = {name: check_key(defaults[name] if key is None else key, name)
                for name, key in given.items()}
        self.next_observation_key = keys["next_observation_key"]
        self.segment_observation_key = keys["segment_observation_key"]
        self.segment_action_key = keys["segment_action_key"]
        self.segment_mask_key = check_key(segment_mask_key, "segment_mask_key")
        correction_key = keys["correction_key"]
        as_tuple = correction_key if isinstance(correction_key, tuple) else (correction_key,)
        self.index_key = as_tuple + ("index",)
        self.log_prob_gain_key = as_tuple + ("log_prob_gain",)
        super().__init__(
            in_keys=[self.observation_key, self.goal_key, self.next_observation_key,
                     self.segment_observation_key, self.segment_action_key, self.segment_mask_key],
            out_keys=[self.goal_key, self.index_key, self.log_prob_gain_key],
        )

        if not (hasattr(low_actor, "in_keys") and hasattr(low_actor, "out_keys")):
            raise TypeError(
                f"low_actor must be a TensorDictModule (with in_keys and out_keys), got "
                f"{type(low_actor).__name__}"
            )
        actor_out = [unravel_key(k) for k in low_actor.out_keys]
        if self.action_key not in actor_out:
            raise ValueError(
                f"low_actor does not write action_key {self.action_key!r}; its out_keys are {actor_out}"
            )
        extra = [unravel_key(k) for k in low_actor.in_keys
                 if unravel_key(k) not in (self.observation_key, self.goal_key)]
        if extra:
            raise ValueError(
                f"low_actor reads {extra}, but the correction feeds it only observation_key "
                f"{self.observation_key!r} and goal_key {self.goal_key!r}"
            )
        # By reference, outside nn.Module's registry: see the class docstring for why.
        self.__dict__["_low_actor"] = low_actor
        self.compiled = bool(compile)
        self.__dict__["_score_actor"] = torch.compile(low_actor) if compile else low_actor

        self.goal_dims = check_goal_dims(goal_dims)
        gdim = len(self.goal_dims)
        goal_low_t = _bounds(goal_low, gdim, "goal_low")
        goal_high_t = _bounds(goal_high, gdim, "goal_high")
        if not (goal_low_t < goal_high_t).all():
            raise ValueError(f"goal_low must be < goal_high on every goal dim, got {goal_low!r} and {goal_high!r}")
        action_low_t = _bounds(action_low, None, "action_low")
        action_high_t = _bounds(action_high, None, "action_high")
        if action_low_t.ndim == 1 and action_high_t.ndim == 1 and action_low_t.numel() != action_high_t.numel():
            raise ValueError(
                f"action_low and action_high must have the same length, got "
                f"{action_low_t.numel()} and {action_high_t.numel()}"
            )
        if not (action_low_t < action_high_t).all():
            raise ValueError(
                f"action_low must be < action_high on every action dim, got {action_low!r} and {action_high!r}"
            )
        if isinstance(num_candidates, bool) or not isinstance(num_candidates, int) or num_candidates < 0:
            raise ValueError(f"num_candidates must be an int >= 0, got {num_candidates!r}")
        self.num_candidates = num_candidates
        if sigma is None:
            sigma_t = 0.5 * (goal_high_t - goal_low_t) / 2
        else:
            sigma_t = _bounds(sigma, gdim, "sigma")
            if not (sigma_t > 0).all():
                raise ValueError(f"sigma must be > 0 on every goal dim, got {sigma!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.generator = generator

        # Not persistent: they are constructor arguments, not learned state, and keeping them
        # out of the state_dict keeps replay-buffer checkpoints independent of them.
        self.register_buffer("goal_low", goal_low_t, persistent=False)
        self.register_buffer("goal_high", goal_high_t, persistent=False)
        self.register_buffer("action_low", action_low_t, persistent=False)
        self.register_buffer("action_high", action_high_t, persistent=False)
        self.register_buffer("sigma", sigma_t, persistent=False)

    @property
    def low_actor(self) -> TensorDictModuleBase:
        """The low-level actor the candidates are scored with (held by reference)."""
        return self._low_actor

    @property
    def num_scored(self) -> int:
        """K: the candidates scored per transition (original + displacement + Gaussian draws)."""
        return self.num_candidates + 2

    # ----------------------------------------------------------------- inputs
    @staticmethod
    def _get(tensordict: TensorDictBase, key: NestedKey, name: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"OffPolicyGoalCorrection: {name} {key!r} not found in the sampled tensordict")
        return value

    def _goal_part(self, x: torch.Tensor) -> torch.Tensor:
        # Normalised against the data's obs_dim: negative goal_dims are allowed, and a dim
        # beyond the observation fails here with a ValueError naming goal_dims.
        dims = check_goal_dims(self.goal_dims, obs_dim=x.shape[-1])
        return x.index_select(-1, torch.tensor(dims, dtype=torch.long, device=x.device))

    def _check_transition(self, s_t: torch.Tensor, goal: torch.Tensor, s_next: torch.Tensor) -> None:
        if s_t.ndim < 1:
            raise ValueError(f"observation_key {self.observation_key!r} must be [*B, obs_dim], got a scalar")
        check_goal_dims(self.goal_dims, obs_dim=s_t.shape[-1])
        if goal.shape != s_t.shape[:-1] + (len(self.goal_dims),):
            raise ValueError(
                f"goal_key {self.goal_key!r} has shape {tuple(goal.shape)}, expected "
                f"{tuple(s_t.shape[:-1]) + (len(self.goal_dims),)} (batch of the observation, len(goal_dims))"
            )
        if s_next.shape != s_t.shape:
            raise ValueError(
                f"next_observation_key {self.next_observation_key!r} has shape {tuple(s_next.shape)}, "
                f"expected the observation's shape {tuple(s_t.shape)}"
            )

    def _segment(self, tensordict: TensorDictBase, s_t: torch.Tensor):
        seg_obs = self._get(tensordict, self.segment_observation_key, "segment_observation_key")
        seg_act = self._get(tensordict, self.segment_action_key, "segment_action_key")
        mask = self._get(tensordict, self.segment_mask_key, "segment_mask_key")
        lead = s_t.shape[:-1]
        if seg_obs.ndim != len(lead) + 2 or seg_obs.shape[: len(lead)] != lead or seg_obs.shape[-1] != s_t.shape[-1]:
            raise ValueError(
                f"segment_observation_key {self.segment_observation_key!r} has shape {tuple(seg_obs.shape)}, "
                f"expected [*B, c, obs_dim] = {tuple(lead)} + (c, {s_t.shape[-1]})"
            )
        c = seg_obs.shape[-2]
        if seg_act.ndim != len(lead) + 2 or seg_act.shape[:-1] != lead + (c,):
            raise ValueError(
                f"segment_action_key {self.segment_action_key!r} has shape {tuple(seg_act.shape)}, "
                f"expected [*B, c, act_dim] = {tuple(lead)} + ({c}, act_dim)"
            )
        act_dim = seg_act.shape[-1]
        for name, bound in (("action_low", self.action_low), ("action_high", self.action_high)):
            if bound.ndim == 1 and bound.numel() != act_dim:
                raise ValueError(
                    f"{name} has {bound.numel()} values but the segment's actions have {act_dim} dims"
                )
        if mask.shape == lead + (c, 1):
            mask = mask.squeeze(-1)
        if mask.shape != lead + (c,):
            raise ValueError(
                f"segment_mask_key {self.segment_mask_key!r} has shape {tuple(mask.shape)}, "
                f"expected [*B, c] = {tuple(lead) + (c,)}"
            )
        if mask.dtype != torch.bool:
            mask = mask != 0
        return seg_obs, seg_act, mask

    # ------------------------------------------------------------- candidates
    def sample_candidates(self, s_t: torch.Tensor, goal: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """The ``[*B, K, goal_dim]`` candidates: original, clipped displacement, clipped Gaussian draws."""
        diff = self._goal_part(s_next) - self._goal_part(s_t)
        low = self.goal_low.to(diff)
        high = self.goal_high.to(diff)
        shape = diff.shape[:-1] + (self.num_candidates, diff.shape[-1])
        gen = self.generator
        noise = torch.randn(
            shape, generator=gen, dtype=diff.dtype, device=gen.device if gen is not None else diff.device
        ).to(diff.device)
        draws = diff.unsqueeze(-2) + noise * self.sigma.to(diff)
        rest = torch.cat([diff.unsqueeze(-2), draws], dim=-2)
        rest = torch.maximum(torch.minimum(rest, high), low)
        return torch.cat([goal.to(diff).unsqueeze(-2), rest], dim=-2)

    def score_candidates(self, tensordict: TensorDictBase, candidates: torch.Tensor) -> torch.Tensor:
        """Log-likelihood ``[*B, K]`` of the segment's actions under each candidate goal ``[*B, K, goal_dim]``.

        Makes exactly one call of ``low_actor``, on a TensorDict of batch ``[N, K, c]``.
        """
        s_t = self._get(tensordict, self.observation_key, "observation_key")
        seg_obs, seg_act, mask = self._segment(tensordict, s_t)
        lead = s_t.shape[:-1]
        gdim = len(self.goal_dims)
        if candidates.ndim != len(lead) + 2 or candidates.shape[: len(lead)] != lead or candidates.shape[-1] != gdim:
            raise ValueError(
                f"candidates must be [*B, K, goal_dim] = {tuple(lead)} + (K, {gdim}), got {tuple(candidates.shape)}"
            )
        n = lead.numel()
        k = candidates.shape[-2]
        c, obs_dim = seg_obs.shape[-2:]
        act_dim = seg_act.shape[-1]
        seg_obs = seg_obs.reshape(n, c, obs_dim)
        seg_act = seg_act.reshape(n, c, act_dim)
        mask = mask.reshape(n, c)
        cand = candidates.reshape(n, k, gdim).to(seg_obs)
        # Roll every candidate along the segment with h(s, g, s') = s + g - s':
        # g~_i = s_t[goal_dims] + g~ - s_i[goal_dims]  ->  [N, K, c, goal_dim].
        start = self._goal_part(s_t).reshape(n, 1, 1, gdim).to(seg_obs)
        goals = start + cand.unsqueeze(-2) - self._goal_part(seg_obs).unsqueeze(1)
        inputs = TensorDict(
            {self.observation_key: seg_obs.unsqueeze(1).expand(n, k, c, obs_dim), self.goal_key: goals},
            batch_size=[n, k, c],
            device=seg_obs.device,
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), torch.autocast(
                seg_obs.device.type, dtype=self.autocast_dtype or seg_obs.dtype,
                enabled=self.autocast_dtype is not None):
            mu = self._score_actor(inputs).get(self.action_key)
        mu = mu.to(seg_obs.dtype)
        if mu.shape != (n, k, c, act_dim):
            raise ValueError(
                f"low_actor wrote {self.action_key!r} of shape {tuple(mu.shape)} for inputs of batch "
                f"[N, K, c] = {[n, k, c]}, expected {(n, k, c, act_dim)} (the action dim of "
                f"segment_action_key {self.segment_action_key!r})"
            )
        half_range = ((self.action_high - self.action_low) / 2).to(mu)
        err = ((seg_act.unsqueeze(1).to(mu) - mu) / half_range).pow(2).sum(-1)
        # where, not multiply: padding may hold anything (even NaN) and must not leak in.
        err = torch.where(mask.unsqueeze(1), err, torch.zeros((), dtype=err.dtype, device=err.device))
        return (-0.5 * err.sum(-1)).reshape(*lead, k)

    # ---------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        s_t = self._get(tensordict, self.observation_key, "observation_key")
        goal = self._get(tensordict, self.goal_key, "goal_key")
        s_next = self._get(tensordict, self.next_observation_key, "next_observation_key")
        self._check_transition(s_t, goal, s_next)
        candidates = self.sample_candidates(s_t, goal, s_next)
        scores = self.score_candidates(tensordict, candidates)
        # argmax returns the first maximum: on ties the original goal (index 0) is kept.
        best = scores.argmax(-1)
        gdim = candidates.shape[-1]
        index = best.unsqueeze(-1).unsqueeze(-1).expand(*best.shape, 1, gdim)
        chosen = candidates.gather(-2, index).squeeze(-2)
        gain = scores.gather(-1, best.unsqueeze(-1)).squeeze(-1) - scores[..., 0]
        tensordict.set(self.goal_key, chosen.to(goal.dtype))
        tensordict.set(self.index_key, best)
        tensordict.set(self.log_prob_gain_key, gain)
        return tensordict

    _NOT_AN_ENV_TRANSFORM = (
        "OffPolicyGoalCorrection is a replay-buffer transform (it needs whole high-level "
        "segments); pass it as ReplayBuffer(transform=...) instead of appending it to an env"
    )

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(self._NOT_AN_ENV_TRANSFORM)

    def transform_output_spec(self, output_spec):
        # An env builds its specs before it steps: refuse here, with the same message, rather than
        # let TorchRL report the correction's keys as unaccounted for.
        raise RuntimeError(self._NOT_AN_ENV_TRANSFORM)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(goal_dims={self.goal_dims}, num_candidates={self.num_candidates}, "
            f"goal_key={self.goal_key!r}, observation_key={self.observation_key!r})"
        )
