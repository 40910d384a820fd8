"""Recorder node: every topic (or a selection) into a rosbag2-compatible MCAP bag.

Run with ``aac-ros run recorder --ros-args -p bag_path:=DIR`` (or ``ros2 run aac_ros
recorder``). Parameters (defaults in ``config/recorder.yaml``):

``bag_path`` (string)
    Output bag directory; ``""`` makes ``aac_ros_<YYYY_MM_DD-HH_MM_SS>`` in the working
    directory (the name is the only use of the wall-clock date). Must not exist or be empty.
``topics`` / ``exclude`` (string arrays)
    Topic names or regular expressions (full match). Empty ``topics`` = all topics.
``chunk_size`` (int, bytes), ``compression`` (none|zstd|lz4), ``fsync`` (bool)
    See :class:`aac_ros.bag.BagWriter`; a ``kill -9`` loses at most one chunk.
``queue_depth`` (int), ``poll_period`` (s), ``diagnostics_period`` (s), ``include_hidden``.

How it works: a timer (steady clock, so it also runs before ``/clock`` arrives) polls the
ROS graph (``get_topic_names_and_types``); each newly seen selected topic with at least one
publisher gets a *raw* subscription (``raw=True``: the callback receives the CDR bytes, which
are recorded unchanged). Its QoS adapts to the publishers, as rosbag2 does: reliable only if
all publishers are reliable, transient-local only if all are (so a late recorder still gets
latched messages such as ``/aac/policy``). The publishers' QoS profiles are stored as the
topic's ``offered_qos_profiles``.

Log time = receive time read from the node clock, ``self.get_clock().now()``: system time by
default, sim time (``/clock``) when ``use_sim_time`` is true (messages received before the
first ``/clock`` then get log time 0). Publish time = ``header.stamp`` for stamped types,
else the log time.

SIGINT/SIGTERM: rclpy's signal handlers shut the context down, the executor returns (the
callback being run finishes first: no ``KeyboardInterrupt`` half-way through a record) and
:meth:`Recorder.close` (from ``run_node``) closes the bag (last chunk, MCAP summary, final ``metadata.yaml``). Per-topic counts
are published on ``/diagnostics`` every ``diagnostics_period`` seconds.
"""
from __future__ import annotations

import datetime
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import ParameterDescriptor

from aac_ros.bag import schema
from aac_ros.bag.writer import BagWriter
from aac_ros.errors import UserError
from aac_ros.nodes.common import declare_realtime_priority, run_node
from aac_ros.paths import config_path

NODE_NAME = "recorder"

# name -> (default, description)
PARAMETERS: dict[str, tuple[Any, str]] = {
    "bag_path": ("", "output bag directory (created; must not exist or be empty); "
                     "'' = aac_ros_<date-time> in the working directory"),
    "topics": ([""], "topics to record: names or regular expressions (full match); "
                     "empty = all"),
    "exclude": ([""], "topics not to record: names or regular expressions (full match)"),
    "include_hidden": (False, "also record hidden topics (a name part starting with '_')"),
    "chunk_size": (1 << 20, "MCAP chunk size in bytes; a killed recorder loses at most one "
                            "chunk"),
    "compression": ("none", "MCAP chunk compression: none, zstd or lz4"),
    "fsync": (False, "fsync the bag file after every chunk (survives an OS crash)"),
    "queue_depth": (1000, "history depth of each recording subscription"),
    "poll_period": (0.5, "period in s (steady clock) of the graph poll for new topics"),
    "diagnostics_period": (1.0, "period in s (steady clock) of the counts on /diagnostics; "
                                "0 = off"),
    "diagnostics_topic": ("/diagnostics", "topic of the recorder's DiagnosticArray"),
}


def declare_parameters(node: Node, table: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare ``table``'s parameters (default, description) and return their values.

    String arrays (default ``[""]``) are declared typed without a default, so not setting
    them means "empty"; numbers accept int or float (dynamic typing, converted here). A
    value of the wrong type raises :class:`UserError` naming the parameter.
    """
    from rclpy.exceptions import ParameterException

    values: dict[str, Any] = {}
    for name, (default, text) in table.items():
        try:
            if isinstance(default, list):
                param = node.declare_parameter(
                    name, Parameter.Type.STRING_ARRAY, ParameterDescriptor(description=text))
                values[name] = [v for v in (param.value or []) if v]
            elif isinstance(default, (int, float)) and not isinstance(default, bool):
                value = node.declare_parameter(name, default, ParameterDescriptor(
                    description=text, dynamic_typing=True)).value
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise UserError(f"parameter {name} must be a number, got {value!r}")
                values[name] = type(default)(value)
            else:
                values[name] = node.declare_parameter(
                    name, default, ParameterDescriptor(description=text)).value
        except (ParameterException, TypeError) as exc:
            raise UserError(f"parameter {name}: {exc}") from exc
    return values


def _compile(patterns: Sequence[str], what: str) -> list[re.Pattern[str]]:
    out = []
    for pattern in patterns:
        try:
            out.append(re.compile(pattern))
        except re.error as exc:
            raise UserError(f"parameter {what}: bad regular expression {pattern!r} ({exc})")
    return out


def adapt_qos(endpoints: Sequence[Any], depth: int) -> QoSProfile:
    """The subscription QoS that connects to all publishers (rosbag2's rule).

    Reliable iff every publisher is reliable; transient-local iff every publisher is
    transient-local; keep-last ``depth``.
    """
    profiles = [e.qos_profile for e in endpoints]
    reliable = bool(profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    latched = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class Recorder(Node):
    """Records the selected topics into a bag; see the module docstring."""

    NODE_NAME = NODE_NAME
    PREFER_EVENTS_EXECUTOR = True  # about half the CPU per message of the default executor

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = declare_parameters(self, PARAMETERS)
        self._validate(p)
        # e.g. below a SCHED_FIFO control loop, so that the recorder still keeps up with it
        self.realtime_priority = declare_realtime_priority(self)
        path = p["bag_path"] or datetime.datetime.now().strftime("aac_ros_%Y_%m_%d-%H_%M_%S")
        self.writer = BagWriter(Path(path), chunk_size=p["chunk_size"],
                                compression=p["compression"], fsync=p["fsync"],
                                custom_data={"recorder": "aac_ros"})
        self._include = _compile(p["topics"], "topics")
        self._exclude = _compile(p["exclude"], "exclude")
        self._include_hidden = bool(p["include_hidden"])
        self._depth = int(p["queue_depth"])
        self._recording: dict[str, Any] = {}
        self._skipped: set[str] = set()
        self._clock = self.get_clock()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        from diagnostic_msgs.msg import DiagnosticArray

        self._diag_pub = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], 10)
        self._poll_timer = self.create_timer(p["poll_period"], self.poll_graph, clock=steady)
        self._diag_timer = (self.create_timer(p["diagnostics_period"], self.publish_diagnostics,
                                              clock=steady)
                            if p["diagnostics_period"] > 0 else None)
        self.get_logger().info(f"recording to {self.writer.path}")
        try:
            self.poll_graph()
        except BaseException:
            self.writer.close()
            raise

    @staticmethod
    def _validate(p: dict[str, Any]) -> None:
        if int(p["chunk_size"]) <= 0:
            raise UserError(f"parameter chunk_size must be > 0, got {p['chunk_size']}")
        if p["compression"] not in ("none", "zstd", "lz4"):
            raise UserError(f"parameter compression must be none, zstd or lz4, "
                            f"got {p['compression']!r}")
        if int(p["queue_depth"]) <= 0:
            raise UserError(f"parameter queue_depth must be > 0, got {p['queue_depth']}")
        if not float(p["poll_period"]) > 0:
            raise UserError(f"parameter poll_period must be > 0 s, got {p['poll_period']}")
        if float(p["diagnostics_period"]) < 0:
            raise UserError("parameter diagnostics_period must be >= 0 s, "
                            f"got {p['diagnostics_period']}")

    # -- selection --------------------------------------------------------------------------
    def selected(self, topic: str) -> bool:
        """Whether a topic is to be recorded (include/exclude patterns, hidden topics)."""
        if not self._include_hidden and any(part.startswith("_") for part in topic.split("/")):
            return False
        if self._include and not any(r.fullmatch(topic) for r in self._include):
            return False
        return not any(r.fullmatch(topic) for r in self._exclude)

    def poll_graph(self) -> None:
        """Subscribe to selected topics that have publishers and no subscription yet."""
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recording or topic in self._skipped or not self.selected(topic):
                continue
            endpoints = self.get_publishers_info_by_topic(topic)
            if not endpoints or not types:
                continue
            self._subscribe(topic, types[0], endpoints)

    def _subscribe(self, topic: str, type_name: str, endpoints: Sequence[Any]) -> None:
        try:
            msg_class = schema.message_class(type_name)
            self.writer.add_topic(topic, type_name, [e.qos_profile for e in endpoints])
        except UserError as exc:
            self._skipped.add(topic)
            self.get_logger().warning(f"not recording {topic}: {exc}")
            return
        write, now = self.writer.write, self._clock.now

        def on_message(data: bytes, _topic: str = topic) -> None:
            write(_topic, data, now().nanoseconds)

        self._recording[topic] = self.create_subscription(
            msg_class, topic, on_message, adapt_qos(endpoints, self._depth), raw=True)
        self.get_logger().info(f"recording {topic} [{type_name}]")

    # -- diagnostics ------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        """Per-topic message counts as one DiagnosticStatus on the diagnostics topic."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        stats = self.writer.stats
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK, name=f"{self.get_name()}: bag",
            hardware_id=str(self.writer.path),
            message=f"recording {len(self._recording)} topics, "
                    f"{stats.message_count} messages")
        status.values = [KeyValue(key="bag_path", value=str(self.writer.path)),
                         KeyValue(key="messages", value=str(stats.message_count)),
                         KeyValue(key="chunks_flushed", value=str(self.writer.chunks_flushed)),
                         KeyValue(key="bytes_flushed", value=str(self.writer.bytes_written))]
        status.values += [KeyValue(key=f"count {t}", value=str(n))
                          for t, n in sorted(stats.per_topic.items())]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._clock.now().to_msg()
        self._diag_pub.publish(msg)

    def close(self) -> None:
        """Finish the bag (idempotent)."""
        if not self.writer.closed:
            self.writer.close()
            if self.context.ok():  # after SIGINT the context (and /rosout) is gone
                self.get_logger().info(
                    f"bag {self.writer.path} closed: {self.writer.stats.message_count} messages")


def default_params_args(args: Sequence[str] | None, config_name: str) -> list[str]:
    """argv with ``config/<config_name>`` as the first params file (user args override it)."""
    argv = list(sys.argv if args is None else args)
    try:
        params = config_path(config_name)
    except FileNotFoundError:
        return argv
    if not params.is_file():
        return argv
    extra = ["--ros-args", "--params-file", str(params)]
    return argv[:1] + extra + argv[1:] if argv else extra


def bound_heap_growth(threshold: int = 128 * 1024) -> bool:
    """Ask glibc to serve allocations ≥ ``threshold`` bytes by ``mmap`` and to trim eagerly.

    The recorder handles large short-lived buffers (1.7 MB policy messages, 1 MB chunks).
    glibc's default *dynamic* mmap threshold rises to the largest buffer freed, after which
    such buffers come from the heap, which fragments: the recorder's RSS crept up by 9.5 % in
    a 10-minute soak, and by 2.2 MB in 80 s of a 5 policies/s stress, against no trend with a
    fixed threshold (``mallopt(M_MMAP_THRESHOLD)`` also switches the dynamic rule off).
    Returns False where there is no glibc ``mallopt`` (nothing changed).
    """
    import ctypes

    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(m_mmap_threshold, threshold)) and bool(
        mallopt(m_trim_threshold, threshold))


def main(args: Sequence[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM, then close the bag; returns the exit code."""
    bound_heap_growth()
    return run_node(Recorder, default_params_args(args, "recorder.yaml"))


if __name__ == "__main__":
    sys.exit(main())
