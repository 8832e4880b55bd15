"""TensorDictModules: goal-refreshing high-level wrapper, discriminators, critics."""

from torchrl_hrl.modules.goal_refresh import GoalRefresh, make_goal_exploration

__all__ = ["GoalRefresh", "make_goal_exploration"]
