"""``send_goal`` — send a goal to the planner and wait for its acknowledgement.

Examples::

    aac-ros run send_goal --joints elbow_flexion --positions 0.8 --time 0.8
    aac-ros run send_goal --joints shoulder_flexion,elbow_flexion --positions 0.5,1.0 --time 0.7 \\
        --positions 0.3,1.3 --time 1.5          # two target pairs
    aac-ros run send_goal --target T3 --time 0.7  # a Flash-Hogan hand target (IK)
    aac-ros run send_goal config/demo_goals.yaml  # a goal file (goals sent one after the other)

Joints a goal does not name keep their current angle (read from ``/joint_states``). The goal's
``header.frame_id`` carries its id; the planner's acknowledgement (``/diagnostics`` status
``aac_ros/planner/goal`` with that ``goal_id``) is printed. Exit code: 0 accepted, 1 rejected,
2 bad arguments, bad file or timeout.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Sequence

import rclpy
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PointStamped
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.duration import Duration as RclpyDuration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from aac_ros import topics
from aac_ros.core.goal import GoalSpec, parse_goal_file, parse_goals
from aac_ros.errors import UserError
from aac_ros.nodes.common import DIAG_QOS, GOAL_QOS, STATE_QOS, set_stamp_ns, stamp_to_ns

#: Longest wait (s) for a goal publisher to match every subscription seen on the graph.
MATCH_TIMEOUT = 15.0
#: How long (s) the graph's subscription count and the matched count must be steady first.
SETTLE_S = 0.5
#: How long (s) after start-up the graph is taken to show every participant.
DISCOVERY_S = 3.2


@dataclass
class Ack:
    """The planner's answer to one goal."""

    goal_id: str
    accepted: bool
    message: str
    values: dict[str, str]

    @property
    def start_time(self) -> float:
        """Plan start (s of ROS time) for an accepted goal, else nan."""
        if "start_time_ns" in self.values:
            return int(self.values["start_time_ns"]) * 1e-9
        return float(self.values.get("start_time", "nan"))

    @property
    def start_ns(self) -> int:
        """Plan start (ns of ROS time) for an accepted goal, else -1."""
        if "start_time_ns" in self.values:
            return int(self.values["start_time_ns"])
        t = self.start_time
        return int(round(t * 1e9)) if t == t else -1


class GoalClient:
    """Goal sending on an existing node: publisher, acknowledgement and joint-state listener.

    Parameters
    ----------
    node
        The node to attach to (spun by :meth:`spin_for` / :meth:`wait_until`).
    goal_topic, policy_topic, state_topic, diagnostics_topic
        Topic names.
    on_state
        Called with every joint state message (after :attr:`posture` is updated).
    state_depth
        History depth of the joint-state subscription (deep, so that a monitor loses none).
    """

    def __init__(self, node: Node, goal_topic: str = topics.GOAL,
                 policy_topic: str = topics.POLICY, goal_point_topic: str = topics.GOAL_POINT,
                 state_topic: str = topics.JOINT_STATES,
                 diagnostics_topic: str = topics.DIAGNOSTICS, on_state=None,
                 state_depth: int = 2000) -> None:
        self.node = node
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        self._pub = node.create_publisher(JointTrajectory, goal_topic, GOAL_QOS)
        self._point_pub = node.create_publisher(PointStamped, goal_point_topic, GOAL_QOS)
        self._policy_topic = policy_topic
        self._acks: dict[str, Ack] = {}
        self._match_seen: dict[str, tuple[tuple[int, int], float]] = {}
        self._created = time.monotonic()
        self.latest_status: dict[str, dict[str, str]] = {}  # diagnostics: name -> values
        self.posture: dict[str, float] = {}
        self.state_ns = -1
        self._on_state_extra = on_state
        node.create_subscription(DiagnosticArray, diagnostics_topic, self._on_diag, DIAG_QOS)
        # A deep queue: a monitor (the demo, tests) must see every state, not the latest ten.
        qos = QoSProfile(depth=state_depth, reliability=STATE_QOS.reliability,
                         durability=STATE_QOS.durability)
        node.create_subscription(JointState, state_topic, self._on_state, qos)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            self.latest_status[st.name] = values
            if st.name != topics.GOAL_ACK:
                continue
            gid = values.get("goal_id", "")
            self._acks[gid] = Ack(gid, values.get("result") == "accepted", st.message, values)

    def _on_state(self, msg: JointState) -> None:
        self.posture = dict(zip(msg.name, msg.position))
        self.state_ns = stamp_to_ns(msg.header.stamp)
        if self._on_state_extra is not None:
            self._on_state_extra(msg)

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for ``seconds`` (wall)."""
        self.wait_until(lambda: False, seconds)

    def wait_until(self, predicate, timeout: float) -> bool:
        """Spin until ``predicate()`` is true or ``timeout`` (wall, s) passes."""
        end = time.monotonic() + timeout
        while not predicate():
            left = end - time.monotonic()
            if left <= 0 or not rclpy.ok(context=self.node.context):
                return predicate()
            self._executor.spin_once(timeout_sec=min(0.05, left))
        return True

    def planner_ready(self) -> bool:
        """A planner is up: someone subscribes to goals *and* publishes policies (the recorder
        also subscribes to goals; the planner creates its publishers after the numba warm-up)."""
        # Matched to *every* goal subscription the graph knows of: another subscriber (the
        # recorder) can match first, and a volatile goal published before the planner's own
        # subscription has matched is lost.
        subs = self.node.get_subscriptions_info_by_topic(self._pub.topic_name)
        pubs = self.node.get_publishers_info_by_topic(self._policy_topic)
        planners = {(i.node_namespace, i.node_name) for i in pubs}
        return (any((i.node_namespace, i.node_name) in planners for i in subs)
                and self._pub.get_subscription_count() >= len(subs))

    def matched_all(self, publisher) -> bool:
        """Whether ``publisher`` has matched every subscription of its topic the graph shows
        (the planner's *and* a recorder's), at least one, both counts have not changed for
        :data:`SETTLE_S`, and this client has watched the graph for :data:`DISCOVERY_S`: a
        process that has just started discovers the other processes one after the other,
        up to a DDS announcement period (3 s with Fast DDS) apart, so the planner can be
        known well before the recorder.
        """
        subs = len(self.node.get_subscriptions_info_by_topic(publisher.topic_name))
        key = (subs, publisher.get_subscription_count())
        now = time.monotonic()
        seen = self._match_seen.get(publisher.topic_name)
        if seen is None or seen[0] != key:
            self._match_seen[publisher.topic_name] = seen = (key, now)
        return (key[1] >= max(1, subs) and now - seen[1] >= SETTLE_S
                and now - self._created >= DISCOVERY_S)

    def _matched_or_warn(self, publisher, timeout: float) -> None:
        """Wait for :meth:`matched_all`; if it does not come, say so (a recorder may miss the
        message) and publish anyway."""
        wait = min(timeout, MATCH_TIMEOUT)
        if not self.wait_for_subscribers(publisher, wait):
            subs = len(self.node.get_subscriptions_info_by_topic(publisher.topic_name))
            print(f"send_goal: warning: {publisher.get_subscription_count()} of {subs} "
                  f"subscriptions of {publisher.topic_name} matched after {wait:g} s; "
                  "publishing anyway (a subscriber that has not matched misses this goal)",
                  file=sys.stderr)

    def _delivered_or_warn(self, publisher, timeout: float) -> None:
        """Wait until every matched subscription has acknowledged the goal (reliable QoS;
        at most ``timeout``, up to :data:`MATCH_TIMEOUT` s). The planner's answer means only
        the planner has it: over a lossy link the recorder's copy may still be in
        re-transmission, and it would be lost with this process."""
        wait = max(0.0, min(timeout, MATCH_TIMEOUT))  # (rcl: a negative one is forever)
        if not publisher.wait_for_all_acked(RclpyDuration(seconds=wait)):
            print(f"send_goal: warning: {publisher.topic_name}: not every subscription "
                  f"acknowledged the goal within {wait:g} s (a recorder may miss it)",
                  file=sys.stderr)

    def wait_for_subscribers(self, publisher, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) until :meth:`matched_all`: a message published once
        before a subscription has matched is lost to it (volatile QoS), e.g. to the recorder.
        """
        return self.wait_until(lambda: self.matched_all(publisher), timeout)

    def wait_for_planner(self, timeout: float) -> bool:
        """Wait until :meth:`planner_ready`."""
        return self.wait_until(self.planner_ready, timeout)

    def wait_for_state(self, timeout: float) -> bool:
        """Wait for a joint state (fills :attr:`posture`)."""
        return self.wait_until(lambda: self.state_ns >= 0, timeout)

    def send(self, goal_id: str, joint_names: Sequence[str], positions: Sequence[Sequence[float]],
             times: Sequence[float], start_ns: int = 0, timeout: float = 10.0) -> Ack | None:
        """Publish one goal and wait for its acknowledgement (None on timeout)."""
        msg = JointTrajectory()
        set_stamp_ns(msg.header.stamp, start_ns)
        msg.header.frame_id = goal_id
        msg.joint_names = list(joint_names)
        for row, t in zip(positions, times):
            pt = JointTrajectoryPoint()
            pt.positions = [float(v) for v in row]
            if math.isfinite(t):
                sec, nsec = divmod(int(round(t * 1e9)), 1_000_000_000)
            else:
                sec, nsec = 0, 0
            pt.time_from_start = Duration(sec=sec, nanosec=nsec)
            msg.points.append(pt)
        self._acks.pop(goal_id, None)
        self._matched_or_warn(self._pub, timeout)
        self._pub.publish(msg)
        if self.wait_until(lambda: goal_id in self._acks, timeout):
            self._delivered_or_warn(self._pub, timeout)
        return self._acks.get(goal_id)

    def send_point(self, xyz: Sequence[float], start_ns: int = 0, frame_id: str = "",
                   timeout: float = 10.0) -> Ack | None:
        """Publish a hand goal (the model's root frame, m) and wait for the planner's
        acknowledgement (goal id ``point-<k>``, the first new one; None on timeout)."""
        self._matched_or_warn(self._point_pub, timeout)
        msg = PointStamped()
        set_stamp_ns(msg.header.stamp, start_ns)
        msg.header.frame_id = frame_id
        msg.point.x, msg.point.y, msg.point.z = (float(c) for c in xyz)
        seen = {g for g in self._acks if g.startswith("point-")}

        def new_ack():
            return next((a for g, a in self._acks.items()
                         if g.startswith("point-") and g not in seen), None)

        self._point_pub.publish(msg)
        if self.wait_until(lambda: new_ack() is not None, timeout):
            self._delivered_or_warn(self._point_pub, timeout)
        return new_ack()


def target_resolver(model, targets_file: str | None = None):
    """Resolver ``name -> joint angles`` for the Flash–Hogan hand targets (IK from the table's
    start posture). Targets are read from ``config/flash_hogan.yaml`` (``flash_hogan.targets``:
    ``[x, y]`` in the plane ``z = table_height``, m, shoulder frame) unless ``targets_file``.
    """
    import numpy as np
    import yaml

    from aac_ros.paths import config_path

    path = targets_file or str(config_path("flash_hogan.yaml"))
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except (OSError, yaml.YAMLError) as exc:
        raise UserError(f"{path}: cannot read the target table ({' '.join(str(exc).split())})") \
            from None
    section = data.get("flash_hogan", data) if isinstance(data, dict) else {}
    table = section.get("targets") if isinstance(section, dict) else None
    if not isinstance(table, dict):
        raise UserError(f"{path}: no 'targets' table")
    z = float(section.get("table_height", 0.0))
    posture = np.asarray(section.get("start_posture", np.zeros(model.n)), float)

    def resolve(name: str):
        if name not in table:
            raise UserError(f"unknown target {name!r} (known: {', '.join(map(str, table))})")
        xy = [float(v) for v in table[name]]
        xyz = np.array(xy + [z] if len(xy) == 2 else xy)
        try:
            return model.inverse_kinematics(xyz, posture)
        except ValueError as exc:
            raise UserError(f"target {name!r}: inverse kinematics failed: {exc}") from None

    return resolve


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="send_goal", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", help="goal YAML file (layout in docs/nodes.md)")
    p.add_argument("--joints", help="comma-separated joint names (default: all, URDF order)")
    p.add_argument("--positions", action="append", default=[],
                   help="comma-separated angles (rad) of one target point; repeat per point")
    p.add_argument("--deg", action="store_true", help="--positions are in degrees")
    p.add_argument("--target", action="append", default=[],
                   help="named Flash-Hogan hand target (T1..T6); repeat per point")
    p.add_argument("--point", metavar="X,Y,Z",
                   help="a hand goal instead (m, the model's root frame; IK in the planner, "
                        "reached after its point_goal_duration)")
    p.add_argument("--time", action="append", type=float, default=[],
                   help="time_from_start (s) of each point, one per --positions/--target")
    p.add_argument("--id", dest="goal_id", help="goal id (default: a unique one)")
    p.add_argument("--start-delay", type=float, default=0.0,
                   help="start this long after the latest joint state's stamp (s); 0 = now")
    p.add_argument("--timeout", type=float, default=15.0,
                   help="seconds to wait for the planner / the acknowledgement")
    p.add_argument("--window", type=float, default=0.3,
                   help="task window (s) to wait after a move before sending the next goal")
    p.add_argument("--targets-file", help="target table (default config/flash_hogan.yaml)")
    p.add_argument("--urdf", default="", help="URDF for --target IK (default the human arm)")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="the stack's namespace (aac-ros up --namespace NS): goals go to "
                        "/NS/aac/goal, the posture is read from /NS/joint_states")
    return p


def _specs_from_args(ns: argparse.Namespace, parser: argparse.ArgumentParser) -> list[GoalSpec]:
    if ns.point is not None:
        if ns.file or ns.positions or ns.target or ns.time:
            parser.error("--point is a goal of its own: no file, --positions, --target or --time")
        try:
            ns.point_xyz = [float(v) for v in ns.point.split(",")]
        except ValueError:
            ns.point_xyz = []
        if len(ns.point_xyz) != 3:
            parser.error(f"--point {ns.point!r}: expected X,Y,Z (three numbers, m)")
        return []
    if ns.file:
        if ns.positions or ns.target:
            parser.error("give either a goal file or --positions/--target, not both")
        return parse_goal_file(ns.file)
    if not ns.positions and not ns.target:
        parser.error("nothing to send: give a goal file, --positions or --target")
    if ns.positions and ns.target:
        parser.error("use either --positions or --target")
    count = len(ns.positions) or len(ns.target)
    if len(ns.time) != count:
        parser.error(f"{count} point(s) but {len(ns.time)} --time value(s)")
    points = []
    for i in range(count):
        if ns.positions:
            try:
                vals = [float(v) for v in ns.positions[i].split(",") if v.strip()]
            except ValueError:
                parser.error(f"--positions {ns.positions[i]!r}: expected comma-separated numbers")
            points.append({"time": ns.time[i], ("positions_deg" if ns.deg else "positions"): vals})
        else:
            points.append({"time": ns.time[i], "target": ns.target[i]})
    goal = {"id": ns.goal_id or f"send_goal-{os.getpid()}-{int(time.time() * 1e3) % 100000}",
            "points": points, "start_delay": ns.start_delay}
    if ns.joints:
        goal["joints"] = [j.strip() for j in ns.joints.split(",") if j.strip()]
    return parse_goals([goal], "command line")


def main(args: Sequence[str] | None = None) -> int:
    """Entry point; ``args`` is a full argv (program name first), may contain ``--ros-args``."""
    from rclpy.utilities import remove_ros_args

    from aac_ros.paths import ensure_ament_prefix

    argv = list(sys.argv if args is None else args)
    parser = _parser()
    try:
        ns = parser.parse_args(remove_ros_args(argv)[1:])
    except SystemExit as exc:  # argparse: usage error (2) or --help (0)
        return int(exc.code or 0)
    if not 0 < ns.timeout < 1e6:
        print(f"send_goal: error: --timeout must be in (0, 1e6) s, got {ns.timeout:g}",
              file=sys.stderr)
        return 2
    try:
        specs = _specs_from_args(ns, parser)
    except SystemExit as exc:
        return int(exc.code or 0)
    except UserError as exc:
        print(f"send_goal: error: {exc}", file=sys.stderr)
        return 2
    ensure_ament_prefix()
    if ns.namespace:
        from aac_ros.topics import namespace_remaps

        try:
            remaps = namespace_remaps(ns.namespace)
        except ValueError as exc:
            print(f"send_goal: error: --namespace: {exc}", file=sys.stderr)
            return 2
        argv = argv + ["--ros-args", *remaps]  # (several --ros-args blocks are allowed)
    rclpy.init(args=argv)
    node = rclpy.create_node("send_goal")
    try:
        return _run(node, specs, ns)
    except UserError as exc:
        print(f"send_goal: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _run(node: Node, specs: list[GoalSpec], ns: argparse.Namespace) -> int:
    model = None
    resolve = None
    names = [p["target"] for s in specs for p in s.points if "target" in p]
    if names:  # check the target names before waiting for anything
        from aac_ros.nodes.common import load_model

        model = load_model(ns.urdf)
        resolve = target_resolver(model, ns.targets_file)
        for name in dict.fromkeys(names):
            resolve(name)
    client = GoalClient(node, state_depth=1)  # only the latest posture and stamp are needed
    if not client.wait_for_planner(ns.timeout):
        print(f"send_goal: error: no planner on {node.resolve_topic_name('/aac/goal')} after "
              f"{ns.timeout:g} s", file=sys.stderr)
        return 2
    if ns.point is not None:
        start_ns = 0
        if ns.start_delay > 0 and client.wait_for_state(ns.timeout):
            start_ns = client.state_ns + int(round(ns.start_delay * 1e9))
        ack = client.send_point(ns.point_xyz, start_ns, timeout=ns.timeout)
        if ack is None:
            print(f"send_goal: error: no acknowledgement for the hand goal after {ns.timeout:g} s",
                  file=sys.stderr)
            return 2
        if not ack.accepted:
            print(f"goal {ack.goal_id}: rejected: {ack.message}")
            return 1
        print(f"goal {ack.goal_id}: accepted (plan {ack.values.get('plan_id', '?')}, "
              f"start {ack.start_time:.3f} s, solved in {ack.values.get('solve_ms', '?')} ms)")
        return 0
    # The current posture fills the joints a goal does not name, gives the joint order and
    # the robot time for delayed starts.
    if not client.wait_for_state(ns.timeout):
        print(f"send_goal: error: no /joint_states after {ns.timeout:g} s", file=sys.stderr)
        return 2
    joint_names = list(model.joint_names) if model is not None else list(client.posture)
    code = 0
    for spec in specs:
        names, rows, times = spec.complete(joint_names, client.posture, resolve)
        start_ns = 0
        if spec.start_delay > 0:
            start_ns = client.state_ns + int(round(spec.start_delay * 1e9))
        ack = client.send(spec.goal_id, names, rows, times, start_ns, ns.timeout)
        if ack is None:
            print(f"send_goal: error: no acknowledgement for goal {spec.goal_id!r} after "
                  f"{ns.timeout:g} s", file=sys.stderr)
            return 2
        if ack.accepted:
            print(f"goal {spec.goal_id}: accepted (plan {ack.values.get('plan_id', '?')}, "
                  f"start {ack.start_time:.3f} s, solved in {ack.values.get('solve_ms', '?')} ms)")
        else:
            print(f"goal {spec.goal_id}: rejected: {ack.message}")
            code = 1
            continue
        if spec is not specs[-1]:  # let the move finish (robot time) before the next goal
            end_ns = ack.start_ns + int(round((times[-1] + ns.window + spec.settle) * 1e9))
            client.wait_until(lambda: client.state_ns >= end_ns, 60.0)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
