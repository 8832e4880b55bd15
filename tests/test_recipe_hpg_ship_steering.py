"""recipes/hpg_ship_steering.py: smoke, same-seed determinism, resume after Ctrl-C, bad input."""

from __future__ import annotations

import os
import signal

import pytest
from recipes_util import load_recipe, rows, run_smoke, same_seed_runs, tiny_config, without_time

recipe = load_recipe("hpg_ship_steering")
tiny = tiny_config(recipe, total_frames=60, window=30, eval_every=60, checkpoint_every=30,
                   eval_episodes=20, flat_max_steps=200, low_max_steps=60, low_batch=20,
                   max_calls=4)


def train_rows(path):
    return [{k: v for k, v in r.items() if k.startswith("train/")} for r in rows(path)]


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it: both learners on both tasks."""
    out = tmp_path / "smoke"
    summary = run_smoke("hpg_ship_steering", out, "policy.pt", "learning_curve_gate.png",
                            "learning_curve_region.png")
    assert summary["frames"] == 4 * 200 and summary["device"] == "cpu"
    for run in ("gate/flat", "gate/hierarchical", "region/flat", "region/hierarchical"):
        assert 0.0 <= summary[f"{run}/eval_success"] <= 1.0
        assert summary[f"{run}/episodes"] == 200 and summary[f"{run}/wall_seconds"] > 0
    assert summary["wall_seconds"] > 0
    metrics = rows(out / "metrics.csv")
    assert len(metrics) == 4 * 2  # a row per round of 100 episodes
    assert {
        "train/gate/hierarchical/success",
        "train/region/flat/episodes",
        "eval/gate/flat/success",
        "time/wall_seconds",
    } <= set(metrics[0])
    assert [float(r["frames"]) for r in metrics] == [100.0 * (i + 1) for i in range(8)]


def test_same_seed_same_metrics(tmp_path):
    a, b = same_seed_runs(recipe, tiny, tmp_path, tasks=("gate",))
    assert a["gate/hierarchical/eval_success"] == b["gate/hierarchical/eval_success"]
    recipe.main(tiny(tmp_path / "c", tasks=("gate",), seed=1))
    assert without_time(rows(tmp_path / "c" / "metrics.csv")) != without_time(
        rows(tmp_path / "a" / "metrics.csv")
    )


def test_resume_extends_the_last_run(tmp_path):
    full = recipe.main(tiny(tmp_path / "full", tasks=("region",), learners=("hierarchical",)))
    out = tmp_path / "run"
    recipe.main(tiny(out, tasks=("region",), learners=("hierarchical",), total_frames=30))
    resumed = recipe.main(tiny(out, tasks=("region",), learners=("hierarchical",), resume=True))
    assert train_rows(out / "metrics.csv") == train_rows(tmp_path / "full" / "metrics.csv")
    assert resumed["frames"] == 60 and resumed["region/hierarchical/episodes"] == 60
    assert resumed["region/hierarchical/eval_success"] == full["region/hierarchical/eval_success"]


def test_ctrl_c_then_resume_continues_the_same_run(tmp_path, monkeypatch):
    """Stopped by SIGINT in the second run (after its first round): the checkpoint holds the first
    run's results and the second's learner; --resume ends with the uninterrupted run's rows, none
    twice."""
    cfg = dict(tasks=("gate", "region"), learners=("flat",))
    recipe.main(tiny(tmp_path / "full", **cfg))
    rounds, played = recipe.rounds, []

    def interrupted(count, window):
        for batch in rounds(count, window):
            played.append(window)
            if len(played) == 3:
                os.kill(os.getpid(), signal.SIGINT)
            yield batch

    monkeypatch.setattr(recipe, "rounds", interrupted)
    out = tmp_path / "run"
    with pytest.raises(SystemExit):
        recipe.main(tiny(out, **cfg))
    assert [float(r["frames"]) for r in rows(out / "metrics.csv")] == [30.0, 60.0, 90.0]
    monkeypatch.setattr(recipe, "rounds", rounds)
    resumed = recipe.main(tiny(out, **cfg, resume=True))
    assert train_rows(out / "metrics.csv") == train_rows(tmp_path / "full" / "metrics.csv")
    assert (
        resumed["frames"] == 120
        and resumed["gate/flat/episodes"] == resumed["region/flat/episodes"] == 60
    )


@pytest.mark.parametrize(("args", "message"), [
    (["--preset", "huge"], "--preset must be one of"),
    (["--preset", "smoke", "--total-frames", "150", "--window", "100"], "multiple of --window"),
    (["--window", "0"], "--window must be >= 1"),
    (["--device", "tpu9"], "--device"),
])
def test_bad_flags_are_refused(args, message):
    with pytest.raises(SystemExit, match=message):
        recipe.parse_config(args)


def test_resume_without_checkpoint_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_presets_default_vs_paper():
    """The default's deviations 6-8 (docs/hpg_ship_steering.md); --preset paper: the thesis's."""
    default, paper = recipe.parse_config([]), recipe.parse_config(["--preset", "paper"])
    assert (default.low_lr, default.top_tilings, default.low_learn_std, default.epsilon_final) == (
        3.0,
        8,
        False,
        0.0,
    )
    assert (paper.low_lr, paper.top_tilings, paper.low_learn_std, paper.epsilon_final) == (
        1.0,
        1,
        True,
        0.2,
    )
    assert default.q_lr == paper.q_lr == 0.5  # not given in the thesis
    assert default.learn_std and paper.learn_std  # the flat learner learns sigma in both
    assert (paper.epsilon, paper.max_calls, paper.low_batch, paper.low_tilings) == (0.2, 10, 500, 3)
    assert default.device == "cpu" and default.total_frames == 20_000


def test_epsilon_is_annealed_linearly_and_logged(tmp_path):
    cfg = recipe.parse_config(
        ["--epsilon", "0.2", "--epsilon-final", "0.05", "--epsilon-decay-episodes", "10000"]
    )
    assert [round(recipe.annealed_epsilon(cfg, e), 6) for e in (0, 5000, 10_000, 20_000)] == [
        0.2,
        0.125,
        0.05,
        0.05,
    ]
    constant = recipe.parse_config(["--epsilon", "0.2", "--epsilon-final", "0.2"])
    assert recipe.annealed_epsilon(constant, 15_000) == pytest.approx(0.2)
    recipe.main(
        tiny(
            tmp_path / "run",
            tasks=("gate",),
            learners=("hierarchical",),
            epsilon=0.3,
            epsilon_final=0.1,
            epsilon_decay_episodes=30,
        )
    )
    logged = [
        float(r["train/gate/hierarchical/epsilon"]) for r in rows(tmp_path / "run" / "metrics.csv")
    ]
    assert logged == pytest.approx([0.3, 0.1])  # rounds start at episodes 0 and 30
