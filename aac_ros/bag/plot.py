"""``aac-ros bag plot BAG [--out DIR] [--urdf FILE] [--namespace NS]``: pictures and numbers of
a recorded run.

Reads the bag with :mod:`aac_ros.bag.reader` (messages decoded with rclpy's deserialiser) and
writes into ``DIR`` (default ``<BAG>_plots``):

``joints.png``
    Per joint: the measured angle (``/joint_states`` position, rad) against the planned mean
    trajectory of every plan (``/aac/plan``, a wide light line from its start; dotted where a
    pre-emption cut it off) and the goals' target angles (crosses at their target times).
``torques.png``
    Per joint: the applied torque (``/joint_states`` effort; the controller's command on
    ``/effort_controller/commands`` thin, when both are recorded) against the URDF effort
    limits (red dashed).
``hand_path.png``
    The hand (forward kinematics of the recorded joint states with the model) in three
    projections of the root frame, the planned hand path (forward kinematics of the plans'
    points; dotted where cut off) and the hand targets.
``per_goal.png``
    Per goal: end error (joint, mrad; hand, mm) and torque energy.
``summary.json``, ``per_goal.csv``
    The numbers (below). ``index.html`` shows it all.

The model: ``--urdf FILE``, else the URDF recorded on ``/robot_description``
(``std_msgs/String``, the last one) if the bag has one, else the package's human arm. A stack
run under a namespace (``/arm2/joint_states``, ...; ``/diagnostics`` is shared) is found by
itself when it is the only one in the bag, else chosen with ``--namespace``.

Per-goal segments: each plan on ``/aac/plan`` (its ``header.frame_id`` is the goal id, its
stamp the start) covers ``[start, start + last point time]`` (target times plus the task
window), cut where the next plan pre-empts it: the controller switches to a new policy when
it arrives, not at its start (it holds the posture until then), so the cut is the log time of
the next goal's acceptance on ``/diagnostics`` (:func:`takeover_ns`); a plan pre-empted before
its start gets an empty segment. In a segment:

* ``end_error_mrad`` = max over joints of ``|θ(t_end) − ξ|`` at the last joint state of the
  segment, ``ξ`` = the goal's last target (``/aac/goal``; a hand goal's: the plan's last point);
* ``hand_end_error_mm`` = ``|hand(θ(t_end)) − target|``, target = the hand goal's point (the
  recorded ``/aac/goal_point``, checked against the acknowledgement's ``hand_target``) or the
  forward kinematics of ``ξ``;
* ``energy`` = :func:`aac_ros.core.metrics.energy` of the torques applied in the segment
  (joint-state efforts of the states in ``(start, t_end]``: the effort of a state is the torque
  over the step that led to it; without efforts the commands answering the states in
  ``[start, t_end)``), ``dt`` = the median joint-state step; ``energy_without_gravity`` likewise
  (:func:`~aac_ros.core.metrics.energy_without_gravity`);
* ``plan_rms_mrad`` = RMS over the segment's states and joints of θ minus the plan (linear
  interpolation); ``peak_torque_ratio`` = max of ``|τ| / τ_max``.

Goals that were rejected or superseded are listed with their result and reason and no numbers.
Times in the files are seconds from the first joint state (``t0_ns`` in ``summary.json``).
A bad bag or argument gives one line on stderr and exit code 2; reading or drawing that takes
more than a few seconds reports its progress on stderr.
"""
from __future__ import annotations

import argparse
import csv
import html
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aac_ros import topics
from aac_ros.errors import UserError

PROG = "aac-ros bag plot"
#: The topics a plot reads (their names without the stack's namespace) and their types.
TOPIC_TYPES = {name: topics.BY_NAME[name].type for name in (
    topics.JOINT_STATES, topics.COMMANDS, topics.PLAN, topics.GOAL, topics.GOAL_POINT,
    topics.DIAGNOSTICS, topics.ROBOT_DESCRIPTION)}
PLOTS = ("joints.png", "torques.png", "hand_path.png", "per_goal.png")
CSV_COLUMNS = ("goal_id", "result", "reason", "plan_id", "start_s", "reach_s", "end_s",
               "preempted", "samples", "expected_samples", "end_error_mrad",
               "hand_end_error_mm", "plan_rms_mrad", "energy", "energy_without_gravity",
               "peak_torque_ratio", "target_source")
MAX_PLOT_POINTS = 4000


class Progress:
    """Progress lines on stderr, only once the work has taken more than ``after`` s."""

    def __init__(self, prog: str = PROG, after: float = 2.0, every: float = 1.0,
                 stream=None, enabled: bool = True) -> None:
        self.prog, self.after, self.every = prog, after, every
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.t0 = time.monotonic()
        self._last = 0.0

    def __call__(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.t0 < self.after or (not force and now - self._last < self.every):
            return
        self._last = now
        print(f"{self.prog}: {text}", file=self.stream, flush=True)


# ------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------

@dataclass
class PlanRec:
    """One ``/aac/plan`` message: the planned mean trajectory of a goal."""

    goal_id: str
    start_ns: int
    times: np.ndarray          # (K,) s from the start
    positions: np.ndarray      # (K, n) model order
    log_ns: int


@dataclass
class GoalRec:
    """One ``/aac/goal`` message (its targets in model order; NaN for joints not named)."""

    goal_id: str
    times: np.ndarray          # (m,) s from the start
    targets: np.ndarray        # (m, n)
    log_ns: int


@dataclass
class Recording:
    """The signals of a run, decoded from a bag."""

    joint_names: list[str]
    stamps: np.ndarray                     # (N,) int64 ns, increasing, unique
    q: np.ndarray                          # (N, n)
    effort: np.ndarray                     # (N, n), NaN when not recorded
    cmd_stamps: np.ndarray                 # (M,) int64 ns (the state each answers)
    cmd: np.ndarray                        # (M, n)
    plans: list[PlanRec] = field(default_factory=list)
    goals: dict[str, GoalRec] = field(default_factory=dict)
    points: list[tuple[int, np.ndarray, str]] = field(default_factory=list)
    acks: dict[str, dict[str, str]] = field(default_factory=dict)  # goal id -> values + result
    ack_order: list[str] = field(default_factory=list)
    urdf_text: str | None = None
    skipped_states: int = 0
    counts: dict[str, int] = field(default_factory=dict)


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _duration_s(d: Any) -> float:
    return int(d.sec) + 1e-9 * int(d.nanosec)


def _deserializer():
    try:
        from rclpy.serialization import deserialize_message
    except ImportError as exc:  # pragma: no cover - rclpy is a runtime dependency
        raise UserError(f"cannot decode bag messages: rclpy is not importable ({exc})") from None
    return deserialize_message


def _cdr_align(o: int, size: int) -> int:
    return 4 + (o - 4 + size - 1) // size * size


def parse_joint_state(data: bytes) -> tuple[int, tuple[str, ...], np.ndarray, np.ndarray] | None:
    """``(stamp ns, names, positions, efforts)`` of a little-endian CDR
    ``sensor_msgs/JointState`` (efforts NaN when the message has none of the right length);
    None when the bytes are not such a message (the caller then uses rclpy's deserialiser).
    About ten times faster than ``deserialize_message`` (the bulk of a bag is joint states)."""
    import struct

    try:
        if len(data) < 16 or data[0] != 0 or data[1] != 1:
            return None
        sec, nsec = struct.unpack_from("<iI", data, 4)
        o = 12
        (length,) = struct.unpack_from("<I", data, o)
        o += 4 + length
        o = _cdr_align(o, 4)
        (count,) = struct.unpack_from("<I", data, o)
        o += 4
        names = []
        for _ in range(count):
            o = _cdr_align(o, 4)
            (length,) = struct.unpack_from("<I", data, o)
            if length == 0 or o + 4 + length > len(data):
                return None
            names.append(data[o + 4:o + 3 + length].decode("utf-8"))
            o += 4 + length
        arrays = []
        for _ in range(3):  # position, velocity, effort
            o = _cdr_align(o, 4)
            (count,) = struct.unpack_from("<I", data, o)
            o += 4
            if count:
                o = _cdr_align(o, 8)
            if o + 8 * count > len(data):
                return None
            arrays.append(np.frombuffer(data, dtype="<f8", count=count, offset=o).copy())
            o += 8 * count
    except (struct.error, UnicodeDecodeError, ValueError):
        return None
    pos, _vel, eff = arrays
    if len(eff) != len(names):
        eff = np.full(len(names), np.nan)
    return sec * 1_000_000_000 + nsec, tuple(names), pos, eff


def parse_float64_array(data: bytes) -> tuple[int, np.ndarray] | None:
    """``(layout.data_offset, data)`` of a little-endian CDR ``std_msgs/Float64MultiArray``;
    None when the bytes are not such a message (then rclpy's deserialiser is used)."""
    import struct

    try:
        if len(data) < 16 or data[0] != 0 or data[1] != 1:
            return None
        (dims,) = struct.unpack_from("<I", data, 4)
        o = 8
        for _ in range(dims):  # label (string), size, stride (uint32)
            (length,) = struct.unpack_from("<I", data, o)
            o = _cdr_align(o + 4 + length, 4) + 8
        (offset, count) = struct.unpack_from("<II", data, o)
        o += 8
        if count:
            o = _cdr_align(o, 8)
        if o + 8 * count > len(data):
            return None
        return offset, np.frombuffer(data, dtype="<f8", count=count, offset=o).copy()
    except (struct.error, ValueError):
        return None


def _in_model_order(names: Sequence[str], values: Sequence[float],
                    model_names: Sequence[str]) -> np.ndarray:
    """``values`` (named by ``names``) in model order; NaN for the model joints not named."""
    where = {str(n): i for i, n in enumerate(names)}
    out = np.full(len(model_names), np.nan)
    for i, j in enumerate(model_names):
        k = where.get(j)
        if k is not None and k < len(values):
            out[i] = float(values[k])
    return out


@dataclass
class RawRecording:
    """The decoded messages, before they are put in a model's joint order."""

    states: list[tuple[int, tuple[str, ...], np.ndarray, np.ndarray]] = field(
        default_factory=list)      # (stamp ns, names, positions, efforts) per usable state
    cmds: list[tuple[int, int, np.ndarray]] = field(default_factory=list)  # key, log ns, data
    plans: list[tuple[str, int, np.ndarray, list[str], list[np.ndarray], int]] = field(
        default_factory=list)
    goals: list[tuple[str, np.ndarray, list[str], list[np.ndarray], int]] = field(
        default_factory=list)
    points: list[tuple[int, np.ndarray, str]] = field(default_factory=list)
    acks: dict[str, dict[str, str]] = field(default_factory=dict)
    ack_order: list[str] = field(default_factory=list)
    urdf_text: str | None = None
    bad_states: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    path: Path = Path()
    namespace: str = ""


def stack_namespace(bag_topics: dict[str, Any], namespace: str | None, where: Path) -> str:
    """The namespace of the stack in a bag: ``namespace`` normalised (``"arm2"`` →
    ``"/arm2"``), or, when None, ``""`` if the bag has ``/joint_states``, else the prefix of
    its only ``<ns>/joint_states`` (JointState).

    Raises
    ------
    UserError
        No joint states, or several namespaced ones and no ``namespace`` given.
    """
    if namespace is not None:
        try:
            return topics.normalize_namespace(namespace)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    js = TOPIC_TYPES[topics.JOINT_STATES]
    if topics.JOINT_STATES in bag_topics:
        return ""
    found = sorted(t[:-len(topics.JOINT_STATES)] for t, info in bag_topics.items()
                   if t.endswith(topics.JOINT_STATES) and info.type == js)
    if len(found) == 1:
        return found[0]
    if found:
        raise UserError(f"{where}: joint states of several stacks ({', '.join(found)}): "
                        "choose one with --namespace")
    raise UserError(f"{where}: no /joint_states of type {js} in the bag: nothing to plot")


def read_raw(bag_dir: str | os.PathLike,
             progress: Callable[[str], None] | None = None,
             namespace: str | None = None) -> RawRecording:
    """Decode the topics of :data:`TOPIC_TYPES` from a bag (rclpy's deserialiser); with a
    ``namespace`` (see :func:`stack_namespace`) every one but ``/diagnostics`` under it.

    Raises
    ------
    UserError
        The bag is missing, not a bag, damaged, or has no ``/joint_states``.
    """
    from aac_ros.bag.reader import iter_bag, open_bag
    from aac_ros.bag.schema import message_class

    bag = open_bag(bag_dir)
    deserialize = _deserializer()
    ns = stack_namespace(bag.topics, namespace, bag.path)
    actual = {base: base if base == topics.DIAGNOSTICS else ns + base for base in TOPIC_TYPES}
    # a foreign type under one of these names is not ours to decode
    wanted = {actual[b]: ty for b, ty in TOPIC_TYPES.items()
              if actual[b] in bag.topics and bag.topics[actual[b]].type == ty}
    if actual[topics.JOINT_STATES] not in wanted:
        raise UserError(f"{bag.path}: no {actual['/joint_states']} of type "
                        f"{TOPIC_TYPES['/joint_states']} in the bag: nothing to plot")
    base_of = {t: b for b, t in actual.items()}
    classes = {t: message_class(ty) for t, ty in wanted.items()}
    total = sum(bag.topics[t].message_count for t in wanted) or 1
    raw = RawRecording(path=bag.path, namespace=ns)
    names: tuple[str, ...] = ()
    done = 0
    for m in iter_bag(bag, wanted):
        done += 1
        topic = base_of[m.topic]
        raw.counts[m.topic] = raw.counts.get(m.topic, 0) + 1
        if progress is not None and done % 1000 == 0:
            progress(f"reading {done}/{total} messages ({100 * done / total:.0f} %)")
        state = parse_joint_state(m.data) if topic == topics.JOINT_STATES else None
        if topic == topics.COMMANDS:
            cmd = parse_float64_array(m.data)
            if cmd is not None:
                raw.cmds.append((cmd[0], m.log_time_ns, cmd[1]))
                continue
        if state is None:
            try:
                msg = deserialize(m.data, classes[m.topic])
            except Exception as exc:  # noqa: BLE001 - rclpy raises assorted errors on bad CDR
                raise UserError(f"{bag.mcap_path}: cannot decode a {m.topic} message at log "
                                f"time {m.log_time_ns} ns ({type(exc).__name__})") from None
            if topic == topics.JOINT_STATES:
                state = (_stamp_ns(msg.header.stamp), tuple(msg.name),
                         np.asarray(msg.position, dtype=np.float64),
                         np.asarray(msg.effort, dtype=np.float64) if len(msg.effort) == len(
                             msg.name) else np.full(len(msg.name), np.nan))
        if state is not None:
            if state[1] != names:
                names = state[1]
            if len(state[2]) != len(names) or len(set(names)) != len(names):
                raw.bad_states += 1
                continue
            raw.states.append((state[0], names, state[2], state[3]))
        elif topic == topics.COMMANDS:
            raw.cmds.append((int(msg.layout.data_offset), m.log_time_ns,
                             np.asarray(msg.data, dtype=np.float64)))
        elif topic == topics.PLAN:
            raw.plans.append((msg.header.frame_id, _stamp_ns(msg.header.stamp),
                              np.array([_duration_s(p.time_from_start) for p in msg.points]),
                              list(msg.joint_names), [np.asarray(p.positions, dtype=np.float64)
                                                      for p in msg.points], m.log_time_ns))
        elif topic == topics.GOAL:
            if msg.header.frame_id and msg.points:
                raw.goals.append((msg.header.frame_id,
                                  np.array([_duration_s(p.time_from_start) for p in msg.points]),
                                  list(msg.joint_names),
                                  [np.asarray(p.positions, dtype=np.float64) for p in msg.points],
                                  m.log_time_ns))
        elif topic == topics.GOAL_POINT:
            raw.points.append((m.log_time_ns, np.array([msg.point.x, msg.point.y, msg.point.z]),
                               msg.header.frame_id))
        elif topic == topics.DIAGNOSTICS:
            for st in msg.status:
                if st.name != topics.GOAL_ACK:
                    continue
                values = {kv.key: kv.value for kv in st.values}
                gid = values.get("goal_id", "")
                if not gid:
                    continue
                values["message"] = st.message
                values["log_time_ns"] = str(m.log_time_ns)
                if gid not in raw.acks:
                    raw.ack_order.append(gid)
                raw.acks[gid] = values
        elif topic == topics.ROBOT_DESCRIPTION:
            raw.urdf_text = str(msg.data)
    if not raw.states:
        raise UserError(f"{bag.path}: no usable /joint_states message in the bag: nothing to "
                        "plot")
    return raw


def build_recording(raw: RawRecording, joint_names: Sequence[str]) -> Recording:
    """The signals of ``raw`` in the order of ``joint_names`` (the model's).

    Joint states that do not name every one of them are skipped (counted); a stamp recorded
    twice (a re-published lockstep state) keeps its first state. Commands are taken to be in
    the same order (the controller's default ``joints``) and are placed at the stamp of the
    state they answer (their ``layout.data_offset`` key), else at their log time.

    Raises
    ------
    UserError
        No joint state names every joint.
    """
    names = list(joint_names)
    n = len(names)
    rec = Recording(names, np.zeros(0, np.int64), np.zeros((0, n)), np.zeros((0, n)),
                    np.zeros(0, np.int64), np.zeros((0, n)), urdf_text=raw.urdf_text,
                    counts=dict(raw.counts))
    js: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    last_names: tuple[str, ...] | None = None
    index: list[int] | None = None
    skipped = raw.bad_states
    for stamp, msg_names, pos, eff in raw.states:
        if msg_names is not last_names:
            last_names = msg_names
            where = {j: i for i, j in enumerate(msg_names)}
            index = [where[j] for j in names] if all(j in where for j in names) else None
        if index is None:
            skipped += 1
            continue
        if stamp not in js:
            js[stamp] = (pos[index], eff[index])
    if not js:
        seen = ", ".join(raw.states[0][1])
        raise UserError(f"{raw.path}: no joint state names every joint of the model "
                        f"({', '.join(names)}); the recorded ones name {seen}: give the "
                        "robot's URDF with --urdf")
    rec.skipped_states = skipped
    stamps = np.array(sorted(js), dtype=np.int64)
    rec.stamps = stamps
    rec.q = np.array([js[int(s)][0] for s in stamps])
    rec.effort = np.array([js[int(s)][1] for s in stamps])
    by_key = {int(s // 1000) & 0xFFFFFFFF: int(s) for s in stamps}
    seen_t: set[int] = set()
    ct, cv = [], []
    for key, log_ns, data in raw.cmds:
        if data.shape != (n,):
            continue
        t = by_key.get(key, log_ns)
        if t in seen_t:
            continue
        seen_t.add(t)
        ct.append(t)
        cv.append(data)
    order = np.argsort(np.array(ct, dtype=np.int64), kind="stable")
    rec.cmd_stamps = np.array(ct, dtype=np.int64).reshape(-1)[order]
    rec.cmd = np.array(cv).reshape(-1, n)[order]
    for gid, start, times, pnames, rows, log_ns in raw.plans:
        pos = np.array([_in_model_order(pnames, r, names) for r in rows]).reshape(-1, n)
        rec.plans.append(PlanRec(gid, start, times, pos, log_ns))
    for gid, times, gnames, rows, log_ns in raw.goals:
        targets = np.array([_in_model_order(gnames, r, names) for r in rows]).reshape(-1, n)
        rec.goals.setdefault(gid, GoalRec(gid, times, targets, log_ns))
    rec.points = list(raw.points)
    rec.acks = dict(raw.acks)
    rec.ack_order = list(raw.ack_order)
    return rec


def read_recording(bag_dir: str | os.PathLike, joint_names: Sequence[str] | None = None,
                   progress: Callable[[str], None] | None = None) -> Recording:
    """:func:`read_raw` + :func:`build_recording` (``joint_names`` None: those of the first
    joint state)."""
    raw = read_raw(bag_dir, progress)
    return build_recording(raw, joint_names if joint_names is not None else raw.states[0][1])


# ------------------------------------------------------------------------------------------
# numbers
# ------------------------------------------------------------------------------------------

def choose_model(bag_dir: str | os.PathLike, urdf: str | os.PathLike | None,
                 urdf_text: str | None, state_names: Sequence[str] = ()):
    """``(model, source)``: ``--urdf``, else the bag's ``/robot_description``, else the arm.

    URDF joints that the recorded states do not name (``state_names``: e.g. a gripper's
    fingers, locked in the stack) are locked.
    """
    import xml.etree.ElementTree as ET

    from aac_ros.core.model import ArmModel
    from aac_ros.paths import config_path

    def unnamed(path: str | os.PathLike) -> list[str]:
        if not state_names:
            return []
        try:
            joints = ET.parse(path).getroot().iter("joint")
        except (OSError, ET.ParseError):
            return []
        return [j.get("name") for j in joints
                if j.get("type") in ("revolute", "continuous", "prismatic")
                and j.get("name") not in set(state_names)]

    def load(path: str | os.PathLike, label: str):
        try:
            return ArmModel.from_urdf(path, locked_joints=unnamed(path) or None), label
        except UserError:
            raise
        except Exception as exc:  # noqa: BLE001 - pinocchio raises assorted errors
            raise UserError(f"cannot load URDF {label}: {' '.join(str(exc).split())[:300]}"
                            ) from None

    if urdf:
        return load(urdf, str(urdf))
    if urdf_text:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "robot_description.urdf"
            path.write_text(urdf_text, encoding="utf-8")
            model, _ = load(path, f"{bag_dir}: /robot_description")
            model.source = "bag:/robot_description"
            return model, model.source
    path = config_path("human_arm.urdf")
    return load(path, str(path))


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    return x


def takeover_ns(rec: Recording, plan: PlanRec) -> int:
    """When ``plan`` replaced the one before it on the robot: the controller switches to a
    new policy at the first state after it arrived (and holds until its start), so this is
    the log time of the planner's acceptance (published with the policy), else of the plan
    message; its start if the log times are not on the stamps' clock (a recorder on another
    time source)."""
    ack = rec.acks.get(plan.goal_id, {})
    t = plan.log_ns
    if ack.get("result") == "accepted" and ack.get("log_time_ns", "").isdigit():
        t = min(t, int(ack["log_time_ns"]))
    lo, hi = int(rec.stamps[0]), int(rec.stamps[-1])
    if not lo - 3_600_000_000_000 <= t <= hi + 3_600_000_000_000:
        return plan.start_ns
    return t


def _segments(rec: Recording) -> list[tuple[PlanRec, int, bool]]:
    """``(plan, end_ns, preempted)`` per non-empty plan, in publication order: from its start
    to its end, or to when the next plan took over (:func:`takeover_ns`), if earlier."""
    out = []
    plans = rec.plans
    for i, p in enumerate(plans):
        if len(p.times) == 0:
            continue
        end = p.start_ns + int(round(p.times[-1] * 1e9))
        preempted = False
        if i + 1 < len(plans):
            nxt = takeover_ns(rec, plans[i + 1])
            if nxt < end:
                end = max(nxt, p.start_ns)
                preempted = True
        out.append((p, end, preempted))
    return out


def _hand_target(rec: Recording, goal_id: str, ack: dict[str, str]) -> np.ndarray | None:
    """A hand goal's point: the acknowledgement's ``hand_target`` (6 digits), or rather the
    recorded ``/aac/goal_point`` it came from (the planner numbers them ``point-1``, ... in
    arrival order) when that one agrees with it."""
    try:
        acked = np.array([float(c) for c in ack.get("hand_target", "").split()])
    except ValueError:
        return None
    if acked.shape != (3,):
        return None
    if goal_id.startswith("point-") and goal_id[6:].isdigit():
        k = int(goal_id[6:]) - 1
        if 0 <= k < len(rec.points):
            exact = rec.points[k][1]
            if np.allclose(exact, acked, rtol=1e-5, atol=1e-6):
                return exact
    return acked


def per_goal(rec: Recording, model) -> list[dict[str, Any]]:
    """One row per goal (the columns of :data:`CSV_COLUMNS`); see the module docstring."""
    from aac_ros.core import metrics

    t0 = int(rec.stamps[0])
    dt = float(np.median(np.diff(rec.stamps))) * 1e-9 if len(rec.stamps) > 1 else 1e-3
    use_effort = bool(np.isfinite(rec.effort).all()) and rec.effort.size > 0
    limit = np.asarray(model.effort_limit, dtype=np.float64)
    rows: list[dict[str, Any]] = []
    planned: set[str] = set()
    for plan, end_ns, preempted in _segments(rec):
        gid = plan.goal_id
        planned.add(gid)
        ack = rec.acks.get(gid, {})
        goal = rec.goals.get(gid)
        row: dict[str, Any] = {c: float("nan") for c in CSV_COLUMNS}
        row.update(goal_id=gid, result=ack.get("result", "accepted"), reason="",
                   plan_id=ack.get("plan_id", ""), start_s=(plan.start_ns - t0) * 1e-9,
                   end_s=(end_ns - t0) * 1e-9, preempted=preempted)
        final_plan = plan.positions[-1]
        if goal is not None:
            target = np.where(np.isfinite(goal.targets[-1]), goal.targets[-1], final_plan)
            row["reach_s"] = float(goal.times[-1])
            source = "goal"
        else:
            target = final_plan
            source = "plan"
        hand_target = _hand_target(rec, gid, ack)
        if hand_target is not None and goal is None:
            source = "plan+hand_target"
        if hand_target is None or hand_target.shape != (3,):
            hand_target = (model.hand_position(target) if np.all(np.isfinite(target))
                           else None)
        row["target_source"] = source
        s = rec.stamps
        inside = (s >= plan.start_ns) & (s <= end_ns)
        row["expected_samples"] = int(round((end_ns - plan.start_ns) * 1e-9 / dt))
        if inside.any():
            k_end = int(np.nonzero(inside)[0][-1])
            q_end = rec.q[k_end]
            if np.all(np.isfinite(target)):
                row["end_error_mrad"] = float(np.abs(q_end - target).max() * 1e3)
            if hand_target is not None:
                row["hand_end_error_mm"] = float(
                    np.linalg.norm(model.hand_position(q_end) - hand_target) * 1e3)
            t_rel = (s[inside] - plan.start_ns) * 1e-9
            planned_q = np.column_stack([np.interp(t_rel, plan.times, plan.positions[:, j])
                                         for j in range(len(rec.joint_names))])
            diff = rec.q[inside] - planned_q
            row["plan_rms_mrad"] = float(np.sqrt(np.nanmean(diff * diff)) * 1e3)
        if use_effort:
            sel = (s > plan.start_ns) & (s <= end_ns)
            tau, q_tau = rec.effort[sel], rec.q[sel]
        else:
            sel = (rec.cmd_stamps >= plan.start_ns) & (rec.cmd_stamps < end_ns)
            tau = rec.cmd[sel]
            idx = np.clip(np.searchsorted(s, rec.cmd_stamps[sel]), 0, len(s) - 1)
            q_tau = rec.q[idx]
        row["samples"] = int(len(tau))
        if len(tau):
            row["energy"] = metrics.energy(tau, dt)
            grav = np.array([model.gravity_torque(q) for q in q_tau])
            row["energy_without_gravity"] = metrics.energy_without_gravity(tau, grav, dt)
            row["peak_torque_ratio"] = float(np.max(np.abs(tau) / limit[None, :]))
        rows.append(row)
    # goals that got no plan: rejected / superseded (or no acknowledgement recorded)
    others = [g for g in rec.ack_order if g not in planned]
    others += [g for g in rec.goals if g not in planned and g not in rec.acks]
    for gid in others:
        ack = rec.acks.get(gid, {})
        row = {c: float("nan") for c in CSV_COLUMNS}
        row.update(goal_id=gid, result=ack.get("result", "no acknowledgement"),
                   reason=ack.get("reason", ""), plan_id="", preempted=False, samples=0,
                   expected_samples=0, target_source="")
        if gid in rec.goals:
            row["reach_s"] = float(rec.goals[gid].times[-1])
        rows.append(row)
    return rows


def summarise(rec: Recording, model, source: str, rows: list[dict[str, Any]],
              bag_dir: str | os.PathLike) -> dict[str, Any]:
    """The ``summary.json`` mapping."""
    from aac_ros.core import metrics

    s = rec.stamps
    dt = float(np.median(np.diff(s))) * 1e-9 if len(s) > 1 else 1e-3
    use_effort = bool(np.isfinite(rec.effort).all()) and rec.effort.size > 0
    tau = rec.effort if use_effort else rec.cmd
    limit = np.asarray(model.effort_limit, dtype=np.float64)
    peak = np.abs(tau).max(axis=0) if len(tau) else np.full(model.n, np.nan)
    return _nan_to_none({
        "bag": str(Path(bag_dir).resolve()),
        "model": source,
        "root_frame": model.root_frame,
        "hand_frame": model.hand_frame,
        "joint_names": list(rec.joint_names),
        "effort_limit": limit.tolist(),
        "t0_ns": int(s[0]),
        "duration_s": (int(s[-1]) - int(s[0])) * 1e-9,
        "dt": dt,
        "joint_states": int(len(s)),
        "joint_states_skipped": rec.skipped_states,
        "commands": int(len(rec.cmd_stamps)),
        "plans": len(rec.plans),
        "torque_source": "/joint_states effort" if use_effort else topics.COMMANDS,
        "energy_total": metrics.energy(tau, dt) if len(tau) else float("nan"),
        "peak_abs_torque": peak.tolist(),
        "peak_torque_ratio": (peak / limit).tolist(),
        "goals": rows,
        "files": list(PLOTS) + ["index.html", "summary.json", "per_goal.csv"],
    })


# ------------------------------------------------------------------------------------------
# drawing
# ------------------------------------------------------------------------------------------

def _figure(width: float, height: float):
    from matplotlib.figure import Figure  # no pyplot: no global backend state (Agg for PNG)

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def _stride(n: int) -> int:
    return max(1, int(math.ceil(n / MAX_PLOT_POINTS)))


def _save(fig, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.savefig(path, format="png")


def plot_joints(rec: Recording, path: Path) -> None:
    """``joints.png`` (see the module docstring)."""
    n = len(rec.joint_names)
    t0 = int(rec.stamps[0])
    k = _stride(len(rec.stamps))
    t = (rec.stamps[::k] - t0) * 1e-9
    fig = _figure(10, 1.5 * n + 1)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    segments = _segments(rec)
    for j, ax in enumerate(axes):
        for i, (p, end_ns, preempted) in enumerate(segments):
            # wide and light under the measurement; what a pre-emption cut off dotted
            tp = (p.start_ns - t0) * 1e-9 + p.times
            used = p.times <= (end_ns - p.start_ns) * 1e-9 + 1e-9
            ax.plot(tp[used], p.positions[used, j], "-", color="C1", lw=4.0, alpha=0.45,
                    solid_capstyle="butt", label="plan" if j == 0 and i == 0 else None)
            if preempted and not used.all():
                ax.plot(tp[~used], p.positions[~used, j], ":", color="C1", lw=1.5,
                        label="plan (pre-empted)" if j == 0 else None)
        ax.plot(t, rec.q[::k, j], color="C0", lw=1.1, label="measured" if j == 0 else None)
        first = True
        for plan in rec.plans:
            g = rec.goals.get(plan.goal_id)
            if g is None:
                continue
            ax.plot((plan.start_ns - t0) * 1e-9 + g.times, g.targets[:, j], "x", color="C2",
                    ms=7, mew=2, label="target" if j == 0 and first else None)
            first = False
        ax.set_ylabel(f"{rec.joint_names[j]}\nrad", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0].set_title("joint angles: measured (/joint_states) vs plan (/aac/plan)")
    axes[-1].set_xlabel("t - t0 (s)")
    _save(fig, path)


def plot_torques(rec: Recording, model, path: Path) -> None:
    """``torques.png``: per joint the torque over time (on its own scale, the URDF limits drawn
    when they are within it) and, on the right, the peak |τ| of each joint as a share of its
    limit."""
    n = len(rec.joint_names)
    t0 = int(rec.stamps[0])
    limit = np.asarray(model.effort_limit, dtype=np.float64)
    use_effort = bool(np.isfinite(rec.effort).all()) and rec.effort.size > 0
    fig = _figure(12, 1.5 * n + 1)
    grid = fig.add_gridspec(n, 2, width_ratios=(4, 1))
    axes = [fig.add_subplot(grid[j, 0]) for j in range(n)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    util_ax = fig.add_subplot(grid[:, 1])
    k = _stride(len(rec.stamps))
    kc = _stride(len(rec.cmd_stamps))
    peaks = np.zeros(n)
    for j, ax in enumerate(axes):
        if use_effort:
            ax.plot((rec.stamps[::k] - t0) * 1e-9, rec.effort[::k, j], color="C0", lw=1.2,
                    label="applied (/joint_states effort)" if j == 0 else None)
            peaks[j] = float(np.abs(rec.effort[:, j]).max())
        if len(rec.cmd_stamps):
            ax.plot((rec.cmd_stamps[::kc] - t0) * 1e-9, rec.cmd[::kc, j], color="C3",
                    lw=0.7 if use_effort else 1.2, alpha=0.7 if use_effort else 1.0,
                    label="command (/effort_controller/commands)" if j == 0 else None)
            if not use_effort:
                peaks[j] = float(np.abs(rec.cmd[:, j]).max())
        lo, hi = ax.get_ylim()
        span = max(hi - lo, 1e-3)
        ax.set_ylim(lo - 0.1 * span, hi + 0.1 * span)
        lo, hi = ax.get_ylim()
        note = ""
        if math.isfinite(limit[j]):
            shown = [sign * limit[j] for sign in (1, -1) if lo <= sign * limit[j] <= hi]
            for i, y in enumerate(shown):
                ax.axhline(y, color="red", ls="--", lw=1.0,
                           label="URDF effort limit" if i == 0 else None)
            note = (f" = {100 * peaks[j] / limit[j]:.1f} % of the limit {limit[j]:g} N m"
                    + ("" if shown else " (off scale)"))
        ax.set_title(f"peak |tau| {peaks[j]:.3g} N m{note}", fontsize=7, loc="right")
        ax.set_ylabel(f"{rec.joint_names[j]}\nN m", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if j < n - 1:
            ax.tick_params(labelbottom=False)
    axes[0].legend(loc="upper left", fontsize=7, ncol=3)
    axes[0].set_title("torques vs URDF effort limits", loc="left")
    axes[-1].set_xlabel("t - t0 (s)")
    ratio = np.where(np.isfinite(limit), 100 * peaks / limit, np.nan)
    y = np.arange(n)[::-1]
    util_ax.barh(y, np.nan_to_num(ratio), color="C0", edgecolor="k")
    util_ax.axvline(100, color="red", ls="--", lw=1.0)
    for yi, r in zip(y, ratio):
        if math.isfinite(r):
            util_ax.annotate(f"{r:.1f} %", (r, yi), xytext=(3, 0), textcoords="offset points",
                             va="center", fontsize=7)
    util_ax.set_yticks(y, rec.joint_names, fontsize=7)
    util_ax.set_xlim(0, 110)
    util_ax.set_xlabel("peak |tau| / limit (%)", fontsize=8)
    util_ax.tick_params(labelsize=7)
    util_ax.grid(axis="x", alpha=0.3)
    _save(fig, path)


def hand_targets(rec: Recording, model) -> np.ndarray:
    """Hand targets (k, 3): goal points, and the forward kinematics of joint goals' last
    targets (joints a goal does not name from its plan's last point)."""
    out = []
    for _, xyz, _frame in rec.points:
        out.append(xyz)
    finals = {p.goal_id: p.positions[-1] for p in rec.plans if len(p.times)}
    for gid, g in rec.goals.items():
        target = g.targets[-1]
        if gid in finals:
            target = np.where(np.isfinite(target), target, finals[gid])
        if np.all(np.isfinite(target)):
            out.append(model.hand_position(target))
    return np.array(out).reshape(-1, 3)


def plot_hand(rec: Recording, model, path: Path) -> np.ndarray:
    """``hand_path.png``; returns the measured hand path (N, 3) it drew (every state)."""
    from aac_ros.core import metrics

    k = _stride(len(rec.stamps))
    hand = metrics.hand_path(model, rec.q)
    planned = [(metrics.hand_path(model, p.positions),
                p.times <= (end_ns - p.start_ns) * 1e-9 + 1e-9)
               for p, end_ns, _ in _segments(rec) if np.all(np.isfinite(p.positions))]
    targets = hand_targets(rec, model)
    fig = _figure(13, 4.8)
    axes = fig.subplots(1, 3)
    views = (("side (x forward, z up)", 0, 2), ("top (x forward, y left)", 0, 1),
             ("front (y left, z up)", 1, 2))
    root = model.root_frame
    for ax, (title, a, b) in zip(axes, views):
        for i, (h, used) in enumerate(planned):  # wide and light under the measurement
            ax.plot(h[used, a], h[used, b], "-", color="C1", lw=4.0, alpha=0.45,
                    label="planned hand" if i == 0 else None)
            if not used.all():
                ax.plot(h[~used, a], h[~used, b], ":", color="C1", lw=1.5)
        ax.plot(hand[::k, a], hand[::k, b], color="C0", lw=1.3, label="measured hand")
        if len(targets):
            ax.plot(targets[:, a], targets[:, b], "x", color="C2", ms=9, mew=2, label="target")
        ax.plot(hand[0, a], hand[0, b], "o", color="k", ms=5, label="start")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(f"{'xyz'[a]} (m, {root})", fontsize=8)
        ax.set_ylabel(f"{'xyz'[b]} (m)", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"hand path ({model.hand_frame}, forward kinematics of /joint_states)",
                 fontsize=10)
    _save(fig, path)
    return hand


def plot_goals(rows: list[dict[str, Any]], path: Path) -> None:
    """``per_goal.png``: bars of end errors and energy per planned goal."""
    planned = [r for r in rows if math.isfinite(r["start_s"])]
    fig = _figure(max(6.0, 1.2 * len(planned) + 3), 7)
    axes = fig.subplots(3, 1, sharex=True)
    if not planned:
        for ax in axes:
            ax.text(0.5, 0.5, "no planned goal in the bag", ha="center", va="center")
        _save(fig, path)
        return
    x = np.arange(len(planned))
    labels = [r["goal_id"] + ("\n(pre-empted)" if r["preempted"] else "") for r in planned]
    for ax, key, unit, color in ((axes[0], "end_error_mrad", "joint end error (mrad)", "C0"),
                                 (axes[1], "hand_end_error_mm", "hand end error (mm)", "C2"),
                                 (axes[2], "energy", "energy (N^2 m^2 s)", "C3")):
        vals = np.array([r[key] for r in planned], dtype=float)
        ax.bar(x, np.nan_to_num(vals), color=color, edgecolor="k")
        for xi, v in zip(x, vals):
            if math.isfinite(v):
                ax.annotate(f"{v:.3g}", (xi, v), ha="center", va="bottom", fontsize=7)
        ax.set_ylabel(unit, fontsize=8)
        ax.margins(y=0.15)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(labelsize=7)
    axes[0].set_title("per goal: error at the end of the segment, torque energy in it")
    axes[-1].set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    _save(fig, path)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def write_tables(rows: list[dict[str, Any]], summary: dict[str, Any], out: Path) -> None:
    """``summary.json``, ``per_goal.csv`` and ``index.html``."""
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n",
                                      encoding="utf-8")
    with open(out / "per_goal.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([_fmt(r[c]) for c in CSV_COLUMNS])
    esc = html.escape
    head = "".join(f"<th>{esc(c)}</th>" for c in CSV_COLUMNS)
    body = "".join("<tr>" + "".join(f"<td>{esc(_fmt(r[c]))}</td>" for c in CSV_COLUMNS)
                   + "</tr>\n" for r in rows)
    facts = (f"bag <code>{esc(summary['bag'])}</code>, model <code>{esc(summary['model'])}"
             f"</code>, {summary['joint_states']} joint states over "
             f"{summary['duration_s']:.3f} s, torques from {esc(summary['torque_source'])}, "
             f"total energy {_fmt(summary['energy_total'] or float('nan'))} N&sup2;m&sup2;s")
    imgs = "".join(f'<h2>{esc(p[:-4].replace("_", " "))}</h2>\n<p><a href="{p}">'
                   f'<img src="{p}" alt="{p}" style="max-width:100%"></a></p>\n' for p in PLOTS)
    page = (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>aac_ros run: "
        f"{esc(Path(summary['bag']).name)}</title>\n<style>body{{font-family:sans-serif;"
        "margin:1em 2em}} table{border-collapse:collapse;font-size:85%} "
        "td,th{border:1px solid #aaa;padding:2px 6px;text-align:right}</style></head><body>\n"
        f"<h1>aac_ros run</h1>\n<p>{facts}</p>\n"
        '<p><a href="summary.json">summary.json</a> &middot; '
        '<a href="per_goal.csv">per_goal.csv</a></p>\n'
        f"<h2>per goal</h2>\n<table><tr>{head}</tr>\n{body}</table>\n{imgs}</body></html>\n")
    (out / "index.html").write_text(page, encoding="utf-8")


# ------------------------------------------------------------------------------------------
# entry points
# ------------------------------------------------------------------------------------------

@dataclass
class PlotResult:
    """What :func:`plot_bag` wrote."""

    out: Path
    files: list[Path]
    summary: dict[str, Any]


def plot_bag(bag_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None,
             urdf: str | os.PathLike | None = None,
             progress: Callable[[str], None] | None = None,
             namespace: str | None = None) -> PlotResult:
    """Write the plots, ``summary.json``, ``per_goal.csv`` and ``index.html`` of a bag.

    Parameters
    ----------
    bag_dir
        The bag directory.
    out_dir
        Output directory (created; existing files of the same names are replaced); default
        ``<bag_dir>_plots``.
    urdf
        Model URDF (default: the bag's ``/robot_description``, else the human arm).
    progress
        Called with progress texts (e.g. a :class:`Progress`).
    namespace
        The stack's namespace (``aac-ros up --namespace``): its topics are ``<ns>/joint_states``
        etc.; None: none if the bag has ``/joint_states``, else the only one it has.

    Raises
    ------
    UserError
        Bad bag, URDF or output directory (one-line message).
    """
    say = progress or (lambda text, force=False: None)
    bag_dir = Path(bag_dir)
    out = Path(out_dir) if out_dir is not None else bag_dir.with_name(bag_dir.name + "_plots")
    if urdf is not None and not Path(urdf).is_file():
        raise UserError(f"{urdf}: URDF file does not exist")
    raw = read_raw(bag_dir, say, namespace)
    names = raw.states[0][1] if raw.states else ()
    model, source = choose_model(bag_dir, urdf, None if urdf is not None else raw.urdf_text,
                                 names)
    rec = build_recording(raw, model.joint_names)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output directory: "
                        f"{exc.strerror or exc}") from None
    if not os.access(out, os.W_OK):
        raise UserError(f"{out}: output directory is not writable")
    say("computing per-goal numbers", True)
    rows = per_goal(rec, model)
    summary = summarise(rec, model, source, rows, bag_dir)
    summary["namespace"] = raw.namespace
    files = []
    steps = (("joints.png", lambda p: plot_joints(rec, p)),
             ("torques.png", lambda p: plot_torques(rec, model, p)),
             ("hand_path.png", lambda p: plot_hand(rec, model, p)),
             ("per_goal.png", lambda p: plot_goals(rows, p)))
    for name, draw in steps:
        say(f"drawing {name}", True)
        draw(out / name)
        files.append(out / name)
    write_tables(rows, summary, out)
    files += [out / "index.html", out / "summary.json", out / "per_goal.csv"]
    return PlotResult(out, files, summary)


def main(argv: Sequence[str] | None = None) -> int:
    """``aac-ros bag plot BAG [--out DIR] [--urdf FILE]``; returns the exit code."""
    parser = argparse.ArgumentParser(prog=PROG, description=(
        "PNG plots of a recorded run: joint angles vs the plan, torques vs the URDF effort "
        "limits, the hand path, per-goal end error and energy; plus index.html, "
        "summary.json and per_goal.csv."))
    parser.add_argument("bag", help="bag directory (holds metadata.yaml and the .mcap file)")
    parser.add_argument("--out", type=Path, help="output directory (default BAG_plots)")
    parser.add_argument("--urdf", type=Path, help="URDF of the robot (default: the bag's "
                        "/robot_description, else config/human_arm.urdf)")
    parser.add_argument("--namespace", metavar="NS", help="the stack's namespace (its topics "
                        "NS/joint_states, ...; default: none, or the only one in the bag)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    from aac_ros.paths import ensure_ament_prefix

    ensure_ament_prefix()
    try:
        result = plot_bag(args.bag, args.out, args.urdf,
                          progress=Progress(enabled=not args.quiet), namespace=args.namespace)
    except UserError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. disk full while writing a PNG
        print(f"{PROG}: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - a bug, still one line (and exit 1, not 2)
        text = " ".join(str(exc).split())[:300]
        print(f"{PROG}: error: internal error: {type(exc).__name__}: {text}", file=sys.stderr)
        return 1
    print(result.out.resolve())
    return 0


if __name__ == "__main__":
    sys.exit(main())
