"""HIRO's training loop beside a single-level TD3 made of TorchRL parts: frames/s, eager and compiled.

    python benchmarks/hiro_vs_td3.py                       # AntMaze, both modes, 2,000 timed frames each
    python benchmarks/hiro_vs_td3.py --modes eager --frames 500 --warmup-frames 200
    python benchmarks/hiro_vs_td3.py --extra --correction-dtype bfloat16   # HIRO with a recipe flag
    python benchmarks/hiro_vs_td3.py --device cuda         # networks and buffers on a GPU, envs on the CPU

The baseline is what a user would write on top of TorchRL for one level: the same env
(``torchrl_hrl/<env>-v0`` through the recipe's env builder, no HIRO transforms; the policy reads
the observation and the target), HIRO's low-level sizes (300-300 actor and twin critics, batch
100), TorchRL's ``TD3Loss``, ``SoftUpdate``, ``AdditiveGaussianModule``, a ``Collector`` of 100
frames per batch into a ``TensorDictReplayBuffer`` over a ``LazyTensorStorage``, and 100 updates
after each batch (one per frame). Its update is written as TorchRL's sota TD3 script writes it
(critic loss, backward, step; every second update the actor loss, backward, step and the target
update); ``compiled`` wraps that whole update in ``torch.compile`` and has the collector
compile the policy (``compile_policy``), as the script's ``compile.compile=True`` does.

The HIRO side is ``recipes/hiro_ant.py``'s own loop (``torchrl_hrl.training.train`` with the
recipe's step: both levels' updates and the off-policy goal correction), eager or ``--compile``
(the updates, the correction's scoring forward and the collector's policy).

Each measurement runs ``--warmup-frames`` untimed first (compilation happens there), then
``--frames`` timed. Prints frames/s of each and the ratio HIRO / TD3 per mode (the target is
>= 0.7 against the compiled baseline).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_hrl.modules.networks import make_actor, make_critic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hiro_throughput import load_recipe, recipe_loop_fps  # noqa: E402

MODES = ("eager", "compiled")
BATCH = 100
FRAMES_PER_BATCH = 100


class TD3Baseline:
    """A single-level TD3 on the recipe's base env, from TorchRL parts (see the module docstring)."""

    def __init__(self, recipe, cfg, *, compiled: bool):
        self.device = torch.device(cfg.device)
        self.env_fn = recipe.base_env_factory(cfg)
        env = self.env_fn()
        spec = env.action_spec
        keys = ["observation", "target"]
        features = sum(env.observation_spec[k].shape[-1] for k in keys)
        spec = spec.to(self.device)
        self.actor = make_actor(keys, "action", spec, features, num_cells=(300, 300)).to(self.device)
        critic = make_critic([*keys, "action"], features + spec.shape[-1],
                             num_cells=(300, 300)).to(self.device)
        env.close()
        self.loss = TD3Loss(self.actor, critic, action_spec=spec)
        self.loss.make_value_estimator(gamma=0.99)
        self.target = SoftUpdate(self.loss, tau=0.005)
        self.actor_optim = torch.optim.Adam(self.loss.actor_network_params.values(True, True), lr=1e-4)
        self.critic_optim = torch.optim.Adam(self.loss.qvalue_network_params.values(True, True), lr=1e-3)
        self.policy = TensorDictSequential(self.actor, AdditiveGaussianModule(
            spec, sigma_init=1.0, sigma_end=1.0, device=self.device))
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(200_000, device=self.device),
                                             batch_size=BATCH)
        self.updates = 0
        self.compiled = compiled
        self._update = torch.compile(self.update) if compiled else self.update

    def update(self, batch, update_actor: bool):
        critic_loss, _ = self.loss.value_loss(batch)
        critic_loss.backward()
        self.critic_optim.step()
        self.critic_optim.zero_grad(set_to_none=True)
        if update_actor:
            actor_loss, _ = self.loss.actor_loss(batch)
            actor_loss.backward()
            self.actor_optim.step()
            self.actor_optim.zero_grad(set_to_none=True)
            self.target.step()
        return critic_loss.detach()

    def run(self, frames: int) -> float:
        """Collect ``frames`` with one update per frame; frames/s."""
        collector = Collector(self.env_fn, self.policy, frames_per_batch=FRAMES_PER_BATCH,
                              total_frames=frames, auto_register_policy_transforms=False,
                              policy_device=self.device, env_device="cpu",
                              storing_device=self.device,
                              compile_policy={"warmup": 1} if self.compiled else None)
        t0 = time.perf_counter()
        for batch in collector:
            self.buffer.extend(batch.reshape(-1))
            for _ in range(batch.numel()):
                self._update(self.buffer.sample(), self.updates % 2 == 0)
                self.updates += 1
        elapsed = time.perf_counter() - t0
        collector.shutdown()
        return frames / elapsed


def measure(env: str, mode: str, frames: int, warmup: int,
            extra: tuple[str, ...] = (), device: str = "cpu") -> dict[str, float]:
    recipe = load_recipe("hiro_ant")
    compiled = mode == "compiled"
    torch.manual_seed(0)
    td3 = TD3Baseline(recipe, recipe.parse_config(["--env", env, "--device", device]),
                      compiled=compiled)
    td3.run(max(warmup, FRAMES_PER_BATCH))  # fills the buffer past a batch and compiles
    td3_fps = td3.run(frames)
    cfg = recipe.parse_config(["--env", env, "--device", device,
                               *(["--compile"] if compiled else []), *extra])
    torch.manual_seed(0)
    agent = recipe.build_agent(cfg, recipe.task(cfg), device=cfg.device)
    with tempfile.TemporaryDirectory() as tmp:
        env_fn = recipe.env_factory(cfg, agent)
        warm = env_fn()
        with torch.no_grad():  # real frames in both buffers before the first update
            agent.extend(warm.rollout(2_000, agent.policy, break_when_any_done=False,
                                      auto_cast_to_device=True))
        warm.close()
        recipe_loop_fps(recipe, cfg, agent, max(warmup, FRAMES_PER_BATCH), Path(tmp) / "warmup")
        hiro_fps = recipe_loop_fps(recipe, cfg, agent, frames, Path(tmp) / "timed")
    return {"td3": td3_fps, "hiro": hiro_fps, "ratio": hiro_fps / td3_fps}


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="AntMaze")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    p.add_argument("--frames", type=int, default=2_000, help="timed frames of each loop")
    p.add_argument("--warmup-frames", type=int, default=500, help="untimed frames of each loop first")
    p.add_argument("--device", default="cpu",
                   help="both sides' networks and replay buffers (the envs step on the CPU)")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags for the HIRO side (recipes/hiro_ant.py), e.g. --extra --c 5")
    a = p.parse_args(argv)
    if a.frames < FRAMES_PER_BATCH or a.frames % FRAMES_PER_BATCH:
        raise SystemExit(f"error: --frames must be a positive multiple of {FRAMES_PER_BATCH}, got {a.frames}")
    results = {mode: measure(a.env, mode, a.frames, a.warmup_frames, tuple(a.extra), a.device)
               for mode in a.modes}
    print(f"env {a.env}, device {a.device}, torch {torch.__version__}, torch threads {torch.get_num_threads()}, "
          f"{a.frames} timed frames after {a.warmup_frames}, HIRO flags {a.extra}")
    print("| mode | TorchRL TD3, frames/s | HIRO loop, frames/s | HIRO / TD3 |")
    print("|---|---|---|---|")
    for mode, r in results.items():
        print(f"| {mode} | {r['td3']:.1f} | {r['hiro']:.1f} | {r['ratio']:.2f} |")
    if "compiled" in results and "eager" in results:
        print(f"HIRO eager / TD3 compiled: {results['eager']['hiro'] / results['compiled']['td3']:.2f}")
    return results


if __name__ == "__main__":
    main()
