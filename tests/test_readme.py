"""README.md's Python blocks run and print what they say (the "After training" steps included)."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

import pytest
from recipes_util import load_recipe

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def run_block(text: str, name: str) -> doctest.TestResults:
    test = doctest.DocTestParser().get_doctest(text, {}, name, str(README), 0)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    return runner.summarize(verbose=False)


def test_readme_has_the_load_and_reuse_examples():
    assert any("load_policy(" in b for b in BLOCKS) and any("GoalTransition" in b for b in BLOCKS)


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs(index, tmp_path, monkeypatch):
    block = BLOCKS[index]
    if "runs/hiro_point/smoke" in block:
        # What the README says to run first, shortened: any policy.pt of the recipe will do.
        monkeypatch.chdir(tmp_path)
        recipe = load_recipe("hiro_point")
        recipe.main(recipe.parse_config(["--preset", "smoke", "--out", "runs/hiro_point/smoke",
                                         "--total-frames", "800", "--warmup-frames", "400",
                                         "--eval-every", "800", "--checkpoint-every", "800"]))
    result = run_block(block, f"README block {index}")
    assert result.attempted > 0 and result.failed == 0
