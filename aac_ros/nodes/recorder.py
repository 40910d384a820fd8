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

How it works: at start-up the recorder subscribes to every selected topic of the stack
(:data:`CONTRACT_TOPICS`, with the stack's types and QoS), as ``ros2 bag record --topics``
does, so a message published once as soon as its publisher has matched the recorder is
recorded. A timer (steady clock, so it also runs before ``/clock`` arrives) polls the ROS
graph (``get_topic_names_and_types``); each newly seen selected topic with at least one
publisher gets a subscription too. Subscriptions are *raw* (``raw=True``: the callback
receives the CDR bytes, which are recorded unchanged). The QoS of a topic found by the poll
adapts to its publishers, as rosbag2 does: reliable only if all publishers are reliable,
transient-local only if all are (so a late recorder still gets latched messages such as
``/aac/policy``). When a publisher appears later that the subscription cannot connect to (a
volatile publisher after a latched one, a best-effort one after reliable ones), the
subscription is re-created with the weaker QoS and a warning says so; the old one is kept
until the new one has matched, and a message both deliver is written once. A topic enters
the bag with its first publisher or message; the publishers' QoS profiles are stored as its
``offered_qos_profiles``.

Losses: per topic, the gaps of exactly periodic stamps (the rmw's message-lost events only
with :data:`RMW_EVENTS`, off) (:class:`PeriodGaps`: lockstep ``/joint_states`` and ``/clock``), on
``/diagnostics`` (``lost <topic>``, level WARN when any) and in ``metadata.yaml``
``custom_data`` (:data:`LOST_KEY`, :data:`LOST_TOTAL_KEY`).

Log time = receive time read from the node clock, ``self.get_clock().now()``: system time by
default, sim time (``/clock``) when ``use_sim_time`` is true (messages received before the
first ``/clock`` then get log time 0). Publish time = ``header.stamp`` for stamped types,
else the log time.

SIGINT/SIGTERM: rclpy's signal handlers shut the context down, the executor returns (the
callback being run finishes first: no ``KeyboardInterrupt`` half-way through a record) and
:meth:`Recorder.close` (from ``run_node``) closes the bag (last chunk, MCAP summary, final
``metadata.yaml``). Per-topic counts are published on ``/diagnostics`` every
``diagnostics_period`` seconds.
"""
from __future__ import annotations

import datetime
import json
import re
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import ParameterDescriptor

from aac_ros import topics
from aac_ros.bag import schema
from aac_ros.bag.writer import LOST_KEY, LOST_TOTAL_KEY, BagWriter, header_stamp_ns
from aac_ros.errors import UserError
from aac_ros.nodes.common import DIAG_QOS, PROGRESS_QOS, qos_profile
from aac_ros.nodes.params import declare_realtime_priority
from aac_ros.nodes.runtime import quiet_on_shutdown, run_node
from aac_ros.paths import config_path

#: Subscription event callbacks (message lost, incompatible QoS). Off: with the
#: EventsExecutor they kept a flooded recorder from stopping on SIGINT/SIGTERM, and Fast DDS
#: reports no lost messages here anyway; losses are counted from stamp gaps.
RMW_EVENTS = False

NODE_NAME = "recorder"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"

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
    "poll_period": (0.5, "period in s (steady clock) of the graph poll for new topics, in "
                         "[0.001, 3600]"),
    "diagnostics_period": (1.0, "period in s (steady clock) of the counts on /diagnostics; "
                                "0 = off, else in [0.001, 3600]"),
    "diagnostics_topic": (topics.DIAGNOSTICS, "topic of the recorder's DiagnosticArray"),
}


def declare_parameters(node: Node, table: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare ``table``'s parameters (default, description) and return their values.

    String arrays (default ``[""]``) are declared typed without a default, so not setting
    them means "empty"; numbers accept int or float (dynamic typing, converted here). A
    value of the wrong type raises :class:`UserError` naming the parameter.
    """
    from rclpy.exceptions import ParameterException

    from aac_ros.nodes.params import record_declaration

    values: dict[str, Any] = {}
    for name, (default, text) in table.items():
        kind = list if isinstance(default, list) else type(default)
        record_declaration(node, name, [] if isinstance(default, list) else default, text,
                           kind, str if isinstance(default, list) else None, False)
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


#: The topics of the stack (:data:`aac_ros.topics.RECORDED`): message type and the QoS the
#: stack's publishers offer. The recorder subscribes to the selected
#: ones at start-up, as ``ros2 bag record --topics`` does, so that a message published once
#: right after its publisher has matched the recorder (``send_goal``) is not missed.
CONTRACT_TOPICS: dict[str, tuple[str, QoSProfile]] = {
    name: (topics.BY_NAME[name].type, qos_profile(topics.BY_NAME[name].qos))
    for name in topics.RECORDED}
#: The lockstep topics whose written stamps make the recorder's progress
#: (:data:`~aac_ros.topics.RECORDER_PROGRESS`): the newest stamp written on each,
#: the smaller of the two, is published every :data:`PROGRESS_EVERY` messages and on a timer.
LOCKSTEP_TOPICS = (topics.CLOCK, topics.JOINT_STATES)
PROGRESS_EVERY = 16
PROGRESS_PERIOD_S = 0.02
#: Longest time (s) an old subscription is kept next to its QoS-adapted replacement.
SWAP_MAX_S = 5.0


def adapt_qos(endpoints: Sequence[Any], depth: int) -> QoSProfile:
    """The subscription QoS that connects to all publishers (rosbag2's rule).

    Parameters
    ----------
    endpoints : sequence of rclpy.topic_endpoint_info.TopicEndpointInfo
        The topic's publishers (``qos_profile`` is read).
    depth : int
        History depth of the subscription.

    Returns
    -------
    QoSProfile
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


def compatible(offered: QoSProfile, requested: QoSProfile) -> bool:
    """Whether a publisher offering ``offered`` connects to a subscription ``requested``.

    Only reliability and durability are compared (the stack sets no deadline or liveliness):
    a reliable subscription needs a reliable publisher, a transient-local one a
    transient-local publisher.
    """
    if (requested.reliability == ReliabilityPolicy.RELIABLE
            and offered.reliability != ReliabilityPolicy.RELIABLE):
        return False
    return not (requested.durability == DurabilityPolicy.TRANSIENT_LOCAL
                and offered.durability != DurabilityPolicy.TRANSIENT_LOCAL)


def _weaker(a: QoSProfile, b: QoSProfile) -> QoSProfile:
    """Per policy the less demanding of two subscription profiles (depth of ``a``)."""
    reliable = (a.reliability == ReliabilityPolicy.RELIABLE
                and b.reliability == ReliabilityPolicy.RELIABLE)
    latched = (a.durability == DurabilityPolicy.TRANSIENT_LOCAL
               and b.durability == DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=a.depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _qos_text(profile: QoSProfile) -> str:
    return f"{profile.reliability.name.lower()}/{profile.durability.name.lower()}"


def _ignore_event(_info: Any) -> None:
    """Incompatible-QoS events: the graph poll adapts the subscription (and says so)."""


class PeriodGaps:
    """Counts messages missing from a stream whose stamps advance by exactly one period.

    Lockstep ``/joint_states`` and ``/clock`` advance by exactly ``dt`` per message, so a
    stamp step of ``k`` periods means ``k - 1`` messages were not received. The period is
    learnt: three equal consecutive steps arm the counter; a step that is not a whole number
    of periods disarms it (a real-time stream, whose wall-clock stamps jitter, never arms it:
    there a gap cannot be told from a late message). Repeated stamps (a re-published state)
    are ignored; a stamp going back (a restarted simulator) starts over.
    """

    ARM_STEPS = 3

    def __init__(self) -> None:
        self.lost = 0
        self.armed_once = False
        self._last = -1
        self._period = 0
        self._candidate = 0
        self._run = 0

    def add(self, stamp_ns: int) -> None:
        """Account for one received stamp (ns)."""
        step = stamp_ns - self._last
        if self._last < 0 or step < 0:
            self._last, self._period, self._candidate, self._run = stamp_ns, 0, 0, 0
            return
        if step == 0:
            return
        self._last = stamp_ns
        period = self._period
        if period:
            if step == period:
                return
            if step % period == 0:
                self.lost += step // period - 1
                return
            self._period = 0
        if step == self._candidate:
            self._run += 1
            if self._run >= self.ARM_STEPS:
                self._period, self.armed_once = step, True
        else:
            self._candidate, self._run = step, 1


class _Topic:
    """Recording state of one topic: its subscription(s), bag registration, losses."""

    def __init__(self, name: str, type_name: str, msg_class: type, qos: QoSProfile,
                 stamped: bool, header_first: bool) -> None:
        self.name = name
        self.type_name = type_name
        self.msg_class = msg_class
        self.qos = qos
        self.stamped = stamped            # a leading header.stamp / Time: gaps are counted
        self.header_first = header_first  # publish time = that stamp
        self.sub: Any = None
        self.sub_slot = 0                 # 0/1: which side of a swap ``sub`` is
        self.old_sub: Any = None          # replaced subscription, kept until the new matches
        self.swap_started = 0.0
        self.dedupe: dict[int, Counter] | None = None
        self.registered = False
        self.rmw_lost = 0
        self.gaps = PeriodGaps()
        self.foreign_types: set[str] = set()
        self.paces = False                    # its written stamps make the progress
        self.newest = -1                      # newest stamp written (ns), -1 = none yet

    @property
    def lost(self) -> int:
        """Messages known to be missing: rmw message-lost events + stamp-period gaps."""
        return self.rmw_lost + self.gaps.lost

    def duplicate(self, data: bytes, slot: int) -> bool:
        """During a subscription swap both subscriptions may receive a message: keep it once.

        Each subscription's messages form a multiset; a message the *other* subscription
        already delivered is dropped (one for one), else it is written and remembered.
        """
        seen = self.dedupe
        if seen is None:
            return False
        other = seen[1 - slot]
        if other[data] > 0:
            other[data] -= 1
            return True
        seen[slot][data] += 1
        return False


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
        self._swap_min_s = max(1.0, 2 * float(p["poll_period"]))
        self._recording: dict[str, _Topic] = {}
        self.fault: UserError | None = None  # why recording stopped early (full disk, ...)
        self._skipped: set[str] = set()
        self._clock = self.get_clock()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        from diagnostic_msgs.msg import DiagnosticArray

        self._diag_pub = self.create_publisher(DiagnosticArray, p["diagnostics_topic"], DIAG_QOS)
        # timers and callbacks quiet when SIGINT/SIGTERM shut the context down mid-callback
        self._poll_timer = self.create_timer(p["poll_period"],
                                             quiet_on_shutdown(self, self.poll_graph),
                                             clock=self._steady)
        self._diag_timer = (self.create_timer(p["diagnostics_period"],
                                              quiet_on_shutdown(self, self.publish_diagnostics),
                                              clock=self._steady)
                            if p["diagnostics_period"] > 0 else None)
        # names as remapped for this node (e.g. a namespaced stack: /arm2/joint_states)
        self._contract_qos = {self.resolve_topic_name(t): qos
                              for t, (_, qos) in CONTRACT_TOPICS.items()}
        self._lockstep_names = {self.resolve_topic_name(t) for t in LOCKSTEP_TOPICS}
        self._progress_name = self.resolve_topic_name(topics.RECORDER_PROGRESS)
        self.get_logger().info(f"recording to {self.writer.path}")
        try:
            for contract_name, (type_name, offered) in CONTRACT_TOPICS.items():
                topic = self.resolve_topic_name(contract_name)
                if self.selected(topic):
                    self._subscribe(topic, type_name, QoSProfile(
                        history=HistoryPolicy.KEEP_LAST, depth=self._depth,
                        reliability=offered.reliability, durability=offered.durability))
            self._pacing = [r for r in self._recording.values() if r.paces]
            self._progress_pub = self._progress_timer = None
            self._progress_sent = -1
            self._progress_msgs = 0
            if self._pacing:
                from rosgraph_msgs.msg import Clock as ClockMsg

                from aac_ros.cdr import ClockEncoder

                self._progress_enc = ClockEncoder()
                self._progress_pub = self.create_publisher(ClockMsg, topics.RECORDER_PROGRESS,
                                                           PROGRESS_QOS)
                self._progress_timer = self.create_timer(
                    PROGRESS_PERIOD_S, quiet_on_shutdown(self, self.publish_progress),
                    clock=self._steady)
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
        if not 1e-3 <= float(p["poll_period"]) <= 3600:
            raise UserError("parameter poll_period must be in [0.001, 3600] s, "
                            f"got {p['poll_period']}")
        if not (float(p["diagnostics_period"]) == 0
                or 1e-3 <= float(p["diagnostics_period"]) <= 3600):
            raise UserError("parameter diagnostics_period must be 0 (off) or in [0.001, 3600] "
                            f"s, got {p['diagnostics_period']}")

    # -- selection --------------------------------------------------------------------------
    def selected(self, topic: str) -> bool:
        """Whether a topic is to be recorded (include/exclude patterns, hidden topics)."""
        if not self._include_hidden and any(part.startswith("_") for part in topic.split("/")):
            return False
        if topic == self._progress_name:  # its own handshake with sim_arm
            return False
        if self._include and not any(r.fullmatch(topic) for r in self._include):
            return False
        return not any(r.fullmatch(topic) for r in self._exclude)

    def poll_graph(self) -> None:
        """Subscribe to new selected topics that have publishers; adapt the QoS of recorded
        topics to newly seen publishers; finish subscription swaps."""
        for rec in list(self._recording.values()):
            self._check_topic(rec)
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recording or topic in self._skipped or not self.selected(topic):
                continue
            if self.resolve_topic_name(topic) != topic:  # remapped away (another stack's)
                self._skipped.add(topic)
                continue
            endpoints = self.get_publishers_info_by_topic(topic)
            if not endpoints or not types:
                continue
            type_name = endpoints[0].topic_type or types[0]
            endpoints = [e for e in endpoints if e.topic_type == type_name]
            rec = self._subscribe(topic, type_name, adapt_qos(endpoints, self._depth))
            if rec is not None:
                self._register(rec, endpoints)

    def _publishers_of(self, rec: _Topic) -> list[Any]:
        """The topic's publishers of the recorded type (warns once per other type)."""
        out = []
        for e in self.get_publishers_info_by_topic(rec.name):
            try:
                same = schema.normalize_type(e.topic_type) == rec.type_name
            except UserError:
                same = False
            if same:
                out.append(e)
            elif e.topic_type not in rec.foreign_types:
                rec.foreign_types.add(e.topic_type)
                self.get_logger().warning(
                    f"{rec.name}: a publisher of type {e.topic_type} is not recorded "
                    f"(the topic is recorded as {rec.type_name})")
        return out

    def _check_topic(self, rec: _Topic) -> None:
        endpoints = self._publishers_of(rec)
        if endpoints and not rec.registered:
            self._register(rec, endpoints)
        if rec.old_sub is not None:
            waited = (self._steady.now().nanoseconds * 1e-9) - rec.swap_started
            matched = rec.sub.get_publisher_count() >= len(endpoints)
            if (matched and waited >= self._swap_min_s) or waited >= SWAP_MAX_S:
                self.destroy_subscription(rec.old_sub)
                rec.old_sub, rec.dedupe = None, None
            return
        bad = [e for e in endpoints if not compatible(e.qos_profile, rec.qos)]
        if not bad:
            return
        new_qos = _weaker(rec.qos, adapt_qos(endpoints, self._depth))
        who = ", ".join(sorted({f"{e.node_namespace.rstrip('/')}/{e.node_name}" for e in bad}))
        self.get_logger().warning(
            f"{rec.name}: publisher(s) {who} offer QoS incompatible with the recording "
            f"subscription ({_qos_text(rec.qos)}): re-subscribing with {_qos_text(new_qos)}")
        rec.old_sub, rec.qos = rec.sub, new_qos
        rec.dedupe = {0: Counter(), 1: Counter()}
        rec.swap_started = self._steady.now().nanoseconds * 1e-9
        rec.sub_slot = 1 - rec.sub_slot
        rec.sub = self._create_subscription(rec, rec.sub_slot)

    def _subscribe(self, topic: str, type_name: str, qos: QoSProfile) -> _Topic | None:
        try:
            full = schema.normalize_type(type_name)
            msg_class = schema.message_class(full)
            header_first = schema.starts_with_header(full)
        except UserError as exc:
            self._skipped.add(topic)
            self.get_logger().warning(f"not recording {topic}: {exc}")
            return None
        rec = _Topic(topic, full, msg_class, qos, header_first or full == CLOCK_TYPE,
                     header_first)
        rec.paces = topic in self._lockstep_names
        rec.sub = self._create_subscription(rec, 0)
        self._recording[topic] = rec
        self.get_logger().info(f"recording {topic} [{full}] ({_qos_text(qos)})")
        return rec

    def _create_subscription(self, rec: _Topic, slot: int) -> Any:
        write, now, register = self.writer.write, self._clock.now, self._register

        def on_message(data: bytes) -> None:
            if rec.dedupe is not None and rec.duplicate(data, slot):
                return
            if not rec.registered:
                register(rec, None)
            t = now().nanoseconds
            stamp = header_stamp_ns(data) if rec.stamped else None
            if stamp is not None:
                rec.gaps.add(stamp)
            try:
                write(rec.name, data, t, stamp if stamp is not None and rec.header_first else t)
            except UserError as exc:  # e.g. a full disk: the bag is closed, stop recording
                self._stop_on_fault(exc)
                return
            if rec.paces and stamp is not None:
                rec.newest = stamp
                self._progress_msgs += 1
                if self._progress_msgs % PROGRESS_EVERY == 0:
                    self.publish_progress()

        def on_lost(info: Any) -> None:
            rec.rmw_lost += int(info.total_count_change)

        return self.create_subscription(
            rec.msg_class, rec.name, quiet_on_shutdown(self, on_message), rec.qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(message_lost=on_lost,
                                                       incompatible_qos=_ignore_event)
            if RMW_EVENTS else None)

    def _stop_on_fault(self, exc: UserError) -> None:
        """The bag cannot be written any more: remember why and shut the node down (the
        writer has already ended the bag at its last complete chunk)."""
        if self.fault is None:
            self.fault = exc
            self.context.try_shutdown()

    def _register(self, rec: _Topic, endpoints: Sequence[Any] | None) -> None:
        """Add the topic to the bag, with the offered QoS of its publishers."""
        if rec.registered:
            return
        if endpoints is None:
            endpoints = self._publishers_of(rec)
        if endpoints:
            offered: list[Any] = [e.qos_profile for e in endpoints]
        elif rec.name in self._contract_qos:
            offered = [self._contract_qos[rec.name]]
        else:
            offered = [rec.qos]
        self.writer.add_topic(rec.name, rec.type_name, offered)
        rec.registered = True

    def publish_progress(self) -> None:
        """Publish the stamp up to which the lockstep topics are written (when it changed)."""
        if self._progress_pub is None or self.fault is not None:
            return
        newest = [r.newest for r in self._pacing if r.newest >= 0]
        if not newest:
            return
        t_ns = min(newest)
        if t_ns != self._progress_sent:
            self._progress_sent = t_ns
            self._progress_pub.publish(self._progress_enc.payload(t_ns))

    # -- diagnostics ------------------------------------------------------------------------
    def losses(self) -> dict[str, int]:
        """Messages known to be missing per recorded topic (see :class:`_Topic.lost`)."""
        return {t: rec.lost for t, rec in sorted(self._recording.items()) if rec.registered}

    def _store_losses(self) -> dict[str, int]:
        """Put the losses into the bag's ``custom_data`` (written with the next metadata)."""
        lost = self.losses()
        self.writer.custom_data[LOST_KEY] = json.dumps(lost, sort_keys=True)
        self.writer.custom_data[LOST_TOTAL_KEY] = str(sum(lost.values()))
        return lost

    def publish_diagnostics(self) -> None:
        """Per-topic message counts and losses as one DiagnosticStatus (WARN if any loss)."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        stats = self.writer.stats
        lost = self._store_losses()
        total = sum(lost.values())
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if total else DiagnosticStatus.OK,
            name=topics.DIAG_RECORDER_BAG, hardware_id=str(self.writer.path),
            message=f"recording {len(self._recording)} topics, "
                    f"{stats.message_count} messages, {total} lost")
        status.values = [KeyValue(key="bag_path", value=str(self.writer.path)),
                         KeyValue(key="messages", value=str(stats.message_count)),
                         KeyValue(key="lost", value=str(total)),
                         KeyValue(key="chunks_flushed", value=str(self.writer.chunks_flushed)),
                         KeyValue(key="bytes_flushed", value=str(self.writer.bytes_written))]
        status.values += [KeyValue(key=f"count {t}", value=str(n))
                          for t, n in sorted(stats.per_topic.items())]
        status.values += [KeyValue(key=f"lost {t}", value=str(n)) for t, n in lost.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._clock.now().to_msg()
        self._diag_pub.publish(msg)

    def close(self) -> None:
        """Finish the bag, with the losses in its metadata (idempotent)."""
        if not self.writer.closed:
            lost = self._store_losses()
            self.writer.close()
            if self.context.ok():  # after SIGINT the context (and /rosout) is gone
                self.get_logger().info(
                    f"bag {self.writer.path} closed: {self.writer.stats.message_count} "
                    f"messages, {sum(lost.values())} known lost")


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
    """Run the recorder until SIGINT/SIGTERM, then close the bag; returns the exit code
    (2 with one line on stderr when the bag could not be written, e.g. a full disk)."""
    bound_heap_growth()
    made: list[Recorder] = []

    def make() -> Recorder:
        made.append(Recorder())
        return made[-1]

    code = run_node(make, default_params_args(args, "recorder.yaml"), prog=NODE_NAME)
    if made and made[0].fault is not None:
        print(f"{NODE_NAME}: error: {made[0].fault}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
