"""torchrl_hrl: hierarchical RL, learned rewards and credit assignment for TorchRL."""

__version__ = "0.1.0"
