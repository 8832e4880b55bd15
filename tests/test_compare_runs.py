"""benchmarks/compare_runs.py: the table of final / last-5 values and the plot, from run folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "compare_runs.py"


def fake_run(path: Path, values: list[float]) -> Path:
    path.mkdir()
    lines = ["frames,train/loss,eval/return"]
    for i, v in enumerate(values):
        lines += [f"{i * 10 + 5},0.1,", f"{(i + 1) * 10},0.2,{v}"]  # eval every other row
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")
    (path / "summary.json").write_text(json.dumps({"wall_seconds": 12.0}))
    return path


def test_table_and_plot(tmp_path):
    a = fake_run(tmp_path / "a", [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    b = fake_run(tmp_path / "b", [10.0, 0.0])
    png = tmp_path / "cmp.png"
    out = subprocess.run([sys.executable, str(SCRIPT), f"A={a}", f"B, K=5={b}", "--out", str(png)],
                         capture_output=True, text=True, check=True).stdout
    assert "| A | 6.0 | 4.0 | 12 |" in out  # last 5 of 1..6: 2..6, mean 4
    assert "| B, K=5 | 0.0 | 5.0 | 12 |" in out  # a label may hold "="
    assert png.stat().st_size > 0


def test_bad_argument_fails_clearly(tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), "no-label", "--out", str(tmp_path / "x.png")],
                         capture_output=True, text=True)
    assert res.returncode != 0 and "LABEL=RUN_DIR" in res.stderr


def test_ratio_to_a_reference_run(tmp_path):
    ref = fake_run(tmp_path / "ref", [2.0, 4.0, 8.0])
    run = fake_run(tmp_path / "run", [1.0, 1.0, 6.0])
    out = subprocess.run([sys.executable, str(SCRIPT), f"ref={ref}", f"run={run}", "--ratio-to", "ref",
                          "--at-least", "0.5", "--out", str(tmp_path / "r.png")],
                         capture_output=True, text=True, check=True).stdout
    assert "| 10 | 0.50 |" in out and "| 20 | 0.25 |" in out and "| 30 | 0.75 |" in out
    assert "run: >= 0.5 of ref at 2 of 3 common evaluations" in out
    bad = subprocess.run([sys.executable, str(SCRIPT), f"ref={ref}", "--ratio-to", "nope",
                          "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert bad.returncode != 0 and "'nope' is none of the runs' labels" in bad.stderr
