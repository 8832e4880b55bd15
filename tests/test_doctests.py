"""Every docstring example in the library runs and prints what it says."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import torchrl_hrl
import torchrl_hrl.envs

# torchrl_hrl.envs lives in envs/ (package-dir mapping), so it is walked on its own.
MODULES = sorted(
    {m.name for m in pkgutil.walk_packages(torchrl_hrl.__path__, prefix="torchrl_hrl.")}
    | {m.name for m in pkgutil.walk_packages(torchrl_hrl.envs.__path__, prefix="torchrl_hrl.envs.")}
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest failures in {name}"
