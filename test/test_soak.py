"""Short `aac-ros bench soak` and `aac-ros bench loop` runs, as a user runs them (JSON checks)."""
from __future__ import annotations

import json

from ros_harness import run_cli

from aac_ros.topics import CLOCK, COMMANDS, GOAL, JOINT_STATES, POLICY


def _stdout_json(text: str) -> dict:
    """The JSON document on stdout (Fast DDS may print its own log lines there first)."""
    start = text.index("\n{") + 1 if not text.startswith("{") else 0
    return json.loads(text[start:])


def test_short_soak_zero_loss(tmp_path, ros_env):
    out = tmp_path / "soak.json"
    png = tmp_path / "rss.png"
    r = run_cli("bench", "soak", "--minutes", "0.5", "--warmup", "4", "--json", str(out),
                "--rss-period", "2", "--plot", str(png),
                "--log-dir", str(tmp_path / "run"), env=ros_env, timeout=420)
    assert r.returncode == 0, r.stderr[-4000:]
    assert "Traceback" not in r.stderr
    res = json.loads(out.read_text())
    assert res == _stdout_json(r.stdout)
    topics = res["topics"]
    for name in (JOINT_STATES, CLOCK, COMMANDS, GOAL,
                 POLICY):
        assert topics[name]["published"] > 0, (name, topics)
        assert topics[name]["recorded"] == topics[name]["published"], (name, topics)
    assert res["zero_loss"] is True
    # a goal every sim second over >= a few sim seconds, and every one planned
    assert res["sim_seconds"] > 3
    assert res["goals_sent"] >= 3
    assert res["goals_planned"] == res["goals_sent"]
    assert all(res["processes_alive_at_end"].values())
    assert res["recorder_exit_code"] == 0
    assert set(res["rss_kib_start"]) == {"recorder", "sim_arm", "controller", "planner"}
    assert all(v > 10_000 for v in res["rss_kib_start"].values())  # KiB: real processes
    assert isinstance(res["rss_ok"], bool)
    assert res["missing_plan_ids"] == []
    # RSS sampled through the run (every 2 s of a 30 s window), start/end are medians of it
    for name, pts in res["rss_kib_series"].items():
        assert len(pts) >= 10, (name, pts)
        kib = sorted(p[1] for p in pts)
        assert kib[0] <= res["rss_kib_start"][name] <= kib[-1]
        assert kib[0] <= res["rss_kib_end"][name] <= kib[-1]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_loop_json(tmp_path, ros_env):
    out = tmp_path / "loop.json"
    r = run_cli("bench", "loop", "--lockstep-seconds", "2", "--realtime-seconds", "3",
                "--goals", "3", "--json", str(out), "--log-dir", str(tmp_path / "run"),
                "--no-compile-time", env=ros_env, timeout=420)
    assert r.returncode == 0, r.stderr[-4000:]
    assert "bench loop: lockstep" in r.stderr  # progress on stderr, JSON on stdout
    res = json.loads(out.read_text())
    assert res == _stdout_json(r.stdout)
    assert res["lockstep_steps_per_s"] > 10  # the loop runs (machine-dependent figure)
    assert abs(res["lockstep_realtime_factor"] * 1000 - res["lockstep_steps_per_s"]) < 1e-6 * \
        res["lockstep_steps_per_s"] + 1  # 1 ms steps: steps/s = 1000 x real-time factor
    assert 0.0 <= res["realtime_on_time_fraction"] <= 1.0
    assert 0.0 <= res["realtime_answered_before_next_tick_fraction"] <= 1.0
    assert 0 < res["realtime_sim_latency_median_s"] <= res["realtime_sim_latency_p99_s"]
    assert res["realtime_counts"]["ticks"] > 500
    assert 0 < res["realtime_latency_median_s"] <= res["realtime_latency_p99_s"]
    assert res["plan_goals_answered"] == 3
    # a planner started with no numba cache plans at once, with the numpy sweep
    assert res["planner_ready_cold_s"] > 0 and res["planner_ready_cold_solver"] == "numpy"
    assert res["planner_ready_warm_s"] > 0 and res["planner_ready_warm_solver"] in ("numba",
                                                                                    "numpy")
    assert 0 < res["planner_reported_solve_median_s"] < res["plan_latency_median_s"] * 1.5 + 1
    assert 0 < res["controller_tick_median_s"] <= res["controller_tick_p99_s"]
    assert res["controller_tick_median_s"] <= res["controller_callback_median_s"]  # + publish
    assert res["controller_tick_source"].startswith("controller diagnostics")
    assert all(rc == 0 for rc in res["lockstep_exit_codes"].values()), res["lockstep_exit_codes"]
    assert {"settings", "versions", "machine"} <= set(res)
    stalls = res["machine_scheduling_stalls"]
    assert stalls["stalls_per_s"] >= 0 and 0 <= stalls["stalled_fraction"] < 1
    assert res["realtime_priority"] in (0, 50)  # FIFO where permitted (default 50)
    assert "realtime_on_time_fraction" in res["realtime_baseline_normal_scheduling"]
