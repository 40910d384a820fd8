"""Time sources that do not match, over real DDS (nodes as separate processes).

* A lockstep sim_arm (it publishes ``/clock``, states stamped from 0 s) and a planner left on
  wall time (``use_sim_time`` false): a goal is rejected ``clock_mismatch`` with a message
  naming ``use_sim_time``, and the planner's WARN about ``/clock`` is on ``/diagnostics``.
  The same stack with the planner on sim time accepts the goal (the check is not the cause).
* Planner and controller with ``use_sim_time`` true and nothing publishing ``/clock``: both
  warn once (``sim_time_without_clock``).
* ``validate_clock`` (pure): an hour's difference either way is the limit.
"""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core.goal import CLOCK_MISMATCH_S, GoalRejected, validate_clock
from aac_ros.topics import CLOCK
from ros_harness import Stack, goal_ack, model, reason_of

M = model()
NAMES = list(M.joint_names)
TARGET = list(np.asarray(M.position_lower) + 0.5 * (np.asarray(M.position_upper)
                                                     - np.asarray(M.position_lower)))
TIMEOUT = 180.0  # the planner's numba warm-up on a cold cache


def time_source_warning(stack: Stack, node: str, reason: str, timeout: float = TIMEOUT):
    return stack.probe.wait_status(
        lambda s: s.name == f"aac_ros/{node}/time_source" and s.values.get("reason") == reason,
        timeout)


def test_validate_clock_limits():
    validate_clock(12.0, 12.0 + CLOCK_MISMATCH_S, sim_time=True)
    validate_clock(1.8e9, 1.8e9 - 5.0, sim_time=False)
    with pytest.raises(GoalRejected) as exc:
        validate_clock(12.0, 1.8e9, sim_time=False)
    assert exc.value.reason == "clock_mismatch"
    assert "use_sim_time" in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(GoalRejected) as exc:
        validate_clock(1.8e9, 3.0, sim_time=True)
    assert exc.value.reason == "clock_mismatch" and "use_sim_time" in str(exc.value)
    with pytest.raises(GoalRejected):
        validate_clock(float("nan"), 3.0, sim_time=True)


def test_lockstep_sim_with_wall_time_planner_rejects_clock_mismatch(tmp_path):
    stack = Stack(tmp_path, mode="lockstep", nodes=("sim_arm", "planner"),
                  params={"planner": {"use_sim_time": False}})
    try:
        assert stack.probe.wait_planner_ready(TIMEOUT), stack.logs()
        since = stack.probe.send_goal(NAMES, [TARGET], [0.8], goal_id="wall-vs-sim")
        ack = goal_ack(stack.probe, "wall-vs-sim", since=since - 1.0)
        assert ack is not None, stack.logs()
        assert reason_of(ack) == "clock_mismatch", ack
        assert ack.values.get("result") == "rejected" and "use_sim_time" in ack.message, ack
        warn = time_source_warning(stack, "planner", "clock_without_sim_time")
        assert warn is not None, stack.logs()
        assert warn.level == 1 and "use_sim_time" in warn.message and CLOCK in warn.message
        # once: a later diagnostics period does not repeat it
        stack.probe.wait_for(lambda: False, 2.5)
        with stack.probe.lock:
            repeats = [s for s in stack.probe.statuses if s.name == "aac_ros/planner/time_source"]
        assert len(repeats) == 1, repeats
    finally:
        stack.close()
    assert "use_sim_time" in stack["planner"].stderr()  # the WARN log line


def test_lockstep_sim_with_sim_time_planner_accepts(tmp_path):
    stack = Stack(tmp_path, mode="lockstep", nodes=("sim_arm", "planner"))
    try:
        assert stack.probe.wait_planner_ready(TIMEOUT), stack.logs()
        since = stack.probe.send_goal(NAMES, [TARGET], [0.8], goal_id="same-clock")
        ack = goal_ack(stack.probe, "same-clock", since=since - 1.0)
        assert ack is not None, stack.logs()
        assert ack.values.get("result") == "accepted", ack
        assert stack.probe.find_status(lambda s: s.name.endswith("/time_source")) is None
    finally:
        stack.close()


def test_sim_time_without_clock_warns_in_planner_and_controller(tmp_path):
    stack = Stack(tmp_path, mode="lockstep", nodes=("controller", "planner"))
    try:
        for node in ("planner", "controller"):
            warn = time_source_warning(stack, node, "sim_time_without_clock")
            assert warn is not None, f"no warning from {node}\n{stack.logs()}"
            assert "use_sim_time" in warn.message and CLOCK in warn.message, warn
    finally:
        stack.close()
