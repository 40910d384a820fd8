"""Pictures of a run: the ``viz`` node's markers and ``aac-ros bag plot`` (issue 12).

* :mod:`aac_ros.core.markers` against an independent computation: Pinocchio's own URDF visual
  geometry (``buildGeomFromUrdf`` + ``updateGeometryPlacements``) places the same shapes;
  boxes, spheres, meshes (cylinders between joint origins) and colours of a small URDF.
* The ``viz`` node in its own process over real DDS: the MarkerArray it publishes decodes, its
  link poses are the forward kinematics of the ``/joint_states`` it received (matched by
  stamp), the plan line, trail and goal targets are hand forward kinematics, and the plan /
  limit JointStates are right.
* ``aac-ros bag plot`` on a bag of a short real stack run (a joint goal, a hand goal pre-empted
  by another joint goal): every PNG is written and shows lines, ``summary.json`` and
  ``per_goal.csv`` agree with numbers computed independently from the bag with ``rosbags``;
  bad input gives one line and exit code 2, no traceback.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from aac_ros.core.markers import ArmMarkers, parse_visuals, plan_at
from aac_ros.core.model import ArmModel
from aac_ros.paths import config_path
from aac_ros.topics import (COMMANDS, DIAGNOSTICS, GOAL, GOAL_ACK, GOAL_POINT, JOINT_STATES,
                            MARKERS, PLAN, ROBOT_DESCRIPTION, VIZ_EFFORT_LIMIT, VIZ_PLAN_STATE)
from ros_harness import NodeProcess, assert_one_line_error, run_cli

URDF = str(config_path("human_arm.urdf"))
PLOTS = ("joints.png", "torques.png", "hand_path.png", "per_goal.png")
C0 = np.array([0.122, 0.467, 0.706])  # matplotlib's first colour (measured lines)


def _rot(qxyzw) -> np.ndarray:
    x, y, z, w = qxyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class Reference:
    """Independent forward kinematics: Pinocchio's URDF parser for the model *and* the visual
    geometry (none of aac_ros's code)."""

    def __init__(self, urdf: str = URDF) -> None:
        self.model = pin.buildModelFromUrdf(urdf)
        self.data = self.model.createData()
        self.geom = pin.buildGeomFromUrdf(self.model, urdf, pin.GeometryType.VISUAL)
        self.gdata = pin.GeometryData(self.geom)
        self.hand_id = self.model.getFrameId("hand")

    def q(self, names, values) -> np.ndarray:
        where = dict(zip(names, values))
        return np.array([where[self.model.names[i]] for i in range(1, self.model.njoints)])

    def links(self, q) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """link -> (position, rotation, marker scale) of its visual."""
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
        out = {}
        for i, obj in enumerate(self.geom.geometryObjects):
            link = self.model.frames[obj.parentFrame].name
            g = obj.geometry
            scale = np.array([2 * g.radius, 2 * g.radius, 2 * g.halfLength])
            out[link] = (np.array(self.gdata.oMg[i].translation),
                         np.array(self.gdata.oMg[i].rotation), scale)
        return out

    def hand(self, q) -> np.ndarray:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return np.array(self.data.oMf[self.hand_id].translation)


def _random_q(model: ArmModel, rng) -> np.ndarray:
    return rng.uniform(model.position_lower, model.position_upper)


# ---------------------------------------------------------------------------------------------
# core.markers
# ---------------------------------------------------------------------------------------------

def test_marker_shapes_match_pinocchio_visual_geometry():
    model = ArmModel.default()
    markers = ArmMarkers(model)
    ref = Reference()
    rng = np.random.default_rng(12)
    assert markers.root_frame == "base_link"
    assert [v.link for v in markers.visuals] == ["upper_arm", "forearm", "hand_link"]
    for _ in range(20):
        q = _random_q(model, rng)
        expected = ref.links(ref.q(model.joint_names, q))
        shapes = markers.shapes(q)
        assert {s.link for s in shapes} == set(expected)
        for s in shapes:
            p, R, scale = expected[s.link]
            assert s.kind == "cylinder"
            np.testing.assert_allclose(s.position, p, atol=1e-12)
            np.testing.assert_allclose(_rot(s.orientation), R, atol=1e-12)
            assert abs(np.linalg.norm(s.orientation) - 1) < 1e-12
            np.testing.assert_allclose(s.scale, scale, atol=1e-12)
        np.testing.assert_allclose(markers.hand(q), ref.hand(ref.q(model.joint_names, q)),
                                   atol=1e-12)


def test_boxes_spheres_meshes_and_colours_of_a_urdf(tmp_path):
    urdf = tmp_path / "toy.urdf"
    urdf.write_text("""<?xml version="1.0"?>
<robot name="toy">
  <material name="blue"><color rgba="0 0 1 1"/></material>
  <link name="world"/>
  <joint name="j1" type="revolute"><parent link="world"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
  <link name="a">
    <inertial><origin xyz="0.2 0 0"/><mass value="1"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0.2 0 0" rpy="0 1.5707963 0"/>
      <geometry><mesh filename="package://toy/a.stl"/></geometry>
      <material name="blue"/></visual>
  </link>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.4 0 0" rpy="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
  <link name="b">
    <inertial><origin xyz="0.1 0 0"/><mass value="0.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0.1 0 0" rpy="0.1 0.2 0.3"/>
      <geometry><box size="0.2 0.05 0.03"/></geometry>
      <material name="red"><color rgba="1 0 0 0.5"/></material></visual>
    <visual><origin xyz="0.2 0 0"/><geometry><sphere radius="0.04"/></geometry></visual>
  </link>
</robot>
""")
    visuals = parse_visuals(urdf)
    assert [(v.link, v.kind, v.source) for v in visuals] == [
        ("a", "cylinder", "mesh"), ("b", "box", "box"), ("b", "sphere", "sphere")]
    bone, box, sphere = visuals
    assert bone.color == (0.0, 0.0, 1.0, 1.0) and box.color == (1.0, 0.0, 0.0, 0.5)
    np.testing.assert_allclose(box.scale, [0.2, 0.05, 0.03])
    np.testing.assert_allclose(sphere.scale, [0.08] * 3)
    np.testing.assert_allclose(bone.scale[2], 0.4)  # link origin to the child joint j2
    model = ArmModel.from_urdf(urdf)
    markers = ArmMarkers(model)
    assert markers.root_frame == "world"
    ref_model = pin.buildModelFromUrdf(str(urdf))
    data = ref_model.createData()
    q = np.array([0.7, -0.4])
    pin.forwardKinematics(ref_model, data, q)
    pin.updateFramePlacements(ref_model, data)
    shapes = markers.shapes(q)
    # the bone runs from joint j1's origin to joint j2's origin, whatever the mesh origin says
    oa = data.oMf[ref_model.getFrameId("a")]
    ob = data.oMf[ref_model.getFrameId("b")]
    axis = _rot(shapes[0].orientation)[:, 2]
    half = shapes[0].scale[2] / 2
    ends = sorted([tuple(shapes[0].position - half * axis),
                   tuple(shapes[0].position + half * axis)])
    np.testing.assert_allclose(sorted([tuple(oa.translation), tuple(ob.translation)]), ends,
                               atol=1e-12)
    # the box: frame of b times its visual origin (rpy 0.1 0.2 0.3, URDF fixed-axis order)
    c, s = np.cos, np.sin
    r, p, y = 0.1, 0.2, 0.3
    Rz = np.array([[c(y), -s(y), 0], [s(y), c(y), 0], [0, 0, 1]])
    Ry = np.array([[c(p), 0, s(p)], [0, 1, 0], [-s(p), 0, c(p)]])
    Rx = np.array([[1, 0, 0], [0, c(r), -s(r)], [0, s(r), c(r)]])
    np.testing.assert_allclose(_rot(shapes[1].orientation), ob.rotation @ Rz @ Ry @ Rx,
                               atol=1e-12)
    np.testing.assert_allclose(shapes[1].position, ob.act(np.array([0.1, 0, 0])), atol=1e-12)
    np.testing.assert_allclose(shapes[2].position, ob.act(np.array([0.2, 0, 0])), atol=1e-12)


def test_without_the_urdf_file_bones_join_the_joints():
    model = ArmModel.default()
    model.source = "/gone/robot_description.urdf"  # e.g. loaded from a deleted temporary file
    markers = ArmMarkers(model)
    ref = Reference()
    q = _random_q(model, np.random.default_rng(5))
    qr = ref.q(model.joint_names, q)
    pin.forwardKinematics(ref.model, ref.data, qr)
    pin.updateFramePlacements(ref.model, ref.data)
    def at(name):
        return np.array(ref.data.oMf[ref.model.getFrameId(name)].translation)
    segments = [("shoulder_rotation", "elbow_flexion"), ("elbow_pronation", "wrist_flexion"),
                ("wrist_deviation", "hand")]
    shapes = markers.shapes(q)
    assert len(shapes) == 3
    for s, (a, b) in zip(shapes, segments):
        axis = _rot(s.orientation)[:, 2]
        ends = np.array([s.position - s.scale[2] / 2 * axis, s.position + s.scale[2] / 2 * axis])
        np.testing.assert_allclose(ends, [at(a), at(b)], atol=1e-12)


def test_plan_at_interpolates_and_holds_the_last_point():
    times = np.array([0.0, 0.01, 0.02])
    pos = np.array([[0.0, 1.0], [1.0, 1.0], [3.0, 0.0]])
    assert plan_at(times, pos, -1e-3) is None
    np.testing.assert_allclose(plan_at(times, pos, 0.015), [2.0, 0.5])
    np.testing.assert_allclose(plan_at(times, pos, 5.0), [3.0, 0.0])
    assert plan_at([], np.zeros((0, 2)), 0.0) is None


# ---------------------------------------------------------------------------------------------
# the viz node over DDS
# ---------------------------------------------------------------------------------------------

class _Peer:
    """An rclpy node in this process (own context) that feeds the viz node and listens."""

    def __init__(self) -> None:
        import rclpy
        from geometry_msgs.msg import PointStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory
        from visualization_msgs.msg import MarkerArray

        from aac_ros.nodes.common import GOAL_QOS, LATCHED_QOS, STATE_QOS

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f"test_viz_peer_{os.getpid()}", context=self.ctx)
        self.lock = threading.Lock()
        self.arrays: list = []
        self.plan_states: list = []
        self.limits: list = []
        n = self.node
        self.js_pub = n.create_publisher(JointState, JOINT_STATES, STATE_QOS)
        self.plan_pub = n.create_publisher(JointTrajectory, PLAN, LATCHED_QOS)
        self.goal_pub = n.create_publisher(JointTrajectory, GOAL, GOAL_QOS)
        self.point_pub = n.create_publisher(PointStamped, GOAL_POINT, GOAL_QOS)
        qos = QoSProfile(depth=100)
        n.create_subscription(MarkerArray, MARKERS, self._keep(self.arrays), qos)
        n.create_subscription(JointState, VIZ_PLAN_STATE, self._keep(self.plan_states),
                              qos)
        n.create_subscription(JointState, VIZ_EFFORT_LIMIT, self._keep(self.limits), qos)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _keep(self, where: list):
        def cb(msg) -> None:
            with self.lock:
                where.append(msg)
        return cb

    def _spin(self) -> None:
        try:
            while self.ctx.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - shutdown races
            pass

    def wait(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.02)
        return bool(pred())

    def close(self) -> None:
        import rclpy

        rclpy.try_shutdown(context=self.ctx)
        self.thread.join(5)
        self.node.destroy_node()


def _by_ns(array) -> dict[str, list]:
    out: dict[str, list] = {}
    for m in array.markers:
        out.setdefault(m.ns, []).append(m)
    return out


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_viz_node_publishes_markers_matching_forward_kinematics(tmp_path, ros_env):
    from builtin_interfaces.msg import Duration
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from visualization_msgs.msg import Marker

    model = ArmModel.default()
    ref = Reference()
    names = list(model.joint_names)
    rng = np.random.default_rng(3)
    peer = _Peer()
    viz = NodeProcess("viz", {"rate": 30.0}, log_dir=tmp_path, env=ros_env)
    try:
        node = peer.node
        assert peer.wait(lambda: node.count_publishers(MARKERS) >= 1
                         and peer.js_pub.get_subscription_count() >= 1
                         and peer.plan_pub.get_subscription_count() >= 1
                         and peer.point_pub.get_subscription_count() >= 1
                         and peer.goal_pub.get_subscription_count() >= 1, 60.0), viz.stderr()
        # a plan starting at 1 s (latched), its points every 10 ms
        start_ns = 1_000_000_000
        q0 = np.clip(np.zeros(7), model.position_lower, model.position_upper)
        q1 = _random_q(model, rng)
        plan_q = [q0 + (q1 - q0) * k / 49 for k in range(50)]
        plan = JointTrajectory()
        plan.header.stamp.sec, plan.header.frame_id = 1, "viz-goal"
        plan.joint_names = names[::-1]  # not the model order: the node must reorder
        for k, row in enumerate(plan_q):
            pt = JointTrajectoryPoint(positions=[float(v) for v in row[::-1]],
                                      time_from_start=Duration(sec=0, nanosec=k * 10_000_000))
            plan.points.append(pt)
        peer.plan_pub.publish(plan)
        # joint states, 100 Hz of stamps, random postures (names in another order again)
        sent: dict[int, np.ndarray] = {}
        perm = rng.permutation(7)
        for i in range(150):
            q = _random_q(model, rng)
            stamp = start_ns + i * 10_000_000
            msg = JointState(name=[names[j] for j in perm], position=[float(q[j]) for j in perm],
                             velocity=[0.0] * 7, effort=[0.0] * 7)
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            sent[stamp] = q
            peer.js_pub.publish(msg)
            time.sleep(0.01)
        assert peer.wait(lambda: len(peer.arrays) >= 20, 20.0), viz.stderr()
        time.sleep(0.3)
        with peer.lock:
            arrays = list(peer.arrays)
            plan_states = list(peer.plan_states)
            limits = list(peer.limits)
        matched = with_plan = 0
        hands = {s: ref.hand(ref.q(names, q)) for s, q in sent.items()}
        for array in arrays:
            by_ns = _by_ns(array)
            for m in array.markers:
                assert m.header.frame_id == "base_link"
            if "links" not in by_ns:
                continue
            stamp = _stamp(by_ns["links"][0].header)
            assert stamp in sent, "links drawn for a state that was never sent"
            expected = ref.links(ref.q(names, sent[stamp]))
            assert {m.text for m in by_ns["links"]} == set(expected)
            for m in by_ns["links"]:
                p, R, scale = expected[m.text]
                assert m.type == Marker.CYLINDER and m.action == Marker.ADD
                assert _stamp(m.header) == stamp
                pos = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
                o = m.pose.orientation
                np.testing.assert_allclose(pos, p, atol=1e-9)
                np.testing.assert_allclose(_rot((o.x, o.y, o.z, o.w)), R, atol=1e-9)
                np.testing.assert_allclose([m.scale.x, m.scale.y, m.scale.z], scale, atol=1e-12)
            hand = by_ns["hand"][0].pose.position
            np.testing.assert_allclose([hand.x, hand.y, hand.z], hands[stamp], atol=1e-9)
            # the trail: hands of states received up to this one, within 2 s, ending here
            trail = by_ns["trail"][0]
            if trail.action == Marker.ADD:
                pts = np.array([[p.x, p.y, p.z] for p in trail.points])
                np.testing.assert_allclose(pts[-1], hands[stamp], atol=1e-9)
                known = np.array([hands[s] for s in sent if s <= stamp])
                for p in pts:
                    assert np.min(np.linalg.norm(known - p, axis=1)) < 1e-9
            # the plan line: the hand along the plan's points (once the plan has arrived: the
            # first timer tick may come before the latched plan's callback)
            line = by_ns["plan"][0]
            assert line.type == Marker.LINE_STRIP
            if line.action == Marker.ADD:
                pts = np.array([[p.x, p.y, p.z] for p in line.points])
                np.testing.assert_allclose(pts, [ref.hand(ref.q(names, q)) for q in plan_q],
                                           atol=1e-9)
                with_plan += 1
            else:
                assert line.action == Marker.DELETE and not with_plan, "plan line dropped"
            matched += 1
        assert matched >= 10 and with_plan >= 8, f"{matched} arrays with links, {with_plan} plan"
        last_stamp = max(sent)
        assert _stamp(arrays[-1].markers[0].header) == last_stamp
        # the plan at the state's stamp; limits = the URDF effort limits
        assert plan_states and limits
        for js in plan_states:
            t = (_stamp(js.header) - start_ns) * 1e-9
            assert list(js.name) == names
            np.testing.assert_allclose(js.position, plan_at(np.arange(50) * 0.01,
                                                            np.array(plan_q), t), atol=1e-12)
        np.testing.assert_allclose(limits[-1].effort, [95, 90, 80, 60, 10, 20, 15])
        # goals: a hand goal is drawn at its point, a joint goal at the FK of its last target
        from geometry_msgs.msg import PointStamped

        point = PointStamped()
        point.point.x, point.point.y, point.point.z = 0.35, -0.1, -0.25
        peer.point_pub.publish(point)

        def goal_at(xyz) -> bool:
            with peer.lock:
                last = peer.arrays[-1] if peer.arrays else None
            goal = _by_ns(last).get("goal", [None])[0] if last else None
            return (goal is not None and goal.action == Marker.ADD and np.allclose(
                [goal.pose.position.x, goal.pose.position.y, goal.pose.position.z], xyz,
                atol=1e-9))

        assert peer.wait(lambda: goal_at([0.35, -0.1, -0.25]), 10.0)
        qg = _random_q(model, rng)
        goal = JointTrajectory(joint_names=names)
        goal.header.frame_id = "joint-goal"
        goal.points = [JointTrajectoryPoint(positions=[0.0] * 7,
                                            time_from_start=Duration(sec=0, nanosec=5 * 10**8)),
                       JointTrajectoryPoint(positions=[float(v) for v in qg],
                                            time_from_start=Duration(sec=1))]
        peer.goal_pub.publish(goal)
        assert peer.wait(lambda: goal_at(ref.hand(ref.q(names, qg))), 10.0)
        assert viz.alive(), viz.stderr()
    finally:
        rc = viz.stop(signal.SIGINT)
        peer.close()
    assert rc == 0, viz.stderr()
    assert "Traceback" not in viz.stderr(), viz.stderr()


# ---------------------------------------------------------------------------------------------
# aac-ros bag plot
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A short lockstep run of the whole stack, recorded: joint goal A; hand goal B, pre-empted
    0.3 s after its start by joint goal C (which starts 0.4 s later)."""
    import rclpy
    import rclpy.parameter

    from aac_ros.nodes.send_goal import GoalClient
    from aac_ros.stack import Stack

    model = ArmModel.default()
    out = tmp_path_factory.mktemp("viz_plot_run")
    stack = Stack(out, "lockstep", record=True, log_to_files=True, env=dict(os.environ),
                  extra={"sim_arm": ["-p", "lockstep_max_rate:=500.0"]})
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("test_viz_plot_run", context=ctx, parameter_overrides=[
        rclpy.parameter.Parameter("use_sim_time", rclpy.parameter.Parameter.Type.BOOL, True)])
    names = list(model.joint_names)
    qa = np.array([0.5, 0.3, 0.1, 1.2, 0.0, 0.2, 0.0])
    qc = np.array([0.2, 0.4, 0.0, 0.8, 0.1, 0.0, 0.1])
    point = model.hand_position(np.array([0.7, 0.2, 0.2, 1.0, 0.0, 0.1, 0.0]))
    try:
        stack.start()
        client = GoalClient(node)
        assert client.wait_until(lambda: bool(stack.dead()) or (
            client.planner_ready() and client.state_ns >= 0
            and node.get_clock().now().nanoseconds > 0), 120.0), f"stack not up; logs {out}"

        def subscribed(topic: str, who: str) -> bool:
            return any(i.node_name == who for i in node.get_subscriptions_info_by_topic(topic))

        assert client.wait_until(lambda: subscribed(JOINT_STATES, "recorder")
                                 and subscribed(COMMANDS, "recorder")
                                 and subscribed(JOINT_STATES, "_planner_latest_joint_states"),
                                 60.0)
        client.spin_for(0.5)
        now = node.get_clock().now().nanoseconds
        ack_a = client.send("viz-A", names, [qa], [0.5], now + 2_000_000_000, timeout=30.0)
        assert ack_a is not None and ack_a.accepted, ack_a
        assert client.wait_until(lambda: client.state_ns >= ack_a.start_ns + 900_000_000, 90.0)
        now = node.get_clock().now().nanoseconds
        ack_b = client.send_point(point, now + 1_000_000_000, timeout=30.0)
        assert ack_b is not None and ack_b.accepted, ack_b
        # C arrives while B moves (the controller takes a new policy when it arrives)
        assert client.wait_until(lambda: client.state_ns >= ack_b.start_ns + 300_000_000, 90.0)
        now = node.get_clock().now().nanoseconds
        ack_c = client.send("viz-C", names, [qc], [0.5], now + 400_000_000, timeout=30.0)
        assert ack_c is not None and ack_c.accepted, ack_c
        assert client.wait_until(lambda: client.state_ns >= ack_c.start_ns + 900_000_000, 90.0)
    finally:
        codes = stack.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert codes.get("recorder") == 0, f"recorder exit {codes}; logs in {out}"
    return out / "bag", {"viz-A": qa, "viz-C": qc, ack_b.goal_id: None}, point, ack_b.goal_id


def _independent(bag: Path, model: ArmModel, point, point_id: str) -> dict[str, dict]:
    """Per-goal numbers straight from the bag with rosbags and Pinocchio (module docstring of
    aac_ros.bag.plot for the definitions)."""
    from rosbags.highlevel import AnyReader

    names = list(model.joint_names)
    ref = Reference()
    states: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    plans, goals, accepted = [], {}, {}
    with AnyReader([bag]) as reader:
        for conn, log_t, raw in reader.messages():
            if conn.topic not in (JOINT_STATES, PLAN, GOAL, DIAGNOSTICS):
                continue
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == DIAGNOSTICS:
                for st in m.status:
                    values = {kv.key: kv.value for kv in st.values}
                    if st.name == GOAL_ACK and values.get("result") == "accepted":
                        accepted[values["goal_id"]] = log_t
                continue
            if conn.topic == JOINT_STATES:
                s = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                idx = [list(m.name).index(j) for j in names]
                states.setdefault(s, (np.asarray(m.position)[idx], np.asarray(m.effort)[idx]))
            elif conn.topic == PLAN:
                idx = [list(m.joint_names).index(j) for j in names]
                plans.append((m.header.frame_id,
                              m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                              m.points[-1].time_from_start.sec * 10**9
                              + m.points[-1].time_from_start.nanosec,
                              np.asarray(m.points[-1].positions)[idx], log_t))
            else:
                idx = [list(m.joint_names).index(j) for j in names]
                goals[m.header.frame_id] = np.asarray(m.points[-1].positions)[idx]
    stamps = np.array(sorted(states))
    q = np.array([states[s][0] for s in stamps])
    tau = np.array([states[s][1] for s in stamps])
    out = {}
    for i, (gid, start, length, last, _log) in enumerate(plans):
        end = start + length
        # the next plan takes over when its policy arrives (~ its acceptance), not at its start
        takeover = min(accepted[plans[i + 1][0]], plans[i + 1][4]) if i + 1 < len(plans) \
            else end
        preempted = takeover < end
        if preempted:
            end = max(takeover, start)
        sel = (stamps > start) & (stamps <= end)
        k_end = np.nonzero(stamps <= end)[0][-1]
        target = goals.get(gid, last)
        hand_target = np.asarray(point) if gid == point_id else ref.hand(ref.q(names, target))
        out[gid] = {
            "energy": float((tau[sel] ** 2).sum() * 1e-3),
            "end_error_mrad": float(np.abs(q[k_end] - target).max() * 1e3),
            "hand_end_error_mm": float(np.linalg.norm(ref.hand(ref.q(names, q[k_end]))
                                                      - hand_target) * 1e3),
            "samples": int(sel.sum()), "preempted": bool(preempted),
            "start_s": (start - stamps[0]) * 1e-9, "end_s": (end - stamps[0]) * 1e-9,
        }
    out["_total"] = {"energy": float((tau ** 2).sum() * 1e-3), "joint_states": len(stamps),
                     "duration_s": (stamps[-1] - stamps[0]) * 1e-9}
    return out


def test_bag_plot_of_a_recorded_run(recorded_run, tmp_path):
    import matplotlib.image as mpimg

    bag, targets, point, point_id = recorded_run
    out = tmp_path / "plots"
    r = run_cli("bag", "plot", str(bag), "--out", str(out), timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(out.resolve())
    assert "Traceback" not in r.stderr and "error" not in r.stderr.lower(), r.stderr
    for name in PLOTS:
        path = out / name
        assert path.is_file() and path.stat().st_size > 10_000, name
        img = mpimg.imread(path)[..., :3]
        assert img.shape[0] > 300 and img.shape[1] > 500, (name, img.shape)
        assert img.std() > 0.05, f"{name} looks blank"
        # lines/bars in the first colour (measured data), not just axes and text
        drawn = (np.abs(img - C0).max(axis=2) < 0.06).sum()
        assert drawn > 500, f"{name}: only {drawn} pixels of data drawn"
    index = (out / "index.html").read_text()
    for name in PLOTS + ("summary.json", "per_goal.csv"):
        assert f'href="{name}"' in index, name
    summary = json.loads((out / "summary.json").read_text())
    model = ArmModel.default()
    expected = _independent(bag, model, point, point_id)
    # the model: the URDF the stack recorded on /robot_description (sim_arm offers it), else
    # the package's human arm
    from aac_ros.bag import open_bag

    recorded = ROBOT_DESCRIPTION in open_bag(bag).topics
    assert summary["model"] == ("bag:/robot_description" if recorded else URDF), summary["model"]
    assert summary["root_frame"] == "base_link"
    assert summary["joint_states"] == expected["_total"]["joint_states"]
    assert summary["duration_s"] == pytest.approx(expected["_total"]["duration_s"], abs=1e-9)
    assert summary["energy_total"] == pytest.approx(expected["_total"]["energy"], rel=1e-9)
    assert summary["effort_limit"] == [95, 90, 80, 60, 10, 20, 15]
    rows = {g["goal_id"]: g for g in summary["goals"]}
    assert set(rows) == set(targets), rows.keys()
    with open(out / "per_goal.csv", newline="") as f:
        csv_rows = {row["goal_id"]: row for row in csv.DictReader(f)}
    assert set(csv_rows) == set(rows)
    for gid, exp in ((g, e) for g, e in expected.items() if g != "_total"):
        got = rows[gid]
        assert got["result"] == "accepted"
        assert got["preempted"] == exp["preempted"], gid
        assert got["samples"] == exp["samples"], gid
        for key in ("energy", "end_error_mrad", "hand_end_error_mm", "start_s", "end_s"):
            assert got[key] == pytest.approx(exp[key], rel=1e-9, abs=1e-12), (gid, key)
            assert float(csv_rows[gid][key]) == pytest.approx(exp[key], rel=1e-5, abs=1e-9)
    assert rows[point_id]["preempted"] and not rows["viz-A"]["preempted"]
    assert not rows["viz-C"]["preempted"]
    # B moved for 0.3 s or more (the loaded machine decides how much) before C took over,
    # well inside its 1.3 s plan
    b = rows[point_id]
    assert 0.2 < b["end_s"] - b["start_s"] < 1.2, b
    assert b["energy_without_gravity"] > 1e-3, b
    # the reaches that ran to their end did reach: a few mrad at most
    assert rows["viz-A"]["end_error_mrad"] < 5 and rows["viz-C"]["end_error_mrad"] < 5


def test_bag_plot_finds_a_namespaced_stack(recorded_run, tmp_path):
    """The same run with every stack topic under /arm2 (``aac-ros up --namespace arm2``;
    /diagnostics stays shared): found without --namespace, the same numbers."""
    from aac_ros.bag import BagWriter, open_bag, read_messages

    bag = recorded_run[0]
    moved = tmp_path / "arm2_bag"
    topics = open_bag(bag).topics
    with BagWriter(moved) as w:
        for name, info in topics.items():
            w.add_topic(name if name == DIAGNOSTICS else "/arm2" + name, info.type,
                        info.offered_qos_profiles)
        for m in read_messages(bag):
            w.write(m.topic if m.topic == DIAGNOSTICS else "/arm2" + m.topic, m.data,
                    m.log_time_ns, m.publish_time_ns)
    r = run_cli("bag", "plot", str(bag), "--out", str(tmp_path / "a"), "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    r = run_cli("bag", "plot", str(moved), "--out", str(tmp_path / "b"), "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert (a["namespace"], b["namespace"]) == ("", "/arm2")
    assert a["goals"] == b["goals"] and a["energy_total"] == b["energy_total"]
    r = run_cli("bag", "plot", str(moved), "--out", str(tmp_path / "c"), "--namespace", "arm3",
                timeout=120)
    assert r.returncode == 2
    assert_one_line_error(r.stderr, "/arm3/joint_states")


def _assert_fails(*args: str, needle: str) -> None:
    r = run_cli("bag", "plot", *args, timeout=120)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert_one_line_error(r.stderr, needle)
    assert r.stdout == ""


def test_bag_plot_bad_input_is_one_line(tmp_path):
    from aac_ros.bag import BagWriter

    _assert_fails(str(tmp_path / "missing"), needle="does not exist")
    (tmp_path / "empty").mkdir()
    _assert_fails(str(tmp_path / "empty"), needle="metadata.yaml")
    (tmp_path / "file.txt").write_text("not a bag\n")
    _assert_fails(str(tmp_path / "file.txt"), needle="not a directory")
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  version: 9\n"
                                        "  storage_identifier: mcap\n"
                                        "  relative_file_paths: [fake_0.mcap]\n")
    (fake / "fake_0.mcap").write_bytes(b"this is no MCAP file" * 10)
    _assert_fails(str(fake), needle="not an MCAP file")
    # a real bag without joint states: nothing to plot
    other = tmp_path / "other"
    with BagWriter(other) as w:
        w.add_topic("/chatter", "std_msgs/msg/String", "")
        w.write("/chatter", bytes([0, 1, 0, 0, 3, 0, 0, 0, ord("h"), ord("i"), 0, 0]), 1000)
    _assert_fails(str(other), needle="no /joint_states")
    _assert_fails(str(other), "--urdf", str(tmp_path / "nope.urdf"), needle="nope.urdf")


# ---------------------------------------------------------------------------------------------
# the Foxglove layout
# ---------------------------------------------------------------------------------------------

def test_foxglove_layout_panels_and_topics():
    layout = json.loads(config_path("foxglove_layout.json").read_text())
    panels = layout["configById"]

    def leaves(node) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert node["direction"] in ("row", "column")
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)  # every panel placed, once
    kinds = {pid.split("!")[0]: cfg for pid, cfg in panels.items()}
    assert set(kinds) >= {"3D", "Plot", "DiagnosticSummary"}
    three_d = kinds["3D"]
    assert three_d["followTf"] == ArmModel.default().root_frame == "base_link"
    assert three_d["topics"][MARKERS]["visible"] is True
    assert three_d["publish"]["pointTopic"] == GOAL_POINT
    assert kinds["DiagnosticSummary"]["topicToRender"] == DIAGNOSTICS
    plots = [cfg for pid, cfg in panels.items() if pid.startswith("Plot!")]
    values = [{p["value"] for p in cfg["paths"]} for cfg in plots]
    n = ArmModel.default().n
    assert {f"/joint_states.position[{i}]" for i in range(n)} | {
        f"/aac/viz/plan_state.position[{i}]" for i in range(n)} in values
    assert {f"/joint_states.effort[{i}]" for i in range(n)} | {
        f"/aac/viz/effort_limit.effort[{i}]" for i in range(n)} in values
    for cfg in plots:
        assert all(p["timestampMethod"] == "headerStamp" and p["enabled"] for p in cfg["paths"])
