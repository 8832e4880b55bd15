"""Speed of torchrl_hrl.attribution.integrated_gradients beside captum's IntegratedGradients.

    python benchmarks/ig_speed.py                    # 1,000 rows, 300-300 MLP, 64 steps, 7 repeats
    python benchmarks/ig_speed.py --rows 200 --repeats 3 --threads 2

Both attribute the same rows of the same float32 MLP (``--features`` inputs, two hidden layers
of 300, one output) from a zero baseline with 64 Gauss-Legendre steps, in one process, the calls
alternating so that machine load hits both alike. Ours always returns the completeness delta, so
captum is timed with ``return_convergence_delta=True`` (and, for reference, without). Prints the
median and the range of each and the ratio of the medians (captum / ours: > 1 means ours is faster).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from captum.attr import IntegratedGradients
from torch import nn

from torchrl_hrl.attribution import integrated_gradients


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1000)
    parser.add_argument("--features", type=int, default=300)
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(args.features, 300), nn.ReLU(), nn.Linear(300, 300), nn.ReLU(),
                        nn.Linear(300, 1))
    x = torch.randn(args.rows, args.features)
    captum = IntegratedGradients(net)
    calls = {
        "ours (with delta)": lambda: integrated_gradients(net, x, n_steps=args.steps),
        "captum (with delta)": lambda: captum.attribute(x, n_steps=args.steps,
                                                        return_convergence_delta=True),
        "captum (no delta)": lambda: captum.attribute(x, n_steps=args.steps),
    }
    ours, theirs = calls["ours (with delta)"](), calls["captum (with delta)"]()
    err = (ours.attributions - theirs[0]).abs().max().item()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(args.repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    print(f"{args.rows} rows x {args.features} features, MLP 300-300, {args.steps} steps, "
          f"{args.threads} thread(s), {args.repeats} repeats; max |ours - captum| = {err:.2e}")
    for name, ts in times.items():
        print(f"  {name:22s} median {statistics.median(ts):.3f} s  "
              f"(min {min(ts):.3f}, max {max(ts):.3f})")
    ratio = statistics.median(times["captum (with delta)"]) / statistics.median(
        times["ours (with delta)"])
    print(f"captum / ours (both with delta): {ratio:.2f}x")


if __name__ == "__main__":
    main()
