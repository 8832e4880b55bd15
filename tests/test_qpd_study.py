"""benchmarks/qpd_study.py on smoke runs: every (task, method, seed), the table, the curves."""

from __future__ import annotations

import json

import pytest
from recipes_util import load_benchmark

study = load_benchmark("qpd_study")


def test_the_study_runs_every_task_method_and_seed_and_reports_them(tmp_path):
    out = tmp_path / "study"
    report = study.main(["--envs", "spread", "--methods", "vdn", "qpd", "--seeds", "1",
                         "--frames", "100", "--final-episodes", "3", "--out", str(out),
                         "--extra", "--preset", "smoke"])
    assert [(r["task"], r["method"], r["seed"], r["frames"]) for r in report["runs"]] == [
        ("spread", "vdn", 0, 100), ("spread", "qpd", 0, 100)]
    for run in report["runs"]:  # the final return is the fresh evaluation's, kept in the run
        saved = json.loads((out / "spread" / run["method"] / "seed0" / "evaluation.json").read_text())
        assert saved["episodes"] == 3 and run["return"] == saved["eval/return"]
        assert run["return"] < 0 and run["recipe_final_return"] < 0
    assert json.loads((out / "results.json").read_text())["runs"] == report["runs"]
    assert "| vdn |" in (out / "results.md").read_text()
    refs = report["references"]["spread"]  # the levels of policies that learn nothing
    assert set(refs) == {"standing still", "uniform random"} and all(v < 0 for v in refs.values())
    assert "| *standing still* |" in (out / "results.md").read_text()
    assert study.reference_returns("spread", 3) == report["references"]["spread"]  # reproducible
    assert (out / "spread.png").stat().st_size > 0
    # --report-only starts nothing: an unfinished method shows "-", the heading says how many ran.
    partial = study.main(["--envs", "spread", "--methods", "vdn", "qpd", "iql", "--seeds", "1",
                          "--final-episodes", "3", "--out", str(out), "--report-only"])
    assert partial["runs"] == report["runs"] and not (out / "spread" / "iql").exists()
    text = (out / "results.md").read_text()
    assert "| iql | - |" in text and "2 of 3 runs finished" in text


@pytest.mark.parametrize("argv", [["--methods", "maddpg"], ["--envs", "pong"], ["--jobs", "0"],
                                  ["--final-episodes", "0"]])
def test_bad_flags_are_refused(tmp_path, argv):
    with pytest.raises(SystemExit, match="error"):
        study.main([*argv, "--out", str(tmp_path / "study")])


def test_the_reference_policies_act_as_named():
    env = study.recipe.make_env(study.recipe.Config(env="speaker_listener"), num_envs=1)
    spec = env.full_action_spec
    still = study.SpecPolicy(spec, random=False)(env.reset())
    for group, n_actions in (("speaker", 3), ("listener", 5)):
        action = still.get((group, "action"))
        assert action.shape[-1] == n_actions and action[..., 0].all() and action.sum() == 1
    rolled = env.rollout(25, study.SpecPolicy(spec, random=True))
    moves = rolled.get(("listener", "action")).argmax(-1)
    assert moves.unique().numel() > 1 and (rolled.get(("listener", "action")).sum(-1) == 1).all()
    env.close()


def test_the_scripted_listeners_bracket_what_communication_is_worth():
    # Told the target, the listener beats parking at the centroid, which beats standing still:
    # the table's levels without and with a useful message (a wrong observation slice or move
    # index would put the scripted listeners at or below standing still).
    refs = study.reference_returns("speaker_listener", 20)
    told, centroid = refs["listener told the target"], refs["listener to the landmarks' centroid"]
    assert told > centroid + 4 and centroid > refs["standing still"] + 8
    env = study.recipe.make_env(study.recipe.Config(env="speaker_listener"), num_envs=2)
    rolled = env.rollout(5, study.ScriptedListener(env.full_action_spec, informed=True))
    assert (rolled.get(("speaker", "action")).argmax(-1) == 0).all()  # the speaker says nothing
    assert (rolled.get(("listener", "action")).sum(-1) == 1).all()  # one move, batched over envs
    env.close()
