"""TensorDictModules: goal-refreshing high-level wrapper, discriminators, a tile-coded Gaussian linear policy,
h-DQN's meta-controller pieces."""

from torchrl_hrl.modules.discriminator import Discriminator
from torchrl_hrl.modules.gaussian_linear import GaussianLinearPolicy
from torchrl_hrl.modules.goal_refresh import GoalRefresh, make_goal_exploration
from torchrl_hrl.modules.meta_controller import (
    GoalAdaptiveEGreedy,
    MetaControllerStep,
    make_meta_controller,
)

__all__ = [
    "Discriminator",
    "GaussianLinearPolicy",
    "GoalAdaptiveEGreedy",
    "GoalRefresh",
    "MetaControllerStep",
    "make_goal_exploration",
    "make_meta_controller",
]
