"""The high level of a two-level policy: a new goal every ``c`` steps, the old one in between.

HIRO (Nachum et al., 2018, https://arxiv.org/abs/1805.08296) runs its high-level policy
only every ``c`` environment steps; in between the goal is carried forward by the goal
transition ``h(s, g, s') = s + g - s'`` (an env transform, ``GoalTransition``), which
TorchRL's ``step_mdp`` moves from ``("next", "goal")`` to the root for the next step.
:class:`GoalRefresh` is the piece that decides, per batch element, whether the goal the
low level sees is a fresh one from the high-level policy or the carried one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, TensorSpec
from torchrl.modules import AdditiveGaussianModule

from torchrl_hrl._checks import check_key, check_positive_int
from torchrl_hrl.modules.networks import group_of, in_group

__all__ = ["GoalRefresh", "make_goal_exploration"]


class GoalRefresh(TensorDictModuleBase):
    """Writes a new goal from ``high_policy`` where ``step_count % c == 0``, keeps the old one elsewhere.

    The high-level policy of HIRO (`Nachum et al., 2018 <https://arxiv.org/abs/1805.08296>`_)
    acts every ``c`` environment steps. This module wraps any high-level
    :class:`~tensordict.nn.TensorDictModule` that writes ``goal_key`` and, on every
    environment step:

    - refreshes the goal where ``step_count % c == 0`` (``step_count`` is 0 right after a
      reset, so every episode starts with a fresh goal), or everywhere when the input holds
      no ``goal_key`` at all (e.g. a first call on a bare reset tensordict). A counter with
      fewer batch dims than the goal is broadcast over the goal's extra ones: with per-agent
      goals ``(group, "goal")`` of batch ``[*B, n_agents]`` and TorchRL's shared root
      ``step_count`` ``[*B, 1]``, every agent refreshes at the same steps;
    - passes the goal already in the tensordict through everywhere else (the env's goal
      transition has rolled it forward);
    - writes the boolean refresh flag under ``refresh_key`` (shape: the goal's batch then 1,
      ``[*B, 1]`` or ``[*B, n_agents, 1]``), which the high-level replay data uses to cut
      segments that start at refreshes.

    The high-level policy is evaluated on the whole batch and the result is kept only
    where a refresh happens: one batched call is simpler and cheaper than gathering the
    refreshing rows, and the high-level network is small. It runs on a shallow
    :meth:`~tensordict.TensorDictBase.select` of its ``in_keys`` so that whatever else it
    writes (hidden states, distribution parameters, its own copy of ``goal_key``) never
    clobbers the entries of the input.

    Exploration noise belongs to ``high_policy`` (see :func:`make_goal_exploration`); as
    with any TorchRL exploration module it is on under ``ExplorationType.RANDOM`` (the
    collectors' default) and off under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)``.

    Used with a low-level actor that reads ``("observation", "goal")``,
    ``TensorDictSequential(GoalRefresh(high, c), low_actor)`` is the hierarchical policy
    a TorchRL collector runs on an env with a ``StepCounter`` and a goal transition.

    Args:
        high_policy (TensorDictModuleBase): the high-level policy; its ``out_keys`` must
            contain ``goal_key``.
        c (int): the high-level period (HIRO uses ``c = 10``).

    Keyword Args:
        goal_key (NestedKey): where the goal lives. Defaults to ``"goal"``.
        step_count_key (NestedKey): the step counter written by
            :class:`~torchrl.envs.StepCounter`. Defaults to ``"step_count"``.
        refresh_key (NestedKey): where the refresh flag is written. Defaults to
            ``"goal_refreshed"`` beside ``goal_key`` (``(group, "goal_refreshed")`` for a goal
            ``(group, "goal")``).

    Raises:
        ValueError: if ``c`` is not a positive int, if ``goal_key`` is not among
            ``high_policy.out_keys``, or if two of the keys coincide.
        TypeError: if ``high_policy`` has no ``in_keys``/``out_keys`` or a key is not a NestedKey.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> high = TensorDictModule(lambda target: target + 1.0, in_keys=["target"], out_keys=["goal"])
        >>> refresh = GoalRefresh(high, c=2)
        >>> td = TensorDict(
        ...     target=torch.zeros(3, 2),
        ...     goal=torch.full((3, 2), 5.0),
        ...     step_count=torch.tensor([[0], [1], [2]]),
        ...     batch_size=[3],
        ... )
        >>> td = refresh(td)
        >>> td["goal"]
        tensor([[1., 1.],
                [5., 5.],
                [1., 1.]])
        >>> td["goal_refreshed"].squeeze(-1)
        tensor([ True, False,  True])
    """

    def __init__(
        self,
        high_policy: TensorDictModuleBase,
        c: int,
        *,
        goal_key: NestedKey = "goal",
        step_count_key: NestedKey = "step_count",
        refresh_key: NestedKey | None = None,
    ):
        super().__init__()
        if not (hasattr(high_policy, "in_keys") and hasattr(high_policy, "out_keys")):
            raise TypeError(
                "high_policy must be a TensorDictModule (with in_keys and out_keys), "
                f"got {type(high_policy).__name__}"
            )
        self.c = check_positive_int(c, "c")
        self.goal_key = check_key(goal_key, "goal_key")
        self.step_count_key = check_key(step_count_key, "step_count_key")
        if refresh_key is None:
            # Beside the goal: per-agent goals get per-agent flags in their group.
            refresh_key = in_group(group_of([self.goal_key]), "goal_refreshed")
        self.refresh_key = check_key(refresh_key, "refresh_key")
        keys = {"goal_key": self.goal_key, "step_count_key": self.step_count_key,
                "refresh_key": self.refresh_key}
        if len(set(keys.values())) != len(keys):
            raise ValueError(f"goal_key, step_count_key and refresh_key must differ, got {keys}")
        high_out = [unravel_key(k) for k in high_policy.out_keys]
        if self.goal_key not in high_out:
            raise ValueError(
                f"goal_key {self.goal_key!r} is not written by high_policy: its out_keys are "
                f"{high_out}; pass the goal_key high_policy writes"
            )
        self.high_policy = high_policy
        self._high_in_keys = [unravel_key(k) for k in high_policy.in_keys]
        in_keys = list(self._high_in_keys)
        for key in (self.step_count_key, self.goal_key):
            if key not in in_keys:
                in_keys.append(key)
        self.in_keys = in_keys
        self.out_keys = [self.goal_key, self.refresh_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        step_count = tensordict.get(self.step_count_key, None)
        if step_count is None:
            raise KeyError(
                f"GoalRefresh needs the step counter {self.step_count_key!r} in the tensordict "
                "(add torchrl.envs.StepCounter to the env, or pass step_count_key)"
            )
        missing = [k for k in self._high_in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"high_policy reads {missing}, which the tensordict does not hold")
        # A shallow copy of the policy's inputs: its writes land there, not in `tensordict`.
        proposal = self.high_policy(tensordict.select(*self._high_in_keys))
        new_goal = proposal.get(self.goal_key)
        refresh = self._refresh_flags(step_count, new_goal.shape[:-1])
        old_goal = tensordict.get(self.goal_key, None)
        if old_goal is None:
            # No goal yet (first call on a bare reset): everything starts with a fresh one.
            goal = new_goal
            refresh = torch.ones_like(refresh)
        else:
            if old_goal.shape != new_goal.shape:
                raise ValueError(
                    f"high_policy wrote {self.goal_key!r} of shape {tuple(new_goal.shape)}, but "
                    f"the tensordict's goal has shape {tuple(old_goal.shape)}"
                )
            goal = torch.where(refresh, new_goal.to(old_goal.dtype), old_goal)
        tensordict.set(self.goal_key, goal)
        tensordict.set(self.refresh_key, refresh)
        return tensordict

    def _refresh_flags(self, step_count: torch.Tensor, lead: torch.Size) -> torch.Tensor:
        """``step_count % c == 0`` as ``[*lead, 1]`` flags, broadcast over the goal's extra dims.

        The counter has the shape of its own batch ``[*B]`` (or ``[*B, 1]``, TorchRL's layout);
        ``B`` must be a leading part of the goal's batch ``lead``: a root counter ``[*B, 1]``
        then refreshes every agent's goal ``[*B, n_agents, goal_dim]`` at once.
        """
        shape = step_count.shape
        candidates = [shape[:-1]] if shape and shape[-1] == 1 else []
        candidates.append(shape)
        counter_batch = next((b for b in candidates if lead[: len(b)] == b), None)
        if counter_batch is None:
            raise ValueError(
                f"{self.step_count_key!r} has shape {tuple(shape)}, which does not lead the goal's "
                f"batch shape {tuple(lead)} (expected [*B, 1] or [*B] with the goal's batch "
                "[*B, ...], e.g. a root counter for per-agent goals)"
            )
        extra = len(lead) - len(counter_batch)
        flags = (step_count % self.c == 0).reshape(*counter_batch, *([1] * extra), 1)
        return flags.expand(*lead, 1).contiguous()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(c={self.c}, goal_key={self.goal_key!r}, "
            f"step_count_key={self.step_count_key!r}, refresh_key={self.refresh_key!r},\n"
            f"  high_policy={self.high_policy})"
        )


def make_goal_exploration(
    actor: TensorDictModuleBase,
    goal_spec: TensorSpec,
    sigma: float | Sequence[float] | torch.Tensor,
    *,
    goal_key: NestedKey = "goal",
) -> TensorDictSequential:
    """Wraps a high-level actor with constant additive Gaussian noise on its goal, as in HIRO.

    Returns ``TensorDictSequential(actor, AdditiveGaussianModule(...))``: the goal
    written by ``actor`` gets ``sigma * N(0, 1)`` added per dimension (in the goal's raw
    units) and is then projected into ``goal_spec`` (clipped to its bounds). The noise is
    constant over training (HIRO does not anneal it) and, like every TorchRL exploration
    module, it is applied only when ``exploration_type()`` is ``RANDOM`` or unset; under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the actor's goal passes
    through untouched.

    A per-dimension ``sigma`` is implemented through the module's ``std`` (with its
    ``sigma`` factor fixed to 1), a scalar one through its ``sigma`` (with ``std = 1``).

    Args:
        actor (TensorDictModuleBase): the deterministic high-level actor; writes ``goal_key``.
        goal_spec (TensorSpec): the goal's spec (a bounded spec of shape ``[goal_dim]`` or
            ``[*B, goal_dim]``; a Composite holding ``goal_key`` is accepted too).
        sigma (float or sequence of float): noise scale, a scalar or one per goal dim, > 0.

    Keyword Args:
        goal_key (NestedKey): the goal entry. Defaults to ``"goal"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> actor = TensorDictModule(lambda target: target * 0.0, in_keys=["target"], out_keys=["goal"])
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> noisy = make_goal_exploration(actor, spec, sigma=[0.5, 5.0])
        >>> td = TensorDict(target=torch.zeros(100, 2), batch_size=[100])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     bool((noisy(td.clone())["goal"] == 0).all())
        True
        >>> goal = noisy(td.clone())["goal"]
        >>> bool((goal != 0).any()), bool((goal.abs() <= 1).all())
        (True, True)
    """
    goal_key = check_key(goal_key, "goal_key")
    if not (hasattr(actor, "in_keys") and hasattr(actor, "out_keys")):
        raise TypeError(f"actor must be a TensorDictModule, got {type(actor).__name__}")
    if goal_key not in [unravel_key(k) for k in actor.out_keys]:
        raise ValueError(f"goal_key {goal_key!r} is not among actor.out_keys {list(actor.out_keys)}")
    if not isinstance(goal_spec, TensorSpec):
        raise TypeError(f"goal_spec must be a TensorSpec, got {type(goal_spec).__name__}")
    leaf = goal_spec[goal_key] if isinstance(goal_spec, Composite) else goal_spec
    if len(leaf.shape) == 0:
        raise ValueError("goal_spec must have a goal dimension (shape [..., goal_dim])")
    goal_dim = leaf.shape[-1]
    sigma_t = torch.as_tensor(sigma, dtype=torch.float32)
    if sigma_t.ndim > 1 or (sigma_t.ndim == 1 and sigma_t.numel() != goal_dim):
        raise ValueError(
            f"sigma must be a scalar or hold one value per goal dim ({goal_dim}), "
            f"got shape {tuple(sigma_t.shape)}"
        )
    if not (torch.isfinite(sigma_t).all() and (sigma_t > 0).all()):
        raise ValueError(f"sigma must be finite and > 0, got {sigma!r}")
    if sigma_t.ndim == 0:
        scale, std = float(sigma_t), 1.0
    else:
        # AdditiveGaussianModule draws sigma * N(mean, std): put the per-dim scale in std.
        scale, std = 1.0, sigma_t.tolist()
    noise = AdditiveGaussianModule(
        spec=goal_spec, sigma_init=scale, sigma_end=scale, std=std, action_key=goal_key,
        device=leaf.device,
    )
    return TensorDictSequential(actor, noise)
