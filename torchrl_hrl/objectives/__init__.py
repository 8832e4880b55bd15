"""Loss modules TorchRL lacks, built on its own (DQNLoss, DDPGLoss, BCLoss, TD3Loss, ...)."""

from torchrl_hrl.objectives.gcsl import GCSLLoss
from torchrl_hrl.objectives.hac import BoundedTD0Estimator, HACLoss, make_hac_critic
from torchrl_hrl.objectives.hdqn import HDQNLoss, OptionTransitionBuilder
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater

__all__ = [
    "BoundedTD0Estimator",
    "GCSLLoss",
    "HACLoss",
    "HDQNLoss",
    "OffPolicyUpdater",
    "OptionTransitionBuilder",
    "make_hac_critic",
]
