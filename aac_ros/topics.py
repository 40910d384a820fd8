"""The stack's contract: topic names, message types and QoS, diagnostic names, reason codes.

One place for each: the nodes declare their ``*_topic`` parameters with these names
(absolute, as ros2_control's ``/joint_states``), create their publishers and subscriptions
with these QoS (:func:`aac_ros.nodes.common.qos_profile` turns a :class:`QoS` into rclpy's),
the recorder subscribes to :data:`RECORDED` at start-up, tools, benchmarks and tests use the
same names, and the topic table of docs/nodes.md is :func:`markdown_table` (checked by a
test). Also the remaps that give one stack its own namespace (:func:`namespace_remaps`).

No rclpy here: the bag tools and ``aac_ros.core`` read this module too.
"""
from __future__ import annotations

from dataclasses import dataclass

# ---- names ---------------------------------------------------------------------------------
JOINT_STATES = "/joint_states"
COMMANDS = "/effort_controller/commands"
CLOCK = "/clock"
GOAL = "/aac/goal"
GOAL_POINT = "/aac/goal_point"
POLICY = "/aac/policy"
PLAN = "/aac/plan"
RECORDER_PROGRESS = "/aac/recorder/progress"
ROBOT_DESCRIPTION = "/robot_description"
MARKERS = "/aac/markers"
VIZ_PLAN_STATE = "/aac/viz/plan_state"
VIZ_EFFORT_LIMIT = "/aac/viz/effort_limit"
DIAGNOSTICS = "/diagnostics"

#: The topics that belong to one stack (one arm); ``/diagnostics`` and ``/rosout`` are shared
#: by every stack, as in any ROS system.
STACK_TOPICS = (JOINT_STATES, COMMANDS, CLOCK, GOAL, GOAL_POINT, POLICY, PLAN,
                RECORDER_PROGRESS, MARKERS, VIZ_PLAN_STATE, VIZ_EFFORT_LIMIT)


# ---- QoS -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class QoS:
    """A QoS profile as plain data: keep-last ``depth``, reliable or best effort, volatile or
    transient local (the stack sets no deadline, lifespan or liveliness)."""

    depth: int
    reliable: bool = True
    transient_local: bool = False

    def text(self) -> str:
        """``"reliable, volatile, depth 10"``."""
        return (f"{'reliable' if self.reliable else 'best effort'}, "
                f"{'transient local' if self.transient_local else 'volatile'}, "
                f"depth {self.depth}")


#: Subscribers of ``/joint_states`` and the commands: reliable (lockstep must not lose a
#: tick), keep-last 10.
STATE_QOS = QoS(10)
#: Their publishers (and ``/clock``'s: rclpy's TimeSource subscribes best effort, which a
#: reliable writer matches): a deep writer history, so that DDS can still re-send to a slow reader
#: (recorder, monitors) what it missed under load; the control path itself has at most one
#: message in flight in lockstep.
STATE_PUB_QOS = QoS(1000)
#: ``/aac/policy``, ``/aac/plan``: one message per plan; transient local, so that a late
#: controller gets the active plan.
LATCHED_QOS = QoS(1, transient_local=True)
#: Goals: volatile (a stale goal must not be replayed to a restarted planner) and deep on
#: both sides: under a flood every goal reaches the planner, which answers each.
GOAL_QOS = QoS(1000)
#: ``/diagnostics``: as ros2 diagnostics, a little deeper for bursts of acknowledgements.
DIAG_QOS = QoS(50)
#: ``/robot_description``: latched, as ``robot_state_publisher`` offers it.
DESCRIPTION_QOS = QoS(1, transient_local=True)
#: The recorder's progress (the stamp up to which it has written ``/clock`` and
#: ``/joint_states``; lockstep back-pressure).
PROGRESS_QOS = QoS(1)
#: The viz node's markers and plot topics.
MARKER_QOS = QoS(5)


@dataclass(frozen=True)
class Topic:
    """One topic of the contract: name, ROS type, the QoS its publisher offers, who talks."""

    name: str
    type: str
    qos: QoS
    publishers: str
    subscribers: str


#: Every topic of the stack, in the order of the docs' table.
TOPICS = (
    Topic(JOINT_STATES, "sensor_msgs/msg/JointState", STATE_PUB_QOS, "sim_arm",
          "controller, planner, viz, recorder"),
    Topic(COMMANDS, "std_msgs/msg/Float64MultiArray", STATE_PUB_QOS, "controller",
          "sim_arm, recorder"),
    Topic(CLOCK, "rosgraph_msgs/msg/Clock", STATE_PUB_QOS, "sim_arm (lockstep)",
          "nodes on sim time, recorder"),
    Topic(GOAL, "trajectory_msgs/msg/JointTrajectory", GOAL_QOS, "user, send_goal",
          "planner, viz, recorder"),
    Topic(GOAL_POINT, "geometry_msgs/msg/PointStamped", GOAL_QOS, "user, send_goal",
          "planner (hand goal), viz, recorder"),
    Topic(POLICY, "std_msgs/msg/Float64MultiArray", LATCHED_QOS, "planner",
          "controller, recorder"),
    Topic(PLAN, "trajectory_msgs/msg/JointTrajectory", LATCHED_QOS, "planner",
          "viz, viewers, recorder"),
    Topic(DIAGNOSTICS, "diagnostic_msgs/msg/DiagnosticArray", DIAG_QOS, "every node",
          "send_goal, monitors, recorder"),
    Topic(RECORDER_PROGRESS, "rosgraph_msgs/msg/Clock", PROGRESS_QOS, "recorder",
          "sim_arm (lockstep back-pressure)"),
    Topic(ROBOT_DESCRIPTION, "std_msgs/msg/String", DESCRIPTION_QOS, "sim_arm",
          "planner, controller, viz (when no urdf_path is given)"),
    Topic(MARKERS, "visualization_msgs/msg/MarkerArray", MARKER_QOS, "viz", "RViz, Foxglove"),
    Topic(VIZ_PLAN_STATE, "sensor_msgs/msg/JointState", MARKER_QOS, "viz",
          "Foxglove plots (the plan's angles)"),
    Topic(VIZ_EFFORT_LIMIT, "sensor_msgs/msg/JointState", MARKER_QOS, "viz",
          "Foxglove plots (the effort limits)"),
)
BY_NAME = {t.name: t for t in TOPICS}

#: What the recorder subscribes to at start-up (as ``ros2 bag record --topics``), with the
#: types and QoS above; other topics it records as they appear.
RECORDED = (JOINT_STATES, COMMANDS, CLOCK, GOAL, GOAL_POINT, POLICY, PLAN, DIAGNOSTICS)


def markdown_table(qos: bool = True) -> str:
    """The topic table of docs/nodes.md (``qos=False``: the README's, without the QoS)."""
    columns = ["topic", "type"] + (["QoS (publisher)"] if qos else []) + ["from → to"]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for t in TOPICS:
        lines.append(f"| `{t.name}` | {t.type} | " + (f"{t.qos.text()} | " if qos else "")
                     + f"{t.publishers} → {t.subscribers} |")
    return "\n".join(lines)


# ---- diagnostics ---------------------------------------------------------------------------
#: ``DiagnosticStatus.name`` of each node's status on ``/diagnostics``.
DIAG_SIM_ARM = "aac_ros/sim_arm"
DIAG_CONTROLLER = "aac_ros/controller"
DIAG_PLANNER = "aac_ros/planner"
DIAG_RECORDER = "aac_ros/recorder"
#: The recorder's per-topic counts and losses of its bag.
DIAG_RECORDER_BAG = "aac_ros/recorder/bag"
#: The planner's answer to each goal (accepted, rejected with a reason, superseded).
GOAL_ACK = "aac_ros/planner/goal"


# ---- reason codes --------------------------------------------------------------------------
# The ``reason`` value of a WARN/ERROR status (and of a rejected goal's acknowledgement): short
# codes for programs, the status message says the rest in words.

#: A goal that :func:`aac_ros.core.goal.validate_goal` rejects.
GOAL_REASONS = ("empty", "duplicate_joint", "unknown_joint", "missing_joint", "wrong_length",
                "not_finite", "outside_limits", "bad_time", "horizon", "start_in_past",
                "start_too_late")
#: The state a goal would be planned from is unusable (:func:`aac_ros.core.goal.validate_state`,
#: :func:`~aac_ros.core.goal.validate_clock`).
STATE_REASONS = ("no_state", "state_not_finite", "clock_mismatch")
#: A hand goal's own (:func:`aac_ros.core.goal.hand_goal_posture`, the planner's frame check).
HAND_REASONS = ("not_finite", "unknown_frame", "unreachable")
#: The planner's: the solve failed, the clock went back, an unexpected exception, a newer goal
#: (result "superseded").
PLANNER_REASONS = ("solver", "clock_restarted", "internal_error", "superseded")

#: The controller's faults (:mod:`aac_ros.core.safety`; ``fault`` / ``reason`` of its ERROR).
STATE_NOT_FINITE = "state_not_finite"
STATE_OUT_OF_RANGE = "state_out_of_range"
STATE_UNUSABLE = "state_unusable"
STAMP_FROZEN = "stamp_frozen"
STAMP_BACKWARDS = "stamp_backwards"
STAMP_LEAP = "stamp_leap"
CLOCK_RESTARTED = "clock_restarted"
CLOCK_JUMPED = "clock_jumped"
TORQUE_NOT_FINITE = "torque_not_finite"
INTERNAL_ERROR = "internal_error"
POLICY_REJECTED = "policy_rejected"
CONTROLLER_REASONS = (STATE_NOT_FINITE, STATE_OUT_OF_RANGE, STATE_UNUSABLE, STAMP_FROZEN,
                      STAMP_BACKWARDS, STAMP_LEAP, CLOCK_RESTARTED, CLOCK_JUMPED,
                      TORQUE_NOT_FINITE, INTERNAL_ERROR, POLICY_REJECTED)

#: A policy the controller refuses (:class:`aac_ros.core.safety.PolicyRejected`; its ERROR's
#: ``reason`` is ``"<code>: <text>"``).
POLICY_REASONS = ("joint_count", "dt", "horizon", "bounds", "target_out_of_limits",
                  "start_time", "malformed", "size")

#: ``sim_arm``'s: no command for ``command_timeout`` (real time: the safe action), a command
#: with NaN/inf refused, the integration diverged (stopped), commands clipped or undecodable.
SIM_REASONS = ("no_command", "nonfinite_command", "diverged", "bad_command")
#: The time-source check of the planner and controller (WARN ``aac_ros/<node>/time_source``).
TIME_SOURCE_REASONS = ("clock_without_sim_time", "sim_time_without_clock")


def normalize_namespace(namespace: str) -> str:
    """``"arm2"``, ``"/arm2/"`` → ``"/arm2"``; ``""`` or ``"/"`` → ``""`` (no namespace).

    Raises
    ------
    ValueError
        If a part is not a valid ROS name token (letters, digits, ``_``; not starting with a
        digit).
    """
    parts = [p for p in namespace.strip().split("/") if p]
    for p in parts:
        if not (p.replace("_", "a").isalnum() and p.isascii() and not p[0].isdigit()):
            raise ValueError(f"invalid namespace {namespace!r}: {p!r} is not a ROS name token")
    return "/" + "/".join(parts) if parts else ""


def namespace_remaps(namespace: str) -> list[str]:
    """``--ros-args`` arguments that move one stack under ``namespace``.

    The node names (``-r __ns:=/arm2``) and every topic of :data:`STACK_TOPICS` (``-r
    /joint_states:=/arm2/joint_states``, ... ``/clock`` too, so that two lockstep stacks keep
    their own sim time). Empty for no namespace.
    """
    ns = normalize_namespace(namespace)
    if not ns:
        return []
    args = ["-r", f"__ns:={ns}"]
    for topic in STACK_TOPICS:
        args += ["-r", f"{topic}:={ns}{topic}"]
    return args
