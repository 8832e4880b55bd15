"""recipes/hiro_ant.py --compile: the collector's policy compiles on its first batch and never
again; --cudagraphs is refused where nothing could be captured."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from recipes_util import load_recipe

from torchrl_hrl.objectives.off_policy_updater import compiled_graph_count

recipe = load_recipe("hiro_ant")


def test_the_compiled_policy_compiles_once_over_a_run():
    cfg = recipe.parse_config(["--preset", "smoke", "--compile", "--max-episode-steps", "150"])
    torch.manual_seed(0)
    agent = recipe.build_agent(cfg, recipe.task(cfg))
    collector = recipe.make_collector(dataclasses.replace(cfg, total_frames=600), agent)
    assert collector.compiled_policy
    batches = iter(collector)
    before = compiled_graph_count()
    first = next(batches)
    graphs = compiled_graph_count()
    assert graphs > before, "the collector's policy was not compiled"
    # 500 more frames: episodes end and reset (150 steps), goals refresh every c steps.
    frames = [first] + list(batches)
    assert compiled_graph_count() == graphs, "the collector's policy recompiled during the run"
    assert sum(b.numel() for b in frames) == 600
    done = torch.cat([b["next", "done"] for b in frames])
    assert done.any()
    refreshed = torch.cat([b["goal_refreshed"] for b in frames])
    assert refreshed.float().mean().item() == pytest.approx(1 / cfg.c, abs=0.02)
    collector.shutdown()


def test_cudagraphs_need_a_cuda_device():
    with pytest.raises(SystemExit, match="--cudagraphs needs --device cuda"):
        recipe.parse_config(["--preset", "smoke", "--cudagraphs"])
