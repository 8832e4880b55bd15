"""recipes/hpg_ship_steering.py: smoke run, same-seed determinism, resume."""

from __future__ import annotations

import json

import pytest
from recipes_util import cli_flags, load_recipe, rows, run_smoke, without_time

recipe = load_recipe("hpg_ship_steering")


def tiny(out, **overrides):
    args = ["--preset", "smoke", "--out", str(out), "--episodes", "60", "--window", "30", "--eval-episodes", "20",
            "--flat-max-steps", "200", "--low-max-steps", "60", "--low-batch", "20", "--max-calls", "4"]
    args += cli_flags(overrides)
    return recipe.parse_config(args)


def test_smoke_preset_writes_everything(tmp_path):
    """The CI smoke run, as a user runs it: both learners on both tasks."""
    out = tmp_path / "smoke"
    run_smoke("hpg_ship_steering", out)
    for name in ("config.json", "metrics.csv", "summary.json", "checkpoint.pt", "learning_curve_gate.png",
                 "learning_curve_region.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 * 200
    for run in ("gate/flat", "gate/hierarchical", "region/flat", "region/hierarchical"):
        assert 0.0 <= summary[f"{run}/eval_success"] <= 1.0
        assert summary[f"{run}/episodes"] == 200
    assert summary["wall_seconds"] > 0
    header = rows(out / "metrics.csv")[0]
    assert "train/gate/hierarchical/success" in header and "time/gate/flat/wall_seconds" in header


def test_same_seed_same_metrics(tmp_path):
    a = recipe.main(tiny(tmp_path / "a", tasks=("gate",)))
    b = recipe.main(tiny(tmp_path / "b", tasks=("gate",)))
    assert without_time(rows(tmp_path / "a" / "metrics.csv")) == without_time(rows(tmp_path / "b" / "metrics.csv"))
    assert a["gate/hierarchical/eval_success"] == b["gate/hierarchical/eval_success"]
    recipe.main(tiny(tmp_path / "c", tasks=("gate",), seed=1))
    assert without_time(rows(tmp_path / "c" / "metrics.csv")) != without_time(rows(tmp_path / "a" / "metrics.csv"))


def test_resume_continues_the_same_run(tmp_path):
    full = recipe.main(tiny(tmp_path / "full", tasks=("region",), learners=("hierarchical",)))
    out = tmp_path / "run"
    recipe.main(tiny(out, tasks=("region",), learners=("hierarchical",), episodes=30))
    resumed = recipe.main(tiny(out, tasks=("region",), learners=("hierarchical",), resume=True))
    train = lambda rs: [{k: v for k, v in r.items() if k.startswith("train/")} for r in rs]  # noqa: E731
    assert train(rows(out / "metrics.csv")) == train(rows(tmp_path / "full" / "metrics.csv"))
    assert resumed["frames"] == 60
    assert resumed["region/hierarchical/eval_success"] == full["region/hierarchical/eval_success"]


def test_resume_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        recipe.main(tiny(tmp_path / "empty", resume=True))


def test_bad_config_is_rejected():
    with pytest.raises(SystemExit, match="--preset must be one of"):
        recipe.parse_config(["--preset", "huge"])
    with pytest.raises(SystemExit, match="multiple of --window"):
        recipe.main(recipe.parse_config(["--preset", "smoke", "--episodes", "150", "--window", "100"]))


def test_presets_default_vs_paper():
    """The default's deviations 6-8 (docs/hpg_ship_steering.md); --preset paper is the thesis's settings."""
    default, paper = recipe.parse_config([]), recipe.parse_config(["--preset", "paper"])
    assert (default.low_lr, default.top_tilings, default.low_learn_std, default.epsilon_final) == (3.0, 8, False, 0.0)
    assert (paper.low_lr, paper.top_tilings, paper.low_learn_std, paper.epsilon_final) == (1.0, 1, True, 0.2)
    assert default.q_lr == paper.q_lr == 0.5  # not given in the thesis
    assert default.learn_std and paper.learn_std  # the flat learner learns sigma in both
    assert (paper.epsilon, paper.max_calls, paper.low_batch, paper.low_tilings) == (0.2, 10, 500, 3)


def test_epsilon_is_annealed_linearly_and_logged(tmp_path):
    cfg = recipe.parse_config(["--epsilon", "0.2", "--epsilon-final", "0.05", "--epsilon-decay-episodes", "10000"])
    assert [round(recipe.annealed_epsilon(cfg, e), 6) for e in (0, 5000, 10_000, 20_000)] == [0.2, 0.125, 0.05, 0.05]
    constant = recipe.parse_config(["--epsilon", "0.2", "--epsilon-final", "0.2"])
    assert recipe.annealed_epsilon(constant, 15_000) == pytest.approx(0.2)
    recipe.main(tiny(tmp_path / "run", tasks=("gate",), learners=("hierarchical",), epsilon=0.3,
                     epsilon_final=0.1, epsilon_decay_episodes=30))
    logged = [float(r["train/gate/hierarchical/epsilon"]) for r in rows(tmp_path / "run" / "metrics.csv")]
    assert logged == pytest.approx([0.3, 0.1])  # rounds start at episodes 0 and 30
