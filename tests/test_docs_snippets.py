"""The Python snippets of the docs' usage sections run as written, without FutureWarnings."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def usage_snippets(page: str) -> list[str]:
    """The ```python blocks of ``page``'s "## Usage" section, in order."""
    text = (DOCS / page).read_text()
    section = text.split("\n## Usage\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^```python\n(.*?)^```", section, flags=re.S | re.M)


def run_snippet(snippet: str, name: str, namespace: dict | None = None) -> dict:
    """Execute ``snippet`` with FutureWarnings as errors; its namespace.

    TorchRL announces its default changes with FutureWarning: the snippets must pass every such
    setting explicitly.
    """
    namespace = {} if namespace is None else namespace
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        exec(compile(snippet, name, "exec"), namespace)
    return namespace


def test_hiro_usage_snippets_run_without_future_warnings():
    snippets = usage_snippets("hiro.md")
    assert len(snippets) == 2
    namespace = run_snippet(snippets[0], "docs/hiro.md: training snippet")
    assert {"train/low_loss_qvalue", "train/high_loss_qvalue"} <= set(namespace["metrics"])
    run_snippet(snippets[1], "docs/hiro.md: SAC snippet", namespace)
    assert {"train/low_loss_alpha", "train/high_loss_alpha"} <= set(namespace["metrics"])


def test_igasil_usage_snippet_runs():
    (snippet,) = usage_snippets("igasil.md")
    namespace = run_snippet(snippet, "docs/igasil.md: usage snippet")
    assert {"loss_discriminator", "loss_actor", "imitation_coef"} <= set(namespace["metrics"])


def test_qpd_usage_snippet_runs_and_its_credit_sums_to_the_critics_gap():
    (snippet,) = usage_snippets("qpd.md")
    namespace = run_snippet(snippet, "docs/qpd.md: usage snippet")
    assert {"loss_critic", "loss_agents", "decomposition_error"} <= set(namespace["metrics"])
    assert namespace["credit"]["agent", "attributed_value"].shape == (4, 25, 3)
    assert namespace["error"] < 1e-3  # Theorem 1 at the default quadrature
