"""One gradient step of a TorchRL actor-critic loss, with TD3's delayed actor and targets.

TorchRL ships the losses (TD3Loss, DDPGLoss, SACLoss, ...) and SoftUpdate but leaves the
optimiser step to each script; a hierarchy runs two of them, so the step lives here once.
"""

from __future__ import annotations

import inspect
import math
import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule, SoftUpdate, TD3Loss

from torchrl_hrl._checks import check_positive_int
from torchrl_hrl._state import PartsState


def _compiled(fn):
    """``torch.compile(fn)`` with its own recompile budget where torch has one.

    Dynamo caches compiled code per code object: every updater's bound methods share one, so two
    levels (or an actor and a critic optimiser each) would count against one limit and, past it,
    fall back to eager. ``isolate_recompiles`` (recent torch) gives each call its own.
    """
    if "isolate_recompiles" in inspect.signature(torch.compile).parameters:
        return torch.compile(fn, isolate_recompiles=True)
    return torch.compile(fn)


def _graphed(fn, *, takes_batch: bool, warmup: int):
    """``fn`` replayed from a captured CUDA graph after ``warmup`` eager calls (tensordict's
    ``CudaGraphModule``, what TorchRL's sota scripts use)."""
    from tensordict.nn import CudaGraphModule

    # in_keys=[]: a TensorDict in, a TensorDict out; None: plain arguments (here none).
    return CudaGraphModule(fn, warmup=warmup, in_keys=[] if takes_batch else None,
                           out_keys=[] if takes_batch else None)


def compiled_graph_count() -> int:
    """How many graphs dynamo has compiled in this process so far (every compiled call
    together): constant once each variant of a compiled step has run, if nothing recompiles."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


class OffPolicyUpdater(PartsState):
    """Optimises a TorchRL off-policy loss module: critic every step, actor and targets every ``policy_delay``.

    ``"loss_actor"`` drives the actor's parameters (``loss.actor_network_params``); every other
    ``"loss_*"`` entry is summed into the critic loss over the remaining trainable parameters.
    That covers TD3Loss (``loss_qvalue``), DDPGLoss (``loss_value``) and SACLoss
    (``loss_qvalue``, ``loss_alpha``).

    Args:
        loss: a TorchRL loss module with ``actor_network_params``.

    Keyword Args:
        actor_lr / critic_lr: Adam learning rates.
        gamma: discount, set through ``loss.make_value_estimator``.
        tau: SoftUpdate's rate for the target networks.
        policy_delay: actor and target updates every this many critic updates (TD3: 2).
        compile: ``torch.compile`` the update step: the losses' forward and backward, and apart
            from them the optimiser steps and the target update (the finite-loss check sits
            between the two, so a bad batch changes nothing). The first calls are slow while
            it compiles; :func:`compiled_graph_count` counts the compilations.
        cudagraphs: replay the same steps from CUDA graphs, each captured after
            ``cudagraph_warmup`` eager calls (with ``compile`` too: the compiled steps are
            captured). Capture needs every tensor the steps touch to keep its memory: the
            gradients are zeroed in place rather than freed, the optimisers are ``capturable``
            on CUDA, and every batch must have the first one's shape and device. Without CUDA
            the steps run eagerly, with the same in-place discipline, and a warning says so
            (tensordict's ``CudaGraphModule`` is not built then: it would take TensorDicts out
            of torch's pytree registry for the whole process).
        cudagraph_warmup: eager calls of each step before its capture.
        name: used in error messages (for example ``"low"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl.objectives import TD3Loss
        >>> from torchrl_hrl.modules.networks import make_actor, make_critic
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> loss = TD3Loss(make_actor(["observation"], "action", spec, 3, num_cells=(8,)),
        ...                make_critic(["observation", "action"], 5, num_cells=(8,)), action_spec=spec)
        >>> updater = OffPolicyUpdater(loss, actor_lr=1e-3, critic_lr=1e-3)
        >>> batch = TensorDict(observation=torch.randn(4, 3), action=torch.rand(4, 2),
        ...     next=TensorDict(observation=torch.randn(4, 3), reward=torch.randn(4, 1),
        ...     done=torch.zeros(4, 1, dtype=torch.bool), terminated=torch.zeros(4, 1, dtype=torch.bool),
        ...     batch_size=[4]), batch_size=[4])
        >>> sorted(updater.step(batch).keys())
        ['loss_actor', 'loss_qvalue']
    """

    state_parts = {"loss": "loss", "actor_optim": "actor_optim", "critic_optim": "critic_optim"}
    state_counters = ("num_updates",)

    def __init__(
        self,
        loss: LossModule,
        *,
        actor_lr: float = 1e-4,
        critic_lr: float = 1e-3,
        gamma: float = 0.99,
        tau: float = 0.005,
        policy_delay: int = 2,
        compile: bool = False,
        cudagraphs: bool = False,
        cudagraph_warmup: int = 5,
        name: str = "",
    ):
        if not hasattr(loss, "actor_network_params"):
            raise TypeError(f"loss must be an actor-critic LossModule with actor_network_params, got {type(loss).__name__}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.loss = loss
        self.name = name
        self.policy_delay = check_positive_int(policy_delay, "policy_delay")
        loss.make_value_estimator(gamma=gamma)
        self.target_updater = SoftUpdate(loss, tau=tau)
        actor_params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
        actor_ids = {id(p) for p in actor_params}
        critic_params = [p for p in loss.parameters() if p.requires_grad and id(p) not in actor_ids]
        self.actor_params, self.critic_params = actor_params, critic_params
        self.cudagraphs = bool(cudagraphs)
        # A captured optimiser step must keep its step counters on the device.
        capturable = self.cudagraphs and any(p.is_cuda for p in critic_params)
        self.actor_optim = torch.optim.Adam(actor_params, lr=actor_lr, capturable=capturable)
        self.critic_optim = torch.optim.Adam(critic_params, lr=critic_lr, capturable=capturable)
        self.num_updates = 0
        self.compiled = bool(compile)
        wrap = _compiled if compile else (lambda fn: fn)
        steps = {"_full": (self._full_backward, True), "_critic": (self._critic_backward, True),
                 "_apply_critic": (self._critic_optim_step, False),
                 "_apply_all": (self._all_optim_step, False)}
        check_positive_int(cudagraph_warmup, "cudagraph_warmup")
        capture = self.cudagraphs and torch.cuda.is_available()
        if self.cudagraphs and not capture:
            warnings.warn(f"{name or 'OffPolicyUpdater'}: cudagraphs=True without CUDA: the "
                          "update steps run eagerly", UserWarning, stacklevel=2)
        for attr, (fn, takes_batch) in steps.items():
            fn = wrap(fn)
            if capture:
                fn = _graphed(fn, takes_batch=takes_batch, warmup=cudagraph_warmup)
            setattr(self, attr, fn)

    def _critic_optim_step(self) -> None:
        self.critic_optim.step()

    def _all_optim_step(self) -> None:
        self.critic_optim.step()
        self.actor_optim.step()
        self.target_updater.step()

    def _losses(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        out = self.loss(batch)
        critic_loss = sum(v for k, v in out.items() if k.startswith("loss_") and k != "loss_actor")
        return out, critic_loss

    def _critic_backward(self, batch: TensorDictBase) -> TensorDictBase:
        if isinstance(self.loss, TD3Loss):
            # TD3Loss.forward computes the actor loss too; on critic-only steps (half of them
            # with policy_delay 2) its public value_loss alone is the same critic loss.
            loss_qvalue, _ = self.loss.value_loss(batch)
            loss_qvalue.backward()
            return TensorDict(loss_qvalue=loss_qvalue.detach())
        out, critic_loss = self._losses(batch)
        critic_loss.backward()
        return out.select(*self._loss_keys(out)).detach()

    def _full_backward(self, batch: TensorDictBase) -> TensorDictBase:
        out, critic_loss = self._losses(batch)
        (critic_loss + out["loss_actor"]).backward()
        return out.select(*self._loss_keys(out)).detach()

    @staticmethod
    def _loss_keys(out: TensorDictBase) -> list[str]:
        return [k for k in out.keys() if k.startswith("loss_")]

    def step(self, batch: TensorDictBase) -> TensorDictBase:
        """One update on ``batch``; returns the detached losses.

        Raises FloatingPointError naming the update when a loss is not finite; the check runs
        before the optimisers step, so the parameters, optimiser states and targets are left
        as they were.
        """
        update_actor = self.num_updates % self.policy_delay == 0
        # A CUDA graph replays into the gradients' memory: zero it, never free it.
        free = not self.cudagraphs
        self.critic_optim.zero_grad(set_to_none=free)
        if update_actor:
            self.actor_optim.zero_grad(set_to_none=free)
        out = (self._full if update_actor else self._critic)(batch)
        values = {k: v.item() for k, v in out.items()}
        if not all(math.isfinite(v) for v in values.values()):
            self.critic_optim.zero_grad(set_to_none=free)
            self.actor_optim.zero_grad(set_to_none=free)
            raise FloatingPointError(
                f"{self.name or 'loss'}: non-finite loss at update {self.num_updates}: "
                + ", ".join(f"{k}={v:.4g}" for k, v in values.items())
            )
        (self._apply_all if update_actor else self._apply_critic)()
        self.num_updates += 1
        return out
