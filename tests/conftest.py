"""Shared test configuration: deterministic, deadline-free hypothesis runs."""

import pytest
from hypothesis import settings

# The shared recipe-test helpers assert too: let pytest explain their failures like a test's.
pytest.register_assert_rewrite("recipes_util")

# Derandomized so that every run draws the same examples (reproducible CI); no deadline
# because the first example of a test pays for imports and torch warm-up.
settings.register_profile("torchrl_hrl", deadline=None, derandomize=True)
settings.load_profile("torchrl_hrl")
