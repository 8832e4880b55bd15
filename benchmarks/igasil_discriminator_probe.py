"""What an IGASIL run's discriminators say about each move: do they prefer one whatever the state?

    python benchmarks/igasil_discriminator_probe.py RUN_DIR [--samples 1024] [--seed 0]

Loads the run's ``checkpoint.pt`` into the agent its ``config.json`` describes (replay and
good-trajectory buffers included), draws ``--samples`` transitions from the replay buffer and
``--samples`` good pairs, and prints per agent: the mean discriminator logit ``log D - log(1 - D)``
(IGASIL's ``r_imit`` before lambda) with each of the moves substituted for the taken one, how often
each move has the highest logit, the spread of the logits over the moves (mean over states of
max - min: the part of ``r_imit`` an action can change) and the moves' counts in the replay and
good samples. A discriminator that saturates on every replay pair gives nearly the same logit to
every move; its small differences then compete with the env reward's own per-step differences.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from study_util import import_recipe  # noqa: E402

from torchrl_hrl.experiment import load_checkpoint  # noqa: E402

recipe = import_recipe("igasil_pettingzoo")
evaluator = import_recipe("evaluate")


def probe(run: Path, samples: int = 1024, seed: int = 0) -> dict:
    if not (run / "checkpoint.pt").exists() or not (run / "config.json").exists():
        raise SystemExit(f"error: {run} is not a run folder with a checkpoint")
    saved = json.loads((run / "config.json").read_text())
    if saved.get("method") != "igasil":
        raise SystemExit(f"error: {run} trained {saved.get('method')!r}; only igasil has discriminators")
    cfg = evaluator.recipe_config(recipe, saved)
    env = recipe.make_env(cfg)
    group = recipe.the_group(env)
    agent = recipe.make_agent(cfg, env, "cpu")
    env.close()
    agent.load_state_dict(load_checkpoint(run / "checkpoint.pt")["agent"])
    if not agent.ready():
        raise SystemExit(f"error: {run}'s good-trajectory buffers are empty: no discriminator was trained")
    torch.manual_seed(seed)
    batch = agent.ddpg.buffer.sample(samples)
    obs, act = batch.get((group, "observation")), batch.get((group, "action"))
    moves = act.shape[-1]
    with torch.no_grad():
        logits = []
        for a in range(moves):
            one_hot = torch.zeros_like(act)
            one_hot[..., a] = 1
            logits.append(agent.discriminator.logit(obs, one_hot).squeeze(-1))
        z = torch.stack(logits, -1)  # [samples, n_agents, moves]
    good = agent.good_pairs(samples).get("action")
    out = {}
    for i in range(z.shape[1]):
        zi = z[:, i]
        out[f"agent {i}"] = {
            "mean_logit_per_move": zi.mean(0).tolist(),
            "argmax_share_per_move": (torch.bincount(zi.argmax(-1), minlength=moves) / zi.shape[0]).tolist(),
            "logit_spread_over_moves": (zi.max(-1).values - zi.min(-1).values).mean().item(),
            "replay_moves": act[:, i].sum(0).tolist(),
            "good_moves": good[:, i].sum(0).tolist(),
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("--samples", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.samples < 1:
        p.error(f"--samples must be >= 1, got {a.samples}")
    out = probe(a.run, a.samples, a.seed)
    for agent, row in out.items():
        print(f"{agent}: mean logit per move " + ", ".join(f"{v:.4f}" for v in row["mean_logit_per_move"])
              + "; highest-logit share " + ", ".join(f"{v:.2f}" for v in row["argmax_share_per_move"])
              + f"; spread over moves {row['logit_spread_over_moves']:.4f}"
              + f"; replay moves {[int(v) for v in row['replay_moves']]}"
              + f"; good moves {[int(v) for v in row['good_moves']]}")
    return out


if __name__ == "__main__":
    main()
