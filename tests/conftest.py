"""Shared test configuration: deterministic, deadline-free hypothesis runs."""

from hypothesis import settings

# Derandomized so that every run draws the same examples (reproducible CI); no deadline
# because the first example of a test pays for imports and torch warm-up.
settings.register_profile("torchrl_hrl", deadline=None, derandomize=True)
settings.load_profile("torchrl_hrl")
