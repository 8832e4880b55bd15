"""Environments of the hierarchical-RL literature, shipped as ``torchrl_hrl.envs``."""

from torchrl_hrl.envs.point_nav import U_MAZE, PointNavEnv, maze_walls

__all__ = ["PointNavEnv", "U_MAZE", "maze_walls"]
