"""The one training loop every collecting recipe runs: collect -> step -> log -> evaluate -> checkpoint.

    run = Run.start("hiro_ant", cfg)          # folder, config.json, seeds, threads (torchrl_hrl.experiment)
    loop = run.restore(agent)                 # {} or the checkpoint's loop counters
    state = LoopState.from_dict(loop)
    train(collector, agent, step, run=run, state=state, total_frames=cfg.total_frames,
          eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every, evaluate=evaluate)

``step(batch, state)`` is the algorithm's part: store the batch and run its updates, returning
``train/`` metrics. Everything else is here, the same for every recipe: every batch's metrics are
logged (with ``time/`` counters), evaluation runs every ``eval_every`` frames and at the end, the
checkpoint is written every ``checkpoint_every`` frames, at the end, and when the run is stopped by
Ctrl-C or SIGTERM (after the batch in hand: the agent is never saved half-updated), and the acting
policy is saved alone beside it.

Why not TorchRL's ``Trainer``: it drives one loss module and one optimiser through its hooks, while
the algorithms here update several levels (or a loss and a discriminator) with their own
schedules; what they share is the loop's bookkeeping, which is what this module holds.
"""

from __future__ import annotations

import logging
import math
import signal
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from torchrl_hrl.experiment import Run, RunConfig
from torchrl_hrl.saved_policy import PolicyExport

__all__ = ["LoopState", "Run", "RunConfig", "Stateful", "crossed", "train"]


class Stateful(Protocol):
    """What the loop checkpoints: an agent with ``state_dict`` / ``load_state_dict``."""

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass
class LoopState:
    """Where a run stands; saved in every checkpoint and restored on resume.

    Attributes:
        frames: env frames collected so far.
        batches: collector batches consumed so far.
        wall_seconds: wall-clock seconds spent in the loop so far (across resumes).
        eval_metrics: the latest evaluation's metrics.
        train_metrics: the latest batch's training metrics.
        extra: a recipe's own counters that must survive a resume (numbers or lists of numbers).
    """

    frames: int = 0
    batches: int = 0
    wall_seconds: float = 0.0
    eval_metrics: dict[str, float] = field(default_factory=dict)
    train_metrics: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, loop: Mapping[str, Any]) -> LoopState:
        """The state a checkpoint's ``"loop"`` entry describes (``{}``: a fresh run)."""
        return cls(**{k: v for k, v in loop.items() if k in cls.__dataclass_fields__})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def frames_per_second(self) -> float:
        return self.frames / max(self.wall_seconds, 1e-9)


def crossed(frames: int, added: int, every: int) -> bool:
    """Whether going from ``frames - added`` to ``frames`` crossed a multiple of ``every``.

    Examples:
        >>> crossed(1000, 100, 500), crossed(1050, 100, 500), crossed(1150, 100, 500)
        (True, True, False)
    """
    return frames // every > (frames - added) // every


class _StopRequest:
    """Turns SIGINT / SIGTERM into a flag the loop reads between batches.

    A second Ctrl-C raises KeyboardInterrupt at once, for a user who cannot wait for the batch.
    """

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame):
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum

    def __enter__(self) -> _StopRequest:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay as they are
                pass
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _check_finite(metrics: Mapping[str, float], frames: int) -> None:
    bad = [k for k, v in metrics.items() if "loss" in k and not math.isfinite(v)]
    if bad:
        raise FloatingPointError(f"non-finite {', '.join(sorted(bad))} at frame {frames}; the checkpoint "
                                 "on disk is from before it")


def _postfix(state: LoopState, show: tuple[str, ...]) -> dict[str, str]:
    post = {"fps": f"{state.frames_per_second:.0f}"}
    for key in show:
        if key in state.eval_metrics:
            post[key.split("/")[-1]] = f"{state.eval_metrics[key]:.3g}"
    losses = [k for k in state.train_metrics if "loss" in k][:3]
    for key in losses:
        post[key.split("/")[-1].replace("loss_", "L")] = f"{state.train_metrics[key]:.3g}"
    return post


def train(
    collector: Iterable[TensorDictBase],
    agent: Stateful,
    step: Callable[[TensorDictBase, LoopState], Mapping[str, float]],
    *,
    run: Run,
    state: LoopState,
    total_frames: int,
    eval_every: int,
    checkpoint_every: int,
    evaluate: Callable[[LoopState], Mapping[str, float]] | None = None,
    policy: PolicyExport | torch.nn.Module | None = None,
    update_weights: bool = True,
    desc: str = "train",
    show: tuple[str, ...] = ("eval/success", "eval/return"),
) -> LoopState:
    """Run ``collector`` until ``total_frames``, stepping, logging, evaluating and checkpointing.

    Args:
        collector: a TorchRL collector (or any iterable of frame batches) built for the frames
            still to collect; its ``update_policy_weights_()`` is called after each step when it has
            one, and its ``shutdown()`` at the end.
        agent: what is checkpointed (``state_dict`` / ``load_state_dict``).
        step: ``step(batch, state) -> metrics``: store the batch, update, return ``train/`` metrics.
            ``state.frames`` already counts the batch.

    Keyword Args:
        run: the :class:`~torchrl_hrl.experiment.Run` (folder, metrics writer, checkpoint path).
        state: where the run stands (:meth:`LoopState.from_dict` of :meth:`Run.restore`'s result).
        total_frames: the run's whole budget, frames before a resume included.
        eval_every / checkpoint_every: in frames; both also happen at the end.
        evaluate: ``evaluate(state) -> eval/ metrics`` (deterministic episodes), or ``None``.
        policy: the acting policy, saved to ``policy.pt`` with every checkpoint: a
            :class:`~torchrl_hrl.saved_policy.PolicyExport` (loadable with
            :func:`~torchrl_hrl.saved_policy.load_policy`) or bare modules (parameters alone).
        update_weights: call the collector's ``update_policy_weights_()`` after each step.
        desc: the progress bar's label.
        show: the evaluation metrics shown on the progress bar, when present.

    Returns:
        the final :class:`LoopState`. A run stopped by Ctrl-C or SIGTERM writes its checkpoint and
        exits with ``SystemExit`` (code 130 / 143) and a one-line message, without a traceback.
    """
    if state.frames >= total_frames:
        _shutdown(collector)
        return state

    def checkpoint() -> None:
        run.save(agent, state.to_dict())
        if policy is not None:
            run.save_policy(policy)

    bar = tqdm(total=total_frames, initial=state.frames, unit="f", desc=desc, dynamic_ncols=True)
    stopped = None
    evaluated_at = None
    try:
        with _StopRequest() as stop, logging_redirect_tqdm(loggers=[logging.getLogger("torchrl")]):
            tick = time.perf_counter()
            batch_start = tick
            for batch in collector:
                collect_seconds = time.perf_counter() - batch_start
                n = batch.numel()
                state.frames += n
                state.batches += 1
                step_start = time.perf_counter()
                train_metrics = {k: float(v) for k, v in step(batch, state).items()}
                _check_finite(train_metrics, state.frames)
                state.train_metrics = train_metrics
                if update_weights and hasattr(collector, "update_policy_weights_"):
                    collector.update_policy_weights_()
                step_seconds = time.perf_counter() - step_start
                row = dict(train_metrics)
                done = state.frames >= total_frames
                if evaluate is not None and (crossed(state.frames, n, eval_every) or done):
                    eval_start = time.perf_counter()
                    state.eval_metrics = {k: float(v) for k, v in evaluate(state).items()}
                    evaluated_at = state.frames
                    row.update(state.eval_metrics)
                    row["time/eval_seconds"] = time.perf_counter() - eval_start
                now = time.perf_counter()
                state.wall_seconds += now - tick
                tick = now
                row.update({"time/collect_seconds": collect_seconds, "time/step_seconds": step_seconds,
                            "time/wall_seconds": state.wall_seconds,
                            "time/frames_per_second": state.frames_per_second})
                run.log.log(row, state.frames)
                if crossed(state.frames, n, checkpoint_every) and not done:
                    checkpoint()
                bar.update(n)
                bar.set_postfix(_postfix(state, show), refresh=False)
                if done:
                    break
                if stop.signal is not None:
                    stopped = stop.signal
                    break
                batch_start = time.perf_counter()
            if evaluate is not None and stopped is None and evaluated_at != state.frames:
                # the collector ran out before total_frames (e.g. a smaller last batch)
                state.eval_metrics = {k: float(v) for k, v in evaluate(state).items()}
                run.log.log(state.eval_metrics, state.frames)
    finally:
        bar.close()
        _shutdown(collector)
    checkpoint()
    if stopped is not None:
        name = signal.Signals(stopped).name
        print(f"stopped by {name} at {state.frames} frames: checkpoint written to {run.checkpoint_path}; "
              f"continue with --resume --out {run.dir}", flush=True)
        raise SystemExit(128 + stopped)
    return state


def _shutdown(collector) -> None:
    shutdown = getattr(collector, "shutdown", None)
    if shutdown is not None:
        shutdown()
