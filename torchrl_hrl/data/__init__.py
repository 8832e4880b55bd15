"""Replay-buffer pieces: high-level segments, trajectory buffers."""

from torchrl_hrl.data.segments import SegmentBuilder

__all__ = ["SegmentBuilder"]
