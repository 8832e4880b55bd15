"""QPD, COMA, QMIX, VDN and IQL on the cooperative tasks: seeds x methods x tasks at one budget.

    python benchmarks/qpd_study.py --envs spread speaker_listener --seeds 3 --frames 150000 \\
        --out runs/qpd_study
    python benchmarks/qpd_study.py --envs spread --methods qmix vdn --seeds 3 --frames 2000 \\
        --out /tmp/qpd_tiny --extra --preset smoke             # a tiny check of the plumbing
    python benchmarks/qpd_study.py --out runs/qpd_study --report-only   # the table so far

Every (task, method, seed) is one run of ``recipes/qpd_pettingzoo.py`` (its default preset,
``--total-frames F``, then ``--extra`` flags) in ``<out>/<task>/<method>/seed<k>``, ``--jobs`` at
a time in their own processes. The study is resumable: a run whose summary.json exists is not
run again, and a cut run (a checkpoint without a summary) continues with ``--resume``.
``--report-only`` starts nothing and reports the runs that finished (safe while another process
runs the rest).

The final return of a run is a fresh evaluation of its saved policy on ``--final-episodes`` (100)
greedy episodes (``recipes/evaluate.py RUN --episodes N``, kept in the run's evaluation.json): the
recipe's own last evaluation reads 10, which on speaker-listener differ from 100 by up to 5 (−14.4
against −19.5 for one QMIX run).

Prints and writes ``<out>/results.md`` (mean ± std over seeds of the final return per method and
task, and every seed's, under the returns of policies that learn nothing: uniform random
actions, and on the mpe2 tasks every agent standing still (on spread standing still beats
random); on speaker-listener also two scripted listeners, one that ignores the message and
parks at the landmarks' centroid and one told the target, the levels without and with
communication), ``<out>/results.json`` (every run's final return, its recipe's own last
``eval/return``, frames, wall seconds) and ``<out>/<task>.png`` (each method's mean evaluation
curve over seeds, a band of ± one std).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import torch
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

recipe = import_recipe("qpd_pettingzoo")

KEY = "eval/return"

#: The tasks whose action 0 is mpe2's no_action (for the speaker, a message, which moves nothing).
STANDING_STILL = ("spread", "speaker_listener")


class SpecPolicy:
    """Acts from the env's action spec alone: uniform random one-hot actions, or every agent's
    action 0 (standing still on the mpe2 tasks): the levels a policy that learned nothing makes."""

    def __init__(self, action_spec, *, random: bool):
        self.spec, self.random = action_spec, random
        self.first = action_spec.zero()
        for key in self.first.keys(True, True):
            self.first.get(key)[..., 0] = 1

    def __call__(self, tensordict):
        return tensordict.update(self.spec.rand() if self.random else self.first)


class ScriptedListener:
    """Speaker-listener without learning: the speaker sends message 0, the listener steers to a
    point with mpe2's discrete moves (1/2: -x/+x, 3/4: -y/+y, 0: none), damping its velocity.

    ``informed=False`` steers to the centroid of the three landmarks, the place nearest them on
    average: what a listener can do when the message says nothing. ``informed=True`` steers to
    the target landmark (read from the speaker's observation, the target's colour): what a
    speaker that names every target allows."""

    #: The listener's observation: its velocity, then the three landmarks' positions relative to
    #: it (mpe2's simple_speaker_listener), then the message.
    VELOCITY, LANDMARKS = slice(0, 2), slice(2, 8)
    DAMPING, TOLERANCE = 0.3, 0.05

    def __init__(self, action_spec, *, informed: bool):
        self.spec, self.informed = action_spec, informed

    def __call__(self, tensordict):
        listener = tensordict.get(("listener", "observation"))[..., 0, :]
        landmarks = listener[..., self.LANDMARKS].unflatten(-1, (3, 2))
        if self.informed:
            target = tensordict.get(("speaker", "observation"))[..., 0, :].argmax(-1)
            point = landmarks.gather(-2, target[..., None, None].expand(*target.shape, 1, 2))[..., 0, :]
        else:
            point = landmarks.mean(-2)
        offset = point - self.DAMPING * listener[..., self.VELOCITY]
        axis = offset.abs().argmax(-1)
        positive = offset.gather(-1, axis[..., None])[..., 0] > 0
        move = torch.where(offset.abs().amax(-1) < self.TOLERANCE, 0, 1 + 2 * axis + positive.long())
        actions = self.spec.zero()
        actions.get(("speaker", "action"))[..., 0, 0] = 1
        actions.get(("listener", "action"))[..., 0, :].scatter_(-1, move[..., None], 1)
        return tensordict.update(actions)


def reference_returns(task: str, episodes: int) -> dict[str, float]:
    """Mean team return of the reference policies on the evaluation env of seed 0 (the recipe's
    own evaluation episodes); the random actions from a fixed seed, the caller's RNG untouched."""
    cfg = recipe.Config(env=task, eval_episodes=episodes)
    probe = recipe.make_env(cfg, num_envs=1)
    spec = probe.full_action_spec
    probe.close()
    policies = {"standing still": SpecPolicy(spec, random=False)} if task in STANDING_STILL else {}
    policies["uniform random"] = SpecPolicy(spec, random=True)
    if task == "speaker_listener":
        policies["listener to the landmarks' centroid"] = ScriptedListener(spec, informed=False)
        policies["listener told the target"] = ScriptedListener(spec, informed=True)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return {name: recipe.evaluate(SimpleNamespace(policy=policy), cfg)[KEY]
                for name, policy in policies.items()}


def run_folder(out: Path, task: str, method: str, seed: int) -> Path:
    return out / task / method / f"seed{seed}"


def command(folder: Path, task: str, method: str, seed: int, frames: int,
            extra: list[str]) -> list[str]:
    resume = ["--resume"] if (folder / "checkpoint.pt").exists() else []
    return [sys.executable, str(ROOT / "recipes" / "qpd_pettingzoo.py"), "--env", task,
            "--method", method, "--seed", str(seed), "--out", str(folder), *extra,
            "--total-frames", str(frames), *resume]


def plot_task(path: Path, task: str, runs: dict[str, list[Path]]) -> None:
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    plot_mean_curves(ax, runs, KEY)
    ax.set_title(f"{task}: greedy team return")
    save_figure(fig, path)


def table(results: list[dict], tasks: list[str], methods: list[str],
          references: dict[str, dict[str, float]]) -> str:
    """Mean ± std over seeds per method and task, each seed's return beside it; then the
    reference policies' returns."""
    lines = ["| method | " + " | ".join(tasks) + " |", "|---" * (len(tasks) + 1) + "|"]
    for method in methods:
        cells = []
        for task in tasks:
            finals = [r["return"] for r in results if r["task"] == task and r["method"] == method]
            seeds = ", ".join(f"{x:.1f}" for x in finals)
            cells.append(f"{mean_std(finals, '.2f')} ({seeds})" if finals else "-")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    names = dict.fromkeys(name for task in tasks for name in references[task])
    for name in names:
        cells = [f"{references[t][name]:.2f}" if name in references[t] else "-" for t in tasks]
        lines.append(f"| *{name}* | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str]) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["spread", "speaker_listener"])
    p.add_argument("--methods", nargs="+", default=list(recipe.METHODS))
    add_final_episodes_flag(p)
    add_study_flags(p, seeds=3, frames=150_000, out="runs/qpd_study",
                    extra_example="--num-envs 8")
    args = p.parse_args(argv)
    bad = [t for t in args.envs if t not in recipe.TASKS]
    bad += [m for m in args.methods if m not in recipe.METHODS]
    if bad:
        raise SystemExit(f"error: unknown tasks/methods {bad} (tasks {recipe.TASKS}, methods "
                         f"{recipe.METHODS})")
    check_study_flags(args)
    check_final_episodes(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(t, m, s) for t in args.envs for m in args.methods for s in range(args.seeds)]
    done = run_missing([(run_folder(out, t, m, s), command(run_folder(out, t, m, s), t, m, s,
                                                            args.frames, args.extra))
                        for t, m, s in runs], args.jobs, report_only=args.report_only)
    results = []
    for task, method, seed in runs:
        folder = run_folder(out, task, method, seed)
        if folder not in done:
            continue
        summary = json.loads((folder / "summary.json").read_text())
        results.append({"task": task, "method": method, "seed": seed,
                        "return": final_evaluation(folder, args.final_episodes)[KEY],
                        "recipe_final_return": summary[KEY], "frames": summary["frames"],
                        "wall_seconds": summary["wall_seconds"]})
    references = {t: reference_returns(t, args.final_episodes) for t in args.envs}
    text = table(results, args.envs, args.methods, references)
    head = runs_head(f"final greedy team return ({args.final_episodes} episodes a run) at "
                     f"{args.frames} frames, mean ± std over seeds (each seed's in brackets)",
                     len(results), len(runs))
    print(f"{head}:\n{text}")
    (out / "results.md").write_text(f"{head}\n\n{text}\n")
    report = {"runs": results, "frames": args.frames, "seeds": args.seeds, "extra": args.extra,
              "final_episodes": args.final_episodes, "references": references}
    (out / "results.json").write_text(json.dumps(report, indent=1))
    for task in args.envs:
        plot_task(out / f"{task}.png", task, {m: [run_folder(out, task, m, s)
                                                 for s in range(args.seeds)]
                                             for m in args.methods})
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
