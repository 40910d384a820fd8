"""Integration tests: sim_arm, controller and planner as real processes over DDS.

The lockstep stack is started once for the module (no recorder); the tests run in file order:
holding without a plan, a reach, rejected goals. Then the real-time loop, the CLIs' errors and
the demo. Every process is stopped in ``finally`` blocks (SIGINT, then SIGKILL).
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
import rclpy
import rclpy.executors
import rclpy.parameter
from diagnostic_msgs.msg import DiagnosticArray

from aac_ros.nodes.send_goal import GoalClient
from aac_ros.stack import Stack, node_command
from aac_ros.topics import (COMMANDS, DIAGNOSTICS, DIAG_CONTROLLER, DIAG_SIM_ARM, GOAL, GOAL_ACK,
                            JOINT_STATES, POLICY)

JOINTS = ["shoulder_flexion", "shoulder_abduction", "shoulder_rotation", "elbow_flexion",
          "elbow_pronation", "wrist_flexion", "wrist_deviation"]
Q0 = np.array([0.3, 0.4, 0.0, 1.3, 0.0, 0.0, 0.0])  # config/sim_arm.yaml initial_positions
MRAD = 1e-3


class StateLog:
    """Every joint state the test receives: stamp (ns) → positions (model order)."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.q: list[list[float]] = []

    def __call__(self, msg) -> None:
        idx = [list(msg.name).index(j) for j in JOINTS]
        self.t.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        self.q.append([msg.position[i] for i in idx])

    def between(self, t0_ns: int, t1_ns: int) -> np.ndarray:
        t = np.asarray(self.t)
        keep = (t >= t0_ns) & (t <= t1_ns)
        return np.asarray(self.q)[keep]


class DiagLog:
    def __init__(self) -> None:
        self.statuses: list = []

    def __call__(self, msg: DiagnosticArray) -> None:
        self.statuses.extend(msg.status)

    def latest(self, name: str):
        for st in reversed(self.statuses):
            if st.name == name:
                return st
        return None


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


@pytest.fixture(scope="class")
def lockstep(tmp_path_factory):
    out = tmp_path_factory.mktemp("stack")
    # paced at half real time (as the demo): the test's own Python subscriber must take every
    # state (a 2000-deep queue) while the machine may be loaded
    stack = Stack(out, "lockstep", record=False, log_to_files=True, env=dict(os.environ),
                  extra={"sim_arm": ["-p", "lockstep_max_rate:=500.0"]})
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    # sim time: goal start times from /clock (the latest tick), not the (deep) state queue
    node = rclpy.create_node("test_stack", context=ctx, parameter_overrides=[
        rclpy.parameter.Parameter("use_sim_time", rclpy.parameter.Parameter.Type.BOOL, True)])
    states = StateLog()
    diags = DiagLog()
    try:
        stack.start()
        client = GoalClient(node, on_state=states)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS, diags, 100)
        ok = client.wait_until(lambda: bool(stack.dead()) or (
            client.planner_ready() and client.state_ns >= 0
            and node.get_clock().now().nanoseconds > 0), 120.0)
        assert ok and not stack.dead(), f"stack did not come up: {stack.dead()}; logs in {out}"
        yield stack, client, states, diags
    finally:
        stack.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _wait_robot_time(client: GoalClient, t_ns: int, timeout: float = 60.0) -> None:
    assert client.wait_until(lambda: client.state_ns >= t_ns, timeout), \
        f"robot time stuck at {client.state_ns * 1e-9:.3f} s"


class TestLockstep:
    """One lockstep stack (class-scoped fixture) for these tests, stopped before the others."""

    def test_controller_holds_without_plan(self, lockstep):
        stack, client, states, diags = lockstep
        t0 = client.state_ns
        _wait_robot_time(client, t0 + 500_000_000)  # 0.5 s of sim time
        q = states.between(t0, client.state_ns)
        assert len(q) > 400  # lockstep: every tick arrives
        drift = np.abs(q - Q0).max()
        assert drift < 1e-4, f"arm drifted {drift:.2e} rad while holding with no plan"
        # the sim's counters are published and the loop advanced
        # a report from after the first tick (one from before it, still "idle", may come first)
        def ticked() -> dict | None:
            status = diags.latest(DIAG_CONTROLLER)
            values = {} if status is None else {kv.key: kv.value for kv in status.values}
            return values if int(values.get("ticks", 0)) > 0 else None
        assert client.wait_until(lambda: ticked() is not None, 10.0), \
            "no controller report after its first tick"
        assert ticked()["state"] == "holding"


    def test_lockstep_reach_within_1_mrad(self, lockstep):
        stack, client, states, diags = lockstep
        target = Q0.copy()
        target[[0, 3, 5]] = [0.7, 0.9, 0.2]  # shoulder flexion, elbow flexion, wrist flexion
        # send first waits until every subscriber has matched: leave room before the start
        start_ns = client.node.get_clock().now().nanoseconds + 2_000_000_000
        ack = client.send("reach-1", JOINTS, [target], [0.8], start_ns, timeout=20.0)
        assert ack is not None and ack.accepted, ack
        assert ack.start_ns == start_ns and abs(ack.start_time - start_ns * 1e-9) < 1e-6
        t_window = start_ns + 800_000_000
        _wait_robot_time(client, t_window + 350_000_000)
        q = states.between(t_window, t_window + 300_000_000)  # the task window
        assert len(q) > 250
        err = np.abs(q - target).max(axis=1)
        assert err[-1] < MRAD, f"end-of-window error {err[-1] * 1e3:.3f} mrad"
        assert (err < MRAD).mean() > 0.5, "less than half of the window within 1 mrad"
        # the arm really moved (more than 0.3 rad on the elbow)
        moved = states.between(start_ns - 1_000_000, start_ns)
        assert abs(moved[-1][3] - 1.3) < 1e-3 and abs(q[-1][3] - 0.9) < 1e-3


    @pytest.mark.parametrize("joint_names, positions, times, reason, fragment", [
        (JOINTS, [[0.3, 0.4, 0.0, 9.0, 0.0, 0.0, 0.0]], [0.8], "outside_limits", "elbow_flexion"),
        (JOINTS[:-1] + ["tail"], [[0.3, 0.4, 0.0, 1.0, 0.0, 0.0, 0.0]], [0.8], "unknown_joint",
         "'tail'"),
        (JOINTS, [[0.3, 0.4, 0.0, 1.0, 0.0, 0.0, 0.0]], [-0.5], "bad_time", "negative"),
        (JOINTS, [[0.3, 0.4, 0.0, 1.0, 0.0, 0.0, 0.0]], [50.0], "horizon", "max_horizon"),
    ])
    def test_rejected_goal_is_reported_and_arm_does_not_move(
            self, lockstep, joint_names, positions, times, reason, fragment):
        stack, client, states, diags = lockstep
        t0 = client.state_ns
        q_before = np.asarray(states.q[-1])
        gid = f"bad-{reason}"
        ack = client.send(gid, joint_names, positions, times, 0, timeout=20.0)
        assert ack is not None and not ack.accepted
        assert ack.values["reason"] == reason and ack.values["result"] == "rejected"
        assert fragment in ack.message

        def find():
            return next((s for s in reversed(diags.statuses) if s.name == GOAL_ACK
                         and {kv.key: kv.value for kv in s.values}.get("goal_id") == gid), None)

        assert client.wait_until(lambda: find() is not None, 5.0)
        st = find()
        assert st.message == ack.message
        assert st.level == bytes([2])  # ERROR
        _wait_robot_time(client, t0 + 300_000_000)
        q = states.between(t0, client.state_ns)
        assert np.abs(q - q_before).max() < MRAD


    def test_hand_goal_reaches_the_point(self, lockstep):
        """/aac/goal_point (PointStamped): IK in the planner, then planned like a joint goal."""
        from aac_ros.core.model import ArmModel

        stack, client, states, diags = lockstep
        arm = ArmModel.default()
        q_now = np.array([client.posture[j] for j in arm.joint_names])
        target = arm.hand_position(q_now) + np.array([0.04, 0.03, 0.05])
        # send_point first waits until every subscriber has matched: leave room before the start
        start_ns = client.node.get_clock().now().nanoseconds + 2_000_000_000
        ack = client.send_point(target, start_ns, frame_id="base_link", timeout=20.0)
        assert ack is not None and ack.accepted, ack
        assert ack.goal_id.startswith("point-") and ack.start_ns == start_ns
        assert np.allclose([float(c) for c in ack.values["hand_target"].split()], target,
                           atol=1e-5)
        end_ns = start_ns + 1_000_000_000 + 300_000_000   # point_goal_duration + task window
        _wait_robot_time(client, end_ns)
        q = states.between(end_ns - 50_000_000, end_ns)[-1]
        q_model = np.asarray(q)[[JOINTS.index(j) for j in arm.joint_names]]
        miss = np.linalg.norm(arm.hand_position(q_model) - target)
        assert miss < 1e-3, f"hand {miss * 1e3:.2f} mm from the point"

    @pytest.mark.parametrize("xyz, frame, reason", [
        ([2.0, 0.0, 0.0], "", "unreachable"),
        ([0.3, -0.1, -0.2], "world", "unknown_frame"),
    ])
    def test_rejected_hand_goal_is_reported_and_arm_does_not_move(self, lockstep, xyz, frame,
                                                                  reason):
        stack, client, states, diags = lockstep
        t0 = client.state_ns
        q_before = np.asarray(states.q[-1])
        ack = client.send_point(xyz, 0, frame_id=frame, timeout=20.0)
        assert ack is not None and not ack.accepted
        assert ack.values["reason"] == reason and ack.values["result"] == "rejected"
        _wait_robot_time(client, t0 + 300_000_000)
        q = states.between(t0, client.state_ns)
        assert np.abs(q - q_before).max() < MRAD

    def test_send_goal_cli_exit_codes(self, lockstep, ros_env, python, tmp_path):
        ok = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", "--joints",
                             "wrist_deviation", "--positions", "0.05", "--time", "0.5"],
                            env=ros_env, capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0, ok.stderr
        assert "accepted" in ok.stdout
        bad = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", "--joints",
                              "wrist_deviation", "--positions", "3.0", "--time", "0.5"],
                             env=ros_env, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 1 and "rejected" in bad.stdout and "wrist_deviation" in bad.stdout
        f = tmp_path / "broken.yaml"
        f.write_text("goals: [\n")
        broken = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", str(f)],
                                env=ros_env, capture_output=True, text=True, timeout=60)
        assert broken.returncode == 2
        assert broken.stderr.strip().count("\n") == 0 and str(f) in broken.stderr
        assert "Traceback" not in broken.stderr
        far = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", "--point",
                              "2,0,0"], env=ros_env, capture_output=True, text=True, timeout=60)
        assert far.returncode == 1 and "rejected" in far.stdout and "mm away" in far.stdout
        short = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", "--point",
                                "1,2"], env=ros_env, capture_output=True, text=True, timeout=60)
        assert short.returncode == 2 and "X,Y,Z" in short.stderr
        forever = subprocess.run([python, "-m", "aac_ros.cli", "run", "send_goal", "--joints",
                                  "wrist_deviation", "--positions", "0.05", "--time", "0.5",
                                  "--timeout", "-1"], env=ros_env, capture_output=True,
                                 text=True, timeout=60)
        assert forever.returncode == 2 and "--timeout" in forever.stderr, forever.stderr


def test_params_file_with_wrong_type_is_one_line_error(ros_env, python, tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("sim_arm:\n  ros__parameters:\n    noise_c: lots\n")
    # (only this params file: rcl silently keeps the first file's type when a later file
    # gives the same parameter another type)
    cmd = [python, "-m", "aac_ros.cli", "run", "sim_arm", "--ros-args", "--params-file"]
    r = subprocess.run(cmd + [str(f)], env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if "RTPS" not in ln]
    assert len(err) == 1 and "noise_c" in err[0] and "number" in err[0], r.stderr
    g = tmp_path / "bad_mode.yaml"
    g.write_text("sim_arm:\n  ros__parameters:\n    mode: fast\n")
    r = subprocess.run(cmd + [str(g)], env=ros_env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "lockstep, realtime" in r.stderr and "Traceback" not in r.stderr
    h = tmp_path / "bad_sim_time.yaml"  # read by rclpy's TimeSource, not by declare()
    h.write_text("controller:\n  ros__parameters:\n    use_sim_time: perhaps\n")
    r = subprocess.run([python, "-m", "aac_ros.cli", "run", "controller", "--ros-args",
                        "--params-file", str(h)], env=ros_env, capture_output=True, text=True,
                       timeout=60)
    err = [ln for ln in r.stderr.splitlines() if "RTPS" not in ln]
    assert r.returncode == 2 and len(err) == 1 and "use_sim_time" in err[0], r.stderr


def _fifo_permitted(python: str) -> bool:
    """Whether a process here may switch itself to SCHED_FIFO."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([python, "-c", code], capture_output=True).returncode == 0


def test_realtime_loop_runs_and_counts(ros_env, python):
    procs = []
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_rt", context=ctx)
    diags = DiagLog()
    node.create_subscription(DiagnosticArray, DIAGNOSTICS, diags, 100)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        procs.append(subprocess.Popen(node_command("sim_arm", ["-p", "mode:=realtime",
                                                               "-p", "realtime_priority:=20"],
                                                   python),
                                      env=ros_env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        procs.append(subprocess.Popen(node_command("controller", [], python), env=ros_env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        end = time.monotonic() + 14.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        sim = diags.latest(DIAG_SIM_ARM)
        ctl = diags.latest(DIAG_CONTROLLER)
        assert sim is not None and ctl is not None, diags.statuses[-5:]
        v = {kv.key: kv.value for kv in sim.values}
        assert v["mode"] == "realtime"
        ticks = int(v["ticks"])
        assert ticks > 200, v
        # missing = ticks whose state had no answer by the next tick; late = answers that came
        # after their tick (so at most one per missing tick, plus the one in flight)
        missing, late = int(v["missing_commands"]), int(v["late_commands"])
        assert 0 <= missing <= ticks and 0 <= late <= missing + 1, v
        # answers within dt of their state, timed by the sim: never more than the answered ones
        assert 0 < int(v["answered_within_dt"]) <= ticks - missing + 1, v
        assert 0 < float(v["latency_median_us"]) <= float(v["latency_p99_us"]), v
        print("realtime sim diagnostics:", v)
        # SCHED_FIFO where this machine permits it (root / CAP_SYS_NICE), else a warning and 0
        assert int(v["realtime_priority"]) == (20 if _fifo_permitted(python) else 0), v
        c = {kv.key: kv.value for kv in ctl.values}
        assert int(c["ticks"]) > 100 and c["state"] in ("holding", "tracking"), c
        assert 0 < float(c["compute_median_us"]) <= float(c["callback_median_us"]), c
        assert int(c["realtime_priority"]) == 0, c  # not asked for
        # watchdog: stop the simulator -> the controller reports the fault (state_timeout 0.5 s)
        _stop(procs[:1])
        end = time.monotonic() + 5.0
        while time.monotonic() < end and diags.latest(DIAG_CONTROLLER).message != \
                "fault: no joint states":
            ex.spin_once(timeout_sec=0.1)
        st = diags.latest(DIAG_CONTROLLER)
        assert st.message == "fault: no joint states" and st.level == bytes([2])
    finally:
        _stop(procs)
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def test_up_stops_all_children_on_sigint(ros_env, python, tmp_path):
    p = subprocess.Popen([python, "-m", "aac_ros.cli", "up", "--out", str(tmp_path / "run")],
                         env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    try:
        end = time.monotonic() + 120.0  # all four nodes up (the planner's warm-up is slowest)
        while time.monotonic() < end and not any("[planner]: ready" in ln for ln in lines):
            assert p.poll() is None, "".join(lines)
            time.sleep(0.2)
        time.sleep(1.0)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=30)
        reader.join(10)
        out = "".join(lines)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, out
    line = next(ln for ln in out.splitlines() if "aac-ros up: stopped" in ln)
    codes = dict(kv.split("=") for kv in line.split("(")[1].rstrip(")").split(", "))
    assert set(codes) == {"sim_arm", "controller", "planner", "recorder"}
    assert all(c == "0" for c in codes.values()), line
    assert (tmp_path / "run" / "bag" / "metadata.yaml").is_file()


def test_demo_prints_summary_and_writes_bag(ros_env, python, tmp_path):
    goals = tmp_path / "goals.yaml"
    goals.write_text("goals:\n"
                     "  - id: to-T3\n    start_delay: 0.3\n    settle: 0.1\n"
                     "    points: [{time: 0.7, target: T3}]\n"
                     "  - id: elbow\n    start_delay: 0.3\n    settle: 0.1\n"
                     "    joints: [elbow_flexion]\n    points: [{time: 0.6, positions: [1.2]}]\n")
    env = dict(ros_env)
    env.pop("ROS_DOMAIN_ID")  # the demo picks a random one
    r = subprocess.run([python, "-m", "aac_ros.cli", "demo", "--out", str(tmp_path / "demo"),
                        "--goals", str(goals)], env=env, capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines()
            if ln.startswith(("to-T3", "elbow"))}
    assert set(rows) == {"to-T3", "elbow"}, r.stdout
    for name, cols in rows.items():
        end_err_mrad, energy = float(cols[3]), float(cols[5])
        assert end_err_mrad < 1.0, r.stdout
        assert energy > 0.0
        got, expected = (int(v) for v in cols[7].split("/"))
        assert got >= 0.95 * expected, f"the bag lacks joint states of move {name}"
    assert "ROS_DOMAIN_ID=" in r.stdout
    assert (tmp_path / "demo" / "bag" / "metadata.yaml").is_file()


def test_demo_summary_matches_direct_sums():
    """summarise_move against sums written out here (no ROS): 1 ms samples, ZOH torques."""
    from types import SimpleNamespace

    from aac_ros.nodes.common import load_model
    from aac_ros.stack import _Recorder, summarise_move

    model = load_model("")
    rng = np.random.default_rng(0)
    rec = _Recorder(model.joint_names)
    names = list(reversed(model.joint_names))  # another order than the model's
    start_ns, dt, T = 2_000_000_000, 1e-3, 1300
    q = Q0 + 0.01 * rng.standard_normal((T, 7))
    tau = rng.standard_normal((T, 7))
    for k in range(T):
        stamp = SimpleNamespace(sec=(start_ns + k * 1_000_000) // 1_000_000_000,
                                nanosec=(start_ns + k * 1_000_000) % 1_000_000_000)
        rec(SimpleNamespace(name=names, header=SimpleNamespace(stamp=stamp),
                            position=list(q[k][::-1]), effort=list(tau[k][::-1])))
        if k == 500:  # a re-published state is counted once
            rec(SimpleNamespace(name=names, header=SimpleNamespace(stamp=stamp),
                                position=list(q[k][::-1]), effort=list(tau[k][::-1])))
    target = Q0
    r = summarise_move(model, rec, "m", start_ns, [0.8], target, 0.3, dt)
    win = slice(800, 1101)  # stamps start + 0.8 s ... start + 1.1 s inclusive
    move = slice(1, 1101)   # states after the start up to the end of the window
    err = np.abs(q[win] - target)
    assert r.samples == 1100 and r.expected == 1100
    assert r.max_error_mrad == pytest.approx(err.max() * 1e3)
    assert r.final_error_mrad == pytest.approx(err[-1].max() * 1e3)
    assert r.task_error == pytest.approx(np.sum((q[win] - target) ** 2) * dt)
    assert r.energy == pytest.approx(np.sum(tau[move] ** 2) * dt)
    g = np.array([model.gravity_torque(x) for x in q[move]])
    assert r.energy_no_gravity == pytest.approx(np.sum((tau[move] - g) ** 2) * dt)


def test_composed_stack_reaches_goal_and_records(ros_env, python, tmp_path):
    """sim_arm + controller + planner + recorder composed in ONE process (`aac-ros compose`).

    Lockstep with sim time, a reach to within 1 mrad in the task window, then SIGINT: the
    recorder (same process) closes a bag that ``rosbags`` reads, with one command per state.
    """
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "bag"
    proc = subprocess.Popen(
        [python, "-m", "aac_ros.cli", "compose", "sim_arm", "controller", "planner", "recorder",
         "--sim-time", "--set", f"recorder.bag_path={bag}",
         "--set", "sim_arm.lockstep_max_rate=500.0"],  # half real time: the test takes every state
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_compose", context=ctx, parameter_overrides=[
        rclpy.parameter.Parameter("use_sim_time", rclpy.parameter.Parameter.Type.BOOL, True)])
    states = StateLog()
    try:
        client = GoalClient(node, on_state=states)
        assert client.wait_until(lambda: proc.poll() is not None or (
            client.planner_ready() and client.state_ns >= 0
            and node.get_clock().now().nanoseconds > 0), 120.0), "composed stack not up"
        assert proc.poll() is None
        wanted = {"sim_arm", "controller", "planner", "recorder"}  # (node names come with
        assert client.wait_until(lambda: wanted <= set(node.get_node_names()), 60.0), \
            set(node.get_node_names())                          # discovery, a little later)
        target = Q0.copy()
        target[[0, 3]] = [0.6, 1.0]
        start_ns = node.get_clock().now().nanoseconds + 2_000_000_000  # (send waits to match)
        ack = client.send("composed-1", JOINTS, [target], [0.7], start_ns, timeout=20.0)
        assert ack is not None and ack.accepted, ack
        t_window = start_ns + 700_000_000
        _wait_robot_time(client, t_window + 320_000_000)
        q = states.between(t_window + 250_000_000, t_window + 300_000_000)
        assert len(q) > 40
        err = np.abs(q - target).max()
        assert err < MRAD, f"composed stack: {err * 1e3:.3f} mrad at the end of the window"
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert "Traceback" not in out
    counts: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for conn, _t, _raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    assert counts.get(POLICY) == 1 and counts.get(GOAL) == 1, counts
    # lockstep: one command per state; the last state may be unanswered when SIGINT lands
    assert 0 <= counts[JOINT_STATES] - counts[COMMANDS] <= 1, counts


def test_compose_bad_arguments_one_line_error(ros_env, python):
    for args, needle in ((["sim_arm", "replay"], "cannot compose"),
                         (["sim_arm", "sim_arm"], "each node once"),
                         (["sim_arm", "--set", "planner.dt=1"], "not one of the composed"),
                         (["sim_arm", "--set", "nonsense"], "NODE.PARAM=VALUE")):
        r = subprocess.run([python, "-m", "aac_ros.cli", "compose", *args], env=ros_env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
