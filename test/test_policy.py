"""Policy message round trip and the per-tick tracker against the planner's own prediction."""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core import riccati as R
from aac_ros.core.aac_problem import reach_problem
from aac_ros.core.hold import hold_gains
from aac_ros.core.policy import Policy, PolicyTracker


def _plan(n=3, seed=0):
    rng = np.random.default_rng(seed)
    targets = rng.uniform(-1, 1, (2, n))
    pr = reach_problem(targets, [0.3, 0.6], dt=1e-3, window=0.1)
    sol = R.solve(pr)
    pol = Policy.from_solution(sol, pr.y[:, :, 0], targets[-1], plan_id=7, start_ns=12_345_000_000)
    return pr, sol, pol


def test_policy_array_round_trip_is_exact_and_layout_matches_docs():
    pr, sol, pol = _plan()
    arr = pol.to_array("full")
    back = Policy.from_array(arr)
    for name in ("w1", "w2", "xi", "gate", "final_target"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pol, name))
    assert (back.plan_id, back.start_sec, back.start_nanosec, back.dt) == (7, 12, 345_000_000, 1e-3)
    n, T = pol.n, pol.steps
    C = 3 * n + 3
    H = 8 + n + 1
    assert arr[0] == 3.0 and arr[8 + n] == 0 and back.first_step == 0  # a new plan: m0 = 0
    np.testing.assert_array_equal(arr[8:8 + n], pol.final_target)
    # documented addressing: data[H + (k n + j) C + c]
    k, j = 123, 2
    assert arr[H + (k * n + j) * C + 0] == sol.w1[k, j]
    assert arr[H + (k * n + j) * C + 1 + 2 * n + 1] == sol.w2[k, j, 2 * n + 1]
    assert arr[H + (k * n + j) * C + 3 * n + 2] == pr.gate[k]
    assert pol.header_size == H
    dims = Policy.layout_dims(n, T)
    assert dims[0] == ("step", T, T * n * C) and arr.size == H + dims[0][2]


def test_per_joint_layout_is_the_same_policy_in_fewer_values():
    """Version 4 (separable reach): exact round trip, documented addressing, 6 per row."""
    pr, sol, pol = _plan(n=4, seed=3)
    n, T = pol.n, pol.steps
    assert pol.per_joint  # the reach problem is separable: u_j sees joint j's state only
    arr = pol.to_array()  # auto -> per joint
    assert arr[0] == 4.0 and arr[7] == 6
    H, C = 8 + n + 1, 6
    assert arr.size == H + T * n * C
    assert pol.to_array("full").size == H + T * n * (3 * n + 3)
    k, j = 77, 3
    row = arr[H + (k * n + j) * C:H + (k * n + j + 1) * C]
    assert row[0] == sol.w1[k, j]
    assert list(row[1:4]) == [sol.w2[k, j, j], sol.w2[k, j, n + j], sol.w2[k, j, 2 * n + j]]
    assert row[4] == pr.y[k, j, 0] and row[5] == pr.gate[k]
    back = Policy.from_array(arr)
    for name in ("w1", "w2", "xi", "gate", "final_target"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pol, name))
    assert Policy.layout_dims(n, T, pol.coefficients())[0] == ("step", T, T * n * C)
    # the tracker gives bit-identical accelerations from either message
    rng = np.random.default_rng(0)
    trackers = []
    for layout in ("full", "per_joint"):
        tr = PolicyTracker(n, hold_gains(1e-3))
        tr.set_policy(Policy.from_array(pol.to_array(layout)))
        trackers.append(tr)
    for i in range(0, T, 97):
        q, v = rng.normal(size=n), rng.normal(size=n)
        t_ns = pol.start_ns + i * 1_000_000
        a, b = (tr.acceleration(t_ns, q, v).copy() for tr in trackers)
        np.testing.assert_array_equal(a, b)


def test_coupled_policy_keeps_full_rows():
    _, _, pol = _plan(n=3, seed=4)
    pol.w2[10, 0, 4] = 1e-12  # joint 0 now depends on joint 1's integral state
    assert not pol.per_joint
    arr = pol.to_array()
    assert arr[0] == 3.0 and arr[7] == 3 * 3 + 3
    np.testing.assert_array_equal(Policy.from_array(arr).w2, pol.w2)
    with pytest.raises(ValueError, match="couples joints"):
        pol.to_array("per_joint")


@pytest.mark.parametrize("mutate, match", [
    (lambda a: np.where(np.arange(a.size) == 7, 24.0, a), "coefficients"),  # v4 header, v3 C
    (lambda a: np.where(np.arange(a.size) == 8 + 3, -1.0, a), "first step"),
    (lambda a: np.where(np.arange(a.size) == 8 + 3, 2.5, a), "first step"),
    (lambda a: a[:5], "too short"),
    (lambda a: np.concatenate([a, [0.0]]), "expected"),
    (lambda a: np.where(np.arange(a.size) == 20, np.nan, a), "NaN"),
    (lambda a: np.where(np.arange(a.size) == 0, 9.0, a), "version"),
])
def test_bad_policy_messages_are_rejected(mutate, match):
    _, _, pol = _plan()
    with pytest.raises(ValueError, match=match):
        Policy.from_array(mutate(pol.to_array()))


@pytest.mark.parametrize("layout, legacy_version", [("full", 1.0), ("per_joint", 2.0)])
def test_versions_1_and_2_are_read_as_first_step_0(layout, legacy_version):
    """A message of the earlier formats (the same rows, no first-step value) gives the same
    policy, with m0 = 0."""
    _, _, pol = _plan(n=3, seed=5)
    pol = pol.tail(40)                              # m0 = 40 here, not representable in v1/v2
    arr = pol.to_array(layout)
    n = pol.n
    legacy = np.delete(arr, 8 + n)                  # drop the first step
    legacy[0] = legacy_version
    back = Policy.from_array(legacy)
    assert back.first_step == 0 and back.origin_ns == back.start_ns == pol.start_ns
    for name in ("w1", "w2", "xi", "gate", "final_target"):
        np.testing.assert_array_equal(getattr(back, name), getattr(pol, name))


def test_first_step_and_origin_of_tails():
    """A re-plan from step m carries m0 + m; its origin is the plan's start, in every tail."""
    _, _, pol = _plan(n=3, seed=6)
    t1 = pol.tail(100)
    t2 = Policy.from_array(t1.to_array()).tail(50)
    assert (t1.first_step, t2.first_step) == (100, 150)
    assert t2.start_ns == pol.start_ns + 150 * 1_000_000
    assert pol.origin_ns == t1.origin_ns == t2.origin_ns == pol.start_ns
    back = Policy.from_array(t2.to_array())
    assert back.first_step == 150 and back.origin_ns == pol.start_ns


def test_tracker_reproduces_expected_trajectory_on_exact_double_integrator():
    """Feeding the tracker the states of an exact ZOH plant gives the plan's mean trajectory."""
    pr, sol, pol = _plan(n=3, seed=1)
    n = pr.n
    x0 = np.concatenate([np.array([0.2, -0.1, 0.05]), np.zeros(n), np.array([0.1, 0.0, -0.2])])
    X = sol.expected_trajectory(x0)
    tr = PolicyTracker(n, hold_gains(1e-3))
    tr.set_policy(pol)
    q, v = x0[:n].copy(), x0[2 * n:].copy()
    h = 1e-3
    for k in range(pol.steps):
        u = tr.acceleration(pol.start_ns + k * 1_000_000, q, v).copy()
        assert tr.mode == "tracking" and tr.step == k
        np.testing.assert_allclose(tr._integral, X[k + 1, n:2 * n], atol=1e-12)
        q, v = q + h * v + h * h / 2 * u, v + h * u
        np.testing.assert_allclose(q, X[k + 1, :n], atol=1e-10)
    # after the plan: hold the final target, mode switches
    tr.acceleration(pol.start_ns + pol.steps * 1_000_000, q, v)
    assert tr.mode == "holding"
    np.testing.assert_array_equal(tr.hold_target, pol.final_target)


def test_tracker_holds_without_plan_and_enters_late_plans_at_the_right_step():
    _, _, pol = _plan()
    tr = PolicyTracker(pol.n, hold_gains(1e-3))
    q0 = np.array([0.3, 0.2, 0.1])
    u = tr.acceleration(0, q0, np.zeros(3))
    assert tr.mode == "holding" and np.allclose(u, 0) and np.allclose(tr.hold_target, q0)
    # displaced from the held posture: restoring acceleration
    u = tr.acceleration(1_000_000, q0 + 0.01, np.zeros(3))
    assert np.all(u < 0)
    tr.set_policy(pol)
    tr.acceleration(pol.start_ns - 5_000_000, q0, np.zeros(3))
    assert tr.mode == "holding"          # plan not started yet: keep holding
    tr.acceleration(pol.start_ns + 250 * 1_000_000 + 300_000, q0, np.zeros(3))
    assert tr.mode == "tracking" and tr.step == 250


def test_hold_regulator_converges_on_exact_plant():
    tr = PolicyTracker(2, hold_gains(1e-3))
    target = np.array([0.5, -0.4])
    tr.set_hold_target(target)
    q, v, h = np.zeros(2), np.zeros(2), 1e-3
    for k in range(6000):
        u = tr.acceleration(k * 1_000_000, q, v).copy()
        q, v = q + h * v + h * h / 2 * u, v + h * u
    np.testing.assert_allclose(q, target, atol=1e-4)


def test_plan_goal_is_reach_problem_solve_and_policy():
    """:func:`plan_goal` (planner node, ``aac-ros plan``, the study) is exactly the three steps."""
    from aac_ros.core.aac_problem import ReachWeights
    from aac_ros.core.planning import plan_goal

    rng = np.random.default_rng(4)
    targets = rng.uniform(-1, 1, (2, 3))
    w = ReachWeights(p_angle=1e5, q=2.0)
    for fast in (True, False):
        plan = plan_goal(targets, [0.3, 0.6], targets[-1], dt=1e-3, window=0.1, weights=w,
                         noise_c=1.5, discount=4.0, fast=fast, plan_id=9, start_ns=7_000_000_001)
        pr = reach_problem(targets, [0.3, 0.6], dt=1e-3, window=0.1, weights=w, noise_c=1.5,
                           discount=4.0)
        sol = R.solve(pr, fast=fast)
        pol = Policy.from_solution(sol, pr.y[:, :, 0], targets[-1], 9, 7_000_000_001)
        assert np.array_equal(plan.policy.to_array("full"), pol.to_array("full"))
        assert np.array_equal(plan.solution.s, sol.s) and np.array_equal(plan.problem.gate, pr.gate)
