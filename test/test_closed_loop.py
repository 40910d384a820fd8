"""AAC + feedback linearisation (Pinocchio) on the simulated human arm, no noise.

The planner predicts with the exact ZOH triple integrator. On the rigid-body arm a torque held
over a 1 ms step cannot keep the acceleration exactly constant (gravity and inertia change with
the posture inside the step), so the checks are:

* one-step prediction: from every measured state x_k, the arm lands on the policy's predicted
  ``A x_k + B u_k + D k_k`` within 1e-6 (rad, rad/s) — the per-step statement of "follows the
  plan", which is what the ZOH model can promise;
* whole trajectory: with the torque evaluated at the mid-step state (``TorqueMap(midstep_dt=h)``)
  the arm stays within 2e-5 rad of the plan's mean trajectory over the whole move, and it reaches
  the target to < 1 mrad; evaluated at the measured state it drifts ~1e-2 rad in flight (where
  AAC's gains are low by design) — measured here, so the README's figures stay honest;
* the identity itself: with the torque re-evaluated inside the step (continuous feedback
  linearisation) the closed loop follows the expected trajectory within 1e-6 at every step.
"""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core import riccati as R
from aac_ros.core.aac_problem import reach_problem, zoh
from aac_ros.core.hold import hold_gains
from aac_ros.core.model import ArmModel, TorqueMap
from aac_ros.core.policy import Policy, PolicyTracker
from aac_ros.core.simulate import Simulator

H = 1e-3


@pytest.fixture(scope="module")
def arm():
    return ArmModel.default()


def _reach(arm, flight=0.6):
    """A 7-joint reach planned from rest: (q0, target, problem, solution, X, policy, tracker)."""
    n = arm.n
    q0 = np.clip(np.array([0.3, 0.4, 0.1, 0.9, 0.2, 0.1, 0.0]),
                 arm.position_lower, arm.position_upper)
    target = np.clip(q0 + np.array([0.4, 0.2, -0.2, 0.5, -0.3, 0.1, 0.1]),
                     arm.position_lower, arm.position_upper)
    problem = reach_problem(target[None], [flight], dt=H, window=0.3)
    solution = R.solve(problem)
    X = solution.expected_trajectory(np.concatenate([q0, np.zeros(2 * n)]))
    policy = Policy.from_solution(solution, problem.y[:, :, 0], target, 1, start_ns=0)
    tracker = PolicyTracker(n, hold_gains(H))
    tracker.set_policy(policy)
    return q0, target, problem, solution, X, policy, tracker


def _run(arm, integrator="rk4", midstep=True, flight=0.6):
    n = arm.n
    q0, target, problem, solution, X, policy, tracker = _reach(arm, flight)
    torque = TorqueMap(arm, midstep_dt=H if midstep else 0.0)
    sim = Simulator(arm, dt=H, integrator=integrator, q0=q0, joint_limit_stop=False)
    T = policy.steps
    one_step = np.zeros(T)
    drift = np.zeros(T + 1)
    for k in range(T):
        sigma = problem.gate[k]
        A, B, D = zoh(H, n, sigma)
        x = np.concatenate([sim.q, tracker._integral, sim.v])
        u = tracker.acceleration(k * 1_000_000, sim.q, sim.v)
        assert tracker.mode == "tracking"
        pred = A @ x + B @ u + D @ solution.k[k]
        sim.step(torque(sim.q, sim.v, u))
        one_step[k] = max(np.abs(sim.q - pred[:n]).max(), np.abs(sim.v - pred[2 * n:]).max())
        drift[k + 1] = np.abs(sim.q - X[k + 1, :n]).max()
    return dict(one_step=one_step, drift=drift, target=target, q=sim.q.copy(), X=X,
                saturated=torque.saturation_count)


@pytest.mark.parametrize("integrator", ["rk4", "gl4"])
def test_feedback_linearised_loop_follows_the_plan(arm, integrator):
    r = _run(arm, integrator, midstep=True)
    assert r["saturated"] == 0
    assert r["one_step"].max() <= 1e-6, r["one_step"].max()
    assert r["drift"].max() <= 2e-5, r["drift"].max()
    assert np.abs(r["X"][-1, :arm.n] - r["target"]).max() < 1e-3     # the plan reaches the target
    assert np.abs(r["q"] - r["target"]).max() < 1e-3                  # and so does the arm


def test_midstep_evaluation_is_what_makes_the_plan_trackable(arm):
    at_state = _run(arm, midstep=False)
    at_mid = _run(arm, midstep=True)
    assert at_state["drift"].max() > 20 * at_mid["drift"].max()
    assert at_state["one_step"].max() > 10 * at_mid["one_step"].max()
    # feedback in the window still gets there
    assert np.abs(at_state["q"] - at_state["target"]).max() < 1e-3


def test_without_gravity_and_coriolis_compensation_the_plan_is_not_followed(arm):
    """Control experiment: τ = M u alone (no N compensation) misses by far more."""
    n = arm.n
    q0 = np.array([0.3, 0.4, 0.1, 0.9, 0.2, 0.1, 0.0])
    target = q0 + 0.2
    problem = reach_problem(target[None], [0.4], dt=H, window=0.1)
    solution = R.solve(problem)
    X = solution.expected_trajectory(np.concatenate([q0, np.zeros(2 * n)]))
    policy = Policy.from_solution(solution, problem.y[:, :, 0], target, 1, start_ns=0)
    tracker = PolicyTracker(n, hold_gains(H))
    tracker.set_policy(policy)
    sim = Simulator(arm, dt=H, q0=q0, joint_limit_stop=False)
    worst = 0.0
    for k in range(policy.steps):
        u = tracker.acceleration(k * 1_000_000, sim.q, sim.v)
        sim.step(arm.mass_matrix(sim.q) @ u)
        worst = max(worst, np.abs(sim.q - X[k + 1, :n]).max())
    assert worst > 1e-2


def test_continuous_feedback_linearisation_follows_the_plan_exactly(arm):
    """The identity behind the plan: with τ(t) = rnea(θ(t), θ̇(t), u_k) re-evaluated inside the
    step (an inner torque loop much faster than 1 kHz), Pinocchio's forward dynamics give
    θ̈ ≡ u_k, so the arm moves exactly as the planner's ZOH triple integrator predicts: the whole
    closed-loop trajectory stays within 1e-6 (rad, rad/s) of the policy's expected trajectory at
    every step. RK4 of that motion (quadratic in t within a step) is exact up to rounding."""
    import pinocchio as pin

    n = arm.n
    pm = arm.model
    pd = pm.createData()
    q0, target, _, _, X, policy, tracker = _reach(arm)

    def accel(q, v, u):  # forward dynamics of the feedback-linearised torque
        return pin.aba(pm, pd, q, v, pin.rnea(pm, pd, q, v, u).copy())

    q, v = q0.copy(), np.zeros(n)
    worst = 0.0
    for k in range(policy.steps):
        u = tracker.acceleration(k * 1_000_000, q, v).copy()
        # RK4 on (q, v) with the torque re-evaluated at every stage
        a1 = accel(q, v, u)
        a2 = accel(q + H / 2 * v, v + H / 2 * a1, u)
        a3 = accel(q + H / 2 * (v + H / 2 * a1), v + H / 2 * a2, u)
        a4 = accel(q + H * (v + H / 2 * a2), v + H * a3, u)
        q = q + H * v + H * H / 6 * (a1 + a2 + a3)
        v = v + H / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        x = np.concatenate([q, tracker._integral, v])
        worst = max(worst, np.abs(x - X[k + 1]).max())
    assert worst <= 1e-6, worst
    assert np.abs(q - target).max() < 1e-3
