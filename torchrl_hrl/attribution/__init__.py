"""Attribution of a network's output to its inputs: integrated gradients and path integrated
gradients, batched over integration steps and rows."""

from torchrl_hrl.attribution.integrated_gradients import (
    METHODS,
    Attribution,
    integrated_gradients,
    quadrature,
)
from torchrl_hrl.attribution.path import PathAttribution, path_integrated_gradients

__all__ = [
    "METHODS",
    "Attribution",
    "PathAttribution",
    "integrated_gradients",
    "path_integrated_gradients",
    "quadrature",
]
