"""Env and replay-buffer transforms: HIRO's goal transition, intrinsic reward and goal correction."""

from torchrl_hrl.transforms.goal_correction import OffPolicyGoalCorrection
from torchrl_hrl.transforms.goal_transition import GoalTransition
from torchrl_hrl.transforms.intrinsic_reward import IntrinsicReward

__all__ = ["GoalTransition", "IntrinsicReward", "OffPolicyGoalCorrection"]
