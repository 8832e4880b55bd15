"""The recipe's evaluation of a hiro_ant run as its checkpoint stands, and its trajectory picture.

    python benchmarks/hiro_ant_trajectory.py RUN_DIR --out antmaze_200k.png
    python benchmarks/hiro_ant_trajectory.py RUN_DIR --out x.png --episodes 3
    python benchmarks/hiro_ant_trajectory.py RUN_DIR --out x.png --target 16 0   # one target only

A long run draws ``trajectory.png`` only when it ends; this draws it (and prints the evaluation
metrics) from the run's ``checkpoint.pt`` at any point, without touching the run folder: the
agent is rebuilt from the run's ``config.json``, loaded, and evaluated exactly as the recipe's
``evaluate`` does (deterministic episodes at each evaluation target, the env seeded with ``seed
+ 10000``), so with the same episode count its numbers are those of the run's evaluation at the
checkpoint's frames. The picture is the last episode at the headline target (or at
``--target``, the only one evaluated then; each target's env is seeded alike, so its numbers
are the same as in the full evaluation).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from recipes_util import load_recipe  # noqa: E402  (recipes/ is not a package)


def main(argv: list[str] | None = None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a hiro_ant run folder (config.json, checkpoint.pt)")
    p.add_argument("--out", type=Path, required=True, help="where the picture goes (.png)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per target (default: the run's)")
    p.add_argument("--target", type=float, nargs=2, default=None, metavar=("X", "Y"),
                   help="evaluate and draw at this one target only (default: the task's targets, "
                        "the headline one drawn)")
    a = p.parse_args(argv)
    recipe = load_recipe("hiro_ant")
    for name in ("config.json", "checkpoint.pt"):
        if not (a.run / name).is_file():
            raise SystemExit(f"error: {a.run} has no {name}: not a hiro_ant run folder")
    saved = json.loads((a.run / "config.json").read_text())
    if a.episodes is not None:
        if a.episodes < 1:
            raise SystemExit(f"error: --episodes must be >= 1, got {a.episodes}")
        saved["eval_episodes"] = a.episodes
    fields = recipe.Config.__dataclass_fields__
    cfg = recipe.Config(**{k: v for k, v in saved.items() if k in fields})
    info = recipe.task(cfg)
    agent = recipe.build_agent(cfg, info)
    state = torch.load(a.run / "checkpoint.pt", weights_only=False)
    agent.load_state_dict(state["agent"])
    frames = int(state["loop"]["frames"])
    targets = None if a.target is None else [tuple(a.target)]
    metrics, episode = recipe.evaluate(agent, cfg, info, targets=targets)
    recipe.plot_episode(info, episode, a.out, target=None if targets is None else targets[0],
                        title=f"{cfg.env} at {frames:,} frames: evaluation episode")
    metrics = {"frames": frames, **metrics}
    print(json.dumps(metrics, indent=2))
    return metrics


if __name__ == "__main__":
    main()
