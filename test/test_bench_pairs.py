"""bench loop's controller/relay comparison: interleaved order and pooling (no nodes)."""
from __future__ import annotations

import pytest

from aac_ros.bench.loop import _interleaved, _pool_realtime


def test_pairs_alternate_abba():
    calls = []
    runs = _interleaved(3, lambda loop: calls.append(loop) or {"n": len(calls)})
    assert calls == ["controller", "relay", "relay", "controller", "controller", "relay"]
    assert [r["n"] for r in runs["controller"]] == [1, 4, 5]
    assert [r["n"] for r in runs["relay"]] == [2, 3, 6]


def _run(ticks: int, on_time: int, p99: float, wall: float) -> dict:
    counts = {"ticks": float(ticks), "answered_within_dt": float(on_time),
              "missing_commands": float(ticks - on_time), "late_commands": 0.0,
              "overruns": 0.0, "safe_action_ticks": 0.0, "wall_s": wall}
    return {"realtime_counts": counts, "realtime_on_time_fraction": on_time / ticks,
            "realtime_latency_median_s": p99 / 2, "realtime_latency_p99_s": p99,
            "realtime_sim_latency_median_s": p99 / 2, "realtime_sim_latency_p99_s": p99,
            "realtime_tick_rate_hz": ticks / wall}


def test_pooling_sums_counts_and_takes_median_latencies():
    pooled = _pool_realtime([_run(1000, 990, 3e-4, 1.0), _run(3000, 2400, 9e-4, 3.0),
                             _run(1000, 1000, 5e-4, 1.0)])
    # on-time over all ticks, not the mean of the runs' fractions (0.93)
    assert pooled["realtime_on_time_fraction"] == pytest.approx(4390 / 5000)
    assert pooled["realtime_answered_before_next_tick_fraction"] == pytest.approx(4390 / 5000)
    assert pooled["realtime_tick_rate_hz"] == pytest.approx(1000.0)
    assert pooled["realtime_latency_p99_s"] == pytest.approx(5e-4)
    assert pooled["realtime_counts"]["ticks"] == 5000 and pooled["realtime_runs"] == 3
