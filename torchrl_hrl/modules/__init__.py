"""TensorDictModules: goal-refreshing high-level wrapper, discriminators, critics."""

from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.modules.goal_refresh import GoalRefresh, make_goal_exploration

__all__ = ["Discriminator", "GoalRefresh", "make_goal_exploration"]
