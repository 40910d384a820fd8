"""The recorded stack: a lockstep reach recorded by the recorder node, read back by ``rosbags``
(an independent reader), then replayed byte for byte.

What it shows (issue 3): the bag holds every topic of the topic contract; joint states and
commands are one per sim step with no gap; the replayed ``/joint_states`` are the recorded
bytes, in order.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
import rclpy.parameter
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState

from aac_ros.nodes.send_goal import GoalClient
from aac_ros.stack import Stack
from aac_ros.topics import CLOCK, COMMANDS, DIAGNOSTICS, GOAL, JOINT_STATES, PLAN, POLICY

JOINTS = ["shoulder_flexion", "shoulder_abduction", "shoulder_rotation", "elbow_flexion",
          "elbow_pronation", "wrist_flexion", "wrist_deviation"]
TOPICS = {JOINT_STATES, COMMANDS, GOAL, POLICY, PLAN,
          DIAGNOSTICS, CLOCK}
DT_NS = 1_000_000


@pytest.fixture(scope="module")
def recorded_reach(tmp_path_factory):
    out = tmp_path_factory.mktemp("stack_bag")
    # paced lockstep so that the Python recorder is never the bottleneck on a loaded machine
    stack = Stack(out, "lockstep", record=True, log_to_files=True, env=dict(os.environ),
                  extra={"sim_arm": ["-p", "lockstep_max_rate:=500.0"]})
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_stack_bag", context=ctx, parameter_overrides=[
        rclpy.parameter.Parameter("use_sim_time", rclpy.parameter.Parameter.Type.BOOL, True)])
    try:
        stack.start()
        client = GoalClient(node)
        assert client.wait_until(lambda: bool(stack.dead()) or (
            client.planner_ready() and client.state_ns >= 0
            and node.get_clock().now().nanoseconds > 0), 120.0), \
            f"stack did not come up; logs in {out}"

        def subscribed(topic: str, who: str) -> bool:
            return any(i.node_name == who for i in node.get_subscriptions_info_by_topic(topic))

        # the recorder subscribes when its graph poll sees a topic; the planner needs a state
        # (its on-demand reader is the helper node "_planner_latest_joint_states", LatestMessage)
        assert client.wait_until(
            lambda: subscribed(JOINT_STATES, "recorder")
            and subscribed(COMMANDS, "recorder")
            and subscribed(JOINT_STATES, "_planner_latest_joint_states"), 60.0)
        client.spin_for(0.5)
        target = np.array([0.6, 0.4, 0.0, 1.0, 0.0, 0.2, 0.0])
        start_ns = node.get_clock().now().nanoseconds + 2_000_000_000  # (send waits to match)
        ack = client.send("bag-reach", JOINTS, [target], [0.6], start_ns, timeout=30.0)
        assert ack is not None and ack.accepted, ack
        end_ns = start_ns + 950_000_000
        assert client.wait_until(lambda: client.state_ns >= end_ns, 90.0), "robot time stuck"
    finally:
        codes = stack.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert codes.get("recorder") == 0, f"recorder exit {codes}; logs in {out}"
    return out / "bag", target, start_ns


def _read(bag):
    msgs: dict[str, list] = {}
    raw_js: list[bytes] = []
    with AnyReader([bag]) as reader:
        topics = {c.topic for c in reader.connections}
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            msgs.setdefault(conn.topic, []).append(msg)
            if conn.topic == JOINT_STATES:
                raw_js.append(bytes(raw))
    return topics, msgs, raw_js


def test_bag_holds_every_topic_and_one_state_and_command_per_step(recorded_reach):
    bag, target, start_ns = recorded_reach
    topics, msgs, _ = _read(bag)
    assert TOPICS <= topics, f"missing topics: {TOPICS - topics}"
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                       for m in msgs[JOINT_STATES]])
    ticks = np.unique(stamps)
    # every sim step from the first recorded state on is there: no gap, nothing lost mid-run
    assert np.all(np.diff(ticks) == DT_NS), "gap in the recorded joint states"
    assert ticks[0] <= start_ns and ticks[-1] >= start_ns + 900_000_000
    # lockstep: one command per published state, matched by the handshake key the controller
    # copies into layout.data_offset (the recorder may have subscribed to the commands a few
    # ticks before the states; the last state may be unanswered at shutdown)
    # and the graph poll subscribes to the two topics in either order: compare from the first
    # state whose command is in the bag)
    keys = (stamps // 1000) % 2**32
    cmd_keys = np.array([m.layout.data_offset for m in msgs[COMMANDS]])
    has_cmd = np.isin(keys, cmd_keys)
    first = int(np.argmax(has_cmd))
    assert stamps[first] < start_ns, "commands recorded only after the move started"
    assert has_cmd[first:-1].all(), "a recorded state without its recorded command"
    # one command per state message, except re-published states (lockstep re-sends a state
    # while no controller answers it yet) that went unanswered
    in_range = np.isin(cmd_keys, keys[first:]).sum()
    distinct = len(np.unique(keys[first:]))
    assert distinct - 1 <= in_range <= len(stamps) - first, (distinct, in_range, len(stamps))
    assert len(msgs[CLOCK]) >= len(ticks) - 1
    # the arm reached the goal: the recorded states say so (end of the task window)
    js = msgs[JOINT_STATES]
    idx = [list(js[0].name).index(j) for j in JOINTS]
    at_end = [m for m, s in zip(js, stamps) if s == start_ns + 900_000_000]
    assert at_end, "no state at the end of the task window"
    assert np.abs(np.asarray(at_end[-1].position)[idx] - target).max() < 1e-3
    assert len(msgs[POLICY]) >= 1 and len(msgs[GOAL]) == 1


def test_replaying_the_bag_reproduces_joint_states_byte_for_byte(recorded_reach, tmp_path):
    bag, _, _ = recorded_reach
    _, _, recorded = _read(bag)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_replay_probe", context=ctx)
    got: list[bytes] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    node.create_subscription(JointState, JOINT_STATES, lambda b: got.append(bytes(b)), qos,
                             raw=True)
    stop = threading.Event()
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05)
                                               for _ in iter(stop.is_set, True)], daemon=True)
    spinner.start()
    try:
        r = subprocess.run([sys.executable, "-m", "aac_ros.cli", "run", "replay", "--ros-args",
                            "-p", f"bag_path:={bag}", "-p", "rate:=4.0",
                            "-p", "topics:=['/joint_states']", "-p", "wait_for_subscribers:=1"],
                           env=dict(os.environ), capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        deadline = time.monotonic() + 20
        while len(got) < len(recorded) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        stop.set()
        spinner.join(5)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert len(got) == len(recorded)
    assert got == recorded
