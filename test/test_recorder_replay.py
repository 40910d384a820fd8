"""Recorder and replay nodes as real processes over real DDS, bags read back with rosbags.

One module-scoped recording (publisher process + recorder process, stopped with SIGINT) is
checked message by message and then replayed into a capturing subscriber process. A second
recording is ended with ``kill -9`` and repaired.
"""
from __future__ import annotations

import json
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from aac_ros.bag import read_messages
from aac_ros.topics import (CLOCK, COMMANDS, DIAG_RECORDER_BAG, DIAGNOSTICS, JOINT_STATES,
                            POLICY)

N_JOINT = 300          # JointState messages published
LATE_EVERY = 5         # the late topic carries every 5th index of the second half
RECORD_OVERHEAD = 31   # bytes of an MCAP Message record besides its data

PUBLISHER = textwrap.dedent('''
    """Publishes known messages once the recorder has subscribed; prints a JSON summary."""
    import json, sys, time
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    n, period, sim_clock = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3] == "clock"
    rclpy.init()
    node = rclpy.create_node("test_publisher")
    reliable = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    if sim_clock:   # sim time: 1000 s + i ms before JointState i
        from rosgraph_msgs.msg import Clock
        clock = node.create_publisher(Clock, "/clock", reliable)
        tick = Clock()
    latched = node.create_publisher(Float64MultiArray, "/aac/policy", QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    latched.publish(Float64MultiArray(data=[7.0, 8.0, 9.0]))   # before any recorder runs
    js = node.create_publisher(JointState, "/joint_states", reliable)
    cmd = node.create_publisher(Float64MultiArray, "/effort_controller/commands", reliable)
    print("ready", flush=True)
    deadline = time.monotonic() + 60.0

    def wait_for_subscriber(pub):
        while pub.get_subscription_count() < 1:
            if time.monotonic() > deadline:
                sys.exit(3)
            time.sleep(0.02)

    wait_for_subscriber(js)
    wait_for_subscriber(cmd)
    while sim_clock and clock.get_subscription_count() < 2:  # the recording and the sim clock
        if time.monotonic() > deadline:
            sys.exit(3)
        time.sleep(0.02)
    if sim_clock:  # pre-roll at 999 s until the test saw the recorder's clock on it ("go")
        import select
        tick.clock.sec = 999
        while not select.select([sys.stdin], [], [], 0.02)[0]:
            clock.publish(tick)
            if time.monotonic() > deadline:
                sys.exit(3)
        sys.stdin.readline()
    late, n_late, sent = None, 0, 0
    for i in range(n):
        if sim_clock:
            tick.clock.sec, tick.clock.nanosec = 1000, 1_000_000 * i
            clock.publish(tick)
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = 100, 1000 * i
        m.header.frame_id = "base"
        m.name = ["shoulder", "elbow"]
        m.position = [0.001 * i, -0.002 * i]
        m.velocity = [float(i), 0.5]
        m.effort = [1.5, -2.5 * i]
        js.publish(m)
        cmd.publish(Float64MultiArray(data=[float(i), 2.0 * i]))
        sent += 1
        if i == n // 2:   # a topic that appears while recording
            late = node.create_publisher(Float64MultiArray, "/late_topic", reliable)
            wait_for_subscriber(late)
        if late is not None and i % 5 == 0:
            late.publish(Float64MultiArray(data=[float(i)]))
            n_late += 1
        time.sleep(period)
    for pub in (js, cmd, late):
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
    print(json.dumps({"joint_states": sent, "late": n_late}), flush=True)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()
''')

CAPTURE = textwrap.dedent('''
    """Captures raw /joint_states bytes (and /clock) with arrival times until n arrived."""
    import json, sys, time
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    n, out, timeout = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    rclpy.init()
    node = rclpy.create_node("test_capture")
    got, clocks = [], []
    node.create_subscription(
        JointState, "/joint_states", lambda b: got.append((time.monotonic(), b.hex())),
        QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    node.create_subscription(Clock, "/clock",
                             lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec), 100)
    print("ready", flush=True)
    end = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    with open(out, "w") as f:
        json.dump({"messages": got, "clocks": clocks}, f)
    node.destroy_node()
    rclpy.shutdown()
''')


def _start(cmd: list[str], env: dict[str, str], **kw) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def _stop(proc: subprocess.Popen[str]) -> None:
    """End a process: SIGTERM, then SIGKILL."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _wait_line(proc: subprocess.Popen[str], text: str, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if text in line:
            return
        if not line and proc.poll() is not None:
            raise AssertionError(f"process ended before printing {text!r}: "
                                 f"{proc.stderr.read()}")
    raise AssertionError(f"no {text!r} within {timeout} s")


def _recorder_cmd(python: str, bag: Path, *params: str) -> list[str]:
    cmd = [python, "-m", "aac_ros.cli", "run", "recorder", "--ros-args",
           "-p", f"bag_path:={bag}", "-p", "poll_period:=0.2", "-p", "diagnostics_period:=0.3"]
    for p in params:
        cmd += ["-p", p]
    return cmd


def _wait_recorded(want: dict[str, int], timeout: float = 90.0, min_stamp_ns: int = 0) -> None:
    """Wait (bounded) until the recorder's ``/diagnostics`` report at least ``want`` messages
    per topic (on a loaded machine it may still be working through its queues when the
    publisher is done) and carry a stamp (its ROS clock) of at least ``min_stamp_ns``."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_wait_recorded", context=ctx)
    seen: dict[str, int] = {}
    stamp = [0]

    def on_diag(msg: DiagnosticArray) -> None:
        if any(st.name == DIAG_RECORDER_BAG for st in msg.status):
            stamp[0] = max(stamp[0], msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        for st in msg.status:
            for kv in st.values:
                if kv.key.startswith("count "):
                    seen[kv.key[len("count "):]] = int(kv.value)

    node.create_subscription(DiagnosticArray, DIAGNOSTICS, on_diag, 50)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    end = time.monotonic() + timeout
    try:
        while not all(seen.get(t, 0) >= n for t, n in want.items()) or stamp[0] < min_stamp_ns:
            assert time.monotonic() < end, \
                f"recorder counts {seen}, stamp {stamp[0]}; expected {want}, {min_stamp_ns}"
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _record(tmp: Path, env: dict[str, str], python: str, bag: Path, n: int, period: float,
            stop: signal.Signals, *params: str, sim_clock: bool = False,
            wait_counts: bool = False) -> tuple[dict, subprocess.CompletedProcess]:
    """Run publisher + recorder; end the recorder with ``stop``; return publisher summary.

    ``wait_counts``: stop the recorder only once its diagnostics count every published
    joint state and late-topic message (instead of after a short pause)."""
    script = tmp / "publisher.py"
    script.write_text(PUBLISHER)
    pub = _start([python, str(script), str(n), str(period), "clock" if sim_clock else "-"],
                 env, stdin=subprocess.PIPE if sim_clock else None)
    rec = None
    try:
        _wait_line(pub, "ready")
        time.sleep(0.5)  # the latched message is out before the recorder starts
        rec = _start(_recorder_cmd(python, bag, *params), env)
        if sim_clock:  # the recorder's ROS clock has the pre-roll /clock: start publishing
            _wait_recorded({}, min_stamp_ns=999 * 10**9)
            pub.stdin.write("go\n")
            pub.stdin.flush()
        out, err = pub.communicate(timeout=120)
        assert pub.returncode == 0, err
        summary = json.loads(out.strip().splitlines()[-1])
        if wait_counts:
            _wait_recorded({JOINT_STATES: summary["joint_states"],
                            "/late_topic": summary["late"]})
        time.sleep(0.7)   # a few more diagnostics
        rec.send_signal(stop)
        r_out, r_err = rec.communicate(timeout=30)
        return summary, subprocess.CompletedProcess(rec.args, rec.returncode, r_out, r_err)
    finally:
        _stop(pub)
        if rec is not None:
            _stop(rec)


def _rosbags(bag: Path) -> dict[str, list]:
    """Topic -> deserialised messages, via rosbags and the bag's own schemas."""
    store = get_typestore(Stores.EMPTY)
    out: dict[str, list] = {}
    with Reader(bag) as reader:
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, _, data in reader.messages():
            out.setdefault(conn.topic, []).append(store.deserialize_cdr(data, conn.msgtype))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory):
    """One SIGINT-ended recording shared by the tests of this module."""
    import os
    import sys

    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    tmp = tmp_path_factory.mktemp("rec")
    bag = tmp / "bag"
    summary, rec = _record(tmp, env, sys.executable, bag, N_JOINT, 0.004, signal.SIGINT)
    return bag, summary, rec


def test_recorder_sigint_exact_counts_and_contents(recording) -> None:
    bag, summary, rec = recording
    assert rec.returncode == 0, rec.stderr
    assert "Traceback" not in rec.stderr
    msgs = _rosbags(bag)
    assert summary["joint_states"] == N_JOINT
    assert len(msgs[JOINT_STATES]) == N_JOINT
    assert len(msgs[COMMANDS]) == N_JOINT
    assert len(msgs["/late_topic"]) == summary["late"] > 0
    assert [m.data.tolist() for m in msgs[POLICY]] == [[7.0, 8.0, 9.0]]  # late joiner
    for i, m in enumerate(msgs[JOINT_STATES]):
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (100, 1000 * i)
        assert m.name == ["shoulder", "elbow"] and m.header.frame_id == "base"
        assert m.position.tolist() == [0.001 * i, -0.002 * i]
        assert m.velocity.tolist() == [float(i), 0.5]
        assert m.effort.tolist() == [1.5, -2.5 * i]
    assert [m.data.tolist() for m in msgs[COMMANDS]] == [
        [float(i), 2.0 * i] for i in range(N_JOINT)]
    assert [m.data[0] for m in msgs["/late_topic"]] == [
        float(i) for i in range(N_JOINT // 2, N_JOINT) if i % LATE_EVERY == 0]
    # the recorder's own diagnostics were recorded too and count /joint_states
    counts = [int(kv.value) for arr in msgs[DIAGNOSTICS] for st in arr.status
              for kv in st.values if kv.key == "count /joint_states"]
    assert counts and counts == sorted(counts) and counts[-1] <= N_JOINT


def test_recorded_metadata_and_mcap(recording) -> None:
    bag, _, _ = recording
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert topics[JOINT_STATES]["message_count"] == N_JOINT
    assert topics[JOINT_STATES]["topic_metadata"]["type"] == "sensor_msgs/msg/JointState"
    policy_qos = yaml.safe_load(topics[POLICY]["topic_metadata"]["offered_qos_profiles"])
    assert policy_qos[0]["durability"] == "transient_local"
    assert policy_qos[0]["reliability"] == "reliable"
    assert info["message_count"] == sum(t["message_count"] for t in topics.values())
    with open(bag / "bag_0.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        js = [m for _, c, m in reader.iter_messages(topics=[JOINT_STATES])]
    assert len(js) == N_JOINT
    log = [m.log_time for m in js]
    assert log == sorted(log) and 0 < log[-1] - log[0] < 60e9  # receive times (node clock)
    assert [m.publish_time for m in js] == [100 * 10**9 + 1000 * i for i in range(N_JOINT)]


def test_recorder_kill9_then_repair(tmp_path: Path, ros_env: dict[str, str],
                                    python: str) -> None:
    bag = tmp_path / "killed"
    chunk = 4096
    summary, rec = _record(tmp_path, ros_env, python, bag, 600, 0.002, signal.SIGKILL,
                           f"chunk_size:={chunk}", "exclude:=['/aac/policy', '/rosout']")
    assert rec.returncode == -signal.SIGKILL
    assert (bag / "metadata.yaml").is_file()
    info = subprocess.run([python, "-m", "aac_ros.cli", "bag", "info", str(bag)], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert info.returncode == 2 and "truncated" in info.stderr and "Traceback" not in info.stderr
    fix = subprocess.run([python, "-m", "aac_ros.cli", "bag", "repair", str(bag)], env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert fix.returncode == 0, fix.stderr
    msgs = _rosbags(bag)
    assert POLICY not in msgs and "/rosout" not in msgs  # excluded
    assert COMMANDS in msgs
    js = msgs.get(JOINT_STATES, [])
    raw = [m.data for m in read_messages(bag, topics=[JOINT_STATES])]
    per_chunk = chunk // (min(len(r) for r in raw) + RECORD_OVERHEAD) + 1
    assert summary["joint_states"] - per_chunk <= len(js) <= summary["joint_states"]
    # what was recovered is the first messages, complete and in order
    assert [m.header.stamp.nanosec for m in js] == [1000 * i for i in range(len(js))]


def test_recorder_sim_time_log_times(tmp_path: Path, ros_env: dict[str, str],
                                     python: str) -> None:
    """With use_sim_time the log time is the node's ROS clock, i.e. the last /clock."""
    bag = tmp_path / "sim"
    n = 100
    summary, rec = _record(tmp_path, ros_env, python, bag, n, 0.004, signal.SIGINT,
                           "use_sim_time:=true",
                           "topics:=['/(joint|late)_.*', '/clock', '/effort_.*']",
                           sim_clock=True, wait_counts=True)
    assert rec.returncode == 0, rec.stderr
    with Reader(bag) as reader:  # topic selection by regular expression
        assert {c.topic for c in reader.connections} == {
            JOINT_STATES, "/late_topic", CLOCK, COMMANDS}
    js = list(read_messages(bag, topics=[JOINT_STATES]))
    assert len(js) == summary["joint_states"] == n
    # every log time is a /clock value the publisher sent: the 999 s pre-roll (the recorder's
    # clock had it before the first joint state was sent) or 1000 s + k ms; never wall time,
    # never 0; in recording order they never go back, and the clock did advance into the run
    clocks = {999 * 10**9} | {1000 * 10**9 + 1_000_000 * k for k in range(n)}
    log = [m.log_time_ns for m in sorted(js, key=lambda m: m.sequence)]
    assert set(log) <= clocks, sorted(set(log) - clocks)[:5]
    assert log == sorted(log)
    assert max(log) >= 1000 * 10**9


def test_replay_byte_identical_and_rate(recording, tmp_path: Path, ros_env: dict[str, str],
                                        python: str) -> None:
    bag, _, _ = recording
    recorded = list(read_messages(bag, topics=[JOINT_STATES]))
    span = (recorded[-1].log_time_ns - recorded[0].log_time_ns) / 1e9
    script = tmp_path / "capture.py"
    script.write_text(CAPTURE)
    out = tmp_path / "captured.json"
    cap = _start([python, str(script), str(len(recorded)), str(out), "40"], ros_env)
    try:
        _wait_line(cap, "ready")
        t0 = time.monotonic()
        replay = subprocess.run(
            [python, "-m", "aac_ros.cli", "run", "replay", "--ros-args", "-p",
             f"bag_path:={bag}", "-p", "rate:=2.0", "-p", "publish_clock:=true",
             "-p", "start_delay:=0.5", "-p", "wait_for_subscribers:=1",
             "-p", "topics:=['/joint_.*']"],
            env=ros_env, capture_output=True, text=True, timeout=120)
        elapsed = time.monotonic() - t0
        assert replay.returncode == 0, replay.stderr
        cap.wait(timeout=60)
    finally:
        _stop(cap)
    data = json.loads(out.read_text())
    got = data["messages"]
    assert [bytes.fromhex(h) for _, h in got] == [m.data for m in recorded]
    measured = got[-1][0] - got[0][0]
    assert 0.6 * span / 2 <= measured <= 1.5 * span / 2 + 0.5, (measured, span)
    assert elapsed >= 0.5 + 0.6 * span / 2
    clocks = data["clocks"]
    assert clocks and clocks == sorted(clocks)
    replayed = [m.log_time_ns for m in recorded]
    assert min(replayed) <= clocks[0] and clocks[-1] <= max(replayed)
    # clock_frequency 100 Hz of bag time: the last clock is within a couple of periods of the
    # last message (the capture may stop on its last joint state before a later clock arrives)
    assert max(replayed) - clocks[-1] <= 25_000_000
    assert len(clocks) <= (max(replayed) - min(replayed)) / 10_000_000 + 2


@pytest.mark.parametrize("damage", ["missing", "truncated", "corrupt", "no_metadata"])
def test_replay_bad_bag_one_line_error(damage: str, recording, tmp_path: Path,
                                       ros_env: dict[str, str], python: str) -> None:
    import shutil

    bag, _, _ = recording
    bad = tmp_path / "bad"
    if damage != "missing":
        shutil.copytree(bag, bad)
    mcap = bad / "bag_0.mcap"
    if damage == "truncated":
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    elif damage == "corrupt":
        raw = bytearray(mcap.read_bytes())
        for k in range(64, len(raw) - 64, 97):
            raw[k] ^= 0x5A
        mcap.write_bytes(bytes(raw))
    elif damage == "no_metadata":
        (bad / "metadata.yaml").unlink()
    for cmd in (["run", "replay", "--ros-args", "-p", f"bag_path:={bad}", "-p",
                 "start_delay:=0.0"], ["bag", "info", str(bad)]):
        res = subprocess.run([python, "-m", "aac_ros.cli", *cmd], env=ros_env,
                             capture_output=True, text=True, timeout=60)
        assert res.returncode != 0, (cmd, res)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0], (cmd, res.stderr)
        assert "Traceback" not in res.stderr


def test_replay_loop_until_sigint(recording, tmp_path: Path, ros_env: dict[str, str],
                                  python: str) -> None:
    bag, _, _ = recording
    recorded = [m.data for m in read_messages(bag, topics=[JOINT_STATES])]
    script = tmp_path / "capture.py"
    script.write_text(CAPTURE)
    out = tmp_path / "captured.json"
    cap = _start([python, str(script), str(2 * len(recorded)), str(out), "40"], ros_env)
    replay = None
    try:
        _wait_line(cap, "ready")
        replay = _start([python, "-m", "aac_ros.cli", "run", "replay", "--ros-args", "-p",
                         f"bag_path:={bag}", "-p", "rate:=8.0", "-p", "loop:=true",
                         "-p", "wait_for_subscribers:=1", "-p", "start_delay:=0.3",
                         "-p", "topics:=['/joint_states']"], ros_env)
        cap.wait(timeout=60)
        assert replay.poll() is None  # still looping
        replay.send_signal(signal.SIGINT)
        _, err = replay.communicate(timeout=30)
        assert replay.returncode == 130 and "Traceback" not in err, err
    finally:
        _stop(cap)
        if replay is not None:
            _stop(replay)
    got = [bytes.fromhex(h) for _, h in json.loads(out.read_text())["messages"]]
    assert got == recorded + recorded


FLOOD = textwrap.dedent('''
    """Publishes /flood as fast as it can until killed (the recorder is busy writing)."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    rclpy.init()
    node = rclpy.create_node("test_flood")
    pub = node.create_publisher(Float64MultiArray, "/flood",
                                QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    msg = Float64MultiArray(data=[float(i) for i in range(32)])
    print("ready", flush=True)
    while rclpy.ok():
        pub.publish(msg)
''')


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_recorder_signal_mid_write_gives_readable_bag(sig: signal.Signals, tmp_path: Path,
                                                      ros_env: dict[str, str],
                                                      python: str) -> None:
    """A signal that lands while a message is being written must not leave a torn record.

    Regression: Python's default SIGINT handler raised ``KeyboardInterrupt`` inside the
    recording callback, between the MCAP record's length placeholder and its completion, and
    the bag's last chunk held a zero-length Message record that ``rosbags`` cannot read.
    Several recorders are stopped while ``/flood`` keeps them busy writing.
    """
    script = tmp_path / "flood.py"
    script.write_text(FLOOD)
    pub = _start([python, str(script)], ros_env)
    try:
        _wait_line(pub, "ready")
        for round_ in range(3):
            bag = tmp_path / f"bag{round_}"
            rec = _start(_recorder_cmd(python, bag, "topics:=['/flood']",
                                       "diagnostics_period:=0.0"), ros_env)
            try:
                end = time.monotonic() + 30
                while time.monotonic() < end and not _flood_recorded(bag):
                    time.sleep(0.1)
                time.sleep(0.3 + 0.1 * round_)
                rec.send_signal(sig)
                _, err = rec.communicate(timeout=30)
            finally:
                _stop(rec)
            assert rec.returncode == 0, err
            assert "Traceback" not in err
            msgs = _rosbags(bag)  # every record complete
            info = yaml.safe_load((bag / "metadata.yaml").read_text())
            counts = {t["topic_metadata"]["name"]: t["message_count"]
                      for t in info["rosbag2_bagfile_information"]["topics_with_message_count"]}
            assert len(msgs["/flood"]) == counts["/flood"] > 0
    finally:
        _stop(pub)


def _flood_recorded(bag: Path) -> bool:
    """Whether the recorder has subscribed to /flood (the topic is in metadata.yaml)."""
    try:
        return "/flood" in (bag / "metadata.yaml").read_text()
    except OSError:
        return False
