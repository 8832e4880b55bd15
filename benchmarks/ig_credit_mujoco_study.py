"""PPO on the delayed reward against PPO on the IG credit reward, delayed MuJoCo, over seeds.

    python benchmarks/ig_credit_mujoco_study.py --jobs 2      # HalfCheetah, 3 seeds, 1M frames
    python benchmarks/ig_credit_mujoco_study.py --envs hopper --seeds 5
    python benchmarks/ig_credit_mujoco_study.py --seeds 1 --frames 200 --out /tmp/igm \\
        --extra --preset smoke                          # a tiny check of the plumbing

Every (env, method, seed) is one run of ``recipes/ig_credit.py --preset paper`` (DelayedReward
k = 20, 4 envs, one whole 1,000-step episode per env and batch; ``--total-frames F``, then
``--extra`` flags) in ``<out>/<env>/<method>/seed<k>``, seed-major, ``--jobs`` at a time.
Resumable: a run with a summary.json is kept, a cut run continues from its checkpoint with
``--resume``, one cut before its first checkpoint starts over; ``--report-only`` starts nothing
and reports the runs that finished.

Prints and writes ``<out>/results.md``: per env and method the final deterministic evaluation
return (undelayed) of every seed, mean ± std, wall seconds per run, and the ratio of the means
IG credit / PPO (the source's target: >= 1.5 on HalfCheetah at 1M frames); ``<out>/results.json``;
``<out>/<env>.png``: each method's mean evaluation curve over seeds in a ± one std band.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from study_util import (
    ROOT,
    add_study_flags,
    check_study_flags,
    import_recipe,
    mean_std,
    plot_mean_curves,
    run_missing,
    runs_head,
    save_figure,
)

from torchrl_hrl.plotting import _pyplot

recipe = import_recipe("ig_credit")

METHODS = ("ppo", "ig_credit")


def run_folder(out: Path, env: str, method: str, seed: int) -> Path:
    return out / env / method / f"seed{seed}"


def command(folder: Path, env: str, method: str, seed: int, frames: int,
            extra: list[str]) -> list[str]:
    resume = ["--resume"] if (folder / "checkpoint.pt").exists() else []
    return [sys.executable, str(ROOT / "recipes" / "ig_credit.py"), "--preset", "paper", "--env", env,
            "--method", method, "--seed", str(seed), "--out", str(folder), *extra,
            "--total-frames", str(frames), *resume]


def table(results: list[dict], envs: list[str], methods: list[str]) -> str:
    lines = ["| task | method | seeds | final eval return per seed | mean ± std | wall s / run |",
             "|---|---|---|---|---|---|"]
    for env in envs:
        means = {}
        for method in methods:
            rows = [r for r in results if r["env"] == env and r["method"] == method]
            if not rows:
                continue
            finals = [r["return"] for r in rows]
            means[method] = statistics.mean(finals)
            lines.append(f"| delayed {env} | {method} | {len(rows)} | "
                         f"{' / '.join(f'{x:,.1f}' for x in finals)} | {mean_std(finals, ',.1f')} | "
                         f"{statistics.mean(r['wall_seconds'] for r in rows):,.0f} |")
        if "ppo" in means and "ig_credit" in means:
            ratio = (f"{means['ig_credit'] / means['ppo']:.2f}" if means["ppo"] > 0
                     else "n/a (PPO's mean is not positive)")
            lines.append(f"| delayed {env} | IG credit / PPO (ratio of means) | | | **{ratio}** | |")
    return "\n".join(lines)


def main(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["halfcheetah"])
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    add_study_flags(p, seeds=3, frames=1_000_000, out="runs/ig_credit_mujoco_study",
                    extra_example="--return-scale 50")
    args = p.parse_args(argv)
    bad = [e for e in args.envs if e not in recipe.MUJOCO] + [m for m in args.methods
                                                              if m not in METHODS]
    if bad:
        raise SystemExit(f"error: unknown envs/methods {bad} (envs {list(recipe.MUJOCO)}, "
                         f"methods {list(METHODS)})")
    check_study_flags(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(e, m, s) for s in range(args.seeds) for e in args.envs for m in args.methods]
    done = run_missing([(run_folder(out, e, m, s), command(run_folder(out, e, m, s), e, m, s,
                                                            args.frames, args.extra))
                        for e, m, s in runs], args.jobs, report_only=args.report_only)
    results = []
    for env, method, seed in runs:
        if run_folder(out, env, method, seed) not in done:
            continue
        summary = json.loads((run_folder(out, env, method, seed) / "summary.json").read_text())
        results.append({"env": env, "method": method, "seed": seed,
                        "return": summary["eval/return"], "frames": summary["frames"],
                        "wall_seconds": summary["wall_seconds"]})
    text = table(results, args.envs, args.methods)
    head = runs_head(f"final deterministic evaluation return at {args.frames:,} frames",
                     len(results), len(runs))
    print(f"{head}:\n{text}")
    (out / "results.md").write_text(f"{head}\n\n{text}\n")
    report = {"runs": results, "frames": args.frames, "seeds": args.seeds, "extra": args.extra}
    (out / "results.json").write_text(json.dumps(report, indent=1))
    for env in args.envs:
        fig, ax = _pyplot().subplots(figsize=(6, 4))
        plot_mean_curves(ax, {m: [run_folder(out, env, m, s) for s in range(args.seeds)]
                              for m in args.methods}, "eval/return")
        ax.set_title(f"delayed {env}: PPO on the delayed vs the IG credit reward")
        save_figure(fig, out / f"{env}.png")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
