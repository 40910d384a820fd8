"""The stack's topic names, and the remaps that give one stack its own namespace.

The nodes' ``*_topic`` parameters default to these names (absolute, as ros2_control's
``/joint_states``); their types and QoS are listed in docs/nodes.md ("Topics").
"""
from __future__ import annotations

JOINT_STATES = "/joint_states"
COMMANDS = "/effort_controller/commands"
CLOCK = "/clock"
GOAL = "/aac/goal"
GOAL_POINT = "/aac/goal_point"
POLICY = "/aac/policy"
PLAN = "/aac/plan"
RECORDER_PROGRESS = "/aac/recorder/progress"
MARKERS = "/aac/markers"
VIZ_PLAN_STATE = "/aac/viz/plan_state"
VIZ_EFFORT_LIMIT = "/aac/viz/effort_limit"
DIAGNOSTICS = "/diagnostics"

#: The topics that belong to one stack (one arm); ``/diagnostics`` and ``/rosout`` are shared
#: by every stack, as in any ROS system.
STACK_TOPICS = (JOINT_STATES, COMMANDS, CLOCK, GOAL, GOAL_POINT, POLICY, PLAN,
                RECORDER_PROGRESS, MARKERS, VIZ_PLAN_STATE, VIZ_EFFORT_LIMIT)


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
