"""The HIRO training loop the recipes share: collect, store, update, evaluate, checkpoint.

Any TorchRL collector works (single-process, multi-process or Ray): the loop only iterates
over it and pushes the new weights with ``update_policy_weights_()``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from torchrl_hrl.experiment import (
    MetricsWriter,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_hrl.hiro import HIRO


@dataclass
class LoopState:
    """Where a run stands: restored from a checkpoint on resume."""

    frames: int = 0
    wall_seconds: float = 0.0
    eval_metrics: dict[str, float] = field(default_factory=dict)
    last_eval: Any = None


def save(agent: HIRO, path: Path, state: LoopState) -> None:
    save_checkpoint(path, {"agent": agent.state_dict(), "rng": rng_state(), "frames": state.frames,
                           "wall_seconds": state.wall_seconds})


def resume(agent: HIRO, path: Path) -> LoopState:
    """Load ``path`` into ``agent`` and the RNG; the collector then starts fresh episodes, so
    the partly built segment is dropped."""
    ckpt = load_checkpoint(path)
    agent.load_state_dict(ckpt["agent"])
    set_rng_state(ckpt["rng"])
    agent.segments.reset()
    return LoopState(frames=int(ckpt["frames"]), wall_seconds=float(ckpt["wall_seconds"]))


def _crossed(frames: int, added: int, every: int) -> bool:
    return frames // every > (frames - added) // every


def train(
    agent: HIRO,
    collector: Iterable,
    evaluate: Callable[[], tuple[dict[str, float], Any]],
    log: MetricsWriter,
    state: LoopState,
    *,
    total_frames: int,
    warmup_frames: int,
    low_updates_per_frame: float,
    high_updates_per_segment: float,
    eval_every: int,
    checkpoint_every: int,
    checkpoint_path: Path,
    desc: str = "hiro",
) -> LoopState:
    """Run until ``total_frames``; evaluate every ``eval_every`` frames and at the end.

    ``evaluate()`` returns ``(metrics, episode)``; the metrics are logged with the training
    metrics of that batch and ``time/``; the episode is kept for the trajectory plot.
    """
    start = time.time()
    bar = tqdm(total=total_frames, initial=state.frames, unit="f", desc=desc, dynamic_ncols=True)
    for batch in collector:
        if state.frames >= total_frames:
            break
        n = batch.numel()
        state.frames += n
        added = agent.extend(batch)
        train_metrics = {}
        if state.frames >= warmup_frames:
            train_metrics = agent.update(low_updates=round(n * low_updates_per_frame),
                                         high_updates=round(added * high_updates_per_segment))
        collector.update_policy_weights_()
        state.wall_seconds += time.time() - start
        start = time.time()
        if _crossed(state.frames, n, eval_every) or state.frames >= total_frames:
            state.eval_metrics, state.last_eval = evaluate()
            log.log({**train_metrics, **state.eval_metrics, "time/wall_seconds": state.wall_seconds,
                     "time/frames_per_second": state.frames / max(state.wall_seconds, 1e-9)},
                    state.frames)
        if _crossed(state.frames, n, checkpoint_every):
            save(agent, checkpoint_path, state)
        bar.update(n)
        bar.set_postfix(fps=f"{state.frames / max(state.wall_seconds, 1e-9):.0f}",
                        success=f"{state.eval_metrics.get('eval/success', float('nan')):.2f}")
    bar.close()
    state.wall_seconds += time.time() - start
    save(agent, checkpoint_path, state)
    return state
