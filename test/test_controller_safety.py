"""The controller's safety contract over real DDS, tried as a hostile or faulty peer would.

sim_arm, controller and planner run as separate processes (lockstep, paced); the test process
is the peer: it publishes hostile policies on ``/aac/policy`` and odd joint states on
``/joint_states`` (written as CDR bytes, so that NaN and inf get through), restarts the sim
(the clock starts again at 0), pre-empts with a delayed goal and changes parameters at run
time. After each, on every command the probe saw: finite and within the effort limits; the
controller is alive and said ERROR with the reason; the arm stayed near the posture it held.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from ros_harness import Stack, current_position, goal_ack, is_rejection, model, wait_until_still

from aac_ros.core.policy import header_values, message_values
from aac_ros.topics import DIAG_CONTROLLER, DIAG_PLANNER, JOINT_STATES, POLICY

MS = 1_000_000


def _stamp_ns(probe) -> int:
    with probe.lock:
        return probe.js_stamp_ns


def _target(m, frac: float, sign: float = 1.0) -> np.ndarray:
    mid = 0.5 * (m.position_lower + m.position_upper)
    return mid + sign * frac * 0.5 * (m.position_upper - m.position_lower)


class Peer:
    """Hostile publishers on the probe's node: raw ``/joint_states`` and ``/aac/policy``."""

    def __init__(self, probe, m) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from aac_ros.cdr import JointStateEncoder
        from aac_ros.nodes.common import LATCHED_QOS, STATE_QOS

        self.node = probe.node
        js = JointState()
        js.name = list(m.joint_names)
        js.position = js.velocity = js.effort = [0.0] * m.n
        self._js = JointStateEncoder(js)
        self.state_pub = self.node.create_publisher(JointState, JOINT_STATES, STATE_QOS)
        self._Float64MultiArray = Float64MultiArray
        self._latched = LATCHED_QOS
        self.policy_pubs = []

    def state(self, t_ns: int, q, v) -> None:
        enc = self._js
        enc.set_stamp_ns(t_ns)
        enc.position[:] = q
        enc.velocity[:] = v
        self.state_pub.publish(enc.payload())

    def policy(self, data: np.ndarray):
        """Publish ``data`` as a policy (raw CDR: NaN/inf pass) from a new latched publisher."""
        from rclpy.serialization import serialize_message

        msg = self._Float64MultiArray()
        msg.data = [0.0] * data.size
        raw = bytearray(serialize_message(msg))
        raw[len(raw) - 8 * data.size:] = np.asarray(data, "<f8").tobytes()
        pub = self.node.create_publisher(self._Float64MultiArray, POLICY, self._latched)
        self.policy_pubs.append(pub)
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        pub.publish(bytes(raw))
        return pub

    def withdraw(self) -> None:
        for pub in self.policy_pubs:
            self.node.destroy_publisher(pub)
        self.policy_pubs = []


def _faults(probe) -> int:
    """The controller's fault count in its newest status (0 before any)."""
    with probe.lock:
        items = [st for st in probe.statuses if st.name == DIAG_CONTROLLER]
    return int(items[-1].values.get("faults", 0)) if items else 0


def controller_status(probe, pred, timeout=120.0, since=0.0):
    return probe.wait_status(lambda s: s.name == DIAG_CONTROLLER and pred(s), timeout, since)


def bad_policies(probe) -> int:
    """The controller's ``bad_policies`` count in its newest status (0 before any)."""
    st = probe.latest_status(DIAG_CONTROLLER)
    return int(st.values.get("bad_policies", 0)) if st is not None else 0


def rejection(probe, since, before: int, timeout=120.0):
    """The first "bad policy" status after ``since`` that counts more rejections than
    ``before`` (a status repeating an earlier rejection does not count)."""
    return controller_status(probe, lambda s: "bad policy" in s.message
                             and int(s.values.get("bad_policies", -1)) > before, timeout, since)


def assert_invariant(probe, m, scale: float = 1.0) -> None:
    with probe.lock:
        peak = None if probe.cmd_abs_max is None else probe.cmd_abs_max.copy()
    assert peak is not None, "no command seen"
    assert np.all(np.isfinite(peak)), peak
    assert np.all(peak <= scale * m.effort_limit + 1e-9), (peak, m.effort_limit)


# ---- frozen stamps (a driver that freezes) -------------------------------------------------------
# (first in this file: it must not share the ROS domain with the module's stack below)

def _settled_count(probe, quiet: float = 1.0) -> int:
    """The probe's command count once it stopped changing for ``quiet`` s (it may lag)."""
    last, since = probe.cmd_count, time.monotonic()
    while time.monotonic() - since < quiet:
        time.sleep(0.05)
        if probe.cmd_count != last:
            last, since = probe.cmd_count, time.monotonic()
    return last


def test_frozen_stamps_stop_the_commands_until_time_moves_again(tmp_path):
    """No sim: this process is the driver, publishing states at ~500 Hz whose stamp stops
    changing (the real-time controller, wall clock)."""
    s = Stack(tmp_path, mode="realtime", nodes=("controller",),
              params={"controller": {"diagnostics_rate": 5.0}},
              probe_kw={"commands": True, "joint_states": False, "policies": False})
    try:
        m = model()
        peer = Peer(s.probe, m)
        q = np.clip(np.zeros(m.n), m.position_lower, m.position_upper)
        v = np.zeros(m.n)
        t = 10**9
        assert s.probe.wait_for(lambda: (peer.state(t, q, v), s.probe.cmd_count)[1] > 0, 60,
                                poll=0.05), s.logs()
        for k in range(1, 200):  # a live driver
            peer.state(t + k * MS, q, v)
            time.sleep(0.002)
        assert s.probe.wait_for(lambda: s.probe.cmd_count >= 150, 20), s.probe.cmd_count
        since = time.perf_counter()
        frozen = t + 199 * MS
        for _ in range(300):
            peer.state(frozen, q, v)
            time.sleep(0.002)
        st = controller_status(s.probe, lambda x: x.values.get("fault") == "stamp_frozen"
                               or "stamp_frozen" in x.values.get("last_fault", ""), since=since)
        assert st is not None, s.logs()
        n_frozen = _settled_count(s.probe)
        for _ in range(100):
            peer.state(frozen, q, v)
            time.sleep(0.002)
        assert _settled_count(s.probe) == n_frozen, "commands kept flowing on frozen stamps"
        for k in range(1, 50):  # time moves again: commands again
            peer.state(frozen + k * MS, q, v)
            time.sleep(0.002)
        assert s.probe.wait_for(lambda: s.probe.cmd_count > n_frozen + 20, 20)
        assert_invariant(s.probe, m)
    finally:
        s.close()


@pytest.mark.parametrize("replan_rate", [pytest.param(0.0, id="plan"),
                                         pytest.param(100.0, id="replans")])
def test_restarted_realtime_controller_holds_instead_of_resuming_the_move(tmp_path, replan_rate):
    """Real time: the controller is killed mid-move, the sim brakes the arm (safe action); the
    restarted controller finds the plan of that move latched, started seconds ago — or, with
    re-planning on, a re-plan of it that starts now but continues a move begun seconds ago:
    it refuses it (the arm has not been following it), ignores the later re-plans, and holds
    where the arm is."""
    s = Stack(tmp_path, mode="realtime", nodes=("sim_arm", "controller", "planner"),
              params={"controller": {"diagnostics_rate": 5.0},
                      "planner": {"replan_rate": replan_rate}},
              probe_kw={"commands": True, "policies": False})
    try:
        s.wait_running(states=500)
        assert s.probe.wait_planner_ready(180), s.logs()
        m = model()
        q0 = current_position(s.probe)
        target = max((_target(m, 0.5, sign) for sign in (1.0, -1.0)),
                     key=lambda t: np.abs(t - q0).max())
        since = s.probe.send_goal(m.joint_names, [target], [6.0], goal_id="rt-restart")
        ack = goal_ack(s.probe, "rt-restart", timeout=120, since=since)
        assert ack is not None and not is_rejection(ack), (ack, s.logs())
        start_ns = int(ack.values["start_time_ns"])
        assert s.probe.wait_for(lambda: _stamp_ns(s.probe) > start_ns + 1_000_000_000, 60)
        if replan_rate:
            # stopped, not killed: a killed reader stays matched for the DDS lease (20 s on
            # Fast DDS), and the planner skips re-plans until it has acknowledged the last one
            assert s.stop("controller") == 0
        else:
            s["controller"].kill9()
        time.sleep(1.0)  # the sim's safe action brakes the arm
        since = time.perf_counter()
        s.start("controller")
        st = rejection(s.probe, since, 0)  # the restarted controller's first
        assert st is not None and "max_policy_lateness" in st.message, s.logs()
        if replan_rate:
            assert "re-plans a move that began" in st.message, st.message
        held = wait_until_still(s.probe, tol=1e-3, timeout=60)
        assert controller_status(s.probe, lambda x: x.values.get("state") == "holding",
                                 since=since) is not None, s.logs()
        time.sleep(2.0)  # past where the plan would have taken it meanwhile
        q_end = current_position(s.probe)
        assert np.abs(q_end - held).max() < 5e-3, "the arm moved on without a plan"
        assert np.abs(q_end - target).max() > 0.1, "it went on to the old target"
        assert_invariant(s.probe, m)
        last = s.probe.latest_status("controller")
        assert last is not None and int(last.values["bad_policies"]) == 1, last.values
        if replan_rate:  # the planner went on re-planning the move: ignored, not errors
            assert int(last.values["replans_ignored"]) > 0, last.values
    finally:
        s.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    # paced so that the probe (a Python subscriber of states and commands) keeps up with the
    # loop: its stamps are the tests' clock
    s = Stack(tmp_path_factory.mktemp("controller_safety"),
              params={"sim_arm": {"lockstep_max_rate": 400.0},
                      # a 12 s horizon: the byte cap (16 MB) is cheap to exceed over DDS
                      "controller": {"diagnostics_rate": 5.0, "max_policy_horizon": 12.0}},
              probe_kw={"commands": True, "policies": True})
    try:
        s.wait_running()
        assert s.probe.wait_planner_ready(180), s.logs()
        s.model = model()
        s.peer = Peer(s.probe, s.model)
        yield s
    finally:
        s.close()


def _move(stack, goal_id: str, target, duration: float) -> int:
    """Send a goal, wait for its acceptance; the plan's start (ns, sim time)."""
    probe, m = stack.probe, stack.model
    since = probe.send_goal(m.joint_names, [target], [duration], goal_id=goal_id)
    ack = goal_ack(probe, goal_id, timeout=120, since=since)
    assert ack is not None and not is_rejection(ack), (ack, stack.logs())
    return int(ack.values["start_time_ns"])


def _wait_stamp(stack, t_ns: int, timeout: float = 180.0) -> None:
    """Wait until the probe has received the joint state stamped ``t_ns`` (it may lag the
    sim: waits relative to its own last stamp could end before a plan even started)."""
    assert stack.probe.wait_for(lambda: _stamp_ns(stack.probe) >= t_ns, timeout), stack.logs()


def _held(stack):
    """Wait until the arm is still; the posture."""
    return wait_until_still(stack.probe, tol=1e-4, timeout=180)


# ---- hostile policies ------------------------------------------------------------------------

def _reach_policy(m, plan_id: int, start_ns: int) -> np.ndarray:
    from aac_ros.core.policy import Policy
    from aac_ros.core.aac_problem import ReachWeights, reach_problem
    from aac_ros.core.riccati import solve

    target = _target(m, 0.2)
    problem = reach_problem(target[None, :], np.array([0.5]), dt=1e-3, window=0.3,
                            weights=ReachWeights())
    return Policy.from_solution(solve(problem), problem.y[:, :, 0], target, plan_id,
                                start_ns).to_array("full")


HOSTILE = {
    "absurd header (start 1e300 s, dt 5e-324)": ("start_time|dt|malformed",
                                                 {2: 1e300, 4: 5e-324}),
    "start an hour ahead": ("start_time", {2: "+3600"}),
    "dt of 2 ms": ("dt", {4: 2e-3}),
    "targets outside the limits": ("target_out_of_limits", {"xi": 5.0}),
    "gains of 1e300": ("bounds", {"w2": 1e300}),
    "NaN in the body": ("malformed", {"nan": True}),
    "wrong joint count": ("malformed|joint_count", {5: 6.0}),
    "one value longer than the byte cap": ("size", {"pad": True}),
    "a re-plan of a move begun 10 s ago": ("start_time", {"first_step": 10_000.0}),
    "a fractional first step": ("malformed", {"first_step": 0.5}),
}


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_policy_is_rejected_and_the_arm_keeps_holding(stack, case):
    probe, m, peer = stack.probe, stack.model, stack.peer
    q_before = _held(stack)
    expect, edits = HOSTILE[case]
    now = _stamp_ns(probe)
    data = _reach_policy(m, 90_000 + len(peer.policy_pubs), now + 100 * MS)
    n, H = m.n, header_values(data[0], m.n)
    C = 3 * n + 3
    body = data[H:].reshape(-1, n, C)
    for key, value in edits.items():
        if key == "xi":
            body[:, :, C - 2] += value
        elif key == "w2":
            body[:, :, 1:3 * n + 1] *= value
        elif key == "first_step":
            data[H - 1] = value
        elif key == "nan":
            body[5, 2, 3] = np.nan
        elif key == "pad":  # the longest acceptable message (12 s of full rows), and one more
            data = np.concatenate([data, np.zeros(message_values(n, 12000) + 1 - data.size)])
        elif value == "+3600":
            data[2] += 3600
        else:
            data[key] = value
    before, since = bad_policies(probe), time.perf_counter()
    peer.policy(data)
    st = rejection(probe, since, before)
    assert st is not None and st.level == 2, stack.logs()
    assert any(f"bad policy: {code}:" in st.message for code in expect.split("|")), st
    stack.wait_sim(0.5, timeout=180)
    assert stack.alive("controller"), stack.logs()
    q_after = current_position(probe)
    assert np.abs(q_after - q_before).max() < 1e-3, "the arm moved on a rejected policy"
    assert_invariant(probe, m)
    peer.withdraw()


def _peak_rss_mb(pid: int) -> float:
    """The process's peak resident memory so far (VmHWM), MB."""
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024


def test_small_policy_claiming_a_huge_body_is_refused_without_the_memory(stack):
    """Per-joint rows (6 values) are expanded into (T, n, 3n) gains: 1 MB that claims 1000
    joints would need 480 MB. The header is checked first, so it costs nothing."""
    probe, m, peer = stack.probe, stack.model, stack.peer
    q_before = _held(stack)
    pid = stack["controller"].pid
    peak0 = _peak_rss_mb(pid)
    n, steps = 1000, 20
    data = np.zeros(8 + n + steps * n * 6)
    data[:8] = (2.0, 91_000, 0, 0, 1e-3, n, steps, 6)
    for k in range(3):
        data[1] = 91_000 + k
        before, since = bad_policies(probe), time.perf_counter()
        peer.policy(data)
        st = rejection(probe, since, before)
        assert st is not None and "bad policy: joint_count:" in st.message, stack.logs()
    # the periodic status repeats the rejection for a while (a monitor that subscribed late
    # sees it), then says holding at OK again: nothing is wrong with the arm
    periodic = controller_status(probe, lambda s: "ticks" in s.values and s.level == 2
                                 and s.message.startswith("bad policy: joint_count:"),
                                 timeout=30, since=since)
    assert periodic is not None, stack.logs()
    calm = controller_status(probe, lambda s: "ticks" in s.values and s.level == 0
                             and s.values.get("state") == "holding", timeout=60,
                             since=periodic.wall)
    assert calm is not None, stack.logs()
    assert calm.wall - st.wall > 2.0, (calm.wall - st.wall)  # the 3 s of the controller
    assert stack.alive("controller"), stack.logs()
    assert _peak_rss_mb(pid) - peak0 < 100, (peak0, _peak_rss_mb(pid))  # one would be 480 MB
    assert np.abs(current_position(probe) - q_before).max() < 1e-3
    assert_invariant(probe, m)
    peer.withdraw()


def test_restarted_controller_survives_a_latched_hostile_policy(stack):
    probe, m, peer = stack.probe, stack.model, stack.peer
    q_before = _held(stack)
    data = _reach_policy(m, 99_001, _stamp_ns(probe) + 100 * MS)
    data[2], data[4] = 1e300, 5e-324
    peer.policy(data)
    stack.stop("controller")
    since = time.perf_counter()
    stack.start("controller")
    st = rejection(probe, since, 0)  # the restarted controller's first
    assert st is not None, stack.logs()
    cmds = probe.cmd_count
    stack.wait_sim(0.5, timeout=180)
    assert stack.alive("controller") and probe.cmd_count > cmds, stack.logs()
    assert np.abs(current_position(probe) - q_before).max() < 1e-2
    assert_invariant(probe, m)
    peer.withdraw()


# ---- untrusted states ---------------------------------------------------------------------------

def _odd_state(m, case: str, t_ns: int, q: np.ndarray):
    v = np.zeros(m.n)
    q = q.copy()
    if case == "NaN position":
        q[2] = np.nan
        return t_ns, q, v, "state_not_finite"
    if case == "inf velocity":
        v[4] = np.inf
        return t_ns, q, v, "state_not_finite"
    if case == "position far outside the limits":
        q[0] = m.position_upper[0] + 3.0
        return t_ns, q, v, "state_out_of_range"
    if case == "stamped an hour ahead":
        return t_ns + 3600 * 10**9, q, v, "stamp_leap"
    if case == "stamped in the past":
        return max(0, t_ns - 10**9), q, v, "stamp_backwards"
    raise AssertionError(case)


STATES = ["NaN position", "inf velocity", "position far outside the limits",
          "stamped an hour ahead", "stamped in the past"]


@pytest.mark.parametrize("case", STATES)
def test_untrusted_state_mid_move_faults_and_the_arm_holds(stack, case):
    probe, m, peer = stack.probe, stack.model, stack.peer
    q0 = _held(stack)
    target = _target(m, 0.25, 1.0 if np.abs(q0 - _target(m, 0.25)).max() > 0.2 else -1.0)
    with probe.lock:
        probe.js_log = []
    start = _move(stack, f"mid-{STATES.index(case)}", target, 2.0)
    _wait_stamp(stack, start + 600 * MS)  # mid-flight
    t_ns = _stamp_ns(probe)
    q_mid = current_position(probe)
    assert np.abs(q_mid - q0).max() > 0.02, "the arm did not move"
    t_bad, q_bad, v_bad, reason = _odd_state(m, case, t_ns, q_mid)
    faults_before = _faults(probe)
    since = time.perf_counter()
    peer.state(t_bad, q_bad, v_bad)
    # the immediate report of this fault (not an earlier one with the same reason)
    st = controller_status(probe, lambda s: s.level == 2 and s.values.get("fault") == reason
                           and int(s.values.get("faults", 0)) > faults_before, since=since)
    assert st is not None, f"no ERROR {reason}\n{stack.logs()}"
    fault_ns = int(st.values["last_fault_stamp_ns"])
    _wait_stamp(stack, start + 2500 * MS)  # the plan would have reached its target by now
    q_end = wait_until_still(probe, timeout=180)
    with probe.lock:
        log, probe.js_log = list(probe.js_log), None
    # where the arm was when the controller faulted (the newest trusted state then)
    at_fault = [q for t, q in log if t == fault_ns and np.all(np.isfinite(q))]
    assert at_fault, f"the probe has no state at the fault's stamp {fault_ns}"
    q_fault = at_fault[0]
    assert stack.alive("controller") and stack.alive("sim_arm"), stack.logs()
    # the plan was dropped: the arm stopped (the hold brakes it from mid-flight speed) well
    # short of the target the plan was heading for
    remaining = np.abs(target - q_fault).max()
    assert remaining > 0.1, "the fault came too late in the move to tell"
    assert np.abs(q_end - q_fault).max() < 0.5 * remaining, (q_end, q_fault, target)
    assert np.abs(q_end - target).max() > 0.05
    assert_invariant(probe, m)
    ok = controller_status(probe, lambda s: s.level == 0 and s.values.get("state") == "holding",
                           since=time.perf_counter())
    assert ok is not None, "the controller did not leave the safe state on good data"


# ---- delayed pre-emption ------------------------------------------------------------------------

@pytest.mark.parametrize("restart_planner", [False, True], ids=["same planner", "restarted"])
def test_delayed_preemption_holds_the_current_posture_until_its_start(stack, restart_planner):
    """B arrives while A is in flight and starts later: until B's start the arm holds the
    posture it had when B arrived — not A's target, nor where A started. Also when B comes
    from a restarted planner (whose plan ids must not collide with A's: B would be taken as
    a re-plan of A, and A would go on)."""
    probe, m = stack.probe, stack.model

    def restart():  # A and B are each the first plan of a planner run
        assert stack.stop("planner") == 0, stack.logs()
        since = time.perf_counter()
        stack.start("planner")
        assert probe.wait_planner_ready(180), stack.logs()
        # ready to plan: it has a joint state (else a goal is rejected no_state)
        assert probe.wait_status(lambda st: st.name == DIAG_PLANNER and st.message == "ready",
                                 180, since) is not None, stack.logs()

    if restart_planner:
        restart()
    q0 = _held(stack)
    a = max((_target(m, 0.4, sign) for sign in (1.0, -1.0)), key=lambda t: np.abs(t - q0).max())
    tag = "-restart" if restart_planner else ""
    since = probe.send_goal(m.joint_names, [a], [9.5 if restart_planner else 3.0],
                            goal_id=f"pre-delay-A{tag}")
    a_ack = goal_ack(probe, f"pre-delay-A{tag}", timeout=120, since=since)
    assert a_ack is not None and not is_rejection(a_ack), (a_ack, stack.logs())
    a_start = int(a_ack.values["start_time_ns"])
    _wait_stamp(stack, a_start + 500 * MS)
    if restart_planner:
        restart()
    # after B's arrival even if the probe lags the sim by 1.5 s
    b_start = max(a_start, _stamp_ns(probe)) + 2500 * MS
    b = _target(m, 0.1)
    since = probe.send_goal(m.joint_names, [b], [0.5], goal_id=f"pre-delay-B{tag}",
                            start_ns=b_start)
    ack = goal_ack(probe, f"pre-delay-B{tag}", timeout=120, since=since)
    assert ack is not None and not is_rejection(ack), ack
    assert ack.values["plan_id"] != a_ack.values["plan_id"]
    with probe.lock:
        probe.js_log = []
    _wait_stamp(stack, b_start + 10 * MS)
    with probe.lock:
        log, probe.js_log = list(probe.js_log), None
    before_b = np.array([q for t, q in log if b_start - 300 * MS <= t <= b_start])
    assert before_b.size, "no states before B's start"
    assert np.abs(before_b - before_b[-1]).max() < 5e-3, "the arm was not held before B"
    assert np.abs(before_b[-1] - a).max() > 0.1, "it went on to A's target"
    assert np.abs(before_b[-1] - q0).max() > 0.02, "it went back to where A started"
    q_end = wait_until_still(probe, timeout=180)
    assert np.abs(q_end - b).max() < 5e-3
    assert_invariant(probe, m)


# ---- run-time parameters -------------------------------------------------------------------------

def test_effort_scale_at_run_time_is_checked_and_takes_effect(stack):
    from test_params_runtime import ParamClient

    SCALE = 0.1
    probe, m = stack.probe, stack.model
    client = ParamClient()
    try:
        for bad in (-5.0, 0.0, 1.5, "strong"):
            res = client.set_one("controller", "effort_scale", bad)
            assert not res.successful and "effort_scale" in res.reason, (bad, res)
        assert client.get("controller", "effort_scale") == [1.0]
        res = client.set_one("controller", "use_sim_time", False)
        assert not res.successful and "use_sim_time" in res.reason
        res = client.set_one("controller", "max_stamp_gap", 9.0)  # read-only
        assert not res.successful and res.reason
        for bad in (1e-300, 1e11, 1e300):  # a watchdog that cannot work is refused
            res = client.set_one("controller", "state_timeout", bad)
            assert not res.successful and "state_timeout" in res.reason, (bad, res)
        res = client.set_one("controller", "state_timeout", 0.6)
        assert res.successful, res.reason
        assert client.get("controller", "state_timeout") == [0.6]
        res = client.set_one("controller", "effort_scale", SCALE)
        assert res.successful, res.reason
        assert client.get("controller", "effort_scale") == [SCALE]
        q0 = _held(stack)
        with probe.lock:
            probe.cmd_abs_max = None
        far = max((_target(m, 0.5, sign) for sign in (1.0, -1.0)),
                  key=lambda t: np.abs(t - q0).max())
        start = _move(stack, "scaled-fast", far, 0.3)
        _wait_stamp(stack, start + 500 * MS)
        with probe.lock:
            peak = probe.cmd_abs_max.copy()
        assert np.all(peak <= SCALE * m.effort_limit + 1e-9), (peak, SCALE * m.effort_limit)
        assert np.any(peak >= SCALE * m.effort_limit - 1e-9), "never saturated: test too weak"
    finally:
        client.set_one("controller", "effort_scale", 1.0)
        client.close()
    wait_until_still(probe, timeout=180)


# ---- the clock restarts --------------------------------------------------------------------------

def test_sim_restart_drops_the_plan_and_no_old_plan_runs_again(stack):
    """The sim restarts mid-move (its clock starts at 0 again): the controller drops the plan
    and holds; a controller restarted with it never runs the plan of the earlier run."""
    probe, m = stack.probe, stack.model
    q0 = _held(stack)
    target = _target(m, 0.35, 1.0 if np.abs(q0 - _target(m, 0.35)).max() > 0.2 else -1.0)
    start = _move(stack, "before-restart", target, 1.5)
    _wait_stamp(stack, start + 300 * MS)
    stack.stop("sim_arm")
    since = time.perf_counter()
    stack.start("sim_arm")
    st = controller_status(probe, lambda s: s.values.get("last_fault", "").split(":")[0] in (
        "stamp_backwards", "clock_restarted"), since=since)
    assert st is not None, stack.logs()
    stack.wait_running()
    q_new = current_position(probe)  # the restarted sim's initial posture
    stack.wait_sim(2.0, timeout=180)
    q = current_position(probe)
    assert np.abs(q - q_new).max() < 1e-2, "the arm moved after the clock restarted"
    # restart the controller too: it gets the planner's latched message again
    stack.stop("controller")
    stack.start("controller")
    stack.wait_sim(2.5, timeout=240)  # beyond the old plan's start and end in the new timeline
    assert np.abs(current_position(probe) - q_new).max() < 1e-2, \
        "a restarted controller ran the plan of the earlier run"
    assert stack.alive("controller") and stack.alive("sim_arm")
    assert_invariant(probe, m)
