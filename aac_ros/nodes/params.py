"""Node parameters: one declaration each, checked at start-up and at run time.

* :func:`declare` — declare a parameter with a description, check its type and value, and turn
  a bad value (e.g. from a ``--params-file``) into a :class:`~aac_ros.errors.UserError`; the
  declaration is recorded on the node (``aac_declared``: docs/parameters.md is generated from
  it). Parameters are read-only unless declared with ``on_change`` (then a run-time set is
  checked the same way and applied); ``use_sim_time`` cannot change on a running node
  (:class:`ParameterGuard`).
* Value checks (:func:`positive`, :func:`non_negative`, :func:`one_of`, :func:`topic_name`,
  :func:`priority_range`).
* ``realtime_priority`` and ``cpu_affinity``, as ros2_control's ``thread_priority`` and
  ``cpu_affinity``.
"""
from __future__ import annotations

import math
import os
import time
from typing import Any, Callable, Sequence

from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from aac_ros.errors import UserError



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


def between(lo: float, hi: float, unit: str = "") -> Callable[[Any], str | None]:
    """Check: ``lo <= v <= hi`` (a time or rate beyond ``hi`` would overflow a ROS duration,
    or make a timer fire without pause)."""
    text = f"must be in [{lo:g}, {hi:g}]{' ' + unit if unit else ''}"
    return lambda v: None if lo <= v <= hi else text


def one_of(*choices: str) -> Callable[[Any], str | None]:
    """Check: one of the given strings."""
    return lambda v: None if v in choices else f"must be one of {', '.join(choices)}"


def topic_name(v: Any) -> str | None:
    """Check: a non-empty topic name."""
    return None if isinstance(v, str) and v.strip() else "must be a non-empty topic name"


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
