"""benchmarks/hiro_throughput.py and benchmarks/hiro_vs_td3.py run end to end (eager, a few
frames): the numbers they print come out, positive and consistent."""

from __future__ import annotations

import pytest
from recipes_util import load_benchmark

throughput = load_benchmark("hiro_throughput")
versus = load_benchmark("hiro_vs_td3")


def test_hiro_throughput_reports_the_parts_the_bound_and_the_loop():
    out = throughput.main(["--frames", "200", "--warmup-frames", "100", "--rollout-frames", "1100"])
    parts = ("env_ms", "policy_ms", "low_update_ms", "high_update_ms", "correction_ms")
    assert all(out[k] > 0 for k in parts)
    per_frame_ms = out["env_ms"] + out["policy_ms"] + out["low_update_ms"] + out["high_update_ms"] / 10
    assert out["bound"] == pytest.approx(1e3 / per_frame_ms)
    assert out["ratio"] == pytest.approx(out["loop"] / out["bound"])
    in_loop = ("in_loop_low_update_ms", "in_loop_low_sample_ms", "in_loop_high_update_ms",
               "in_loop_high_sample_ms", "in_loop_rest_ms")
    assert all(out[k] > 0 for k in in_loop)
    # the parts timed inside the loop fit in the loop's own time per frame
    loop_ms = 1e3 / out["loop"]
    assert out["in_loop_low_update_ms"] + out["in_loop_rest_ms"] < loop_ms


def test_hiro_vs_td3_reports_both_loops_and_their_ratio():
    out = versus.main(["--modes", "eager", "--frames", "100", "--warmup-frames", "100"])
    row = out["eager"]
    assert row["td3"] > 0 and row["hiro"] > 0
    assert row["ratio"] == pytest.approx(row["hiro"] / row["td3"])
    with pytest.raises(SystemExit, match="multiple of 100"):
        versus.main(["--frames", "150"])


def test_timed_calls_counts_each_call_and_restores_the_method():
    class Box:
        def get(self, x):
            return x + 1

    box = Box()
    with throughput.timed_calls({"get": (box, "get")}) as totals:
        assert [box.get(i) for i in range(3)] == [1, 2, 3]
    assert totals["get"][1] == 3 and totals["get"][0] >= 0.0
    assert "get" not in vars(box) and box.get(1) == 2


overhead = load_benchmark("hiro_collector_overhead")


def test_hiro_collector_overhead_reports_the_three_ways_and_a_profile(capsys):
    out = overhead.main(["--frames", "100", "--profile", "5"])
    assert set(out) == {"manual_ms", "collector_ms", "collector_extend_ms"}
    assert all(v > 0 for v in out.values())
    printed = capsys.readouterr().out
    assert "collector + HIRO.extend" in printed and "most own time" in printed
    with pytest.raises(SystemExit):
        overhead.main(["--frames", "0"])


correction_speed = load_benchmark("goal_correction_speed")


def test_goal_correction_speed_times_every_mode_on_the_same_candidates():
    out = correction_speed.main(["--frames", "300", "--batches", "2", "--reps", "1",
                                 "--extra", "--preset", "smoke"])
    assert set(out) == {"float32", "compiled", "bfloat16"}
    assert all(row["ms"] > 0 for row in out.values())
    assert out["float32"]["agreement"] == 1.0  # the reference against itself: same draws
    assert out["compiled"]["agreement"] > 0.9 and out["bfloat16"]["agreement"] > 0.9
    with pytest.raises(SystemExit):
        correction_speed.main(["--reps", "0"])


def test_hiro_throughput_refuses_a_gpu_device():
    with pytest.raises(SystemExit):
        throughput.main(["--extra", "--device", "meta"])
