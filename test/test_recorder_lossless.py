"""The recorder misses nothing it could have had, and counts what it knows it missed.

Real processes over real DDS: the recorder node, one-shot publishers, ``send_goal`` and a
stand-in planner; bags read back with ``rosbags``.

* The stack's topics are subscribed at start-up (no graph poll needed): a message published
  once, as soon as its publisher has matched the recorder, is in the bag.
* ``send_goal`` waits for every subscription on the graph (the recorder's too) before it
  publishes: its goal is in the bag, for ``--point`` and joint goals.
* A volatile publisher that appears after a latched one is recorded (the subscription is
  re-created with a compatible QoS), and nothing of the latched publisher is lost or doubled.
* Gaps in exactly periodic stamps are counted, on ``/diagnostics`` and in ``metadata.yaml``.
"""
from __future__ import annotations

import json
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rosbags.rosbag2 import Reader

from aac_ros.bag import format_info, open_bag
from aac_ros.bag.writer import LOST_KEY, LOST_TOTAL_KEY
from aac_ros.nodes.recorder import PeriodGaps
from aac_ros.topics import (CLOCK, COMMANDS, DIAGNOSTICS, DIAG_RECORDER_BAG, GOAL, GOAL_POINT,
                            JOINT_STATES, PLAN, POLICY)
from test_recorder_replay import _rosbags, _start, _stop, _wait_line

PUBLISHER = textwrap.dedent('''
    """Publisher driven by stdin lines: 'pub N START' publishes N Float64MultiArray [START+i]
    once the publisher has matched a subscription; 'quit' ends. Prints 'done N' after each."""
    import sys, time
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    topic, reliability, durability = sys.argv[1:4]
    rclpy.init()
    node = rclpy.create_node("test_qos_pub")
    pub = node.create_publisher(Float64MultiArray, topic, QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE if reliability == "reliable"
        else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if durability == "transient_local"
        else DurabilityPolicy.VOLATILE))
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] == "quit":
            break
        n, start = int(words[1]), int(words[2])
        end = time.monotonic() + 30
        while pub.get_subscription_count() < 1 and time.monotonic() < end:
            time.sleep(0.01)
        for i in range(n):
            pub.publish(Float64MultiArray(data=[float(start + i)]))
            time.sleep(0.002)
        pub.wait_for_all_acked(Duration(seconds=10))
        print(f"done {n}", flush=True)
    node.destroy_node()
    rclpy.shutdown()
''')

ONE_SHOT_POINT = textwrap.dedent('''
    """Publishes one PointStamped on /aac/goal_point as soon as a subscription has matched."""
    import sys, time
    import rclpy
    from rclpy.duration import Duration
    from geometry_msgs.msg import PointStamped
    from aac_ros.nodes.common import GOAL_QOS

    rclpy.init()
    node = rclpy.create_node("test_one_shot")
    pub = node.create_publisher(PointStamped, "/aac/goal_point", GOAL_QOS)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1:
        if time.monotonic() > end:
            sys.exit(3)
        time.sleep(0.005)
    msg = PointStamped()
    msg.header.frame_id = "one-shot"
    msg.point.x, msg.point.y, msg.point.z = 0.25, -0.5, 0.125
    pub.publish(msg)
    pub.wait_for_all_acked(Duration(seconds=10))
    node.destroy_node()
    rclpy.shutdown()
''')

FAKE_PLANNER = textwrap.dedent('''
    """Stand-in planner: subscribes to goals, publishes a latched policy, joint states and an
    acknowledgement per goal (as the planner does), until SIGINT."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory
    from aac_ros.nodes.common import DIAG_QOS, GOAL_QOS, LATCHED_QOS, STATE_PUB_QOS

    rclpy.init()
    node = rclpy.create_node("planner")
    diag = node.create_publisher(DiagnosticArray, "/diagnostics", DIAG_QOS)
    node.create_publisher(Float64MultiArray, "/aac/policy", LATCHED_QOS).publish(
        Float64MultiArray(data=[1.0]))
    states = node.create_publisher(JointState, "/joint_states", STATE_PUB_QOS)
    points = [0]

    def ack(goal_id):
        values = {"goal_id": goal_id, "result": "accepted", "plan_id": "1",
                  "start_time_ns": "1000000000", "solve_ms": "1"}
        st = DiagnosticStatus(name="aac_ros/planner/goal", message="accepted",
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
        diag.publish(DiagnosticArray(status=[st]))

    def on_point(msg):
        points[0] += 1
        ack(f"point-{points[0]}")

    node.create_subscription(JointTrajectory, "/aac/goal", lambda m: ack(m.header.frame_id),
                             GOAL_QOS)
    node.create_subscription(PointStamped, "/aac/goal_point", on_point, GOAL_QOS)

    def state():
        js = JointState(name=["elbow_flexion"], position=[0.0], velocity=[0.0], effort=[0.0])
        js.header.stamp.sec = 1
        states.publish(js)

    node.create_timer(0.05, state)
    try:
        rclpy.spin(node)
    except Exception:
        pass
    rclpy.try_shutdown()
''')

STAMPED = textwrap.dedent('''
    """Publishes /joint_states stamped k ms for k in 0..N-1 except the skipped ones."""
    import sys, time
    import rclpy
    from rclpy.duration import Duration
    from sensor_msgs.msg import JointState
    from aac_ros.nodes.common import STATE_PUB_QOS

    n, skip = int(sys.argv[1]), {int(k) for k in sys.argv[2].split(",")}
    rclpy.init()
    node = rclpy.create_node("test_stamped")
    pub = node.create_publisher(JointState, "/joint_states", STATE_PUB_QOS)
    end = time.monotonic() + 30
    while pub.get_subscription_count() < 1 and time.monotonic() < end:
        time.sleep(0.01)
    sent = 0
    for k in range(n):
        if k in skip:
            continue
        js = JointState(name=["a"], position=[float(k)])
        js.header.stamp.sec, js.header.stamp.nanosec = 5 + k // 1000, (k % 1000) * 1_000_000
        pub.publish(js)
        sent += 1
        time.sleep(0.001)
    pub.wait_for_all_acked(Duration(seconds=10))
    print(f"sent {sent}", flush=True)
    node.destroy_node()
    rclpy.shutdown()
''')


def _recorder(python: str, bag: Path, env: dict[str, str], *params: str) -> subprocess.Popen:
    cmd = [python, "-m", "aac_ros.cli", "run", "recorder", "--ros-args",
           "-p", f"bag_path:={bag}", "-p", "diagnostics_period:=0.3"]
    for p in params:
        cmd += ["-p", p]
    return _start(cmd, env)


def _finish(rec: subprocess.Popen) -> tuple[str, str]:
    rec.send_signal(signal.SIGINT)
    out, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    assert "Traceback" not in err, err
    return out, err


class Graph:
    """An in-process node that looks at the ROS graph."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_graph_probe", context=self.ctx)

    def recorder_subs(self, topic: str) -> list:
        return [i for i in self.node.get_subscriptions_info_by_topic(topic)
                if i.node_name == "recorder"]

    def wait(self, predicate, timeout: float = 60.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            time.sleep(0.05)
        return predicate()

    def close(self) -> None:
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


# -- 1. the stack's topics at start-up ---------------------------------------------------------
def test_contract_topics_subscribed_at_startup_one_shot_recorded(
        tmp_path: Path, ros_env: dict[str, str], python: str, graph: Graph) -> None:
    bag = tmp_path / "bag"
    # no graph poll after start-up: only the start-up subscriptions can record the goal
    rec = _recorder(python, bag, ros_env, "poll_period:=1000.0", "exclude:=['/aac/plan']")
    try:
        # every contract topic subscribed (DDS announces the subscriptions one by one)
        contract = (GOAL_POINT, JOINT_STATES, COMMANDS, CLOCK, GOAL, POLICY, DIAGNOSTICS)
        assert graph.wait(lambda: all(graph.recorder_subs(t) for t in contract)), \
            ([t for t in contract if not graph.recorder_subs(t)], rec.stderr)
        # the QoS of the stack: latched policy, reliable volatile states
        policy = graph.recorder_subs(POLICY)[0].qos_profile
        assert policy.durability.name == "TRANSIENT_LOCAL" and policy.reliability.name == "RELIABLE"
        states = graph.recorder_subs(JOINT_STATES)[0].qos_profile
        assert states.durability.name == "VOLATILE" and states.reliability.name == "RELIABLE"
        assert not graph.recorder_subs(PLAN)  # excluded
        assert not graph.node.get_publishers_info_by_topic(GOAL_POINT)
        script = tmp_path / "one_shot.py"
        script.write_text(ONE_SHOT_POINT)
        shot = subprocess.run([python, str(script)], env=ros_env, capture_output=True,
                              text=True, timeout=120)
        assert shot.returncode == 0, shot.stderr
        _finish(rec)
    finally:
        _stop(rec)
    msgs = _rosbags(bag)
    points = msgs[GOAL_POINT]
    assert len(points) == 1
    assert points[0].header.frame_id == "one-shot"
    assert (points[0].point.x, points[0].point.y, points[0].point.z) == (0.25, -0.5, 0.125)
    with Reader(bag) as reader:  # topics without any publisher are not in the bag
        assert GOAL not in {c.topic for c in reader.connections}


# -- 2. send_goal waits for the recorder ---------------------------------------------------------
def test_send_goal_waits_for_the_recorder(tmp_path: Path, ros_env: dict[str, str],
                                          python: str, graph: Graph) -> None:
    bag = tmp_path / "bag"
    script = tmp_path / "planner.py"
    script.write_text(FAKE_PLANNER)
    planner = _start([python, str(script)], ros_env)
    rec = _recorder(python, bag, ros_env)
    try:
        assert graph.wait(lambda: graph.recorder_subs(GOAL_POINT)
                          and graph.node.get_publishers_info_by_topic(POLICY))
        send = [python, "-m", "aac_ros.cli", "run", "send_goal", "--timeout", "30"]
        point = subprocess.run(send + ["--point", "0.3,-0.1,-0.2"], env=ros_env,
                               capture_output=True, text=True, timeout=120)
        assert point.returncode == 0, point.stderr
        assert "goal point-1: accepted" in point.stdout
        joint = subprocess.run(send + ["--joints", "elbow_flexion", "--positions", "0.8",
                                       "--time", "0.8", "--id", "bag-goal"],
                               env=ros_env, capture_output=True, text=True, timeout=120)
        assert joint.returncode == 0, joint.stderr
        _finish(rec)
    finally:
        _stop(rec)
        planner.send_signal(signal.SIGINT)
        _stop(planner)
    msgs = _rosbags(bag)
    assert [(p.point.x, p.point.y, p.point.z) for p in msgs[GOAL_POINT]] == [
        (0.3, -0.1, -0.2)]
    goals = msgs[GOAL]
    assert [g.header.frame_id for g in goals] == ["bag-goal"]
    assert goals[0].joint_names == ["elbow_flexion"]
    assert goals[0].points[0].positions.tolist() == [0.8]


# -- 3. QoS adaptation ----------------------------------------------------------------------------
def _publisher(tmp_path: Path, python: str, env: dict[str, str], topic: str,
               reliability: str, durability: str) -> subprocess.Popen:
    script = tmp_path / "qos_pub.py"
    script.write_text(PUBLISHER)
    proc = subprocess.Popen([python, str(script), topic, reliability, durability], env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    _wait_line(proc, "ready", 60.0)
    return proc


def _publish(proc: subprocess.Popen, n: int, start: int) -> None:
    proc.stdin.write(f"pub {n} {start}\n")
    proc.stdin.flush()
    _wait_line(proc, f"done {n}", 60.0)


def _mixed_qos(tmp_path: Path, python: str, env: dict[str, str], graph: Graph, topic: str,
              first: str, second: str, policy: str, expected: str) -> tuple[str, list[float]]:
    """Record ``topic`` from a publisher of QoS ``first`` (``reliability durability``; one
    message 0 before the recorder starts if latched), then one of QoS ``second`` (50 messages
    from 1000) once the recorder's subscription ``policy`` (reliability/durability) is
    ``expected``, then 20 more from the first (1..20). Returns the recorder's log and the
    recorded values."""
    bag = tmp_path / "bag"
    one = _publisher(tmp_path, python, env, topic, *first.split())
    rec = two = None
    try:
        if "transient_local" in first:  # before the recorder: it gets it as a late joiner
            _publish(one, 1, 0)
        rec = _recorder(python, bag, env, f"topics:=['{topic}']", "poll_period:=0.2")
        assert graph.wait(lambda: graph.recorder_subs(topic))
        two = _publisher(tmp_path, python, env, topic, *second.split())
        # the recorder re-subscribes with a weaker QoS: then the second publisher matches it
        assert graph.wait(lambda: [getattr(s.qos_profile, policy).name
                                   for s in graph.recorder_subs(topic)] == [expected])
        _publish(two, 50, 1000)
        _publish(one, 20, 1)
        _, err = _finish(rec)
    finally:
        for proc in (rec, two, one):
            if proc is not None:
                _stop(proc)
    return err, [m.data[0] for m in _rosbags(bag)[topic]]


def test_volatile_publisher_after_latched_one_is_recorded(
        tmp_path: Path, ros_env: dict[str, str], python: str, graph: Graph) -> None:
    err, values = _mixed_qos(tmp_path, python, ros_env, graph, "/qos_mix",
                             "reliable transient_local", "reliable volatile",
                             "durability", "VOLATILE")
    assert "incompatible" in err and "re-subscribing with reliable/volatile" in err, err
    assert sorted(values) == [float(v) for v in range(21)] + [float(1000 + i) for i in range(50)]


def test_best_effort_publisher_after_reliable_one_is_recorded(
        tmp_path: Path, ros_env: dict[str, str], python: str, graph: Graph) -> None:
    err, values = _mixed_qos(tmp_path, python, ros_env, graph, "/qos_be",
                             "reliable volatile", "best_effort volatile",
                             "reliability", "BEST_EFFORT")
    assert "re-subscribing with best_effort/volatile" in err, err
    assert len(values) == len(set(values))  # nothing written twice
    assert sorted(v for v in values if v < 1000) == [float(v) for v in range(1, 21)]
    # best effort over the loopback: (nearly) all arrive; before, none was recorded
    assert len([v for v in values if v >= 1000]) >= 40


# -- 4. losses ---------------------------------------------------------------------------------
def test_period_gaps_counts_only_on_exactly_periodic_stamps() -> None:
    gaps = PeriodGaps()
    for k in [0, 1, 2, 3, 4, 7, 8, 8, 9, 12]:  # 5, 6 and 10, 11 missing; 8 repeated
        gaps.add(k * 1_000_000)
    assert gaps.lost == 4 and gaps.armed_once
    jitter = PeriodGaps()  # wall-clock stamps: never armed, nothing counted
    t = 0
    for step in [1_000_100, 999_950, 1_000_013, 2_000_007, 1_000_001, 3_000_000, 999_999]:
        t += step
        jitter.add(t)
    assert jitter.lost == 0 and not jitter.armed_once
    restart = PeriodGaps()
    for k in [10, 11, 12, 13, 0, 1, 2, 3, 5]:  # a restarted simulator, then one gap
        restart.add(k)
    assert restart.lost == 1


def test_stamp_gaps_reported_on_diagnostics_and_in_metadata(
        tmp_path: Path, ros_env: dict[str, str], python: str, graph: Graph) -> None:
    bag = tmp_path / "bag"
    skipped = [50, 51, 52, 120, 199]
    script = tmp_path / "stamped.py"
    script.write_text(STAMPED)
    rec = _recorder(python, bag, ros_env, "topics:=['/joint_states', '/diagnostics']")
    try:
        assert graph.wait(lambda: graph.recorder_subs(JOINT_STATES))
        pub = subprocess.run([python, str(script), "300", ",".join(map(str, skipped))],
                             env=ros_env, capture_output=True, text=True, timeout=120)
        assert pub.returncode == 0 and "sent 295" in pub.stdout, pub.stderr
        time.sleep(1.0)  # a few diagnostics after the last state
        _finish(rec)
    finally:
        _stop(rec)
    msgs = _rosbags(bag)
    assert len(msgs[JOINT_STATES]) == 295
    reported = [int(kv.value) for arr in msgs[DIAGNOSTICS] for st in arr.status
                if st.name == DIAG_RECORDER_BAG for kv in st.values
                if kv.key == "lost /joint_states"]
    assert reported and reported[-1] == len(skipped) and reported == sorted(reported)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    lost = json.loads(info["custom_data"][LOST_KEY])
    assert lost[JOINT_STATES] == len(skipped) and lost[DIAGNOSTICS] == 0
    assert info["custom_data"][LOST_TOTAL_KEY] == str(len(skipped))
    with Reader(bag) as reader:  # rosbags reads the extra custom_data keys
        assert reader.storage.metadata.custom[LOST_KEY] == info["custom_data"][LOST_KEY]
    assert "Known lost:        5 (/joint_states: 5)" in format_info(open_bag(bag))
