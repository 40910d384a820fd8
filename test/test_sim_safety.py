"""sim_arm never integrates a bad command: NaN/inf refused, huge torques clipped, divergence
reported.

``sim_arm`` runs alone in its own process (lockstep and real time) over real DDS; the test
process is the controller: an rclpy node (on the harness probe's context) answers every joint
state with a command carrying the state's stamp key in ``layout.data_offset``, written as CDR
bytes (:class:`aac_ros.cdr.Float64ArrayEncoder`; rclpy's message setter refuses inf). The
torque it answers with is switched by the test: zeros, NaN / +inf / -inf entries, ±1e9 N·m.
"""
from __future__ import annotations

import threading

import numpy as np

from aac_ros.nodes.common import stamp_key
from aac_ros.topics import COMMANDS, JOINT_STATES
from ros_harness import Stack, model

DT_NS = 1_000_000
NAN = float("nan")


class Answerer:
    """In-test stand-in controller: answers each joint state with :attr:`torque`.

    Records every received state (stamp ns, position, velocity, effort) with the torque it
    was answered with.
    """

    def __init__(self, stack: Stack, n: int) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from aac_ros.cdr import Float64ArrayEncoder
        from aac_ros.nodes.common import STATE_QOS

        self.lock = threading.Lock()
        self.torque = np.zeros(n)
        self.states: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._enc = Float64ArrayEncoder(Float64MultiArray(data=[0.0] * n))
        node = stack.probe.node
        self._pub = node.create_publisher(Float64MultiArray, COMMANDS,
                                          STATE_QOS)
        deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
        self._sub = node.create_subscription(JointState, JOINT_STATES, self._on_state, deep)

    def set(self, torque) -> None:
        with self.lock:
            self.torque = np.array(torque, dtype=float)

    def _on_state(self, msg) -> None:
        with self.lock:
            torque = self.torque
            self._enc.values[:] = torque
            self._enc.set_data_offset(stamp_key(msg.header.stamp))
            self._pub.publish(self._enc.payload())
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            self.states.append((stamp, np.array(msg.position), np.array(msg.velocity),
                                np.array(msg.effort), torque))

    def count(self) -> int:
        with self.lock:
            return len(self.states)

    def since(self, k: int) -> list:
        with self.lock:
            return self.states[k:]


def _sim_stack(tmp_path, mode: str, **params) -> Stack:
    p = {"diagnostics_rate": 5.0, **params}
    return Stack(tmp_path, mode=mode, nodes=["sim_arm"], params={"sim_arm": p},
                 probe_kw={"joint_states": False, "commands": False, "policies": False})


def _sim_status(stack: Stack, pred, timeout: float = 30.0, since: float = 0.0):
    st = stack.probe.wait_status(lambda s: "sim_arm" in s.name and pred(s), timeout, since)
    assert st is not None, stack.logs()
    return st


def _wait_states(stack: Stack, ans: Answerer, count: int, timeout: float = 60.0) -> None:
    target = ans.count() + count
    assert stack.probe.wait_for(lambda: ans.count() >= target, timeout), stack.logs()


def _assert_finite_states(states) -> None:
    for stamp, q, v, eff, _ in states:
        assert np.isfinite(q).all() and np.isfinite(v).all() and np.isfinite(eff).all(), stamp


def test_lockstep_refuses_nonfinite_and_clips_huge_commands(tmp_path):
    arm = model()
    n, limit = arm.n, np.asarray(arm.effort_limit)
    stack = _sim_stack(tmp_path, "lockstep", lockstep_timeout=0.1)
    try:
        ans = Answerer(stack, n)
        _wait_states(stack, ans, 50)

        # NaN, +inf, -inf: the sim does not step; it re-publishes the same state
        for bad in (NAN, np.inf, -np.inf):
            k0 = ans.count()
            ans.set([0.0] * (n - 1) + [bad])
            _wait_states(stack, ans, 3)
            later = ans.since(k0)
            first_bad = next(i for i, s in enumerate(later) if not np.isfinite(s[4]).all())
            held = {s[0] for s in later[first_bad:]}
            assert len(held) == 1, f"sim time advanced on a {bad} command: {sorted(held)}"
        st = _sim_status(stack, lambda s: s.level == 2 and s.values["reason"] == "nonfinite_command"
                         and int(s.values["nonfinite_commands"]) >= 3)
        assert "non-finite" in st.message
        held_stamp = held.pop()
        _assert_finite_states(ans.since(0))

        # finite but far beyond the limits: clipped, the loop goes on
        k0 = ans.count()
        huge = np.where(np.arange(n) % 2 == 0, 1e9, -1e9)
        ans.set(huge)
        _wait_states(stack, ans, 200)
        states = ans.since(0)
        assert states[-1][0] > held_stamp, "sim time did not advance after finite commands"
        _assert_finite_states(states)
        applied = {}
        for stamp, _q, _v, _eff, torque in states:  # the first finite answer to a state counts
            if np.isfinite(torque).all():
                applied.setdefault(stamp, torque)
        checked = 0
        for stamp, _q, _v, eff, _ in states:
            assert np.all(np.abs(eff) <= limit * (1 + 1e-12)), (stamp, eff)
            if stamp - DT_NS in applied:  # effort = the clipped command for the previous state
                np.testing.assert_allclose(eff, np.clip(applied[stamp - DT_NS], -limit, limit))
                checked += 1
        assert checked >= 150
        assert any(np.allclose(np.abs(s[3]), limit) for s in ans.since(k0))
        st = _sim_status(stack, lambda s: int(s.values["clipped_commands"]) > 0
                         and s.values["reason"] == "")
        assert st.level == 1 and "clipped to the effort limits" in st.message
        assert (int(st.values["nonfinite_commands"]) >= 3
                and "non-finite commands refused" in st.message)
        assert stack.alive("sim_arm")
    finally:
        stack.close()


def test_realtime_nonfinite_commands_get_the_safe_action(tmp_path):
    arm = model()
    n, limit = arm.n, np.asarray(arm.effort_limit)
    stack = _sim_stack(tmp_path, "realtime")
    try:
        ans = Answerer(stack, n)
        _wait_states(stack, ans, 200)
        _sim_status(stack, lambda s: s.level == 0 and s.values["safe_action"] == "False")

        k0 = ans.count()
        ans.set([NAN] + [0.0] * (n - 1))
        st = _sim_status(stack, lambda s: s.level == 2 and s.values["reason"] == "nonfinite_command"
                         and s.values["safe_action"] == "True")
        assert "non-finite" in st.message and "safe action" in st.message
        ans.set([np.inf] + [-np.inf] * (n - 1))
        _wait_states(stack, ans, 300)
        during = ans.since(k0)
        _assert_finite_states(during)
        for _stamp, _q, _v, eff, _ in during:
            assert np.all(np.abs(eff) <= limit * (1 + 1e-12)), eff

        k0 = ans.count()
        ans.set(np.where(np.arange(n) % 2 == 0, -1e9, 1e9))
        st = _sim_status(stack, lambda s: int(s.values["clipped_commands"]) > 0
                         and s.values["reason"] == "")
        assert st.level == 1 and int(st.values["nonfinite_commands"]) >= 1
        _wait_states(stack, ans, 300)
        after = ans.since(k0)
        _assert_finite_states(after)
        for _stamp, _q, _v, eff, _ in after:
            assert np.all(np.abs(eff) <= limit * (1 + 1e-12)), eff
        assert any(np.allclose(np.abs(s[3]), limit) for s in after)
        assert stack.alive("sim_arm")
    finally:
        stack.close()


STIFF = """<?xml version="1.0"?>
<robot name="stiff">
  <link name="base"/>
  <joint name="swing" type="revolute"><parent link="base"/><child link="bob"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1e6" velocity="3"/></joint>
  <link name="bob"><inertial><origin xyz="0 0 -0.01"/><mass value="0.001"/>
    <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial></link>
</robot>
"""


def test_divergence_stops_the_sim_and_is_reported(tmp_path):
    """A valid but far too stiff arm for dt (a 1 mg bob, 1e6 N·m allowed): the first full
    torque makes the state non-finite; the sim stops stepping, stays up and says why."""
    urdf = tmp_path / "stiff.urdf"
    urdf.write_text(STIFF)
    stack = _sim_stack(tmp_path, "lockstep", urdf_path=str(urdf), lockstep_timeout=0.1)
    try:
        ans = Answerer(stack, 1)
        _wait_states(stack, ans, 20)
        ans.set([1e6])
        st = _sim_status(stack, lambda s: s.level == 2 and s.values["reason"] == "diverged")
        assert st.message.startswith("stopped:") and "non-finite" in st.message
        assert "simulation stopped" in stack["sim_arm"].stderr()
        _assert_finite_states(ans.since(0))  # the diverged state is never published
        assert stack.alive("sim_arm")
    finally:
        stack.close()
