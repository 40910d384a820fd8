"""Planner safety over real DDS (planner, sim_arm, controller as separate processes).

* A goal with an absurd start (``header.stamp.sec`` = 2³¹ − 1) is rejected ``start_too_late``
  and leaves the running plan alone (the controller keeps tracking it).
* A flood of goals published back to back: every goal gets one answer (accepted, rejected or
  superseded), the newest is accepted, and the answers come in a few arrays, not one each.
* Planner alone, fed by this test's ``/joint_states`` and ``/clock``: goals planned from a
  non-finite state (hand and joint goals) are rejected ``state_not_finite`` and the planner
  stays up; when ``/clock`` goes back (100 s → 0 s, a restarted sim) the latched ``/aac/policy``
  becomes a cancel (T = 0) that a late transient-local subscriber receives.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from aac_ros.core.policy import Policy
from aac_ros.topics import CLOCK, DIAG_CONTROLLER, GOAL_ACK, GOAL_POINT, JOINT_STATES, PLAN, POLICY
from ros_harness import (Stack, goal_ack, is_rejection, model, policies_since,
                         reason_of)


M = model()
NAMES = list(M.joint_names)
LO, HI = np.asarray(M.position_lower), np.asarray(M.position_upper)
ANSWERS = ("accepted", "rejected", "superseded")


def target(frac: float) -> list[float]:
    """A posture a fraction ``frac`` of the way between the joint limits."""
    return list(LO + frac * (HI - LO))


def acks(probe) -> dict[str, list]:
    """Every planner acknowledgement received so far, by goal id."""
    out: dict[str, list] = {}
    with probe.lock:
        for s in probe.statuses:
            if s.name == GOAL_ACK:
                out.setdefault(s.values.get("goal_id", ""), []).append(s)
    return out


# ---- the lockstep stack ---------------------------------------------------------------------

def planner_ready(s: Stack, *closing) -> Stack:
    """``s`` once its planner reports ready; on failure ``s`` and ``closing`` are closed."""
    try:
        assert s.probe.wait_planner_ready(180), s.logs()
    except BaseException:
        for c in (*closing, s):
            c.close()
        raise
    return s


@pytest.fixture(scope="class")
def stack(tmp_path_factory):
    """sim_arm + controller + planner in lockstep, for one test class."""
    s = planner_ready(Stack(tmp_path_factory.mktemp("safety_stack"),
                            probe_kw={"commands": False}))
    yield s
    s.close()


class TestLockstep:
    """sim_arm + controller + planner in lockstep (one stack for the class)."""

    def test_absurd_start_is_rejected_and_the_running_plan_goes_on(self, stack):
        probe = stack.probe
        since = probe.send_goal(NAMES, [target(0.4)], [4.0], goal_id="long-run")
        ack = goal_ack(probe, "long-run", since=since)
        assert ack is not None and not is_rejection(ack), (ack, stack.logs())
        plan_id = ack.values["plan_id"]
        # the controller tracks it
        tracking = probe.wait_status(lambda s: s.name == DIAG_CONTROLLER
                                     and s.values.get("plan_id") == plan_id
                                     and s.values.get("state") == "tracking", 30, since)
        assert tracking is not None, stack.logs()
        with probe.lock:
            n_policies = len(probe.policies)

        since_bad = probe.send_goal(NAMES, [target(0.6)], [1.0], goal_id="absurd-start",
                                    start_ns=(2**31 - 1) * 1_000_000_000)
        bad = goal_ack(probe, "absurd-start", since=since_bad)
        assert bad is not None, stack.logs()
        assert is_rejection(bad) and reason_of(bad) == "start_too_late", bad
        assert bad.values["result"] == "rejected" and "max_start_delay" in bad.message
        # the controller still tracks the first plan after the rejection ...
        after = probe.wait_status(lambda s: s.name == DIAG_CONTROLLER
                                  and s.wall > bad.wall, 30, bad.wall)
        assert after is not None
        assert after.values["plan_id"] == plan_id and after.values["state"] == "tracking", after
        # ... and nothing was published for the rejected goal
        assert not policies_since(probe, since_bad)
        with probe.lock:
            assert len(probe.policies) == n_policies
        assert stack.alive("planner") and stack.alive("controller")

    def test_goal_flood_every_goal_is_answered_and_the_newest_accepted(self, stack):
        probe = stack.probe
        count = 300
        ids = [f"flood-{i}" for i in range(count)]
        with probe.lock:
            arrays_before = probe.diag_count
        since = time.perf_counter()
        for i, gid in enumerate(ids):
            frac = 0.3 + 0.2 * (i % 7) / 7
            if i % 50 == 25:   # a few invalid ones among them
                probe.send_goal(NAMES, [target(frac)], [-1.0], goal_id=gid)
            else:
                probe.send_goal(NAMES, [target(frac)], [1.0], goal_id=gid)
        last = goal_ack(probe, ids[-1], timeout=60, since=since)
        assert last is not None, stack.logs()
        assert last.values["result"] == "accepted", last
        probe.wait_for(lambda: set(ids) <= set(acks(probe)), 60)
        time.sleep(0.2)
        answered = acks(probe)
        unanswered = [g for g in ids if g not in answered]
        assert not unanswered, f"{len(unanswered)} goals got no answer: {unanswered[:10]}\n" \
            f"{stack.logs()}"
        results = {}
        for gid in ids:
            got = answered[gid]
            assert len(got) == 1, got          # exactly one answer per goal
            st = got[0]
            assert st.values["result"] in ANSWERS, st
            results[gid] = st
        for i in range(25, count, 50):  # invalid: rejected (bad_time) unless a newer one won
            assert reason_of(results[ids[i]]) in ("bad_time", "superseded"), results[ids[i]]
        superseded = [st for st in results.values() if st.values["result"] == "superseded"]
        assert superseded, "no goal was superseded: the flood was planned one by one"
        for st in superseded:
            assert is_rejection(st) and reason_of(st) == "superseded"
            assert st.values["superseded_by"] in ids and "newer goal" in st.message
        # the answers came in a few arrays, not one per goal (statuses of one array share the
        # probe's receive time)
        arrays = {st.wall for st in results.values()}
        assert len(arrays) < count // 3, len(arrays)
        with probe.lock:
            assert probe.diag_count - arrays_before < count // 2
        # the newest goal's policy arrived and the stack is alive
        assert probe.wait_for(lambda: [p for p in policies_since(probe, since)
                                       if str(p.plan_id) == last.values["plan_id"]], 30)
        assert stack.alive("planner") and stack.alive("controller") and stack.alive("sim_arm")


# ---- the planner alone, fed by this test ----------------------------------------------------

class FakeRobot:
    """Publishes ``/joint_states`` and ``/clock`` from this process (50 Hz, a thread).

    The clock runs from ``start_s`` with wall time; :meth:`restart` sets it back.
    """

    def __init__(self, node, start_s: float) -> None:
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState

        from aac_ros.nodes.common import STATE_PUB_QOS, STATE_QOS

        self._Clock, self._JointState = Clock, JointState
        self._state_pub = node.create_publisher(JointState, JOINT_STATES, STATE_QOS)
        self._clock_pub = node.create_publisher(Clock, CLOCK, STATE_PUB_QOS)
        self.lock = threading.Lock()
        self.q = np.array(target(0.5))
        self.v = np.zeros(len(NAMES))
        self._t0_ns, self._wall0 = int(start_s * 1e9), time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def now_ns(self) -> int:
        with self.lock:
            return self._t0_ns + int((time.monotonic() - self._wall0) * 1e9)

    def set_state(self, q, v=None) -> None:
        with self.lock:
            self.q = np.array(q, float)
            self.v = np.zeros(len(NAMES)) if v is None else np.array(v, float)

    def restart(self, start_s: float) -> None:
        with self.lock:
            self._t0_ns, self._wall0 = int(start_s * 1e9), time.monotonic()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            t = self.now_ns()
            clock = self._Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(t, 1_000_000_000)
            js = self._JointState()
            js.header.stamp = clock.clock
            js.name = NAMES
            with self.lock:
                js.position, js.velocity = self.q.tolist(), self.v.tolist()
            js.effort = [0.0] * len(NAMES)
            try:
                self._clock_pub.publish(clock)
                self._state_pub.publish(js)
            except Exception:  # noqa: BLE001 - the probe's context shut down
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@pytest.fixture(scope="class")
def rig(tmp_path_factory):
    """A planner (sim time) fed by :class:`FakeRobot`, for one test class."""
    from geometry_msgs.msg import PointStamped

    from aac_ros.nodes.common import GOAL_QOS

    s = Stack(tmp_path_factory.mktemp("safety_planner"), nodes=("planner",),
              probe_kw={"joint_states": False, "commands": False, "plans": True})
    s.robot = FakeRobot(s.probe.node, start_s=100.0)
    s.point_pub = s.probe.node.create_publisher(PointStamped, GOAL_POINT, GOAL_QOS)
    s.hand_goals = 0
    planner_ready(s, s.robot)
    try:
        assert s.probe.wait_for(lambda: s.point_pub.get_subscription_count() > 0, 10)
        time.sleep(0.5)  # the reliable match completes after the count shows it
        yield s
    finally:
        s.robot.close()
        s.close()


class TestPlannerAlone:
    """One planner (sim time) fed by :class:`FakeRobot`; the tests run in file order."""

    @staticmethod
    def send_point(rig, xyz) -> tuple[str, float]:
        from geometry_msgs.msg import PointStamped

        msg = PointStamped()
        msg.point.x, msg.point.y, msg.point.z = (float(c) for c in xyz)
        rig.hand_goals += 1
        since = time.perf_counter()
        rig.point_pub.publish(msg)
        return f"point-{rig.hand_goals}", since

    @staticmethod
    def settle(rig) -> None:
        """Let the planner's newest joint state be the one just set (50 Hz publisher)."""
        time.sleep(0.3)

    @pytest.mark.parametrize("which", ["position_nan", "velocity_inf"])
    def test_non_finite_state_rejects_hand_and_joint_goals(self, rig, which):
        probe, robot = rig.probe, rig.robot
        q, v = np.array(target(0.5)), np.zeros(len(NAMES))
        if which == "position_nan":
            q[2] = np.nan
        else:
            v[4] = np.inf
        robot.set_state(q, v)
        self.settle(rig)
        reachable = M.hand_position(np.array(target(0.5))) + np.array([0.02, 0.0, 0.02])
        gid, since = self.send_point(rig, reachable)
        ack = goal_ack(probe, gid, since=since)
        assert ack is not None, rig.logs()
        assert is_rejection(ack) and reason_of(ack) == "state_not_finite", ack
        assert NAMES[2 if which == "position_nan" else 4] in ack.message, ack
        jid = f"joint-{which}"
        since = probe.send_goal(NAMES, [target(0.45)], [1.0], goal_id=jid)
        ack = goal_ack(probe, jid, since=since)
        assert ack is not None, rig.logs()
        assert is_rejection(ack) and reason_of(ack) == "state_not_finite", ack
        assert rig.alive("planner"), rig.logs()
        assert not policies_since(probe, since)
        # a finite state again: the same goal is planned (the planner is alive and well)
        robot.set_state(target(0.5))
        self.settle(rig)
        ok_id = f"after-{which}"
        since = probe.send_goal(NAMES, [target(0.45)], [1.0], goal_id=ok_id)
        ack = goal_ack(probe, ok_id, since=since)
        assert ack is not None and ack.values["result"] == "accepted", (ack, rig.logs())

    def test_clock_restart_replaces_the_latched_plan_by_a_cancel(self, rig):
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        from aac_ros.nodes.common import LATCHED_QOS

        probe, robot = rig.probe, rig.robot
        robot.set_state(target(0.5))
        since = probe.send_goal(NAMES, [target(0.55)], [1.0], goal_id="before-restart")
        ack = goal_ack(probe, "before-restart", since=since)
        assert ack is not None and ack.values["result"] == "accepted", (ack, rig.logs())
        assert int(ack.values["start_time_ns"]) >= 100_000_000_000
        pols = probe.wait_for(lambda: policies_since(probe, since), 30)
        assert pols and pols[-1].steps > 0

        since = time.perf_counter()
        robot.restart(0.0)                         # the sim restarted: sim time -> 0 s
        warn = probe.wait_status(lambda s: s.name == "aac_ros/planner/clock", 20, since)
        assert warn is not None, rig.logs()
        assert warn.level == 1 and "clock went back" in warn.message
        assert "latched plan cancelled" in warn.message, warn

        # a late (re)connecting controller: transient-local subscriber created now
        got: list = []
        plans: list = []
        node = probe.node
        node.create_subscription(Float64MultiArray, POLICY,
                                 lambda m: got.append(np.asarray(m.data, float)), LATCHED_QOS)
        node.create_subscription(JointTrajectory, PLAN, plans.append, LATCHED_QOS)
        assert probe.wait_for(lambda: got and plans, 20), "no latched policy/plan received"
        cancel = Policy.from_array(got[-1])
        assert cancel.is_cancel and cancel.steps == 0 and len(got) == 1
        assert cancel.plan_id > int(ack.values["plan_id"])
        assert cancel.start_ns < 100_000_000_000   # stamped on the new clock
        assert len(plans[-1].points) == 0
        # the running probe (an old reader) got the cancel too
        assert probe.wait_for(lambda: policies_since(probe, since), 10)
        assert policies_since(probe, since)[-1].steps == 0

        # and the planner plans on the new clock
        since = probe.send_goal(NAMES, [target(0.5)], [1.0], goal_id="after-restart")
        ack = goal_ack(probe, "after-restart", since=since)
        assert ack is not None and ack.values["result"] == "accepted", (ack, rig.logs())
        assert int(ack.values["start_time_ns"]) < 100_000_000_000
        assert rig.alive("planner")
