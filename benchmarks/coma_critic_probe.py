"""COMA: does the actor follow the critic, and does the critic tell one agent's actions apart?

    python benchmarks/coma_critic_probe.py RUN [RUN ...]          # qpd_pettingzoo --method coma runs
    python benchmarks/coma_critic_probe.py RUN --envs 8 --step-lr 0.001

Loads each run's checkpoint (the agent as training left it), collects one batch of ``--envs`` x
the task's episode length with the exploring policy on a fresh env, and prints:

* ``E_pi[Q]`` before and after one actor step on COMA's own loss over that batch (at
  ``--step-lr``): a policy gradient that follows its critic raises it;
* how often the greedy action is the critic's best allowed action;
* how far apart the agents' action values are, slot by slot (``|Q_a(s, k) - Q_b(s, k)|`` over
  agent pairs, mean and max), beside the spread of one agent's values over its slots: a critic
  whose agents' rows match has learned a per-slot offset, not what each agent's action is worth.

The agent is changed in memory only; nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import qpd_pettingzoo as recipe  # noqa: E402
from evaluate import checkpoint_agent  # noqa: E402


def policy_probs(loss, batch) -> torch.Tensor:
    """The actor's action probabilities ``[*B, T, n, A]`` (its exploration floor included)."""
    kind, key = loss.policy_key()
    with torch.no_grad(), set_exploration_type(loss.deterministic_sampling_mode):
        out = loss.actor_network(batch.select(*loss.actor_in_keys).copy()).get(key)
    return out.softmax(-1) if kind == "logits" else out


@torch.no_grad()
def agent_gap(q: torch.Tensor) -> tuple[float, float]:
    """Mean and max of ``|Q_a(s, k) - Q_b(s, k)|`` over steps, agent pairs ``a < b`` and slots."""
    n = q.shape[-2]
    gaps = torch.stack([(q[..., a, :] - q[..., b, :]).abs()
                        for a in range(n) for b in range(a + 1, n)])
    return float(gaps.mean()), float(gaps.max())


def probe(run: Path, envs: int, step_lr: float, seed: int) -> dict:
    cfg, agent = checkpoint_agent(recipe, run, method="coma")
    env = recipe.make_env(cfg, num_envs=envs, seed=seed)
    steps = cfg.max_cycles or recipe.EPISODE_LENGTH[cfg.env]
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        batch = env.rollout(steps, agent.policy, break_when_any_done=False)
    env.close()
    loss, group = agent.loss, agent.group
    batch = batch if group in batch.keys() else agent.merge(batch)
    with torch.no_grad():
        q = loss.action_values(batch)  # [B, T, n, A]
    allowed = batch.get((group, "action_mask"), None)
    allowed = torch.ones_like(q, dtype=torch.bool) if allowed is None else allowed.bool().expand_as(q)
    before = policy_probs(loss, batch)
    agent.actor_optimizer.zero_grad(set_to_none=True)
    loss(batch).get("loss_actor").backward()
    with torch.no_grad():
        params = [p for g in agent.actor_optimizer.param_groups for p in g["params"] if p.grad is not None]
        for p in params:  # one plain gradient step (not Adam's), so its size is step_lr's alone
            p -= step_lr * p.grad
    after = policy_probs(loss, batch)
    best = torch.where(allowed, q, -torch.inf).argmax(-1)
    mean_gap, max_gap = agent_gap(q) if q.shape[-2] > 1 else (float("nan"), float("nan"))
    spread = torch.where(allowed, q, -torch.inf).amax(-1) - torch.where(allowed, q, torch.inf).amin(-1)
    return {"run": str(run), "env": cfg.env, "steps": int(batch.numel()),
            "e_pi_q_before": float((before * q).sum(-1).mean()),
            "e_pi_q_after": float((after * q).sum(-1).mean()),
            "greedy_is_critic_best": float((before.argmax(-1) == best).float().mean()),
            "agent_gap_mean": mean_gap, "agent_gap_max": max_gap,
            "slot_spread_mean": float(spread.mean())}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="qpd_pettingzoo --method coma run folders")
    p.add_argument("--envs", type=int, default=4, help="episodes collected side by side")
    p.add_argument("--step-lr", type=float, default=1e-3, help="the probe's one actor step")
    p.add_argument("--seed", type=int, default=5, help="the fresh env's seed")
    args = p.parse_args(argv)
    if args.envs < 1 or args.step_lr <= 0:
        raise SystemExit(f"error: --envs must be >= 1 and --step-lr > 0, got {args.envs}, {args.step_lr}")
    torch.manual_seed(args.seed)
    rows = [probe(run, args.envs, args.step_lr, args.seed) for run in args.runs]
    for r in rows:
        print(f"{r['run']} ({r['env']}, {r['steps']} steps): E_pi[Q] {r['e_pi_q_before']:.3f} -> "
              f"{r['e_pi_q_after']:.3f} after one actor step; greedy = critic's best "
              f"{r['greedy_is_critic_best']:.2f}; agents' values apart by {r['agent_gap_mean']:.3f} "
              f"(max {r['agent_gap_max']:.3f}) against a spread over slots of {r['slot_spread_mean']:.3f}")
    return rows


if __name__ == "__main__":
    main()
