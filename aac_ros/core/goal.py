"""Goals for the planner: validation and goal YAML files (pure Python/numpy, no ROS).

A goal is a set of target pairs ``(ξ_i, t_i)``: joint angles ``ξ_i`` (rad) to be reached at
``t_i`` seconds after the goal's start time, then held for the task window. On the wire it is a
``trajectory_msgs/JointTrajectory`` (one point per pair, ``header.stamp`` = start time, zero =
now, ``header.frame_id`` = goal id); in a file it is YAML (see :func:`parse_goal_file`).

:func:`validate_goal` checks a goal against the model and the planner's limits and returns a
:class:`Goal` in model joint order, or raises :class:`GoalRejected` whose ``reason`` is a short
machine-readable code and whose message is one line naming the offending joint/point/value.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from aac_ros import topics
from aac_ros.errors import UserError

#: The rejection codes :func:`validate_goal` uses (``GoalRejected.reason``).
REASONS = topics.GOAL_REASONS

#: The rejection codes of :func:`validate_state` (the state a goal would be planned from).
STATE_REASONS = topics.STATE_REASONS

#: :func:`validate_clock`: a joint-state stamp further than this from the planner's clock, s
#: (sim time from a lockstep ``/clock`` starts at 0, wall time is ~1.8e9 s: hours apart).
CLOCK_MISMATCH_S = 3600.0


class GoalRejected(UserError):
    """A goal the planner cannot accept.

    Attributes
    ----------
    reason
        One of :data:`REASONS`.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Goal:
    """A validated goal in model joint order.

    Attributes
    ----------
    goal_id
        Identifier echoed in the planner's acknowledgement.
    targets
        ``(m, n)`` target joint angles ξ_i, rad, model joint order.
    times
        ``(m,)`` times t_i after ``start_time``, s, strictly increasing, > 0.
    start_time
        Start of the goal, s of ROS time (already resolved: "zero = now" replaced by now).
    """

    goal_id: str
    targets: np.ndarray
    times: np.ndarray
    start_time: float

    @property
    def final_target(self) -> np.ndarray:
        """The last target ξ_m (rad)."""
        return self.targets[-1]


def validate_goal(joint_names: Sequence[str], positions: Sequence[Sequence[float]],
                  times: Sequence[float], *, model_joint_names: Sequence[str],
                  lower: np.ndarray, upper: np.ndarray, now: float,
                  start_time: float | None = None, max_horizon: float = 10.0,
                  start_tolerance: float = 0.1, max_start_delay: float = 10.0,
                  window: float = 0.0, goal_id: str = "", step: float | None = None) -> Goal:
    """Check a goal and return it in model joint order.

    Parameters
    ----------
    joint_names
        Names of the goal's columns; must be exactly the model's joints (any order).
    positions
        One sequence of angles (rad) per point, in ``joint_names`` order.
    times
        ``time_from_start`` of each point, s.
    model_joint_names, lower, upper
        The model's joints and position limits (rad).
    now
        Current ROS time, s.
    start_time
        Goal start, s of ROS time; ``None`` or 0 means ``now``.
    max_horizon
        Longest accepted plan: ``t_m + window <= max_horizon`` (s).
    start_tolerance
        A start up to this far in the past (s) is accepted (the controller enters the plan at
        the right step); further in the past is rejected.
    max_start_delay
        A start at most this far (s) after ``now`` is accepted; later is rejected
        (``start_too_late``: e.g. a stamp of 2³¹ − 1 s would otherwise pre-empt the running
        plan with one that never starts). ``math.inf`` = no limit.
    window
        Task window after the last point (s), counted in the horizon.
    step
        The planner's time step (s): when given, each time is rounded to the nearest multiple
        of it before the time checks (the plan is discrete).

    Raises
    ------
    GoalRejected
        With the first problem found (checks in the order of :data:`REASONS`).
    """
    m = len(positions)
    if m == 0 or len(times) == 0:
        raise GoalRejected("empty", "empty trajectory: the goal has no points")
    if len(times) != m:
        raise GoalRejected("wrong_length", f"{m} position rows but {len(times)} times")
    names = [str(j) for j in joint_names]
    model = [str(j) for j in model_joint_names]
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise GoalRejected("duplicate_joint", f"joint {name!r} appears twice in joint_names")
        seen.add(name)
    unknown = [j for j in names if j not in model]
    if unknown:
        raise GoalRejected("unknown_joint", f"unknown joint {unknown[0]!r} (the model has "
                           f"{', '.join(model)})")
    missing = [j for j in model if j not in seen]
    if missing:
        raise GoalRejected("missing_joint", f"missing joint{'s' if len(missing) > 1 else ''} "
                           f"{', '.join(missing)}: a goal must name every model joint")
    col = [names.index(j) for j in model]
    n = len(model)
    targets = np.empty((m, n))
    t = np.empty(m)
    for i, (row, ti) in enumerate(zip(positions, times)):
        if len(row) != len(names):
            raise GoalRejected("wrong_length", f"point {i}: {len(row)} positions for "
                               f"{len(names)} joints")
        for k, j in enumerate(col):
            v = float(row[j])
            if not math.isfinite(v):
                raise GoalRejected("not_finite", f"point {i}: position of {model[k]!r} is {v}")
            targets[i, k] = v
        ti = float(ti)
        if not math.isfinite(ti):
            raise GoalRejected("not_finite", f"point {i}: time_from_start is {ti}")
        t[i] = ti if step is None else round(ti / step) * step
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    for i in range(m):
        for k in range(n):
            if not lo[k] <= targets[i, k] <= hi[k]:
                raise GoalRejected("outside_limits", f"point {i}: {model[k]!r} = "
                                   f"{targets[i, k]:.4g} rad is outside its limits "
                                   f"[{lo[k]:.4g}, {hi[k]:.4g}]")
    for i in range(m):
        if t[i] < 0:
            raise GoalRejected("bad_time", f"point {i}: negative time_from_start {t[i]:g} s")
        if t[i] == 0:
            raise GoalRejected("bad_time", f"point {i}: time_from_start must be > 0 s")
        if i > 0 and t[i] <= t[i - 1]:
            raise GoalRejected("bad_time", f"point {i}: times must increase ({t[i]:g} s after "
                               f"{t[i - 1]:g} s)")
    horizon = float(t[-1]) + float(window)
    if horizon > max_horizon:
        raise GoalRejected("horizon", f"horizon {horizon:g} s (last time {t[-1]:g} s + task "
                           f"window {window:g} s) exceeds max_horizon {max_horizon:g} s")
    if start_time is None or start_time == 0:
        start = float(now)
    else:
        start = float(start_time)
        if not math.isfinite(start):
            raise GoalRejected("not_finite", f"start time is {start}")
        if start < now - start_tolerance:
            raise GoalRejected("start_in_past", f"start time is {now - start:.3g} s in the past "
                               f"(start_tolerance {start_tolerance:g} s)")
        if start > now + max_start_delay:
            raise GoalRejected("start_too_late", f"start time is {start - now:.6g} s after now "
                               f"(max_start_delay {max_start_delay:g} s)")
    return Goal(goal_id=str(goal_id), targets=targets, times=t, start_time=start)


def validate_state(joint_names: Sequence[str], q: np.ndarray, v: np.ndarray) -> None:
    """Check that a joint state can be planned from (finite angles and velocities).

    Parameters
    ----------
    joint_names
        Names of the entries of ``q`` and ``v`` (for the message).
    q, v
        Joint angles (rad) and velocities (rad/s), the plan's ``x_0``.

    Raises
    ------
    GoalRejected
        ``state_not_finite``, naming the first joint whose angle or velocity is NaN/inf: a
        plan from such a state would be garbage (and inverse kinematics from it fails).
    """
    for what, values in (("position", q), ("velocity", v)):
        bad = np.flatnonzero(~np.isfinite(np.asarray(values, dtype=float)))
        if bad.size:
            k = int(bad[0])
            name = joint_names[k] if k < len(joint_names) else f"#{k}"
            raise GoalRejected("state_not_finite", f"the newest joint state is not finite "
                               f"({what} of {name!r} is {float(values[k])}): cannot plan from it")


def validate_clock(state_stamp: float, now: float, *, sim_time: bool,
                   tolerance: float = CLOCK_MISMATCH_S) -> None:
    """Check that the newest joint state and the planner's clock are on the same time base.

    Parameters
    ----------
    state_stamp
        ``header.stamp`` of the newest joint state, s.
    now
        The planner's ROS clock, s.
    sim_time
        Whether the planner runs with ``use_sim_time`` (for the advice in the message).
    tolerance
        Largest accepted difference, s (:data:`CLOCK_MISMATCH_S`).

    Raises
    ------
    GoalRejected
        ``clock_mismatch`` when they differ by more than ``tolerance``: one side runs on sim
        time (a lockstep sim_arm's ``/clock``), the other on wall time, and a plan would start
        decades away from the arm's time. The message names ``use_sim_time``.
    """
    gap = abs(now - state_stamp)
    if math.isfinite(gap) and gap <= tolerance:
        return
    if sim_time:
        advice = ("this planner has use_sim_time:=true: run the sim in lockstep mode (it "
                  "publishes /clock), or the planner with use_sim_time:=false")
    else:
        advice = ("this planner runs on wall time (use_sim_time:=false): with a lockstep "
                  "sim_arm (/clock) start the planner and the controller with "
                  "use_sim_time:=true")
    raise GoalRejected("clock_mismatch", f"clock mismatch: the newest joint state is stamped "
                       f"{state_stamp:.3f} s but the planner's clock reads {now:.3f} s "
                       f"({gap:.3g} s apart, more than {tolerance:g} s); {advice}")


#: The extra rejection codes of a hand goal (:func:`hand_goal_posture`, the planner's frame check)
HAND_REASONS = topics.HAND_REASONS


def hand_goal_posture(model, target_xyz: Sequence[float], q_posture: np.ndarray,
                      tol: float = 1e-4) -> np.ndarray:
    """Joint angles that put the hand at ``target_xyz`` (m, the model's root frame).

    Inverse kinematics (:meth:`aac_ros.core.model.ArmModel.inverse_kinematics`, damped least
    squares) preferring ``q_posture`` — the current posture, so that the arm reaches the point
    with the least change of posture — within ``tol`` (m) and the joint limits.

    Raises
    ------
    GoalRejected
        ``not_finite`` for a NaN/inf coordinate; ``unreachable`` when the IK does not get the
        hand within ``tol`` (the message gives the closest distance found).
    """
    from aac_ros.core.model import IKError

    xyz = np.asarray(target_xyz, dtype=float)
    if xyz.shape != (3,) or not np.isfinite(xyz).all():
        raise GoalRejected("not_finite", f"hand target {list(np.ravel(xyz))} is not three finite "
                           "coordinates")
    try:
        return model.inverse_kinematics(xyz, q_posture, tol=tol)
    except IKError as exc:
        raise GoalRejected("unreachable", str(exc)) from None
    except (np.linalg.LinAlgError, FloatingPointError, OverflowError) as exc:
        # a finite point so far away that the IK's arithmetic overflows (1e308 m)
        raise GoalRejected("unreachable", f"hand target {xyz.tolist()} m: no IK solution "
                           f"({exc})") from None


# --------------------------------------------------------------------------------------------
# Goal YAML files
# --------------------------------------------------------------------------------------------

@dataclass
class GoalSpec:
    """One goal as written in a file or on a command line, before validation.

    ``joints`` may name a subset of the model's joints (:meth:`complete` fills the rest from
    the current posture); a point gives either ``positions`` (rad, in ``joints`` order) or a
    named ``target`` (e.g. a Flash–Hogan hand target ``T3``, resolved by the caller to a full
    joint vector).
    """

    goal_id: str
    joints: list[str] | None
    points: list[dict[str, Any]]
    start_delay: float = 0.0
    settle: float = 0.5
    extra: dict[str, Any] = field(default_factory=dict)

    def complete(self, model_joint_names: Sequence[str], current: Mapping[str, float],
                 resolve: Callable[[str], Sequence[float]] | None = None
                 ) -> tuple[list[str], list[list[float]], list[float]]:
        """Return ``(joint_names, positions, times)`` naming every model joint.

        Joints missing from ``joints`` keep their value in ``current`` (name → rad); a named
        target is turned into a full joint vector by ``resolve``.

        Raises
        ------
        UserError
            A target name without a resolver, or a joint with no current value.
        """
        model = list(model_joint_names)
        joints = list(self.joints or model)
        if any(j not in model for j in joints):
            # Pass the names through unchanged: the planner rejects them with its reason.
            if any("target" in p for p in self.points):
                raise UserError(f"goal {self.goal_id!r}: named targets need the model's joints")
            return joints, [list(p["positions"]) for p in self.points], \
                [float(p["time"]) for p in self.points]
        rows: list[list[float]] = []
        times: list[float] = []
        for i, p in enumerate(self.points):
            if "target" in p:
                if resolve is None:
                    raise UserError(f"goal {self.goal_id!r} point {i}: named target "
                                    f"{p['target']!r} but no target table is available")
                full = dict(zip(model, (float(v) for v in resolve(str(p["target"])))))
            else:
                full = {j: float(current[j]) for j in model if j in current}
                full.update(zip(joints, (float(v) for v in p["positions"])))
            lacking = [j for j in model if j not in full]
            if lacking:
                raise UserError(f"goal {self.goal_id!r}: no value for joint(s) "
                                f"{', '.join(lacking)} (not in the goal, no current posture)")
            rows.append([full[j] for j in model])
            times.append(float(p["time"]))
        return model, rows, times


def _num(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    return float(value)


def parse_goals(data: Any, source: str = "<goals>") -> list[GoalSpec]:
    """Parse goal data (already loaded YAML) into :class:`GoalSpec` objects.

    Accepted layouts: a mapping with a ``goals:`` list, a list of goals, or one goal mapping.
    Each goal::

        id: reach-1            # optional, default "<source>#<index>"
        joints: [a, b, ...]    # optional, default: every model joint
        start_delay: 0.2       # optional, s after "now" (0 = start immediately)
        settle: 0.5            # optional, s to wait after the task window (demo)
        points:                # one or more target pairs
          - {time: 0.8, positions: [..]}        # rad, joints order
          - {time: 1.5, positions_deg: [..]}    # or degrees
          - {time: 2.2, target: T3}             # or a named target

    Raises
    ------
    UserError
        One line starting with ``source`` and naming the offending entry.
    """
    try:
        if isinstance(data, Mapping) and "goals" in data:
            items = data["goals"]
        elif isinstance(data, Mapping):
            items = [data]
        else:
            items = data
        if not isinstance(items, list) or not items:
            raise ValueError("expected a non-empty list of goals (a 'goals:' list)")
        specs = []
        for gi, g in enumerate(items):
            where = f"goal {gi}"
            if not isinstance(g, Mapping):
                raise ValueError(f"{where}: expected a mapping, got {type(g).__name__}")
            unknown = set(g) - {"id", "joints", "points", "start_delay", "settle", "comment"}
            if unknown:
                raise ValueError(f"{where}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
            joints = g.get("joints")
            if joints is not None:
                if not isinstance(joints, list) or not all(isinstance(j, str) for j in joints):
                    raise ValueError(f"{where}: 'joints' must be a list of names")
            pts = g.get("points")
            if not isinstance(pts, list) or not pts:
                raise ValueError(f"{where}: 'points' must be a non-empty list")
            points = []
            for pi, p in enumerate(pts):
                pw = f"{where} point {pi}"
                if not isinstance(p, Mapping) or "time" not in p:
                    raise ValueError(f"{pw}: expected a mapping with 'time'")
                kinds = [k for k in ("positions", "positions_deg", "target") if k in p]
                if len(kinds) != 1:
                    raise ValueError(f"{pw}: give exactly one of positions, positions_deg, target")
                point: dict[str, Any] = {"time": _num(p["time"], f"{pw}: time")}
                if kinds[0] == "target":
                    point["target"] = str(p["target"])
                else:
                    vals = p[kinds[0]]
                    if not isinstance(vals, list) or not vals:
                        raise ValueError(f"{pw}: {kinds[0]} must be a non-empty list")
                    vals = [_num(v, f"{pw}: {kinds[0]}") for v in vals]
                    if kinds[0] == "positions_deg":
                        vals = [math.radians(v) for v in vals]
                    if joints is not None and len(vals) != len(joints):
                        raise ValueError(f"{pw}: {len(vals)} positions for {len(joints)} joints")
                    point["positions"] = vals
                points.append(point)
            specs.append(GoalSpec(
                goal_id=str(g.get("id", f"{Path(source).stem}#{gi}")), joints=joints,
                points=points,
                start_delay=_num(g.get("start_delay", 0.0), f"{where}: start_delay"),
                settle=_num(g.get("settle", 0.5), f"{where}: settle")))
        return specs
    except ValueError as exc:
        raise UserError(f"{source}: {exc}") from None


def parse_goal_file(path: str | Path) -> list[GoalSpec]:
    """Read a goal YAML file (layout in :func:`parse_goals`).

    Raises
    ------
    UserError
        One line naming the file: missing, unreadable, invalid YAML, or a bad entry.
    """
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise UserError(f"{p}: cannot read goal file ({exc.strerror or exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise UserError(f"{p}: invalid YAML{at}: {problem}") from None
    return parse_goals(data, str(p))


def parse_target_table(data: Any, source: str = "<targets>") -> dict[str, Any]:
    """Named targets from YAML data: ``{targets: {T1: {...}, ...}}`` or ``{T1: ..., ...}``.

    Values are returned as given (joint vectors, or hand positions for IK); the caller knows
    which. Raises :class:`UserError` naming ``source`` on a bad layout.
    """
    table = data.get("targets", data) if isinstance(data, Mapping) else None
    if not isinstance(table, Mapping) or not table:
        raise UserError(f"{source}: expected a mapping of named targets")
    return {str(k): v for k, v in table.items()}
