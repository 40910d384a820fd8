"""Unit tests of goal validation and goal YAML parsing (aac_ros.core.goal; no ROS)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from aac_ros.core.goal import (REASONS, STATE_REASONS, GoalRejected, parse_goal_file,
                               parse_goals, validate_goal, validate_state)
from aac_ros.errors import UserError

NAMES = ["a", "b", "c"]
LOWER = np.array([-1.0, 0.0, -2.0])
UPPER = np.array([1.0, 2.0, 2.0])


def check(joint_names=NAMES, positions=([0.1, 0.5, -0.3],), times=(0.8,), **kw):
    args = dict(model_joint_names=NAMES, lower=LOWER, upper=UPPER, now=100.0,
                max_horizon=5.0, start_tolerance=0.1, window=0.3)
    args.update(kw)
    return validate_goal(joint_names, list(positions), list(times), **args)


def rejected(reason: str, **kw) -> str:
    with pytest.raises(GoalRejected) as info:
        check(**kw)
    assert info.value.reason == reason, str(info.value)
    assert isinstance(info.value, ValueError)
    text = str(info.value)
    assert "\n" not in text and text
    return text


def test_valid_goal_is_reordered_to_model_order_and_start_resolved():
    goal = check(joint_names=["c", "a", "b"], positions=[[-0.3, 0.1, 0.5], [1.0, -1.0, 2.0]],
                 times=[0.5, 1.2], goal_id="g1")
    np.testing.assert_array_equal(goal.targets, [[0.1, 0.5, -0.3], [-1.0, 2.0, 1.0]])
    np.testing.assert_array_equal(goal.times, [0.5, 1.2])
    assert goal.start_time == 100.0  # zero/None = now
    assert goal.goal_id == "g1"
    np.testing.assert_array_equal(goal.final_target, [-1.0, 2.0, 1.0])
    assert check(start_time=100.05).start_time == 100.05  # within tolerance in the past
    assert check(start_time=103.0).start_time == 103.0  # future start


def test_limits_are_inclusive():
    goal = check(positions=[[-1.0, 2.0, 2.0]])
    np.testing.assert_array_equal(goal.targets[0], [-1.0, 2.0, 2.0])


def test_empty():
    rejected("empty", positions=[], times=[])


def test_unknown_joint_is_named():
    assert "'x'" in rejected("unknown_joint", joint_names=["a", "b", "x"])


def test_missing_joint_is_named():
    text = rejected("missing_joint", joint_names=["a", "b"], positions=[[0.1, 0.2]])
    assert "c" in text


def test_duplicate_joint():
    rejected("duplicate_joint", joint_names=["a", "a", "b"])


def test_wrong_length():
    assert "point 1" in rejected("wrong_length", positions=[[0, 0.5, 0], [0, 0.5]],
                                 times=[0.5, 1.0])
    rejected("wrong_length", positions=[[0, 0.5, 0]], times=[0.5, 1.0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_not_finite_position(bad):
    assert "'b'" in rejected("not_finite", positions=[[0.0, bad, 0.0]])


def test_not_finite_time():
    rejected("not_finite", times=[math.nan])


def test_outside_limits_names_joint_and_limits():
    text = rejected("outside_limits", positions=[[0.0, 2.5, 0.0]])
    assert "'b'" in text and "2.5" in text and "[0, 2]" in text
    rejected("outside_limits", positions=[[-1.0001, 1.0, 0.0]])


def test_negative_zero_and_non_increasing_times():
    assert "negative" in rejected("bad_time", times=[-0.1])
    rejected("bad_time", times=[0.0])
    text = rejected("bad_time", positions=[[0, 1, 0], [0, 1, 0]], times=[0.8, 0.8])
    assert "point 1" in text
    rejected("bad_time", positions=[[0, 1, 0], [0, 1, 0]], times=[0.8, 0.5])


def test_times_rounded_to_step_before_checks():
    goal = check(positions=[[0, 1, 0], [0, 1, 0]], times=[0.3004, 0.6], step=1e-3)
    np.testing.assert_allclose(goal.times, [0.3, 0.6], atol=1e-12)
    rejected("bad_time", times=[0.0004], step=1e-3)  # rounds to 0


def test_horizon_counts_task_window():
    check(times=[4.7])  # 4.7 + 0.3 = 5.0 = max_horizon: accepted
    assert "max_horizon" in rejected("horizon", times=[4.8])


def test_start_in_past_beyond_tolerance():
    assert "in the past" in rejected("start_in_past", start_time=99.8)


def test_start_too_late_beyond_max_start_delay():
    assert check(start_time=110.0).start_time == 110.0  # exactly max_start_delay (10 s): fine
    text = rejected("start_too_late", start_time=110.001)
    assert "after now" in text and "max_start_delay 10" in text
    # the stamp of the safety issue: header.stamp.sec = 2^31 - 1
    rejected("start_too_late", start_time=float(2**31 - 1))
    rejected("start_too_late", start_time=100.6, max_start_delay=0.5)
    assert check(start_time=float(2**31 - 1), max_start_delay=math.inf).start_time == 2**31 - 1
    assert check(start_time=None, max_start_delay=0.0).start_time == 100.0  # zero = now


def test_every_reason_is_covered_by_a_test():
    tested = {"empty", "duplicate_joint", "unknown_joint", "missing_joint", "wrong_length",
              "not_finite", "outside_limits", "bad_time", "horizon", "start_in_past",
              "start_too_late"}
    assert tested == set(REASONS)
    assert "state_not_finite" in STATE_REASONS


def test_validate_state_accepts_a_finite_state():
    validate_state(NAMES, np.array([0.1, 0.2, 0.3]), np.zeros(3))


@pytest.mark.parametrize("which, k", [("position", 1), ("velocity", 2)])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_validate_state_names_the_non_finite_joint(which, k, bad):
    q, v = np.array([0.1, 0.2, 0.3]), np.zeros(3)
    (q if which == "position" else v)[k] = bad
    with pytest.raises(GoalRejected) as info:
        validate_state(NAMES, q, v)
    text = str(info.value)
    assert info.value.reason == "state_not_finite"
    assert f"{which} of {NAMES[k]!r}" in text and "\n" not in text


# ---- YAML -----------------------------------------------------------------------------------

def test_parse_goals_layouts_and_units(tmp_path):
    f = tmp_path / "g.yaml"
    f.write_text("goals:\n"
                 "  - id: r1\n    joints: [b, a]\n    start_delay: 0.2\n"
                 "    points:\n      - {time: 0.8, positions_deg: [90, -45]}\n"
                 "      - {time: 1.5, positions: [0.5, 0.25]}\n"
                 "  - points:\n      - {time: 1.0, target: T3}\n")
    specs = parse_goal_file(f)
    assert [s.goal_id for s in specs] == ["r1", "g#1"]
    assert specs[0].start_delay == 0.2 and specs[1].start_delay == 0.0
    np.testing.assert_allclose(specs[0].points[0]["positions"], [math.pi / 2, -math.pi / 4])
    names, rows, times = specs[0].complete(NAMES, {"a": 0.0, "b": 1.0, "c": -1.5})
    assert names == NAMES and times == [0.8, 1.5]
    np.testing.assert_allclose(rows[0], [-math.pi / 4, math.pi / 2, -1.5])
    np.testing.assert_allclose(rows[1], [0.25, 0.5, -1.5])
    names, rows, _ = specs[1].complete(NAMES, {}, resolve=lambda name: [0.0, 1.0, float(len(name))])
    assert rows == [[0.0, 1.0, 2.0]]
    with pytest.raises(UserError, match="no target table"):
        specs[1].complete(NAMES, {})
    with pytest.raises(UserError, match="no value for joint"):
        specs[0].complete(NAMES, {"a": 0.0})
    # a single goal mapping is also accepted
    assert len(parse_goals({"points": [{"time": 1, "positions": [0, 1, 0]}]})) == 1


def test_unknown_joint_names_pass_through_complete_for_the_planner_to_reject():
    spec = parse_goals({"joints": ["a", "zz"], "points": [{"time": 1, "positions": [0, 1]}]})[0]
    names, rows, _ = spec.complete(NAMES, {"a": 0, "b": 0, "c": 0})
    assert names == ["a", "zz"]
    with pytest.raises(GoalRejected) as info:
        check(joint_names=names, positions=rows)
    assert info.value.reason == "unknown_joint"


@pytest.mark.parametrize("text, fragment", [
    ("goals: [\n  - id: x\n", "invalid YAML at line"),
    ("goals: []\n", "non-empty list"),
    ("goals:\n  - points: [{time: 1}]\n", "exactly one of"),
    ("goals:\n  - points: [{time: one, positions: [1]}]\n", "time must be a number"),
    ("goals:\n  - joints: [a]\n    points: [{time: 1, positions: [1, 2]}]\n", "2 positions for 1"),
    ("goals:\n  - pointz: []\n", "unknown key"),
])
def test_bad_yaml_is_one_line_naming_the_file(tmp_path, text, fragment):
    f = tmp_path / "bad_goal.yaml"
    f.write_text(text)
    with pytest.raises(UserError) as info:
        parse_goal_file(f)
    msg = str(info.value)
    assert msg.startswith(str(f)) and fragment in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="cannot read goal file"):
        parse_goal_file(tmp_path / "nope.yaml")


# ---- hand goals ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def arm():
    from aac_ros.core.model import ArmModel

    return ArmModel.default()


def test_hand_goal_posture_reaches_the_point_near_the_current_posture(arm):
    from aac_ros.core.goal import hand_goal_posture

    q_now = np.array([0.3, 0.4, 0.0, 1.3, 0.0, 0.0, 0.0])
    target = arm.hand_position(q_now) + np.array([0.05, -0.04, 0.06])
    q = hand_goal_posture(arm, target, q_now)
    assert np.linalg.norm(arm.hand_position(q) - target) <= 1e-4          # within 0.1 mm
    assert np.all(q >= arm.position_lower) and np.all(q <= arm.position_upper)
    assert np.abs(q - q_now).max() < 0.6      # a nearby posture, not some far IK branch
    assert arm.root_frame == "base_link"


@pytest.mark.parametrize("xyz, reason, fragment", [
    ([2.0, 0.0, 0.0], "unreachable", "mm away"),
    ([0.3, float("nan"), 0.0], "not_finite", "finite"),
    ([1e308, 1e308, 1e308], "unreachable", "m"),   # finite, but the IK's arithmetic overflows
    ([-1e200, 0.0, 1e200], "unreachable", "m"),
])
def test_hand_goal_posture_rejects_with_a_reason(arm, xyz, reason, fragment):
    from aac_ros.core.goal import hand_goal_posture

    with pytest.raises(GoalRejected) as exc:
        hand_goal_posture(arm, xyz, np.zeros(arm.n))
    assert exc.value.reason == reason and fragment in str(exc.value)
