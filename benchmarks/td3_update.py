"""Time one TD3Loss update (HIRO's low level: 300-300 nets, batch 100), eager against torch.compile.

    python benchmarks/td3_update.py [--updates 300] [--obs 30 --goal 15 --act 8]

Both run in the same process on the same data; the compiled timing excludes compilation
(the first calls of each compiled step). Prints ms per update and the speed-up.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import TD3Loss

from torchrl_hrl.modules.networks import make_actor, make_critic
from torchrl_hrl.objectives.off_policy_updater import OffPolicyUpdater


def make_batch(n, obs, goal, act):
    flags = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict(
        observation=torch.randn(n, obs), goal=torch.randn(n, goal), action=torch.rand(n, act) * 2 - 1,
        next=TensorDict(observation=torch.randn(n, obs), goal=torch.randn(n, goal),
                        intrinsic_reward=torch.randn(n, 1), done=flags, terminated=flags, batch_size=[n]),
        batch_size=[n],
    )


def make_updater(obs, goal, act, compile):
    spec = Bounded(-1.0, 1.0, shape=(act,))
    actor = make_actor(["observation", "goal"], "action", spec, obs + goal)
    critic = make_critic(["observation", "goal", "action"], obs + goal + act)
    loss = TD3Loss(actor, critic, action_spec=spec, loss_function="smooth_l1")
    loss.set_keys(reward="intrinsic_reward")
    return OffPolicyUpdater(loss, compile=compile)


def time_updates(updater, batches, warmup):
    for b in batches[:warmup]:
        updater.step(b)
    t0 = time.perf_counter()
    for b in batches[warmup:]:
        updater.step(b)
    return (time.perf_counter() - t0) / (len(batches) - warmup) * 1e3


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--obs", type=int, default=30)
    p.add_argument("--goal", type=int, default=15)
    p.add_argument("--act", type=int, default=8)
    a = p.parse_args()
    torch.manual_seed(0)
    warmup = 20
    batches = [make_batch(a.batch, a.obs, a.goal, a.act) for _ in range(a.updates + warmup)]
    eager = time_updates(make_updater(a.obs, a.goal, a.act, False), batches, warmup)
    compiled = time_updates(make_updater(a.obs, a.goal, a.act, True), batches, warmup)
    print(f"threads={torch.get_num_threads()} batch={a.batch} 300-300 TD3 update: eager {eager:.2f} ms, "
          f"compiled {compiled:.2f} ms, speed-up x{eager / compiled:.2f}")


if __name__ == "__main__":
    main()
