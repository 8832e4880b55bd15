"""What a QPD run's critic and agents prefer: one agent's action swapped into the critic at a time.

    python benchmarks/qpd_critic_probe.py RUN_DIR                 # a qpd_pettingzoo run folder
    python benchmarks/qpd_critic_probe.py RUN_DIR --episodes 40 --seed 1

Loads the run's checkpoint (the agent as training left it), plays ``--episodes`` exploring
episodes (its ε at that point) on a fresh env and, at every step, substitutes each of an agent's
actions into ``Q_tot`` with the other agents' actions kept. Prints, per agent group:

* how much one agent's action moves ``Q_tot`` (mean of max minus min over its actions) beside
  the mean ``|Q_tot|``: the signal the decomposition has to hand to the agents;
* how often the agents' own argmax agrees with the critic's counterfactual argmax, and the
  counts of each argmax over the actions;
* the decomposition's relative error on these episodes (Theorem 1 on the trained critic: the
  largest ``|sum_i Q_i(t) - (Q_tot(x_t) - Q_tot(x_E))|`` over the largest gap);
* the correlation of the agents' attributed targets (``QPDLoss.decompose``) with the critic's
  advantage of the taken action (its value minus the mean over the agent's actions);
* on ``spread``, how often each argmax is the move toward the agent's nearest landmark (the
  observation holds the landmarks' positions relative to the agent at 4:10; actions 1-4 are
  -x, +x, -y, +y), against 1/5 for a random choice.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import qpd_pettingzoo as recipe  # noqa: E402
from evaluate import checkpoint_agent  # noqa: E402


def load_run(run: Path, qpd_end: str | None = None):
    overrides = {} if qpd_end is None else {"qpd_end": qpd_end}
    return checkpoint_agent(recipe, run, method="qpd", **overrides)


def critic_values(loss, batch, actions: dict) -> torch.Tensor:
    """``Q_tot`` of ``batch``'s observations with ``actions`` (group -> one-hot)."""
    td = batch.select(*((g, "observation") for g in actions))
    for g, a in actions.items():
        td.set((g, "action"), a.to(td.get((g, "observation")).dtype))
    with loss.critic_network_params.to_module(loss.critic_network):
        return loss.critic_network(td).get(loss.tensor_keys.global_value).squeeze(-1)


def nearest_landmark_move(observation: torch.Tensor) -> torch.Tensor:
    """spread: the move (1-4) along the larger axis toward the agent's nearest landmark."""
    landmarks = observation[..., 4:10].unflatten(-1, (3, 2))
    nearest = landmarks.norm(dim=-1).argmin(-1)
    rel = torch.gather(landmarks, -2, nearest[..., None, None].expand(*nearest.shape, 1, 2))[..., 0, :]
    along_x = rel[..., 0].abs() > rel[..., 1].abs()
    return torch.where(along_x, torch.where(rel[..., 0] > 0, 2, 1), torch.where(rel[..., 1] > 0, 4, 3))


def corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1])


@torch.no_grad()
def probe(run: Path, episodes: int, seed: int, qpd_end: str | None = None) -> dict:
    cfg, agent = load_run(run, qpd_end)
    torch.manual_seed(seed)
    env = recipe.make_env(cfg, agent, num_envs=1, seed=cfg.seed + 20_000 + seed)
    with set_exploration_type(ExplorationType.RANDOM):
        batch = torch.stack([env.rollout(100_000, agent.policy, break_when_any_done=True)
                             for _ in range(episodes)])
    batch.set(("collector", "mask"), torch.ones(batch.batch_size, dtype=torch.bool))
    loss = agent.loss
    taken = {g: batch.get((g, "action")) for g in agent.groups}
    q_tot = critic_values(loss, batch, taken)
    credit = loss.decompose(batch)
    with agent.loss.agent_network_params.to_module(agent.loss.agent_network):
        values = agent.loss.agent_network(batch.clone(False))
    gap = credit.get("q_tot") - credit.get("q_tot_end")
    credit_sum = sum(credit.get((g, "attributed_value")).sum(-1) for g in agent.groups)
    out = {"run": str(run), "episodes": episodes, "qpd_end": cfg.qpd_end,
           "mean_abs_q_tot": float(q_tot.abs().mean()),
           # Theorem 1 on this run's own critic: the agents' credits against what they must sum to.
           "decomposition_error": float((credit_sum - gap).abs().max() / gap.abs().max()),
           "largest_abs_gap": float(gap.abs().max())}
    for g in agent.groups:
        n_agents, n_actions = taken[g].shape[-2:]
        swapped = torch.zeros(*batch.batch_size, n_agents, n_actions)
        for i in range(n_agents):
            for a in range(n_actions):
                actions = {**taken, g: taken[g].clone()}
                actions[g][..., i, :] = 0
                actions[g][..., i, a] = 1
                swapped[..., i, a] = critic_values(loss, batch, actions)
        mine = values.get((g, "action_value"))
        advantage = (swapped * taken[g]).sum(-1) - swapped.mean(-1)
        row = {
            "action_effect_on_q_tot": float((swapped.amax(-1) - swapped.amin(-1)).mean()),
            "agents_agree_with_critic": float((mine.argmax(-1) == swapped.argmax(-1)).float().mean()),
            "agents_argmax_counts": torch.bincount(mine.argmax(-1).flatten(), minlength=n_actions).tolist(),
            "critic_argmax_counts": torch.bincount(swapped.argmax(-1).flatten(), minlength=n_actions).tolist(),
            "corr_target_vs_critic_advantage": corr(credit.get((g, "attributed_value")), advantage),
        }
        if cfg.env == "spread":
            move = nearest_landmark_move(batch.get((g, "observation")))
            row["agents_move_to_nearest_landmark"] = float((mine.argmax(-1) == move).float().mean())
            row["critic_moves_to_nearest_landmark"] = float((swapped.argmax(-1) == move).float().mean())
        out[g] = row
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a qpd_pettingzoo run folder (method qpd)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--qpd-end", choices=["anchored", "origin", "last_step"], default=None,
                   help="the path end to decompose with (default: the run's; runs made before "
                        "--qpd-end existed ended their paths at the last step)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"error: --episodes must be >= 1, got {args.episodes}")
    result = probe(args.run, args.episodes, args.seed, args.qpd_end)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
