"""Shared ROS helpers for the aac_ros nodes: QoS profiles, diagnostics, parameters, ``main``.

Everything here is rclpy glue; the math lives in :mod:`aac_ros.core`.

* QoS profiles for the topics of the stack (DESIGN §3).
* :class:`Diagnostics` — one ``diagnostic_msgs/DiagnosticArray`` publisher per node.
* :func:`declare` — declare a parameter with a description, check its type and value, and turn
  a bad value (e.g. from a ``--params-file``) into a :class:`~aac_ros.errors.UserError`.
  Parameters are read-only unless declared with ``on_change`` (then a run-time set is checked
  the same way and applied); ``use_sim_time`` cannot change on a running node
  (:class:`ParameterGuard`).
* :func:`run_node` — the ``main`` of every node: init, spin (see :func:`make_executor`),
  clean shutdown on Ctrl-C / SIGTERM, one-line errors and an exit code instead of tracebacks.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from aac_ros import topics
from aac_ros.errors import UserError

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
    who = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                  for i in node.get_publishers_info_by_topic(name)})
    domain = os.environ.get("ROS_DOMAIN_ID", "0") or "0"
    raise UserError(f"another {what} is running in ROS_DOMAIN_ID={domain} "
                    f"({', '.join(who)} publishes {name}); stop it, use another ROS_DOMAIN_ID, "
                    f"or remap this stack's topics (e.g. -r {name}:=/arm2{name})")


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


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

_TYPE_NAMES = {bool: "a bool", int: "an integer", float: "a number", str: "a string",
               list: "a list"}

#: The reason a running node gives when asked to change ``use_sim_time``.
USE_SIM_TIME_REASON = "use_sim_time cannot change on a running node: restart it"


def _type_ok(value: Any, kind: type, item: type | None) -> tuple[bool, Any]:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False, value
        return True, float(value)
    if kind is int:
        return (isinstance(value, int) and not isinstance(value, bool)), value
    if kind is bool:
        return isinstance(value, bool), value
    if kind is str:
        return isinstance(value, str), value
    if kind is list:
        if not isinstance(value, (list, tuple)) and not hasattr(value, "tolist"):
            return False, value
        seq = list(value.tolist() if hasattr(value, "tolist") else value)
        if item is float:
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in seq):
                return False, value
            return True, [float(v) for v in seq]
        if item is str:
            return all(isinstance(v, str) for v in seq), seq
        return True, seq
    return True, value


def _check_value(value: Any, kind: type, item: type | None,
                 check: Callable[[Any], str | None] | None) -> tuple[Any, str | None]:
    """``(coerced value, None)``, or ``(value, problem)`` — the same rules at start-up and at
    run time: the type (see :func:`declare`), finite floats, then ``check``."""
    ok, coerced = _type_ok(value, kind, item)
    if not ok:
        what = _TYPE_NAMES.get(kind, kind.__name__)
        if kind is list and item is not None:
            what = f"a list of {_TYPE_NAMES.get(item, item.__name__)[2:].lstrip('n ')}s"
        return value, f"must be {what}"
    if kind is float and not math.isfinite(coerced):
        return value, "must be finite"
    problem = check(coerced) if check is not None else None
    return (value, problem) if problem else (coerced, None)


class _RuntimeParameter:
    """What :class:`ParameterGuard` needs to validate and apply one runtime parameter."""

    __slots__ = ("kind", "item", "check", "on_change", "value")

    def __init__(self, kind: type, item: type | None, check: Callable[[Any], str | None] | None,
                 on_change: Callable[[Any], None], value: Any) -> None:
        self.kind, self.item, self.check, self.on_change = kind, item, check, on_change
        self.value = value  # the validated value in use (for a rollback)


class ParameterGuard:
    """The one set-parameters callback of a node (installed by :func:`guard_parameters`).

    On ``set_parameters`` (``ros2 param set``, the ``~/set_parameters`` services) of a declared
    parameter, in this order:

    * ``use_sim_time`` (declared by rclpy itself) is refused with :data:`USE_SIM_TIME_REASON`:
      switching clocks under a running node makes stamps and plan times jump;
    * a parameter :func:`declare`\\ d with ``on_change`` is checked with the type and ``check``
      of its declaration, then ``on_change(value)`` applies it (a ``ValueError`` it raises
      refuses the change, its text is the reason); only then does rclpy store the value, so
      ``get`` shows the value in use;
    * any other parameter is refused: it is read at start-up only. (Those declared by
      :func:`declare` without ``on_change`` are also ``read_only`` in their descriptor, so
      rclpy refuses them before this callback with "Trying to set a read-only parameter";
      this catches parameters declared by other means.)

    Several parameters set atomically are all checked first, then applied in order; if one
    ``on_change`` refuses, those already applied are restored. Parameters being *declared*
    (not yet known to the node) pass: :func:`declare` checks them itself.
    """

    def __init__(self, node: Node) -> None:
        self._node = node
        self.runtime: dict[str, _RuntimeParameter] = {}

    def __call__(self, parameters: Sequence[Parameter]) -> SetParametersResult:
        node = self._node
        changes: list[tuple[str, _RuntimeParameter, Any]] = []
        for param in parameters:
            name = param.name
            if not node.has_parameter(name):  # being declared
                continue
            if name == "use_sim_time":
                return _refused(USE_SIM_TIME_REASON)
            spec = self.runtime.get(name)
            if spec is None:
                return _refused(f"parameter {name!r} cannot change at run time (it is read at "
                                "start-up): restart the node with the new value")
            value, problem = _check_value(param.value, spec.kind, spec.item, spec.check)
            if problem:
                return _refused(f"parameter {name!r} {problem}, got {param.value!r}")
            changes.append((name, spec, value))
        applied: list[_RuntimeParameter] = []
        for name, spec, value in changes:
            try:
                spec.on_change(value)
            except Exception as exc:  # noqa: BLE001 - ValueError (UserError is one) or worse
                for done in reversed(applied):
                    done.on_change(done.value)
                return _refused(f"parameter {name!r}: {exc}")
            applied.append(spec)
        for name, spec, value in changes:
            spec.value = value
            node.get_logger().info(f"parameter {name!r} changed to {value!r}")
        return SetParametersResult(successful=True)


def _refused(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


def guard_parameters(node: Node) -> ParameterGuard:
    """The node's :class:`ParameterGuard`, installed on first use (one callback per node).

    :func:`declare` calls it, and so does :func:`run_nodes` for every node it runs, so a node
    whose parameters are declared by other means still refuses run-time changes of them and
    of ``use_sim_time``.
    """
    guard = getattr(node, "_aac_parameter_guard", None)
    if guard is None:
        guard = ParameterGuard(node)
        node._aac_parameter_guard = guard  # noqa: SLF001 - our attribute on the rclpy node
        node.add_on_set_parameters_callback(guard)
    return guard


def set_attribute(obj: Any, attribute: str) -> Callable[[Any], None]:
    """An ``on_change`` for :func:`declare` that stores the new value in ``obj.attribute``.

    Example: ``self.max_horizon = declare(self, "max_horizon", 10.0, "...", check=positive,
    on_change=set_attribute(self, "max_horizon"))``.
    """
    return lambda value: setattr(obj, attribute, value)


def record_declaration(node: Node, name: str, default: Any, description: str, kind: type,
                       item: type | None, runtime: bool) -> None:
    """Keep what a parameter was declared with (``node.aac_declared``), the single source of
    the parameter tables and of the checks of ``config/<node>.yaml``
    (:mod:`aac_ros.paramdoc`)."""
    if not hasattr(node, "aac_declared"):
        node.aac_declared = []
        node.aac_created = time.monotonic()  # discovery has been running since about now
    ros_types = {float: "double", int: "integer", bool: "bool", str: "string"}
    type_name = (f"{ros_types.get(item, 'string')}[]" if kind is list else
                 ros_types.get(kind, kind.__name__))
    node.aac_declared.append({"name": name, "type": type_name, "default": default,
                              "description": description, "runtime": runtime})


def declare(node: Node, name: str, default: Any, description: str, *,
            kind: type | None = None, item: type | None = None,
            check: Callable[[Any], str | None] | None = None,
            read_only: bool | None = None,
            on_change: Callable[[Any], None] | None = None) -> Any:
    """Declare a parameter with a description, check its type and value; read-only unless
    ``on_change`` is given.

    Every parameter is *read-only* by default (``ParameterDescriptor.read_only``: rclpy refuses
    ``ros2 param set`` with "Trying to set a read-only parameter"), so that ``get`` never
    shows a value the node does not use. A parameter that may change on a running node is
    declared with ``on_change``: a set is then checked exactly as at start-up (``kind``,
    ``item``, finite, ``check``) and refused with a reason naming the parameter and the
    problem, or passed to ``on_change(value)``, which must make it take effect (for the next
    goal, tick, ...). Example::

        self.max_horizon = declare(self, "max_horizon", 10.0, "longest plan, s",
                                   check=positive, on_change=set_attribute(self, "max_horizon"))
        declare(self, "q", 1.0, "weight", check=positive,
                on_change=lambda v: self._set_weight("q", v))  # may raise ValueError

    ``on_change`` runs in the executor thread, between the node's other callbacks; a
    ``ValueError`` it raises refuses the change (its text is the reason), e.g. when the value
    is fine alone but not with the others. The helper installs one set-parameters callback
    per node (:class:`ParameterGuard`), which also refuses changes of ``use_sim_time``.

    Parameters
    ----------
    node
        The node declaring the parameter.
    name, default, description
        As for ``Node.declare_parameter``; the description goes into the ParameterDescriptor.
        An empty list default needs ``kind=list`` and ``item``.
    kind, item
        Expected Python type (``float`` accepts integers, e.g. ``p_angle: 200000``) and, for
        lists, the element type. Inferred from ``default`` when omitted.
    check
        Returns an error text (\"must be > 0\") or ``None`` when the value is fine; applied at
        start-up and to every run-time change.
    read_only
        Kept for compatibility: ``True`` is the default anyway; ``False`` needs ``on_change``.
    on_change
        Makes the parameter runtime-changeable: called with the validated value (floats
        coerced) on each accepted ``set_parameters``.

    Returns
    -------
    Any
        The validated value (floats coerced).

    Raises
    ------
    UserError
        One line naming the node, the parameter, the bad value and what was expected.
    ValueError
        ``read_only=False`` without ``on_change`` or ``read_only=True`` with it (a
        programming error).
    """
    if read_only is not None and read_only != (on_change is None):
        raise ValueError(f"declare({name!r}): a parameter is runtime-changeable exactly when "
                         "on_change is given (read_only is implied)")
    guard = guard_parameters(node)
    if kind is None:
        kind = type(default) if not isinstance(default, tuple) else list
    if kind is list and item is None and default:
        item = type(default[0])
    record_declaration(node, name, default, description, kind, item, on_change is not None)
    descriptor = ParameterDescriptor(
        description=description, read_only=on_change is None, dynamic_typing=True,
        additional_constraints="can change at run time" if on_change else
        "read-only: set at start-up")
    if kind is list and not default:
        ptype = {float: Parameter.Type.DOUBLE_ARRAY, str: Parameter.Type.STRING_ARRAY,
                 int: Parameter.Type.INTEGER_ARRAY}[item or str]
        descriptor.dynamic_typing = False
        try:
            value = node.declare_parameter(name, ptype, descriptor).value
        except ParameterException as exc:
            raise UserError(f"{node.get_name()}: parameter {name!r}: {exc}") from None
        value = [] if value is None else value
    else:
        try:
            value = node.declare_parameter(name, list(default) if isinstance(default, tuple)
                                           else default, descriptor).value
        except ParameterException as exc:
            raise UserError(f"{node.get_name()}: parameter {name!r}: {exc}") from None
    coerced, problem = _check_value(value, kind, item, check)
    if problem:
        raise UserError(f"{node.get_name()}: parameter {name!r} {problem}, got {value!r}")
    if on_change is not None:
        guard.runtime[name] = _RuntimeParameter(kind, item, check, on_change, coerced)
    return coerced


def positive(v: Any) -> str | None:
    """Check: strictly positive."""
    return None if v > 0 else "must be > 0"


def non_negative(v: Any) -> str | None:
    """Check: >= 0."""
    return None if v >= 0 else "must be >= 0"


def one_of(*choices: str) -> Callable[[Any], str | None]:
    """Check: one of the given strings."""
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


def topic_name(v: Any) -> str | None:
    """Check: a non-empty topic name."""
    return None if isinstance(v, str) and v.strip() else "must be a non-empty topic name"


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


def quiet_on_shutdown(node: Node, callback: Callable[..., Any]) -> Callable[..., Any]:
    """``callback`` for a subscription or timer, quiet when the node is being shut down.

    SIGINT/SIGTERM shut the context down at any moment, also in the middle of a callback:
    its next ``publish`` then raises ``RCLError`` ("publisher's context is invalid"), which
    the executor would log as ``[FATAL] Exception in 'subscriptions' callback``. The wrapper
    returns quietly when that happens after shutdown; an exception while the context is
    still valid is raised as before.
    """
    context = node.context

    def wrapper(*args: Any) -> Any:
        try:
            return callback(*args)
        except Exception:  # noqa: BLE001 - re-raised unless shutting down
            if context.ok():
                raise
            return None

    wrapper.__name__ = getattr(callback, "__name__", "callback")
    wrapper.__doc__ = callback.__doc__
    return wrapper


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


def priority_range(v: Any) -> str | None:
    """Check: a SCHED_FIFO priority 1-99, or 0 for normal scheduling."""
    return None if 0 <= v <= 99 else "must be 0 (normal scheduling) or a priority 1-99"


def declare_realtime_priority(node: Node) -> int:
    """Declare ``realtime_priority`` and apply it to every thread of the process.

    As ros2_control's ``thread_priority``: ``SCHED_FIFO`` at that priority for the executor
    thread *and* the DDS threads that deliver its messages (the whole control path), so the
    1 kHz loop is not queued behind a recorder or a planner on a small machine. Needs
    ``CAP_SYS_NICE`` or an ``rtprio`` limit; if refused, a warning and normal scheduling.
    The kernel's real-time throttling (``sched_rt_runtime_us``) still leaves CPU to others.

    Returns the priority in effect (0 = normal scheduling).
    """
    priority = declare(node, "realtime_priority", 0, "SCHED_FIFO priority (1-99) of all "
                       "threads of this process, as ros2_control's thread_priority; "
                       "0 = normal scheduling", kind=int, check=priority_range, read_only=True)
    if priority == 0:
        return 0
    problem = set_process_realtime_priority(priority)
    if problem:
        node.get_logger().warning(f"realtime_priority {priority} not applied ({problem}); "
                                  "running with normal scheduling")
        return 0
    node.get_logger().info(f"SCHED_FIFO priority {priority} for all threads")
    return priority


def declare_cpu_affinity(node: Node) -> list[int]:
    """Declare ``cpu_affinity`` and pin every thread of the process to those CPUs.

    As ros2_control's ``cpu_affinity``: keeping the 1 kHz loop on its own core keeps its
    caches warm between ticks. ``[]`` (default) = no pinning. A CPU that does not exist is a
    parameter error; a refused call is a warning. Returns the CPUs in effect ([] = all).
    """
    cpus = declare(node, "cpu_affinity", [], "CPUs (ids) for all threads of this process, as "
                   "ros2_control's cpu_affinity; [] = no pinning", kind=list, item=int,
                   read_only=True)
    if not cpus:
        return []
    available = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    bad = [c for c in cpus if c not in available]
    if bad:
        raise UserError(f"{node.get_name()}: parameter 'cpu_affinity': CPUs {bad} are not "
                        f"available (this process may use {available})")
    problem = set_process_affinity(cpus)
    if problem:
        node.get_logger().warning(f"cpu_affinity {cpus} not applied ({problem})")
        return []
    return list(cpus)


def set_process_affinity(cpus) -> str | None:
    """Pin every thread of this process to ``cpus`` (Linux); None on success, else why not."""
    try:
        for tid in (int(t) for t in os.listdir("/proc/self/task")):
            os.sched_setaffinity(tid, cpus)
    except (OSError, AttributeError) as exc:
        return getattr(exc, "strerror", None) or str(exc)
    return None


def set_process_realtime_priority(priority: int) -> str | None:
    """``SCHED_FIFO`` at ``priority`` for every thread of this process (Linux).

    Threads started later inherit it from their creator. Returns None on success, else why
    not (no permission, not Linux).
    """
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
        param = os.sched_param(priority)
        for tid in tids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
    except (OSError, AttributeError) as exc:
        return getattr(exc, "strerror", None) or str(exc)
    return None


# --------------------------------------------------------------------------------------------
# main wrapper
# --------------------------------------------------------------------------------------------

def make_executor(prefer_events: bool = False):
    """The executor a node spins in.

    ``rclpy.experimental.EventsExecutor`` (rclpy 7.1) is much lighter than the default
    executor (lockstep roughly 1.5-2x faster here, the real-time loop ~860 Hz instead of ~370 Hz
    on the loaded test machine), but in this environment its ``spin()`` stalls with timers (a
    1 ms timer fired once, then the process ignored SIGTERM); driven by ``spin_once`` (as
    :func:`run_node` does) it works. Nodes that set ``PREFER_EVENTS_EXECUTOR = True`` get it;
    ``AAC_ROS_EXECUTOR=single`` / ``=events`` overrides for every node.
    """
    choice = os.environ.get("AAC_ROS_EXECUTOR", "events" if prefer_events else "single")
    if choice == "events":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor()
        except Exception:  # noqa: BLE001 - older rclpy: fall back
            pass
    return SingleThreadedExecutor()


def run_node(node_cls: Callable[[], Node], args: Sequence[str] | None = None,
             prog: str | None = None) -> int:
    """Run one node until Ctrl-C / SIGTERM / ``rclpy.shutdown``; the ``main`` of every node.

    Returns the exit code: 0 on a clean stop, 2 for a :class:`UserError` (bad parameter,
    bad file; printed as one line), 1 for a ROS initialisation failure.
    """
    return run_nodes([node_cls], args, prog)


def run_nodes(node_classes: Sequence[Callable[[], Node]], args: Sequence[str] | None = None,
              prog: str | None = None) -> int:
    """Run several nodes in this process, one executor, until Ctrl-C / SIGTERM / shutdown.

    :func:`run_node` for one node; ``aac-ros compose`` for several (composition). The nodes
    are created in order; if one fails, those already created are closed and destroyed.
    The executor is the ``EventsExecutor`` if every node prefers it (see
    :func:`make_executor`). Exit codes as :func:`run_node`.
    """
    prog = prog or (getattr(node_classes[0], "NODE_NAME", None) if len(node_classes) == 1
                    else None) or "aac_ros"
    from aac_ros.paths import ensure_ament_prefix

    ensure_ament_prefix()
    quiet_python_signal_handlers()
    try:
        rclpy.init(args=list(args) if args is not None else None)
    except Exception as exc:  # noqa: BLE001 - e.g. a params file rcl cannot parse
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    nodes: list[Node] = []
    code = 0
    executor = None
    try:
        for node_cls in node_classes:
            nodes.append(node_cls())
            guard_parameters(nodes[-1])  # also for nodes that declare nothing via declare()
        freeze_startup_objects()
        executor = make_executor(all(getattr(n, "PREFER_EVENTS_EXECUTOR", False)
                                     for n in nodes))
        for node in nodes:
            executor.add_node(node)
        spin_guarded(executor, prog)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except ParameterException as exc:  # e.g. use_sim_time of a wrong type, read by rclpy itself
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:  # noqa: BLE001
        if rclpy.ok():
            raise
        # Shutting down (SIGINT/SIGTERM): rclpy 7.1 can fail to take a message that arrived
        # while the context was torn down ("Unable to convert call argument"); not an error.
        code = 0
        del exc
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if callable(close):
                try:
                    close()
                except Exception:  # noqa: BLE001 - shutting down anyway
                    pass
        if executor is not None:
            try:
                executor.shutdown()
            except Exception:  # noqa: BLE001
                pass
        for node in nodes:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        rclpy.try_shutdown()
    return code


def spin_guarded(executor, prog: str) -> None:
    """Spin until shutdown; an exception escaping a callback is logged, never ends the node.

    The nodes handle their own inputs (the controller's safe state, the planner's
    rejections); this is the net under them: a callback that raises anyway is reported at
    ERROR (its first occurrence with the exception text, then every 100th, with the count)
    and the executor goes on with the next event. Returns when the context shuts down.
    """
    from rclpy.logging import get_logger

    failures: dict[str, int] = {}
    while rclpy.ok():
        try:
            executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            return
        except Exception as exc:  # noqa: BLE001 - the net under every callback
            if not rclpy.ok():
                return  # shutting down: see run_nodes
            text = f"{type(exc).__name__}: {_one_line(exc)}"
            count = failures[text] = failures.get(text, 0) + 1
            if count == 1 or count % 100 == 0:
                get_logger(prog).error(f"a callback failed ({count}x, the node goes on): {text}")


def freeze_startup_objects() -> None:
    """Move every object alive after start-up out of the garbage collector's reach.

    A node's start-up leaves a few hundred thousand long-lived objects (numpy, scipy,
    pinocchio, numba, rclpy); each full collection would scan them all, a pause of several
    milliseconds at some random 1 kHz tick. ``gc.freeze()`` puts them in the permanent
    generation (they are never freed anyway); the collector keeps working on what the
    running node allocates.
    """
    import gc

    gc.collect()
    gc.freeze()


def quiet_python_signal_handlers() -> None:
    """Make SIGINT/SIGTERM stop a node through rclpy only; call before ``rclpy.init``.

    rclpy's signal handler shuts the context down (the executor then returns) and afterwards
    calls the previous *Python* handler. Python's default SIGINT handler raises
    ``KeyboardInterrupt`` at whatever bytecode is running: inside a callback, half-way through
    writing a record (the recorder once left a torn MCAP Message record in its last chunk
    that way), or in a ``__del__``. A no-op Python handler lets the running callback finish.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _ignore_signal)


def _ignore_signal(signum, frame) -> None:  # noqa: ARG001 - rclpy has already shut down
    """Signal handler chained after rclpy's: nothing left to do."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:400] or type(exc).__name__
