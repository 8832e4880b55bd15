"""IGASIL against its baselines on predator-prey: seeds x methods at one budget.

    python benchmarks/predator_prey_study.py --seeds 3 --out runs/predator_prey_study   # igasil, iddpg
    python benchmarks/predator_prey_study.py --methods igasil iddpg maddpg --frames 150000
    python benchmarks/predator_prey_study.py --seeds 1 --frames 240 --out /tmp/pp \\
        --extra --preset smoke                                 # a tiny check of the plumbing

Every (method, seed) is one run of ``recipes/igasil_pettingzoo.py --env predator_prey`` (its
predator-prey defaults, ``--total-frames F``, then ``--extra`` flags) in ``<out>/<method>/seed<k>``,
``--jobs`` at a time in their own processes. Resumable: a run whose summary.json exists is not run
again, and a cut run (a checkpoint without a summary) continues with ``--resume``;
``--report-only`` starts nothing and reports the runs that finished.

The final evaluation is a fresh one of each run's saved policy (``recipes/evaluate.py RUN
--episodes N``, ``--final-episodes`` 100 by default, kept in the run's evaluation.json): the
recipe's own 5 evaluation episodes tell a capture in one of five episodes (0.2) from none, too
coarse to rank methods whose predators capture in 0-20 % of their episodes.

Prints and writes ``<out>/results.md`` (mean ± std over seeds of the final greedy evaluation:
the predators' mean episode return, the share of joint captures worth 11, captures per episode),
``<out>/results.json`` (every run's finals, frames and wall seconds) and ``<out>/curves.png``
(return and share-11 against frames, each method's mean over seeds in a ± one std band).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from study_util import (
    ROOT,
    add_final_episodes_flag,
    add_study_flags,
    check_final_episodes,
    check_study_flags,
    final_evaluation,
    import_recipe,
    mean_std,
    plot_mean_curves,
    run_missing,
    runs_head,
    save_figure,
)

from torchrl_hrl.plotting import _pyplot

recipe = import_recipe("igasil_pettingzoo")

#: The final evaluation's metrics the study reports, with their table headers.
KEYS = {"eval/return": "mean episode return", "eval/share_11": "share of captures worth 11",
        "eval/captures": "joint captures per episode"}


def run_folder(out: Path, method: str, seed: int) -> Path:
    return out / method / f"seed{seed}"


def command(folder: Path, method: str, seed: int, frames: int, extra: list[str]) -> list[str]:
    resume = ["--resume"] if (folder / "checkpoint.pt").exists() else []
    return [sys.executable, str(ROOT / "recipes" / "igasil_pettingzoo.py"), "--env",
            "predator_prey", "--method", method, "--seed", str(seed), "--out", str(folder),
            *extra, "--total-frames", str(frames), *resume]


def table(results: list[dict], methods: list[str]) -> str:
    lines = ["| method | seeds | " + " | ".join(KEYS.values()) + " |", "|---" * (len(KEYS) + 2) + "|"]
    for method in methods:
        rows = [r for r in results if r["method"] == method]
        cells = [mean_std([r[key] for r in rows], ".2f") if rows else "-" for key in KEYS]
        lines.append(f"| {method} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(path: Path, runs: dict[str, list[Path]]) -> None:
    fig, axes = _pyplot().subplots(1, 2, figsize=(11, 4))
    for ax, key, title in zip(axes, ("eval/return", "eval/share_11"),
                              ("predators' mean episode return", "share of captures worth 11"),
                              strict=True):
        plot_mean_curves(ax, runs, key)
        ax.set_title(f"predator-prey: {title}")
    save_figure(fig, path)


def main(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", nargs="+", default=["igasil", "iddpg"])
    add_final_episodes_flag(p)
    add_study_flags(p, seeds=3, frames=300_000, out="runs/predator_prey_study",
                    extra_example="--imitation-coef 2")
    args = p.parse_args(argv)
    bad = [m for m in args.methods if m not in recipe.METHODS]
    if bad:
        raise SystemExit(f"error: unknown methods {bad} (methods {recipe.METHODS})")
    check_study_flags(args)
    check_final_episodes(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Seed-major: a study cut short still compares the methods on the seeds it finished.
    runs = [(m, s) for s in range(args.seeds) for m in args.methods]
    done = run_missing([(run_folder(out, m, s), command(run_folder(out, m, s), m, s, args.frames,
                                                         args.extra)) for m, s in runs],
                       args.jobs, report_only=args.report_only)
    results = []
    for method, seed in runs:
        folder = run_folder(out, method, seed)
        if folder not in done:
            continue
        summary = json.loads((folder / "summary.json").read_text())
        final = final_evaluation(folder, args.final_episodes)
        results.append({"method": method, "seed": seed, **{key: final[key] for key in KEYS},
                        "frames": summary["frames"], "wall_seconds": summary["wall_seconds"]})
    text = table(results, args.methods)
    head = runs_head(f"final greedy evaluation ({args.final_episodes} episodes a run) at "
                     f"{args.frames} frames, mean ± std over seeds", len(results), len(runs))
    print(f"{head}:\n{text}")
    (out / "results.md").write_text(f"{head}\n\n{text}\n")
    report = {"runs": results, "frames": args.frames, "seeds": args.seeds, "extra": args.extra,
              "final_episodes": args.final_episodes}
    (out / "results.json").write_text(json.dumps(report, indent=1))
    plot(out / "curves.png", {m: [run_folder(out, m, s) for s in range(args.seeds)]
                              for m in args.methods})
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
