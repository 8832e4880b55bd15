"""TensorDictModules: goal-refreshing high-level wrapper, discriminators, a tile-coded Gaussian linear policy."""

from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy
from torchrl_hrl.modules.goal_refresh import GoalRefresh, make_goal_exploration

__all__ = ["Discriminator", "GaussianLinearPolicy", "GoalRefresh", "make_goal_exploration"]
