"""Random malformed (and some valid) goals into one running lockstep stack (hypothesis).

Properties: the planner never dies; every goal gets exactly one answer on ``/diagnostics``
keyed by its goal id (``header.frame_id``): a plan (then a policy arrives) or a rejection with
one of the documented reasons; the answer agrees with the core validator
(:func:`aac_ros.core.goal.validate_goal`) on *whether* the goal is acceptable.
"""
from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aac_ros.core.goal import REASONS, GoalRejected, validate_goal
from ros_harness import (Stack, goal_ack, is_rejection, model, policies_since,
                         reason_of)


M = model()
NAMES = list(M.joint_names)
N = M.n
LO, HI = np.asarray(M.position_lower), np.asarray(M.position_upper)
IDS = itertools.count()


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("prop_stack"), probe_kw={"commands": False})
    try:
        s.wait_running()
        assert s.probe.wait_planner_ready(180), s.logs()
        yield s
    finally:
        s.close()


weird = st.sampled_from([math.nan, math.inf, -math.inf, 1e6, -1e6, 10.0])


@st.composite
def goals(draw):
    """(joint_names, rows, times): mostly small corruptions of a valid goal."""
    names = list(NAMES)
    m = draw(st.sampled_from([1, 2, 1, 3, 0, 1]))
    rows = []
    for _ in range(m):
        frac = np.array(draw(st.lists(st.floats(0.2, 0.8), min_size=N, max_size=N)))
        rows.append(list(LO + frac * (HI - LO)))
    t, times = 0.0, []
    for _ in range(m):
        t += draw(st.floats(0.2, 0.8))
        times.append(round(t, 3))
    corruption = draw(st.sampled_from(
        ["none", "none", "rename", "drop_joint", "swap_joints", "short_row", "weird_value",
         "time_order", "negative_time", "long_horizon", "zero_time"]))
    if corruption == "rename":
        names[draw(st.integers(0, N - 1))] += draw(st.sampled_from(["_x", "2", " "]))
    elif corruption == "drop_joint":
        k = draw(st.integers(0, N - 1))
        names.pop(k)
        rows = [r[:k] + r[k + 1:] for r in rows]
    elif corruption == "swap_joints":  # valid: any joint order is accepted
        i, j = draw(st.integers(0, N - 1)), draw(st.integers(0, N - 1))
        names[i], names[j] = names[j], names[i]
        for r in rows:
            r[i], r[j] = r[j], r[i]
    elif corruption == "short_row" and rows:
        rows[draw(st.integers(0, len(rows) - 1))].pop()
    elif corruption == "weird_value" and rows:
        rows[draw(st.integers(0, len(rows) - 1))][draw(st.integers(0, N - 1))] = draw(weird)
    elif corruption == "time_order" and len(times) >= 2:
        times[0], times[-1] = times[-1], times[0]
    elif corruption == "negative_time" and times:
        times[0] = -times[0]
    elif corruption == "long_horizon" and times:
        times[-1] = 500.0
    elif corruption == "zero_time" and times:
        times[0] = 0.0
    # a JointTrajectory point carries its positions and its time together
    k = min(len(rows), len(times))
    return names, rows[:k], times[:k]


def _offline_verdict(names, rows, times) -> str | None:
    """None if the core validator accepts the goal, else its reason (independent of the stack)."""
    try:
        validate_goal(names, rows, times, model_joint_names=NAMES, lower=LO, upper=HI, now=10.0,
                      start_time=None, max_horizon=10.0, window=0.3)
    except GoalRejected as exc:
        return exc.reason
    return None


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(goal=goals())
def test_every_goal_gets_a_plan_or_a_rejection(stack, goal):
    names, rows, times = goal
    probe = stack.probe
    gid = f"prop-{next(IDS)}"
    since = probe.send_goal(names, rows, times, goal_id=gid)
    ack = goal_ack(probe, gid, timeout=30, since=since)
    assert ack is not None, f"no answer to {gid}: {goal}\n{stack.logs()}"
    assert stack.alive("planner"), stack.logs()
    expected = _offline_verdict(names, rows, times)
    if is_rejection(ack):
        assert reason_of(ack) in REASONS + ("solver",), ack
        # the horizon limit is the planner's parameter: only that may differ from our guess
        assert expected is not None or reason_of(ack) == "horizon", (goal, ack)
    else:
        assert expected is None or expected == "horizon", (goal, ack, expected)
        assert probe.wait_for(lambda: policies_since(probe, since), 30), f"no policy for {gid}"
    # exactly one answer per goal
    time.sleep(0.05)
    with probe.lock:
        answers = [s for s in probe.statuses if s.values.get("goal_id") == gid
                   and "planner" in s.name]
    assert len(answers) == 1, answers
