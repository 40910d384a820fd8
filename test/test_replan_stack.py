"""Re-planning over real DDS: sim_arm + controller + planner (``replan_rate`` 100 Hz) in lockstep.

A 7-DOF reach: the planner publishes re-plans of the running plan during the move (the same
plan id, start = the step of the joint state they were anchored at, the remaining rows); the
controller swaps them in at their start with θ̄ carried. Checked: the goal is reached (within
1 mrad at the end of the window), the controller took several re-plans with no fault and no
rejected policy, and the torque jump at every swap is within the bound — 0 N·m: a re-plan is
the tail of the plan (:func:`aac_ros.core.riccati.replan`), so the command at the swap is the
same function (TorqueMap) of the same state and acceleration.
"""
from __future__ import annotations

import time

import numpy as np

from ros_harness import Stack, goal_ack, is_rejection, model

from aac_ros.topics import DIAG_CONTROLLER, DIAG_PLANNER


M = model()
NAMES = list(M.joint_names)
TORQUE_JUMP_BOUND_NM = 1e-9   # derived: 0 exactly (module docstring); slack for the text


def _num(st, key: str) -> float:
    return float(st.values[key])


def test_replan_rate_parameter_is_checked_and_changes_at_run_time():
    """In process: the declared range [0, 1/dt], and ``ros2 param set`` re-times the poll."""
    import rclpy
    from rclpy.parameter import Parameter

    from aac_ros.paramdoc import _create
    from aac_ros.nodes.planner import Planner

    ctx = rclpy.Context()
    rclpy.init(args=["--ros-args", "--log-level", "error"], context=ctx)
    try:
        node = _create(Planner, ctx)
        try:
            row, = [r for r in node.aac_declared if r["name"] == "replan_rate"]
            assert row["default"] == 0.0 and row["runtime"] and row["description"]
            assert node._replan_timer is None and node._replan_values() == {}
            ok = node.set_parameters([Parameter("replan_rate", value=50.0)])[0]
            assert ok.successful, ok.reason
            assert node._replan_timer.timer_period_ns == 10_000_000   # polls at twice the rate
            assert node._replan_steps == 20 and node._replan_values()["replan_rate"] == 50.0
            for bad in (-1.0, 1001.0):
                r = node.set_parameters([Parameter("replan_rate", value=bad)])[0]
                assert not r.successful and "replan_rate" in r.reason and "Hz" in r.reason
            assert node.replan_rate == 50.0
            assert node.set_parameters([Parameter("replan_rate", value=0.0)])[0].successful
            assert node._replan_timer is None
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_lockstep_reach_with_replans_at_100_hz(tmp_path):
    s = Stack(tmp_path, params={"planner": {"replan_rate": 100.0}},
              probe_kw={"commands": False, "policies": True})
    try:
        probe = s.probe
        assert probe.wait_planner_ready(180), s.logs()
        q0 = probe.position()
        assert q0 is not None
        target = q0.copy()
        target[[0, 3, 5]] = np.clip([0.7, 0.9, 0.2], M.position_lower[[0, 3, 5]],
                                    M.position_upper[[0, 3, 5]])
        since = probe.send_goal(NAMES, [target.tolist()], [0.8], goal_id="replan-reach")
        ack = goal_ack(probe, "replan-reach", timeout=60, since=since)
        assert ack is not None and not is_rejection(ack), (ack, s.logs())
        plan_id, start_ns = int(ack.values["plan_id"]), int(ack.values["start_time_ns"])
        steps = int(ack.values["steps"])
        end_ns = start_ns + steps * 1_000_000
        assert probe.wait_for(lambda: probe.stamp_ns() >= end_ns + 50_000_000, 180), s.logs()
        err = float(np.abs(probe.position() - target).max())
        assert err < 1e-3, f"end-of-window error {err * 1e3:.3f} mrad"

        # the controller's report after the move
        t_end = time.perf_counter()
        ctrl = probe.wait_status(lambda st: st.name == DIAG_CONTROLLER and st.wall > t_end,
                                 30, t_end)
        plan = probe.wait_status(lambda st: st.name == DIAG_PLANNER and st.wall > t_end,
                                 30, t_end)
        assert ctrl is not None and plan is not None, s.logs()
        taken = int(_num(ctrl, "replans_taken"))
        assert taken >= 5, ctrl.values
        assert int(_num(ctrl, "faults")) == 0 and ctrl.values["fault"] == "", ctrl.values
        assert int(_num(ctrl, "bad_policies")) == 0, ctrl.values
        assert int(_num(ctrl, "policies")) >= 1 + taken, ctrl.values
        assert _num(ctrl, "replan_torque_jump_max_nm") <= TORQUE_JUMP_BOUND_NM, ctrl.values
        assert _num(ctrl, "replan_accel_jump_max") == 0.0, ctrl.values
        assert int(ctrl.values["plan_id"]) == plan_id   # the lineage keeps the goal's plan id
        published = int(_num(plan, "replans"))
        assert published >= taken, (plan.values, ctrl.values)
        assert _num(plan, "replan_latency_median_ms") > 0, plan.values
        # measured angle − the plan's expected trajectory at the re-plans: finite (in lockstep
        # the controller enters the plan a few ms of sim time late: it lags the prediction)
        assert np.isfinite(_num(plan, "replan_deviation_max_rad")), plan.values

        # what went out on /aac/policy: the plan, then its tails, anchored later and later (the
        # probe's reader keeps the newest sample only: it may not see every one)
        with probe.lock:
            pols = [p for p in probe.policies if p.plan_id == plan_id]
        assert len(pols) >= 2, len(pols)
        for p in pols:
            m, rest = divmod(p.start_ns - start_ns, 1_000_000)
            assert rest == 0 and 0 <= m < steps and p.steps == steps - m, (m, p.steps, steps)
            np.testing.assert_array_equal(p.final_target, pols[0].final_target)
        assert all(b.start_ns > a.start_ns for a, b in zip(pols, pols[1:]))
    finally:
        s.close()

