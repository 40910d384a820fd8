"""Shared ROS helpers for the aac_ros nodes: QoS, stamps, the model, diagnostics, readers.

Everything here is rclpy glue; the math lives in :mod:`aac_ros.core`. Parameters are in
:mod:`aac_ros.nodes.params`, a node's ``main`` in :mod:`aac_ros.nodes.runtime`.

* rclpy QoS profiles of the topic contract (:mod:`aac_ros.topics`).
* Stamps, the arm model from a URDF or ``/robot_description``, :class:`JointStateView`.
* One stack per domain (:func:`refuse_second_stack`).
* :class:`Diagnostics` — one ``diagnostic_msgs/DiagnosticArray`` publisher per node.
* :class:`LatestMessage`, :class:`OnDemandSimTime`, :class:`ClockCheck`.
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

from aac_ros import topics
from aac_ros.errors import UserError
from aac_ros.nodes.params import declare
from aac_ros.nodes.runtime import quiet_on_shutdown

# --------------------------------------------------------------------------------------------
# QoS profiles
# --------------------------------------------------------------------------------------------

def qos_profile(qos: topics.QoS) -> QoSProfile:
    """rclpy's profile of a contract QoS (:mod:`aac_ros.topics`): keep last ``depth``."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=qos.depth,
                      reliability=(ReliabilityPolicy.RELIABLE if qos.reliable
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if qos.transient_local
                                  else DurabilityPolicy.VOLATILE))


#: The contract's QoS (:mod:`aac_ros.topics`, where each is explained) as rclpy profiles.
STATE_QOS = qos_profile(topics.STATE_QOS)
STATE_PUB_QOS = qos_profile(topics.STATE_PUB_QOS)
LATCHED_QOS = qos_profile(topics.LATCHED_QOS)
GOAL_QOS = qos_profile(topics.GOAL_QOS)
DIAG_QOS = qos_profile(topics.DIAG_QOS)
DESCRIPTION_QOS = qos_profile(topics.DESCRIPTION_QOS)
PROGRESS_QOS = qos_profile(topics.PROGRESS_QOS)
MARKER_QOS = qos_profile(topics.MARKER_QOS)

OK, WARN, ERROR, STALE = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                          DiagnosticStatus.STALE)


def steady_clock() -> Clock:
    """A monotonic clock for watchdogs and wall-rate timers.

    Liveness (\"no joint state for 0.5 s\") and the real-time 1 kHz loop are about wall time by
    nature: with ``use_sim_time`` a stalled simulator also stops the ROS clock, so a ROS-time
    watchdog would never fire. Everything that is *about the robot* uses ``node.get_clock()``.
    """
    return Clock(clock_type=ClockType.STEADY_TIME)


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` → integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_key(stamp: Any) -> int:
    """Tick key the lockstep handshake uses: the stamp in microseconds modulo 2³².

    The controller copies it into ``Float64MultiArray.layout.data_offset`` of the command it
    computes for that state (ros2_control's forward controller ignores the layout), so the
    simulator can tell the command *for* state t from a late one for an earlier state.
    """
    return ((int(stamp.sec) * 1_000_000 + int(stamp.nanosec) // 1000) & 0xFFFFFFFF)


def stamp_key_ns(t_ns: int) -> int:
    """:func:`stamp_key` of a stamp given in integer nanoseconds (µs modulo 2³²)."""
    return (int(t_ns) // 1000) & 0xFFFFFFFF


def set_stamp_ns(stamp: Any, t_ns: int) -> None:
    """Write integer nanoseconds into a ``builtin_interfaces/Time`` in place."""
    stamp.sec, stamp.nanosec = divmod(int(t_ns), 1_000_000_000)


def load_model(path: str = "", locked_joints: Sequence[str] = (), *,
               text: str | None = None):
    """:class:`~aac_ros.core.model.ArmModel` from a URDF path ('' = the package's human arm)
    or from URDF ``text`` (a ``/robot_description``); ``locked_joints`` are left out of the
    model, fixed at their neutral angle (e.g. a gripper's fingers).

    Raises
    ------
    UserError
        One line naming the file when it cannot be loaded.
    """
    import tempfile

    from aac_ros.core.model import ArmModel
    from aac_ros.paths import config_path

    tmp = None
    if text is not None:
        tmp = tempfile.NamedTemporaryFile("w", suffix=".urdf", prefix="robot_description_",
                                          delete=False)
        with tmp:
            tmp.write(text)
        path = tmp.name
    path = path or str(config_path("human_arm.urdf"))
    what = topics.ROBOT_DESCRIPTION if text is not None else repr(path)
    try:
        return ArmModel.from_urdf(path, locked_joints=list(locked_joints) or None)
    except UserError as exc:
        raise UserError(str(exc).replace(path, what) if tmp else str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - pinocchio raises assorted errors on bad files
        raise UserError(f"cannot load URDF {what}: {' '.join(str(exc).split())[:300]}") from None
    finally:
        if tmp is not None:
            os.unlink(tmp.name)


def declare_model(node: Node, *, read_description: bool = True):
    """Declare ``urdf_path`` and ``locked_joints`` and load the model they name.

    ``urdf_path`` '' means: the URDF on ``/robot_description`` when a publisher of it is
    found at start-up (``read_description``; as ``robot_state_publisher`` or ``sim_arm``
    offer it), else the package's human arm. Returns ``(model, source)`` (source = the file
    or ``/robot_description``).
    """
    urdf = declare(node, "urdf_path", "", "URDF of the arm ('' = /robot_description if it is "
                   "published at start-up, else the package's human arm)")
    locked = declare(node, "locked_joints", [], "joints fixed at their neutral angle and left "
                     "out of the model (e.g. a gripper's fingers)", kind=list, item=str)
    text = None
    if not urdf and read_description:
        text = _robot_description(node)
    model = load_model(urdf, locked, text=text)
    source = topics.ROBOT_DESCRIPTION if text is not None else (urdf or "human arm (package)")
    return model, source


def _robot_description(node: Node, wait_s: float | None = None) -> str | None:
    """The URDF text on ``/robot_description`` if it has a publisher (found within ``wait_s``,
    default :data:`DISCOVERY_WAIT_S`)."""
    from std_msgs.msg import String
    from rclpy.wait_for_message import wait_for_message

    name = node.resolve_topic_name(topics.ROBOT_DESCRIPTION)
    if not _publisher_found(node, name, DISCOVERY_WAIT_S if wait_s is None else wait_s):
        return None
    ok, msg = wait_for_message(String, node, name, qos_profile=DESCRIPTION_QOS,
                               time_to_wait=5.0)
    if not ok or not msg.data.strip():
        node.get_logger().warning(f"{name} has a publisher but sent no URDF in 5 s: using the "
                                  "package's human arm")
        return None
    return msg.data


class JointStateView:
    """Reads ``sensor_msgs/JointState`` into preallocated arrays in a fixed joint order.

    The name → index map is rebuilt only when the message's name list changes; :meth:`read`
    allocates no arrays. ``q``/``v`` (rad, rad/s) are in ``joint_names`` order.
    """

    def __init__(self, joint_names: Sequence[str]) -> None:
        self.joint_names = list(joint_names)
        n = len(self.joint_names)
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.stamp_ns = -1
        self.bad = 0  # messages that lacked joints or had wrong lengths
        self._names: list[str] | None = None
        self._index = np.zeros(n, dtype=np.intp)

    def read(self, msg: Any) -> bool:
        """Copy positions/velocities of ``msg``; False (and ``bad`` += 1) if it is unusable."""
        names = msg.name
        if names != self._names:
            if len(set(names)) != len(names):  # which of two values of a joint is meant?
                self.bad += 1
                return False
            try:
                self._index[:] = [list(names).index(j) for j in self.joint_names]
            except ValueError:
                self.bad += 1
                return False
            self._names = list(names)
        m = len(names)
        if len(msg.position) != m or len(msg.velocity) != m:
            self.bad += 1
            return False
        np.take(np.frombuffer(msg.position, dtype=np.float64), self._index, out=self.q)
        np.take(np.frombuffer(msg.velocity, dtype=np.float64), self._index, out=self.v)
        self.stamp_ns = stamp_to_ns(msg.header.stamp)
        return True


# --------------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------------

#: How long (s) after a node's creation it looks for another stack's publisher or for
#: ``/robot_description`` (:func:`refuse_second_stack`, :func:`declare_model`): DDS discovery
#: on one host takes ~0.3 s, more than 1 s on a loaded machine; the node's own start-up
#: (model, kernels) runs meanwhile.
DISCOVERY_WAIT_S = 2.5


def _publisher_found(node: Node, name: str, wait_s: float) -> bool:
    """Whether ``name`` has a publisher, discovered until ``wait_s`` after the node's creation
    (``aac_created``, set by its first :func:`declare`)."""
    end = getattr(node, "aac_created", time.monotonic()) + wait_s
    while node.count_publishers(name) == 0:
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def refuse_second_stack(node: Node, topic: str, msg_type: type, what: str, *,
                        alive: Callable[[], bool] | None = None,
                        wait_s: float = DISCOVERY_WAIT_S) -> None:
    """Refuse to start beside a running stack in the same ROS domain.

    Waits until ``wait_s`` after the node's creation for a publisher of ``topic`` to be
    discovered. If there is one, it is running when a message of it arrives within 2 s (or
    when ``alive()``
    says so); a publisher that sends nothing is a process that died (its DDS lease lasts
    ~20 s) and does not count.

    Raises
    ------
    UserError
        One line naming the topic, the other nodes and what to do (another
        ``ROS_DOMAIN_ID``, or a namespace/remapping of the stack's topics).
    """
    from rclpy.wait_for_message import wait_for_message

    name = node.resolve_topic_name(topic)
    if not _publisher_found(node, name, wait_s):
        return
    if alive is not None:
        running = alive()
    else:
        running, _ = wait_for_message(msg_type, node, name, qos_profile=STATE_QOS,
                                      time_to_wait=2.0)
    if not running:
        node.get_logger().info(f"{name} has a publisher that sends nothing (a stopped "
                               "process?): starting")
        return
    who = _publisher_nodes(node, name)
    domain = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    raise UserError(f"another {what} is running in ROS_DOMAIN_ID={domain} "
                    f"({', '.join(who)} publishes {name}); stop it, use another ROS_DOMAIN_ID, "
                    f"or remap this stack's topics (e.g. -r {name}:=/arm2{name})")


def _publisher_nodes(node: Node, topic: str, wait_s: float = 3.0) -> list[str]:
    """The names of the nodes publishing ``topic``. DDS can discover a publisher before the
    name of its node (rmw says ``_NODE_NAME_UNKNOWN_``): wait up to ``wait_s`` for it."""
    end = time.monotonic() + wait_s
    while True:
        infos = node.get_publishers_info_by_topic(topic)
        unknown = any("_UNKNOWN_" in i.node_name for i in infos)
        if not unknown or time.monotonic() > end:
            return sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}" if "_UNKNOWN_" not
                           in i.node_name else "a node whose name is not known yet"
                           for i in infos})
        time.sleep(0.1)


class Diagnostics:
    """Publishes ``DiagnosticArray`` messages on ``/diagnostics`` for one node.

    Parameters
    ----------
    node
        The publishing node (its clock stamps the array).
    name
        ``DiagnosticStatus.name`` prefix, e.g. ``"aac_ros/controller"``.
    topic
        Topic name (default ``/diagnostics``).
    """

    def __init__(self, node: Node, name: str, topic: str = topics.DIAGNOSTICS) -> None:
        self._node = node
        self.name = name
        self._pub = node.create_publisher(DiagnosticArray, topic, DIAG_QOS)

    @property
    def publisher(self):  # noqa: D401 - simple accessor
        """The underlying rclpy publisher."""
        return self._pub

    @staticmethod
    def status(name: str, level: int | bytes, message: str,
               values: Mapping[str, Any] | None = None, hardware_id: str = "") -> DiagnosticStatus:
        """Build one ``DiagnosticStatus`` (values are stringified)."""
        st = DiagnosticStatus()
        st.level = level if isinstance(level, bytes) else bytes([int(level)])
        st.name = name
        st.message = message
        st.hardware_id = hardware_id
        st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in (values or {}).items()]
        return st

    def publish(self, level: int | bytes, message: str, values: Mapping[str, Any] | None = None,
                suffix: str = "") -> None:
        """Publish one status named ``name[/suffix]``."""
        name = f"{self.name}/{suffix}" if suffix else self.name
        self.publish_many([self.status(name, level, message, values)])

    def publish_many(self, statuses: Sequence[DiagnosticStatus]) -> None:
        """Publish several statuses in one array, stamped with the node's clock."""
        arr = DiagnosticArray()
        arr.header.stamp = self._node.get_clock().now().to_msg()
        arr.status = list(statuses)
        self._pub.publish(arr)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return ",".join(_fmt(v) for v in value)
    return str(value)


def status_values(status: DiagnosticStatus) -> dict[str, str]:
    """``DiagnosticStatus.values`` as a dict."""
    return {kv.key: kv.value for kv in status.values}


class LatestMessage:
    """The newest message of a topic, taken when asked for, with no callback per message.

    A node that needs only the *latest* sample of a 1 kHz topic (the planner: the joint state
    when a goal arrives) would otherwise run an executor callback a thousand times a second
    on a machine whose cores the control loop needs. The subscription (keep-last 1) belongs
    to a helper node that no executor spins, so DDS keeps just the newest sample and
    :meth:`take` fetches it on demand, as ``rclpy.wait_for_message`` does.

    Parameters
    ----------
    node
        The owning node (its context and name; the helper node is
        ``_<name>_latest_<topic>``, e.g. ``_planner_latest_joint_states``: hidden, as ROS hides
        names starting with an underscore from ``ros2 node list``).
    msg_type, topic
        As for ``create_subscription``.
    qos
        Depth is forced to 1 (keep-last): only the newest sample matters.
    """

    def __init__(self, node: Node, msg_type: Any, topic: str, qos: QoSProfile) -> None:
        # one helper node per reader, named after the topic (node names must be unique)
        suffix = "".join(c if c.isalnum() else "_" for c in topic.strip("/"))
        self._node = rclpy.create_node(
            f"_{node.get_name()}_latest_{suffix}", namespace=node.get_namespace(),
            context=node.context, start_parameter_services=False, enable_rosout=False)
        profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=qos.reliability, durability=qos.durability)
        self._sub = self._node.create_subscription(msg_type, topic, _never_called, profile)
        self.msg: Any = None
        self.taken = 0

    def take(self) -> Any:
        """The newest message received so far (``None`` before the first one)."""
        handle = self._sub.handle
        with handle:
            while True:
                got = handle.take_message(self._sub.msg_type, False)
                if got is None:
                    break
                self.msg = got[0]
                self.taken += 1
        return self.msg

    def destroy(self) -> None:
        """Destroy the helper node (and its subscription)."""
        self._node.destroy_node()


def _never_called(msg: Any) -> None:  # noqa: ARG001 - LatestMessage's node is never spun
    """Callback of :class:`LatestMessage`'s subscription (its node is in no executor)."""


class OnDemandSimTime:
    """Sim time (``use_sim_time``) without an executor callback per ``/clock`` message.

    rclpy's ``TimeSource`` subscribes to ``/clock`` and runs a Python callback for each
    message: a thousand a second in lockstep, in a node that may read its clock once a second
    (the controller: diagnostics stamps; the planner: a goal's "now"). This replaces that
    subscription by a :class:`LatestMessage` and hands the newest ``/clock`` to the
    ``TimeSource`` when :meth:`update` is called, just before the clock is read. Without
    ``use_sim_time`` it does nothing. (Uses rclpy's ``Node._time_source``; if a future rclpy
    lacks it, the standard per-message subscription stays and ``update`` is a no-op.)
    """

    def __init__(self, node: Node) -> None:
        self._source = getattr(node, "_time_source", None)
        self._reader: LatestMessage | None = None
        sub = getattr(self._source, "_clock_sub", None)
        if self._source is None or sub is None or not self._source.ros_time_is_active:
            return
        from rosgraph_msgs.msg import Clock as ClockMsg

        node.destroy_subscription(sub)
        self._source._clock_sub = None
        # best effort, depth 1: as rclpy's TimeSource subscribes
        self._reader = LatestMessage(node, ClockMsg, topics.CLOCK,
                                     qos_profile(topics.QoS(1, reliable=False)))

    def update(self) -> None:
        """Set the node's ROS clock to the newest ``/clock`` received (if any)."""
        if self._reader is not None:
            msg = self._reader.take()
            if msg is not None and self._source._clock_sub is None:
                self._source.clock_callback(msg)

    def destroy(self) -> None:
        """Destroy the ``/clock`` reader."""
        if self._reader is not None:
            self._reader.destroy()
            self._reader = None


class ClockCheck:
    """Warns once when a node's time source does not match the graph's.

    A lockstep ``sim_arm`` publishes ``/clock`` (sim time from 0); a node started without
    ``use_sim_time:=true`` then runs on wall time (about 1.8e9 s) and everything it stamps or
    schedules is decades off. Every ``period`` s (steady clock) this counts the publishers of
    ``/clock`` (a graph query: no subscription, no callback per message) and, once per
    condition, logs a WARN and publishes a WARN status ``<diag name>/time_source`` with
    ``reason``:

    * ``clock_without_sim_time`` — ``/clock`` is published but ``use_sim_time`` is false;
    * ``sim_time_without_clock`` — ``use_sim_time`` is true and nothing has published
      ``/clock`` for ``grace`` s since start-up (a ``/clock`` that was there and has gone is a
      stopped sim, not a mismatch: no warning).

    Parameters
    ----------
    node
        The node (its ``use_sim_time`` parameter, graph and logger).
    diag
        Its :class:`Diagnostics` (None: one is created, named ``aac_ros/<node name>``).
    """

    REASON_CLOCK = "clock_without_sim_time"
    REASON_NO_CLOCK = "sim_time_without_clock"

    def __init__(self, node: Node, diag: "Diagnostics | None" = None, *, period: float = 1.0,
                 grace: float = 5.0) -> None:
        self._node = node
        self._diag = diag if diag is not None else Diagnostics(node, f"aac_ros/{node.get_name()}")
        self._grace = float(grace)
        self._steady = steady_clock()
        self._start_ns = self._steady.now().nanoseconds
        self.warned: dict[str, str] = {}  # reason -> text, once each
        self._clock_topic = node.resolve_topic_name(topics.CLOCK)  # as remapped (a namespace)
        self._clock_seen = False  # a /clock publisher that stops later is a stopped sim
        self._timer = node.create_timer(period, quiet_on_shutdown(node, self.check),
                                        clock=self._steady)

    @property
    def sim_time(self) -> bool:
        return bool(self._node.get_parameter("use_sim_time").value)

    def problem(self) -> tuple[str, str] | None:
        """``(reason, text)`` if the time source does not match the graph now, else None."""
        publishers = self._node.count_publishers(self._clock_topic)
        self._clock_seen = self._clock_seen or publishers > 0
        if not self.sim_time and publishers > 0:
            return self.REASON_CLOCK, (
                f"/clock is published ({publishers} publisher(s), e.g. a lockstep sim_arm) but "
                "this node runs on wall time: start it with use_sim_time:=true (or run the sim "
                "in realtime mode)")
        waited = (self._steady.now().nanoseconds - self._start_ns) * 1e-9
        if self.sim_time and publishers == 0 and waited >= self._grace and not self._clock_seen:
            return self.REASON_NO_CLOCK, (
                f"use_sim_time is true but nothing has published /clock for {waited:.0f} s: "
                "its clock stands at 0; start the sim in lockstep mode, or this node with "
                "use_sim_time:=false")
        return None

    def check(self) -> None:
        """Timer: warn (log + /diagnostics) the first time each mismatch is seen."""
        found = self.problem()
        if found is None or found[0] in self.warned:
            return
        reason, text = found
        self.warned[reason] = text
        self._node.get_logger().warning(text)
        self._diag.publish(WARN, text, {"reason": reason, "use_sim_time": self.sim_time,
                                        "clock_publishers": self._node.count_publishers(
                                            self._clock_topic)},
                           suffix="time_source")

    def destroy(self) -> None:
        """Stop checking."""
        self._node.destroy_timer(self._timer)
