"""The GASIL study: PPO against PPO + GASIL on delayed HalfCheetah and Hopper, over seeds.

    python benchmarks/gasil_study.py --jobs 2                      # run what is missing, then report
    python benchmarks/gasil_study.py --report-only                 # table and plots of what is done
    python benchmarks/gasil_study.py --envs hopper --seeds 0 1 2 -- --total-frames 200000

Runs recipes/gasil_mujoco.py (``--preset paper``: 1M frames; flags after ``--`` are added) for
every (env, method, seed) whose summary.json is not yet in --out, ``--jobs`` at a time, one
thread each. A run stopped part-way (the process killed, the
session over) is continued from its checkpoint.pt with ``--resume`` the next time; one stopped
before its first checkpoint holds nothing to resume and starts over. Then prints a
markdown table (final deterministic evaluation, mean +- std over the finished seeds, the ratio
GASIL / PPO) and writes docs/img/gasil_study_<env>.png (evaluation return vs frames).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from study_util import clear_unresumable, mean_std, metric_curve, run_commands, save_figure

ROOT = Path(__file__).resolve().parent.parent
STUDY_FLAGS = ["--preset", "paper"]
COLORS = {"ppo": "tab:blue", "gasil": "tab:orange", "gail": "tab:green"}


def run_path(out: Path, env: str, method: str, seed: int) -> Path:
    return out / f"{env}_{method}_s{seed}"


def command(path: Path, env: str, method: str, seed: int, extra: list[str]) -> list[str]:
    cmd = [sys.executable, str(ROOT / "recipes" / "gasil_mujoco.py"), *STUDY_FLAGS, "--env", env,
           "--method", method, "--seed", str(seed), "--out", str(path), *extra]
    return cmd + (["--resume"] if (path / "checkpoint.pt").exists() else [])


def report(out: Path, envs: list[str], methods: list[str], seeds: list[int], plot_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    print("| task | method | seeds done | final eval return per seed | mean ± std | frames | wall s / run |")
    print("|---|---|---|---|---|---|---|")
    for env in envs:
        means = {}
        fig, ax = plt.subplots(figsize=(6, 4))
        for method in methods:
            done = [s for s in seeds if (run_path(out, env, method, s) / "summary.json").exists()]
            sums = [json.loads((run_path(out, env, method, s) / "summary.json").read_text()) for s in done]
            if sums:
                finals = [s["eval/return"] for s in sums]
                means[method] = statistics.mean(finals)
                print(f"| delayed {env} | {method} | {', '.join(map(str, done))} | "
                      f"{' / '.join(f'{x:,.1f}' for x in finals)} | {mean_std(finals, ',.1f')} | {sums[0]['frames']:,} | "
                      f"{statistics.mean(s['wall_seconds'] for s in sums):,.0f} |")
            curves = [metric_curve(run_path(out, env, method, s), "eval/return") for s in seeds
                      if (run_path(out, env, method, s) / "metrics.csv").exists()]
            for i, (x, y) in enumerate(curves):
                ax.plot(x, y, color=COLORS.get(method), alpha=0.8 if len(curves) == 1 else 0.3, lw=1,
                        label=f"{method.upper()} ({len(curves)} seed{'s' * (len(curves) > 1)})" if i == 0 else None)
            if len(curves) > 1:
                n = min(len(c[0]) for c in curves)
                ax.plot(curves[0][0][:n], [statistics.mean(c[1][i] for c in curves) for i in range(n)],
                        color=COLORS.get(method), lw=2)
        if "ppo" in means and "gasil" in means and means["ppo"] > 0:
            print(f"| delayed {env} | GASIL / PPO (ratio of means) | | | **{means['gasil'] / means['ppo']:.2f}** | | |")
        ax.set_xlabel("frames")
        ax.set_ylabel("evaluation return (undelayed, deterministic)")
        ax.set_title(f"delayed {env}: per seed (thin) and mean (thick)")
        ax.grid(alpha=0.3)
        ax.legend()
        save_figure(fig, plot_dir / f"gasil_study_{env}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["halfcheetah", "hopper"])
    parser.add_argument("--methods", nargs="+", default=["ppo", "gasil"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (one thread each)")
    parser.add_argument("--out", type=Path, default=Path("runs/gasil_study"))
    parser.add_argument("--plot-dir", type=Path, default=ROOT / "docs" / "img")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help="after --: flags passed on to the recipe")
    args = parser.parse_args()
    extra = args.extra[1:] if args.extra[:1] == ["--"] else args.extra
    if not args.report_only:
        # seed-major order, so that a study cut short has whole seeds of every (env, method)
        runs = [(e, m, s) for s in args.seeds for e in args.envs for m in args.methods
                if not (run_path(args.out, e, m, s) / "summary.json").exists()]
        for e, m, s in runs:
            clear_unresumable(run_path(args.out, e, m, s))
        todo = [(run_path(args.out, e, m, s).with_suffix(".log"),
                 command(run_path(args.out, e, m, s), e, m, s, extra)) for e, m, s in runs]
        run_commands(todo, args.jobs)
    report(args.out, args.envs, args.methods, args.seeds, args.plot_dir)


if __name__ == "__main__":
    main()
