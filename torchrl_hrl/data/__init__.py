"""Replay-buffer pieces: high-level segments, hindsight transitions and relabeling, trajectory buffers."""

from torchrl_hrl.data.hindsight import HindsightTransitions, goal_reached
from torchrl_hrl.data.hindsight_relabel import (
    STRATEGIES,
    GoalReachedReward,
    HindsightRelabel,
    flatten_trajectories,
    hindsight_goal_indices,
    make_her_replay_buffer,
    mark_trajectory_ends,
)
from torchrl_hrl.data.segments import SegmentBuilder
from torchrl_hrl.data.trajectory_buffer import TopKTrajectoryBuffer

__all__ = [
    "STRATEGIES",
    "GoalReachedReward",
    "HindsightRelabel",
    "HindsightTransitions",
    "SegmentBuilder",
    "TopKTrajectoryBuffer",
    "flatten_trajectories",
    "goal_reached",
    "hindsight_goal_indices",
    "make_her_replay_buffer",
    "mark_trajectory_ends",
]
