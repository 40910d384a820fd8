"""Offset-free re-planning (:mod:`aac_ros.core.offset_free`) against independent computations.

In the exact ZOH model of the planner with a known constant acceleration disturbance d
injected: the estimate converges to d by the filter's formula; the re-planned closed loop
reaches the target with the end error of the undisturbed plan, the one-plan loop does not.
With d̂ = 0 the re-plan is the plan (1e-12); with the cost on the physical acceleration it is
the plan minus d̂ (the substitution u' = u + d̂); the drift added is exactly B d̂.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from aac_ros.core import riccati as R
from aac_ros.core.aac_problem import reach_problem, zoh_joint
from aac_ros.core.hold import hold_gains
from aac_ros.core.offset_free import (DisturbanceEstimator, OffsetFreeReplanner, disturbed_tail,
                                      replan_feedforward)
from aac_ros.core.policy import Policy, PolicyTracker


DT = 1e-3
TARGET = np.array([0.5, -0.3, 0.8])
D = np.array([4.0, -6.0, 2.0])          # rad/s², the injected disturbance


@pytest.fixture(scope="module")
def plan():
    problem = reach_problem(TARGET[None, :], [0.6], dt=DT, window=0.3)
    solution = R.solve(problem)
    policy = Policy.from_solution(solution, problem.y[:, :, 0], TARGET, 1, 0)
    return problem, solution, policy, hold_gains(DT)


def _zoh_loop(accel, steps, d):
    """The planner's exact ZOH model with the arm accelerating by u + d: (angles, end error)."""
    q, v = np.zeros(len(d)), np.zeros(len(d))
    Q = np.empty((steps + 1, len(d)))
    for k in range(steps):
        Q[k] = q
        u = np.array(accel(k, q, v))
        q = q + DT * v + DT * DT / 2 * (u + d)
        v = v + DT * (u + d)
    Q[steps] = q
    return Q, float(np.max(np.abs(q - TARGET)))


def _one_plan(policy, hold_K):
    tracker = PolicyTracker(policy.n, hold_K, dt=DT)
    tracker.set_policy(policy)
    return lambda k, q, v: tracker.acceleration(k * 1_000_000, q, v)


@pytest.mark.parametrize("coupled", [False, True])
def test_zero_disturbance_replan_is_the_plan_and_physical_is_the_plan_minus_d(plan, coupled):
    problem, solution, _, _ = plan
    if coupled:
        problem = problem.to_coupled()
        solution = R.solve(problem)
    for m in (1, 10, 300, solution.steps - 1):
        for cost in ("physical", "commanded"):
            w1 = replan_feedforward(problem, solution, m, np.zeros(3), cost)
            np.testing.assert_allclose(w1, solution.w1[m:], rtol=0, atol=1e-12)
        w1 = replan_feedforward(problem, solution, m, D, "physical")
        np.testing.assert_allclose(w1, solution.w1[m:] - D, rtol=0, atol=1e-10)
        # the commanded variant does not simply cancel d̂
        w1 = replan_feedforward(problem, solution, m, D, "commanded")
        assert np.max(np.abs(w1 - (solution.w1[m:] - D))) > 0.1


def test_the_drift_added_is_the_zoh_image_of_a_constant_acceleration(plan):
    problem = plan[0]
    tail = disturbed_tail(problem, 5, D)
    dk = tail.k - problem.k[5:]
    for t in (0, 400, tail.steps - 1):       # in flight (σ = 0) and in the window (σ = 1)
        A3, B3, D3 = zoh_joint(DT, tail.gate[t])
        for j in range(3):
            np.testing.assert_allclose(D3 @ dk[t, j], B3 * D[j], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(tail.omega, problem.omega[5:] - D)
    np.testing.assert_array_equal(disturbed_tail(problem, 5, D, "commanded").omega,
                                  problem.omega[5:])
    assert not np.shares_memory(tail.k, problem.k)     # the plan's problem is not modified


def test_estimator_follows_the_first_order_filter_to_the_disturbance():
    est = DisturbanceEstimator(3, DT, time_constant=0.02)
    alpha = 1 - math.exp(-DT / 0.02)
    rng = np.random.default_rng(0)
    q, v = rng.normal(size=3), rng.normal(size=3)
    for k in range(200):
        est.update(q, v)
        u = rng.normal(size=3) * 10          # any commands: the estimate sees u + d − u
        est.commanded(u)
        q = q + DT * v + DT * DT / 2 * (u + D)
        v = v + DT * (u + D) + rng.normal(size=3) * 1.0 * math.sqrt(DT)  # noise: velocity row
    d_hat = est.update(q, v)
    np.testing.assert_allclose(d_hat, D * (1 - (1 - alpha) ** 200), rtol=1e-6)
    # the velocity row sees the noise c/√h per sample
    est_v = DisturbanceEstimator(3, DT, time_constant=0.02, row="velocity")
    est_v.update(np.zeros(3), np.zeros(3))
    est_v.commanded(np.zeros(3))
    assert est_v.update(np.zeros(3), np.full(3, DT * 5.0)) == pytest.approx(5.0 * alpha)


def test_constant_disturbance_replanned_loop_reaches_the_target_one_plan_does_not(plan):
    problem, solution, policy, hold_K = plan
    T = solution.steps
    Q0, nominal = _zoh_loop(_one_plan(policy, hold_K), T, np.zeros(3))
    _, one_plan = _zoh_loop(_one_plan(policy, hold_K), T, D)
    ends, paths = {}, {}
    for cost in ("physical", "commanded"):
        of = OffsetFreeReplanner(problem, solution, policy, hold_K, DT, cost=cost)
        paths[cost], ends[cost] = _zoh_loop(of.acceleration, T, D)
        assert of.replans == (T - 1) // of.period
        np.testing.assert_allclose(of.d_hat, D, rtol=1e-9)
    assert one_plan > 100 * nominal
    # the physical variant: the nominal end error; its path ends on the nominal one
    assert ends["physical"] < 1.5 * nominal
    np.testing.assert_allclose(paths["physical"][-1], Q0[-1], atol=1e-5)
    # the commanded variant trades the effort against the error: better than one plan only
    assert ends["commanded"] < one_plan / 2
    # without a disturbance the re-planned loop is the one-plan loop
    of = OffsetFreeReplanner(problem, solution, policy, hold_K, DT)
    Q1, _ = _zoh_loop(of.acceleration, T, np.zeros(3))
    np.testing.assert_allclose(Q1, Q0, rtol=0, atol=1e-12)


def test_bad_parameters_are_refused(plan):
    problem, solution, policy, hold_K = plan
    for kw in ({"cost": "torque"}, {"replan_rate": 0.0}, {"time_constant": -1.0},
               {"row": "both"}):
        with pytest.raises(ValueError):
            OffsetFreeReplanner(problem, solution, policy, hold_K, DT, **kw)
    with pytest.raises(ValueError):
        OffsetFreeReplanner(problem, solution, policy, hold_K, 2 * DT)
