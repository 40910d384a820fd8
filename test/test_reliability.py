"""Stack-level reliability (issue 5): bad goals, killed nodes, bad files, effort limits.

Real nodes in separate processes over real DDS (the run's own ROS domain, see conftest), a
probe node in this process (``ros_harness.Stack``), real bags read back with ``rosbags`` and
``mcap``. Lockstep sim time unless a test is about real time.
"""
from __future__ import annotations

import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from ros_harness import (Stack, assert_one_line_error, current_position, goal_ack,
                         is_rejection, model, policies_since, reason_of, run_cli,
                         wait_until_still)

from aac_ros.topics import JOINT_STATES


STACK_NODES = ("controller", "planner")


# =============================================================================================
# helpers
# =============================================================================================

def _read_rosbags(bag: Path) -> dict[str, list]:
    """Every message of a bag, deserialized by the independent ``rosbags`` library."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def _mcap_counts(bag: Path) -> dict[str, int]:
    """Per-topic counts read message by message with the ``mcap`` library."""
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    (mcap_file,) = bag.glob("*.mcap")
    with open(mcap_file, "rb") as f:
        for _schema, channel, _msg in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def _metadata_counts(bag: Path) -> dict[str, int]:
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: int(t["message_count"])
              for t in meta["topics_with_message_count"]}
    assert sum(counts.values()) == int(meta["message_count"])
    return {t: n for t, n in counts.items() if n}  # topics seen but never published: 0


def _stamps_ns(msgs) -> np.ndarray:
    return np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs])


def _assert_contiguous_ticks(stamps: np.ndarray, dt_ns: int = 1_000_000) -> None:
    """Lockstep joint states: every tick between the first and last recorded one is there."""
    ticks = np.unique(np.round(stamps / dt_ns).astype(np.int64))
    assert ticks.size >= 2
    missing = np.setdiff1d(np.arange(ticks[0], ticks[-1] + 1), ticks)
    assert missing.size == 0, f"{missing.size} ticks lost, first {missing[:5]}"


def _recording_stack(tmp_path: Path, **kw) -> Stack:
    """sim (lockstep) + recorder, driven by the real controller (the sim steps exactly once per
    answered state)."""
    nodes = ["recorder", "sim_arm", "controller"]
    # paced at half real time: the probe's own Python subscriber must take every state even on
    # a loaded machine (the bag is compared with what it received)
    return Stack(tmp_path, nodes=nodes,
                 params={"recorder": {"chunk_size": 16384},
                         "sim_arm": {"lockstep_max_rate": 500.0}},
                 probe_kw={"answer": False, "commands": False, "policies": False},
                 **kw)


def _wait_recording(stack: Stack, topic: str = JOINT_STATES, timeout: float = 30) -> None:
    rec = stack["recorder"]
    ok = stack.probe.wait_for(lambda: f"recording {topic}" in rec.stderr()
                              or f"recording {topic}" in rec.stdout(), timeout)
    assert ok, stack.logs()


# =============================================================================================
# bad files: one-line error naming the file and the problem, non-zero exit, no traceback
# =============================================================================================

def test_urdf_that_does_not_parse(tmp_path, ros_env):
    bad = tmp_path / "garbage.urdf"
    bad.write_text("<robot name='x'><link name='a'><joint oops")
    r = run_cli("run", "sim_arm", "--ros-args", "-p", f"urdf_path:={bad}", env=ros_env)
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(bad))


def test_urdf_missing_file(tmp_path, ros_env):
    bad = tmp_path / "nope.urdf"
    r = run_cli("run", "sim_arm", "--ros-args", "-p", f"urdf_path:={bad}", env=ros_env)
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(bad))


@pytest.mark.parametrize("exe, key, value", [
    ("sim_arm", "dt", "fast"),
    ("sim_arm", "mode", 3),
    ("sim_arm", "realtime_priority", 150),
    ("controller", "realtime_priority", "high"),
    pytest.param("controller", "state_timeout", "soon"),
    # rclpy's own use_sim_time (declared inside Node.__init__): a one-line error, no traceback
    pytest.param("controller", "use_sim_time", "perhaps"),
])
def test_params_file_with_wrong_type(tmp_path, ros_env, exe, key, value):
    params = tmp_path / "bad.yaml"
    params.write_text(yaml.safe_dump({exe: {"ros__parameters": {key: value}}}))
    r = run_cli("run", exe, "--ros-args", "--params-file", str(params), env=ros_env, timeout=60)
    assert r.returncode != 0, r.stderr
    assert_one_line_error(r.stderr, key)


def _small_bag(path: Path, count: int = 200) -> Path:
    """A real bag of std_msgs/String written by the package's writer (CDR by hand)."""
    import struct

    from aac_ros.bag import BagWriter

    w = BagWriter(path, chunk_size=512)
    w.add_topic("/chatter", "std_msgs/msg/String")
    for i in range(count):
        s = f"message {i}".encode() + b"\0"
        cdr = b"\x00\x01\x00\x00" + struct.pack("<I", len(s)) + s
        w.write("/chatter", cdr, 1_000_000_000 + i * 1_000_000)
    w.close()
    return path


def test_truncated_bag_info_and_replay(tmp_path, ros_env):
    bag = _small_bag(tmp_path / "bag")
    (mcap_file,) = bag.glob("*.mcap")
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: len(data) // 2])
    r = run_cli("bag", "info", str(bag), env=ros_env)
    assert r.returncode == 2
    assert_one_line_error(r.stderr, mcap_file.name)
    assert "repair" in r.stderr  # says what to do
    r = run_cli("run", "replay", "--ros-args", "-p", f"bag_path:={bag}", env=ros_env, timeout=60)
    assert r.returncode == 2, r.stderr
    assert_one_line_error(r.stderr, mcap_file.name)


def test_garbage_bag_info_and_replay(tmp_path, ros_env):
    bag = _small_bag(tmp_path / "bag")
    (mcap_file,) = bag.glob("*.mcap")
    mcap_file.write_bytes(b"this is not an mcap file" * 100)
    for args in (("bag", "info", str(bag)),
                 ("run", "replay", "--ros-args", "-p", f"bag_path:={bag}")):
        r = run_cli(*args, env=ros_env, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert_one_line_error(r.stderr, mcap_file.name)


def test_goal_yaml_with_a_typo(tmp_path, ros_env):
    goal = tmp_path / "goal.yaml"
    goal.write_text("goals:\n  - id: g1\n    pionts:\n"
                    "      - {time: 1.0, positions: [0, 0, 0, 0.5, 0, 0, 0]}\n")
    r = run_cli("run", "send_goal", str(goal), env=ros_env, timeout=60)
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(goal), "pionts")
    goal.write_text("goals: [ {id: g1, points: [ {time: 1.0, positions: [0, 0}] }")  # bad YAML
    r = run_cli("run", "send_goal", str(goal), env=ros_env, timeout=60)
    assert r.returncode != 0
    assert_one_line_error(r.stderr, str(goal), "YAML")


# =============================================================================================
# recorder faults at stack level
# =============================================================================================

def test_recorder_kill9_bag_repairable(tmp_path, ros_env):
    stack = _recording_stack(tmp_path)
    try:
        _wait_recording(stack)
        stack.wait_running()
        stack.wait_sim(1.0, timeout=60)
        stack["recorder"].kill9()
        bag = stack.bag_path
    finally:
        stack.close()
    r = run_cli("bag", "repair", str(bag), env=ros_env)
    assert r.returncode == 0, r.stderr
    msgs = _read_rosbags(bag)
    js = msgs[JOINT_STATES]
    assert len(js) > 200  # > 0.2 s of 1 kHz states survived (at most one 16 KiB chunk lost)
    _assert_contiguous_ticks(_stamps_ns(js))
    assert all(len(m.position) == 7 for m in js)
    counts = _mcap_counts(bag)
    assert counts == {t: len(v) for t, v in msgs.items()}
    assert _metadata_counts(bag) == counts
    r = run_cli("bag", "info", str(bag), env=ros_env)
    assert r.returncode == 0 and "warning" not in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_stop_gives_complete_bag(tmp_path, ros_env, sig):
    stack = _recording_stack(tmp_path)
    stack.probe.js_log = []
    try:
        _wait_recording(stack)
        stack.wait_running()
        # long enough that the span both saw covers >= 0.5 s even if the loop ran ahead of
        # one of them while discovery was matching (unpaced lockstep: ~1 s of sim in 0.5 s)
        stack.wait_sim(2.0, timeout=60)
        rc = stack["recorder"].stop(sig)
        assert rc == 0, f"recorder exit code {rc}:\n{stack['recorder'].stderr()[-3000:]}"
        with stack.probe.lock:
            seen = list(stack.probe.js_log)
        bag = stack.bag_path
    finally:
        stack.close()
    msgs = _read_rosbags(bag)  # no repair needed: the bag was finalised
    js = msgs[JOINT_STATES]
    stamps = _stamps_ns(js)
    _assert_contiguous_ticks(stamps)
    counts = {t: len(v) for t, v in msgs.items()}
    assert _metadata_counts(bag) == counts == _mcap_counts(bag)
    # exact counts: what the probe received over the recorded span is what the bag holds
    # (after the first step: before it both may have missed some of the sim's re-publications
    # of the initial state while discovery was matching them)
    seen_stamps = np.array([s for s, _ in seen])
    lo = max(stamps[stamps > 0].min(), seen_stamps[seen_stamps > 0].min())
    hi = min(stamps.max(), seen_stamps.max())
    assert hi - lo >= 0.5e9  # the comparison covers most of the run
    probe_part = np.sort(seen_stamps[(seen_stamps >= lo) & (seen_stamps <= hi)])
    bag_part = np.sort(stamps[(stamps >= lo) & (stamps <= hi)])
    np.testing.assert_array_equal(bag_part, probe_part)


# =============================================================================================
# killed nodes (each test its own stack; these run before the module-scoped goal stack exists,
# so no two sims share the domain)
# =============================================================================================

def _controller_state(st) -> str:
    return (st.values.get("state") or st.values.get("mode") or st.message).lower()


def test_planner_killed_mid_move_controller_finishes_and_holds(tmp_path):
    stack = Stack(tmp_path, probe_kw={"commands": False})
    try:
        stack.wait_running()
        assert stack.probe.wait_planner_ready(180), stack.logs()
        m = model()
        target = _valid_target(m, 0.3, -1.0)
        since = stack.probe.send_goal(m.joint_names, [target], [1.0], goal_id="move")
        assert stack.probe.wait_for(lambda: policies_since(stack.probe, since), 30), stack.logs()
        stack.wait_sim(0.3)
        stack["planner"].kill9()
        q_mid = current_position(stack.probe)
        assert np.abs(q_mid - target).max() > 0.05  # still moving when the planner died
        stack.wait_sim(1.5)
        q_end = wait_until_still(stack.probe)
        assert np.abs(q_end - target).max() < 5e-3
        assert stack.alive("controller") and stack.alive("sim_arm")
        st = stack.probe.wait_status(lambda s: "controller" in s.name and "holding" in
                                     _controller_state(s), 10, since=time.perf_counter())
        assert st is not None and st.level == 0, st
    finally:
        stack.close()


def test_sim_killed_controller_faults_then_resumes(tmp_path):
    stack = Stack(tmp_path, nodes=("sim_arm", "controller"), probe_kw={"policies": False})
    probe = stack.probe
    try:
        stack.wait_running()
        stack.wait_sim(0.5)
        stack["sim_arm"].kill9()
        t_kill = time.perf_counter()
        fault = probe.wait_status(lambda s: "controller" in s.name and "fault" in
                                  _controller_state(s), 10, since=t_kill)
        assert fault is not None, stack.logs()
        assert fault.level >= 2  # ERROR
        time.sleep(0.3)
        with probe.lock:
            n_cmd = probe.cmd_count
        time.sleep(1.0)
        assert probe.cmd_count == n_cmd, "the controller keeps commanding a dead sim"
        # a sim comes back (sim time restarts at 0): the controller holds again
        stack.start("sim_arm")
        stack.wait_running(states=200)
        back = probe.wait_status(lambda s: "controller" in s.name and s.level == 0 and
                                 "holding" in _controller_state(s), 20,
                                 since=time.perf_counter())
        assert back is not None, stack.logs()
        q0 = current_position(probe)
        stack.wait_sim(1.0)
        assert np.abs(current_position(probe) - q0).max() < 1e-3
    finally:
        stack.close()


def test_controller_killed_realtime_sim_applies_safe_action(tmp_path):
    stack = Stack(tmp_path, mode="realtime", nodes=("sim_arm", "controller"),
                  probe_kw={"policies": False, "commands": False})
    probe = stack.probe
    try:
        stack.wait_running(states=500)
        running = probe.wait_status(lambda s: "sim_arm" in s.name and s.values.get(
            "safe_action") in ("False", "false"), 20, since=time.perf_counter())
        assert running is not None, stack.logs()
        stack["controller"].kill9()
        t_kill = time.perf_counter()
        safe = probe.wait_status(lambda s: "sim_arm" in s.name and s.values.get(
            "safe_action") in ("True", "true"), 10, since=t_kill)
        assert safe is not None, stack.logs()
        assert safe.level == 1 and "safe" in safe.message.lower()
        assert safe.wall - t_kill < 3.0
        time.sleep(1.5)
        with probe.lock:
            v = probe.js_velocity.copy()
        assert np.abs(v).max() < 0.05  # gravity compensation + damping: the arm does not fall
        assert stack.alive("sim_arm")
    finally:
        stack.close()


# =============================================================================================
# bad goals: rejected with a reason, planner alive, controller keeps holding
# =============================================================================================

def _valid_target(m, frac: float = 0.3, sign: float = 1.0) -> np.ndarray:
    mid = 0.5 * (m.position_lower + m.position_upper)
    half = 0.5 * (m.position_upper - m.position_lower)
    return mid + sign * frac * half


@pytest.fixture(scope="module")
def goal_stack(tmp_path_factory):
    # paced: the tests compare the probe's log of joint states with plans, so the probe (a
    # Python subscriber in this process) must keep up with the loop
    stack = Stack(tmp_path_factory.mktemp("goal_stack"),
                  params={"sim_arm": {"lockstep_max_rate": 1000.0}},
                  probe_kw={"plans": True, "commands": True})
    try:
        stack.wait_running()
        assert stack.probe.wait_planner_ready(180), stack.logs()
        m = model()
        target = _valid_target(m)
        since = time.perf_counter()
        stack.probe.send_goal(m.joint_names, [target], [0.6], goal_id="init")
        ack = goal_ack(stack.probe, "init", since=since)
        assert ack is not None and not is_rejection(ack), (ack, stack.logs())
        stack.wait_sim(1.2)
        wait_until_still(stack.probe)
        stack.model = m
        stack.target = target
        yield stack
    finally:
        stack.close()


def _bad_goal_cases(m, now_ns: int):
    names = list(m.joint_names)
    ok = list(_valid_target(m, 0.1))
    hi = list(ok)
    hi[3] = float(m.position_upper[3]) + 0.5
    nan = list(ok)
    nan[2] = float("nan")
    inf = list(ok)
    inf[0] = float("inf")
    typo = list(names)
    typo[1] = names[1] + "_typo"
    return {
        "unknown_joint": (typo, [ok], [1.0], 0, "unknown_joint"),
        "missing_joint": (names[:-1], [ok[:-1]], [1.0], 0, "missing_joint"),
        "duplicate_joint": (names[:-1] + [names[0]], [ok], [1.0], 0, "duplicate_joint"),
        "wrong_length": (names, [ok[:-2]], [1.0], 0, "wrong_length"),
        "nan": (names, [nan], [1.0], 0, "not_finite"),
        "inf": (names, [inf], [1.0], 0, "not_finite"),
        "outside_limits": (names, [hi], [1.0], 0, "outside_limits"),
        "non_increasing_times": (names, [ok, ok], [1.0, 0.5], 0, "bad_time"),
        "equal_times": (names, [ok, ok], [0.7, 0.7], 0, "bad_time"),
        "negative_time": (names, [ok], [-0.5], 0, "bad_time"),
        "empty": (names, [], [], 0, "empty"),
        "horizon": (names, [ok], [1000.0], 0, "horizon"),
        "start_in_past": (names, [ok], [1.0], now_ns - 1_000_000_000, "start_in_past"),
    }


BAD_GOALS = ["unknown_joint", "missing_joint", "duplicate_joint", "wrong_length", "nan", "inf",
             "outside_limits", "non_increasing_times", "equal_times", "negative_time", "empty",
             "horizon", "start_in_past"]


@pytest.mark.parametrize("case", BAD_GOALS)
def test_bad_goal_rejected_and_arm_holds(goal_stack, case):
    stack, probe = goal_stack, goal_stack.probe
    now_ns = probe.stamp_ns()
    assert now_ns > 1_200_000_000  # sim time is past 1 s (start_in_past needs room)
    names, rows, times, start_ns, reason = _bad_goal_cases(stack.model, now_ns)[case]
    q_before = current_position(probe)
    gid = f"bad-{case}"
    since = probe.send_goal(names, rows, times, goal_id=gid, start_ns=start_ns)
    ack = goal_ack(probe, gid, since=since)
    assert ack is not None, f"no acknowledgement of {gid}\n{stack.logs()}"
    assert is_rejection(ack), ack
    assert reason_of(ack) == reason, ack
    assert ack.message.strip(), ack
    # the reason is in the planner's log too
    assert probe.wait_for(lambda: gid in stack["planner"].stderr() + stack["planner"].stdout(),
                          5), stack["planner"].stderr()[-2000:]
    stack.wait_sim(0.3)
    assert not policies_since(probe, since), "a rejected goal produced a policy"
    assert stack.alive("planner") and stack.alive("controller") and stack.alive("sim_arm")
    q_after = current_position(probe)
    assert np.abs(q_after - q_before).max() < 1e-3  # < 1 mrad: still holding
    assert np.abs(q_after - stack.target).max() < 5e-3  # ... the previous target


def _set_sim_rate(probe, rate: float) -> None:
    """Set sim_arm's ``lockstep_max_rate`` at run time (its parameter service)."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = probe.node.create_client(SetParameters, "/sim_arm/set_parameters")
    try:
        assert client.wait_for_service(timeout_sec=60.0), "no /sim_arm/set_parameters"
        future = client.call_async(SetParameters.Request(
            parameters=[Parameter("lockstep_max_rate", value=rate).to_parameter_msg()]))
        assert probe.wait_for(future.done, 30), "sim_arm did not answer set_parameters"
        assert all(r.successful for r in future.result().results), future.result()
    finally:
        probe.node.destroy_client(client)


def _wait_stamp(probe, stamp_ns: int, timeout: float = 60.0) -> None:
    """Wait until the probe has received the joint state stamped ``stamp_ns`` (or later)."""
    assert probe.wait_for(lambda: probe.stamp_ns() >= stamp_ns, timeout), \
        f"the probe's joint states did not reach {stamp_ns} ns (at {probe.stamp_ns()})"


def test_goal_while_running_preempts_from_current_state(goal_stack):
    stack, probe, m = goal_stack, goal_stack.probe, goal_stack.model
    # paced so that the probe (a Python subscriber in this busy process) keeps up and has
    # every state; times below are stamps relative to the plans' own start (planner's ack)
    _set_sim_rate(probe, 400.0)
    try:
        _preempt_from_current_state(stack, probe, m)
    finally:
        _set_sim_rate(probe, 1000.0)


def _preempt_from_current_state(stack, probe, m) -> None:
    a_target = _valid_target(m, 0.35, -1.0)
    b_target = _valid_target(m, 0.15, 1.0)
    q_start = current_position(probe)
    with probe.lock:
        probe.js_log = []
    since = probe.send_goal(m.joint_names, [a_target], [1.5], goal_id="pre-A")
    ack_a = goal_ack(probe, "pre-A", since=since)
    assert ack_a is not None and not is_rejection(ack_a), ack_a
    start_a = int(ack_a.values["start_time_ns"])
    _wait_stamp(probe, start_a + 600_000_000)  # mid-flight of A (1.5 s)
    q_mid = current_position(probe)
    assert np.abs(q_mid - q_start).max() > 0.05, "A did not start moving"
    since_b = probe.send_goal(m.joint_names, [b_target], [0.8], goal_id="pre-B")
    ack_b = goal_ack(probe, "pre-B", since=since_b)
    assert ack_b is not None and not is_rejection(ack_b), ack_b
    pols = probe.wait_for(lambda: policies_since(probe, since_b), 20)
    assert pols, "no policy for the pre-empting goal"
    pol_a = [p for p in policies_since(probe, since) if p.wall < since_b]
    assert pol_a and pols[0].plan_id != pol_a[-1].plan_id
    np.testing.assert_allclose(pols[0].final_target, b_target, atol=1e-9)
    # the new plan starts from the current (mid-flight) state, not from A's start or target
    plans = probe.wait_for(lambda: [p for p in probe.plans if p[0] >= since_b and
                                    p[1] == "pre-B"], 10)
    assert plans, "no /aac/plan for the pre-empting goal"
    names, first = plans[0][2], plans[0][3]
    first = first[[names.index(j) for j in m.joint_names]]
    # where the arm was at B's plan start (the state the planner had when B arrived)
    start_b = int(ack_b.values["start_time_ns"])
    assert start_b == pols[0].start_ns, (start_b, pols[0].start_ns)
    _wait_stamp(probe, start_b + 10_000_000)
    with probe.lock:
        log = list(probe.js_log)
        probe.js_log = None
    stamps = np.array([t for t, _ in log])
    i_near = int(np.argmin(np.abs(stamps - pols[0].start_ns)))
    # the probe must have seen the state at B's start (it keeps up: the stack is paced)
    assert abs(stamps[i_near] - pols[0].start_ns) <= 1_000_000, \
        f"the probe has no joint state within 1 ms of B's start ({stamps[i_near]} vs " \
        f"{pols[0].start_ns} ns)"
    at_start = log[i_near][1]
    assert np.abs(first - at_start).max() < 0.03  # starts from the current state ...
    assert np.abs(first - q_start).max() > 0.05   # ... not where A started
    # ... and B wins: the arm ends at B's target, not A's
    _wait_stamp(probe, start_b + 800_000_000 + 100_000_000)  # B's flight (0.8 s) is over
    q_end = wait_until_still(probe)
    assert np.abs(q_end - b_target).max() < 5e-3
    assert np.abs(q_end - a_target).max() > 0.1
    stack.target = b_target


# =============================================================================================
# effort limits
# =============================================================================================

def test_commands_never_exceed_effort_limits(goal_stack):
    stack, probe, m = goal_stack, goal_stack.probe, goal_stack.model
    with probe.lock:
        probe.cmd_abs_max = None
    far = _valid_target(m, 0.9, -1.0)  # far across the range, in 0.05 s
    since = probe.send_goal(m.joint_names, [far], [0.05], goal_id="far-fast")
    ack = goal_ack(probe, "far-fast", since=since)
    assert ack is not None and not is_rejection(ack), ack
    stack.wait_sim(1.5)
    with probe.lock:
        peak = None if probe.cmd_abs_max is None else probe.cmd_abs_max.copy()
    assert peak is not None and peak.shape == (m.n,)
    limit = np.asarray(m.effort_limit)
    assert np.all(peak <= limit * (1 + 1e-12)), (peak, limit)
    assert np.any(peak >= limit * (1 - 1e-9)), "the far, fast goal should saturate"
    sat = probe.wait_status(lambda st: "controller" in st.name and any(
        "saturat" in k and _num(v) > 0 for k, v in st.values.items()), 10, since=since)
    assert sat is not None, "saturation is not reported on /diagnostics"
    wait_until_still(probe, tol=1e-3)
    stack.target = current_position(probe)


def _num(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return float("nan")
