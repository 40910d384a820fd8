"""``viz`` — the arm, its goal and its plan as ``visualization_msgs/MarkerArray`` for RViz and
Foxglove.

Run with ``aac-ros run viz [--ros-args -p use_sim_time:=true]`` (or ``ros2 run aac_ros viz``)
next to a running stack, or next to ``replay`` of a bag. At ``rate`` Hz (steady clock) it
publishes on ``/aac/markers`` (reliable, volatile), every marker in the URDF's root frame
(``base_link`` for the human arm; no TF is needed, set RViz's / Foxglove's fixed frame to it):

=========  =====================================================================================
namespace  marker
=========  =====================================================================================
``links``  one per URDF ``<visual>`` (cylinder / sphere / box; a mesh as a cylinder between
           joint origins: :mod:`aac_ros.core.markers`), placed by forward kinematics of the
           newest ``/joint_states``; ``header.stamp`` = that state's stamp
``hand``   a small sphere at the hand frame
``trail``  LINE_STRIP: the hand over the last ``trail_duration`` s (state stamps)
``plan``   LINE_STRIP: the hand along the latest ``/aac/plan`` (forward kinematics of its points)
``goal``   sphere: the hand target — the ``/aac/goal_point`` point, or the forward kinematics of
           the last point of the latest ``/aac/goal`` (joints it does not name at their current
           angle)
=========  =====================================================================================

For Foxglove's / PlotJuggler's time plots it also publishes, with each marker array and the
same stamp, two ``sensor_msgs/JointState`` in model joint order: ``/aac/viz/plan_state``
(``position`` = the latest plan at the state's stamp, linear between its points, its last point
after its end; nothing before its start) and ``/aac/viz/effort_limit`` (``effort`` = the URDF
effort limits, so a plot can draw them next to ``/joint_states.effort[i]``).

Markers that have nothing to show (no plan yet, an empty plan after a clock restart, a trail of
one point) are sent with action DELETE. Joint states are not taken one callback per message:
the newest is read when the timer fires (:class:`~aac_ros.nodes.common.LatestMessage`).

Parameters: ``urdf_path`` ('' = ``/robot_description`` if published, else the human arm),
``locked_joints``, ``rate`` (Hz, default 30), ``trail_duration`` (s, 2), ``line_width`` (m,
0.006), ``markers_topic``, ``joint_states_topic``, ``plan_topic``, ``goal_topic``,
``goal_point_topic``, ``plan_state_topic``, ``effort_limit_topic``; all read-only.
"""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from geometry_msgs.msg import Point, PointStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from aac_ros import topics
from aac_ros.nodes.common import (GOAL_QOS, LATCHED_QOS, LatestMessage, MARKER_QOS, STATE_QOS,
                                  declare_model, set_stamp_ns, stamp_to_ns, steady_clock)
from aac_ros.nodes.params import between, declare, non_negative, positive, topic_name
from aac_ros.nodes.runtime import run_node

NODE_NAME = "viz"
_KIND = {"box": Marker.CUBE, "cylinder": Marker.CYLINDER, "sphere": Marker.SPHERE}
HAND_COLOR = (0.2, 0.2, 0.2, 1.0)
TRAIL_COLOR = (1.0, 0.55, 0.0, 1.0)
PLAN_COLOR = (0.1, 0.4, 1.0, 1.0)
GOAL_COLOR = (0.1, 0.8, 0.2, 0.8)


class Viz(Node):
    """The marker publisher (see the module docstring)."""

    NODE_NAME = NODE_NAME

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        rate = declare(self, "rate", 30.0, "marker rate, Hz (steady clock), in [0.01, 1000]",
                       check=between(0.01, 1000.0, "Hz"))
        self.trail_s = declare(self, "trail_duration", 2.0, "hand trail length, s of state "
                               "stamps", check=non_negative)
        self.width = declare(self, "line_width", 0.006, "width of the plan and trail lines, m",
                             check=positive)
        out_topic = declare(self, "markers_topic", topics.MARKERS, "published MarkerArray",
                            check=topic_name)
        state_topic = declare(self, "joint_states_topic", topics.JOINT_STATES, "subscribed state",
                              check=topic_name)
        plan_topic = declare(self, "plan_topic", topics.PLAN, "subscribed expected trajectory "
                             "(transient local)", check=topic_name)
        goal_topic = declare(self, "goal_topic", topics.GOAL, "subscribed joint goals",
                             check=topic_name)
        point_topic = declare(self, "goal_point_topic", topics.GOAL_POINT,
                              "subscribed hand goals", check=topic_name)
        plan_state_topic = declare(self, "plan_state_topic", topics.VIZ_PLAN_STATE,
                                   "published JointState: the plan at the state's stamp",
                                   check=topic_name)
        limit_topic = declare(self, "effort_limit_topic", topics.VIZ_EFFORT_LIMIT,
                              "published JointState: the URDF effort limits", check=topic_name)

        from aac_ros.core.markers import ArmMarkers

        self.model, source = declare_model(self)
        urdf = self.get_parameter("urdf_path").value
        self.markers = ArmMarkers(self.model, urdf or None)
        self.frame = self.markers.root_frame
        self.q: np.ndarray | None = None
        self.stamp_ns = -1
        self.trail: deque[tuple[int, np.ndarray]] = deque()
        self.plan_points: np.ndarray | None = None  # (K, 3) hand along the plan
        self.plan: tuple[int, np.ndarray, np.ndarray] | None = None  # start, times, angles
        self.goal: tuple[np.ndarray, str] | None = None  # hand target and its frame
        self.published = 0

        self._pub = self.create_publisher(MarkerArray, out_topic, MARKER_QOS)
        self._plan_state_pub = self.create_publisher(JointState, plan_state_topic, MARKER_QOS)
        self._limit_pub = self.create_publisher(JointState, limit_topic, MARKER_QOS)
        self._state = LatestMessage(self, JointState, state_topic, STATE_QOS)
        self.create_subscription(JointTrajectory, plan_topic, self._on_plan, LATCHED_QOS)
        self.create_subscription(JointTrajectory, goal_topic, self._on_goal, GOAL_QOS)
        self.create_subscription(PointStamped, point_topic, self._on_goal_point, GOAL_QOS)
        self.create_timer(1.0 / rate, self._tick, clock=steady_clock())
        self.get_logger().info(f"markers on {out_topic} at {rate:g} Hz in frame {self.frame!r}")

    # ---- inputs ----------------------------------------------------------------------------
    def _on_plan(self, msg: JointTrajectory) -> None:
        rows = [self.markers.joint_vector(msg.joint_names, pt.positions, self.q)
                for pt in msg.points]
        keep = [i for i, r in enumerate(rows) if r is not None]
        if not keep:
            self.plan_points = self.plan = None
            return
        angles = np.array([rows[i] for i in keep])
        times = np.array([msg.points[i].time_from_start.sec
                          + 1e-9 * msg.points[i].time_from_start.nanosec for i in keep])
        self.plan_points = self.markers.hand_points(angles)
        self.plan = (stamp_to_ns(msg.header.stamp), times, angles)

    def _on_goal(self, msg: JointTrajectory) -> None:
        if not msg.points:
            return
        fill = self.q if self.q is not None else np.clip(np.zeros(self.model.n),
                                                         self.model.position_lower,
                                                         self.model.position_upper)
        q = self.markers.joint_vector(msg.joint_names, msg.points[-1].positions, fill)
        if q is not None and np.all(np.isfinite(q)):
            self.goal = (self.markers.hand(q), self.frame)

    def _on_goal_point(self, msg: PointStamped) -> None:
        xyz = np.array([msg.point.x, msg.point.y, msg.point.z])
        if np.all(np.isfinite(xyz)):
            self.goal = (xyz, msg.header.frame_id or self.frame)

    def _read_state(self) -> None:
        msg = self._state.take()
        if msg is None:
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp == self.stamp_ns:
            return
        q = self.markers.joint_vector(msg.name, msg.position)
        if q is None or not np.all(np.isfinite(q)):
            return
        if stamp < self.stamp_ns:  # the clock went back (sim restarted): a new trail
            self.trail.clear()
        self.q, self.stamp_ns = q, stamp
        self.trail.append((stamp, self.markers.hand(q)))
        horizon = stamp - int(self.trail_s * 1e9)
        while self.trail and self.trail[0][0] < horizon:
            self.trail.popleft()

    # ---- output ----------------------------------------------------------------------------
    def _marker(self, ns: str, mid: int, kind: int, color, frame: str | None = None) -> Marker:
        m = Marker()
        m.header.frame_id = frame or self.frame
        set_stamp_ns(m.header.stamp, max(self.stamp_ns, 0))
        m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
        m.pose.orientation.w = 1.0
        m.color.r, m.color.g, m.color.b, m.color.a = (float(c) for c in color)
        return m

    def _line(self, ns: str, points: np.ndarray | None, color) -> Marker:
        m = self._marker(ns, 0, Marker.LINE_STRIP, color)
        if points is None or len(points) < 2:
            m.action = Marker.DELETE
            return m
        m.scale.x = self.width
        m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
        return m

    def build(self) -> MarkerArray:
        """The MarkerArray of the current state, plan, goal and trail."""
        out = MarkerArray()
        if self.q is not None:
            for i, s in enumerate(self.markers.shapes(self.q)):
                m = self._marker("links", i, _KIND[s.kind], s.color)
                m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, s.position)
                (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
                 m.pose.orientation.w) = map(float, s.orientation)
                m.scale.x, m.scale.y, m.scale.z = map(float, s.scale)
                m.text = s.link
                out.markers.append(m)
            hand = self._marker("hand", 0, Marker.SPHERE, HAND_COLOR)
            hand.pose.position.x, hand.pose.position.y, hand.pose.position.z = map(
                float, self.trail[-1][1])
            hand.scale.x = hand.scale.y = hand.scale.z = 0.02
            out.markers.append(hand)
        out.markers.append(self._line("trail", np.array([p for _, p in self.trail])
                                      if self.trail else None, TRAIL_COLOR))
        out.markers.append(self._line("plan", self.plan_points, PLAN_COLOR))
        goal = self._marker("goal", 0, Marker.SPHERE, GOAL_COLOR,
                            self.goal[1] if self.goal else None)
        if self.goal is None:
            goal.action = Marker.DELETE
        else:
            goal.pose.position.x, goal.pose.position.y, goal.pose.position.z = map(
                float, self.goal[0])
            goal.scale.x = goal.scale.y = goal.scale.z = 0.04
        out.markers.append(goal)
        return out

    def _joint_state(self, **fields: Any) -> JointState:
        msg = JointState()
        set_stamp_ns(msg.header.stamp, max(self.stamp_ns, 0))
        msg.name = list(self.model.joint_names)
        for key, values in fields.items():
            setattr(msg, key, [float(v) for v in values])
        return msg

    def _tick(self) -> None:
        from aac_ros.core.markers import plan_at

        self._read_state()
        self._pub.publish(self.build())
        self.published += 1
        if self.q is None:
            return
        if self.plan is not None:
            start, times, angles = self.plan
            ref = plan_at(times, angles, (self.stamp_ns - start) * 1e-9)
            if ref is not None:
                self._plan_state_pub.publish(self._joint_state(position=ref))
        self._limit_pub.publish(self._joint_state(effort=self.model.effort_limit))

    def close(self) -> None:
        """Destroy the joint-state reader (called by run_node)."""
        self._state.destroy()


def main(args: list[str] | None = None) -> int:
    """Run the ``viz`` node."""
    return run_node(Viz, args)


if __name__ == "__main__":
    raise SystemExit(main())
