"""CTC, minimum-jerk planning and the PID grid search (aac_ros.core.baselines)."""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from aac_ros.core.baselines import (CTC, GainResult, Reference, grid_search_pid,
                                    hand_line_minimum_jerk, minimum_jerk, minimum_jerk_scalar,
                                    routh_hurwitz_stable)
from aac_ros.core.model import ArmModel
from aac_ros.core.simulate import Simulator

POSTURE = np.array([0.6, 0.2, 0.6, 1.4, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


@pytest.fixture(scope="module")
def endpoints(arm):
    q0 = arm.inverse_kinematics([0.32, 0.05, -0.25], POSTURE, tol=1e-10)
    q1 = arm.inverse_kinematics([0.45, 0.20, -0.25], q0, tol=1e-10)
    return q0, q1


def run(arm, ctc: CTC, q0, steps: int, noise: float = 0.0, seed: int = 0):
    sim = Simulator(arm, dt=ctc.dt, noise_c=noise, seed=seed, q0=q0)
    Q = np.empty((steps + 1, arm.n))
    TAU = np.empty((steps, arm.n))
    for k in range(steps):
        Q[k] = sim.q
        TAU[k] = ctc.step(k, sim.q, sim.v)
        sim.step(TAU[k])
    Q[steps] = sim.q
    return Q, TAU


# ------------------------------------------------------------------------ minimum jerk
def test_minimum_jerk_matches_formula_and_boundary_conditions():
    T = 0.7
    t = np.linspace(0, T, 701)
    q0, q1 = np.array([0.1, -0.3]), np.array([0.9, 0.5])
    q, qd, qdd = minimum_jerk(q0, q1, T, t)
    tau = t / T
    expected = q0 + (10 * tau**3 - 15 * tau**4 + 6 * tau**5)[:, None] * (q1 - q0)
    np.testing.assert_allclose(q, expected, atol=1e-14)
    np.testing.assert_allclose(q[0], q0)
    np.testing.assert_allclose(q[-1], q1)
    for end in (0, -1):
        np.testing.assert_allclose(qd[end], 0.0, atol=1e-12)
        np.testing.assert_allclose(qdd[end], 0.0, atol=1e-9)
    # derivatives agree with finite differences of the positions (independent check)
    dt = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(q, dt, axis=0)[1:-1], qd[1:-1],
                               atol=1e-4)  # O(dt²) FD error
    np.testing.assert_allclose(np.gradient(qd, dt, axis=0)[1:-1], qdd[1:-1], atol=1e-3)
    # symmetric bell: peak speed 1.875 D/T at mid-time
    s, sd, _ = minimum_jerk_scalar(T, t)
    assert abs(t[np.argmax(sd)] - T / 2) < 1e-9 and sd.max() == pytest.approx(1.875 / T)
    # outside [0, T] the path rests at the end points
    qa, qda, _ = minimum_jerk(q0, q1, T, np.array([-0.1, T + 0.2]))
    np.testing.assert_allclose(qa, [q0, q1])
    np.testing.assert_allclose(qda, 0.0)
    with pytest.raises(ValueError, match="duration"):
        minimum_jerk(q0, q1, 0.0, t)


def test_hand_line_minimum_jerk_is_straight(arm, endpoints):
    q0, _ = endpoints
    h0 = arm.hand_position(q0)
    h1 = np.array([0.27, -0.12, -0.25])
    path = hand_line_minimum_jerk(arm, q0, None, h1, 0.8, 1e-3)
    hand = np.array([arm.hand_position(q) for q in path.q])     # forward kinematics
    u = (h1 - h0) / np.linalg.norm(h1 - h0)
    rel = hand - h0
    deviation = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    assert deviation.max() <= 1e-3
    assert np.linalg.norm(hand[-1] - h1) < 1e-6 and np.linalg.norm(hand[0] - h0) < 1e-6
    np.testing.assert_allclose(path.qd[0], 0.0)
    np.testing.assert_allclose(path.qd[-1], 0.0)
    # progress along the line follows the minimum-jerk profile
    s, _, _ = minimum_jerk_scalar(0.8, path.t)
    np.testing.assert_allclose(rel @ u / np.linalg.norm(h1 - h0), s, atol=1e-6)
    # the joint velocities are consistent with the hand velocity: J q̇ = ḣ
    k = len(path.t) // 2
    hdot = np.gradient(hand, 1e-3, axis=0)[k]
    np.testing.assert_allclose(arm.hand_jacobian(path.q[k]) @ path.qd[k], hdot, atol=1e-4)


# ------------------------------------------------------------------------ CTC
def test_ctc_law_is_paper_eq29(arm, endpoints):
    """τ = M(ξ̈ + Kp e + Kv ė + Ki ē) − N computed from M and C v + g separately."""
    q0, q1 = endpoints
    ref = Reference.minimum_jerk(q0, q1, 0.5, 0.3, 1e-3)
    ctc = CTC(300.0, 35.0, 50.0, ref, arm, effort_limit=np.full(arm.n, np.inf), integral="full")
    rng = np.random.default_rng(3)
    q = q0 + 0.05 * rng.standard_normal(arm.n)
    v = 0.3 * rng.standard_normal(arm.n)
    k = 200
    tau = ctc.step(k, q, v).copy()
    xi, xd, xdd = ref.xi[k], ref.xi_dot[k], ref.xi_ddot[k]
    e = xi - q
    ebar = e * ref.dt            # first call: one rectangle
    u = xdd + 300.0 * e + 35.0 * (xd - v) + 50.0 * ebar
    expected = arm.mass_matrix(q) @ u + arm.nonlinear_effects(q, v)
    np.testing.assert_allclose(tau, expected, rtol=1e-10, atol=1e-10)


def test_ctc_integral_only_in_window_by_default(arm, endpoints):
    q0, q1 = endpoints
    ref = Reference.step(q1, 0.5, 0.3, 1e-3)
    win = CTC(100.0, 20.0, 10.0, ref, arm)
    full = CTC(100.0, 20.0, 10.0, ref, arm, integral="full", integral_limit=0.01)
    for k in range(400):                      # in flight
        win.step(k, q0, np.zeros(arm.n))
        full.step(k, q0, np.zeros(arm.n))
    np.testing.assert_array_equal(win.e_bar, 0.0)
    assert np.max(np.abs(full.e_bar)) == pytest.approx(0.01)   # wound up, clamped
    for k in range(500, 510):                 # in the window
        win.step(k, q0, np.zeros(arm.n))
    np.testing.assert_allclose(win.e_bar, 10 * (q1 - q0) * 1e-3)


def test_ctc_tracks_minimum_jerk_on_noiseless_arm(arm, endpoints):
    q0, q1 = endpoints
    flight, window, dt = 0.6, 0.2, 1e-3
    ref = Reference.minimum_jerk(q0, q1, flight, window, dt)
    ctc = CTC(400.0, 40.0, 0.0, ref, arm)
    Q, TAU = run(arm, ctc, q0, ref.steps)
    err = np.abs(Q[:-1] - ref.xi)
    assert err.max() < 1e-3                   # rad, throughout the move
    assert np.abs(Q[-1] - q1).max() < 1e-4
    assert ctc.saturation_count == 0
    # the feed-forward does the work: the torque is close to rnea(ξ, ξ̇, ξ̈) along the path
    ff = np.array([pin.rnea(arm.model, arm.model.createData(), ref.xi[k], ref.xi_dot[k],
                            ref.xi_ddot[k]) for k in range(0, ref.steps, 50)])
    np.testing.assert_allclose(TAU[::50], ff, atol=0.05 * np.abs(ff).max())


def test_ctc_saturation_respected(arm, endpoints):
    q0, q1 = endpoints
    ref = Reference.step(q1, 0.4, 0.2, 1e-3)
    limit = np.array([20.0, 20.0, 15.0, 10.0, 2.0, 3.0, 3.0])
    ctc = CTC(5000.0, 150.0, 0.0, ref, arm, effort_limit=limit)
    Q, TAU = run(arm, ctc, q0, ref.steps)
    assert np.all(np.abs(TAU) <= limit + 1e-12)
    assert ctc.saturation_count > 0
    assert np.any(np.isclose(np.abs(TAU), limit))
    # the saturated torque is the clipped eq. 29 torque (recomputed at one step)
    ctc2 = CTC(5000.0, 150.0, 0.0, ref, arm, effort_limit=limit)
    raw = arm.inverse_dynamics(Q[0], np.zeros(arm.n), 5000.0 * (q1 - Q[0]))
    np.testing.assert_allclose(ctc2.step(0, Q[0], np.zeros(arm.n)), np.clip(raw, -limit, limit))


def test_ctc_rejects_bad_input(arm, endpoints):
    q0, q1 = endpoints
    ref = Reference.step(q1, 0.4, 0.2, 1e-3)
    with pytest.raises(ValueError, match="integral"):
        CTC(1.0, 1.0, 0.0, ref, arm, integral="sometimes")
    with pytest.raises(ValueError, match="gains"):
        CTC(-1.0, 1.0, 0.0, ref, arm)


# ------------------------------------------------------------------------ grid search
@pytest.mark.parametrize("kp,kv,ki", [(100, 20, 0), (100, 20, 1000), (100, 20, 3000), (1, 0.5, 1),
                                      (1e4, 3, 2e4)])
def test_routh_hurwitz_matches_roots(kp, kv, ki):
    coeffs = [1, kv, kp, ki] if ki > 0 else [1, kv, kp]
    stable = bool(np.all(np.real(np.roots(coeffs)) < 0))
    assert routh_hurwitz_stable(kp, kv, ki) == stable


def test_grid_search_refines_a_known_optimum():
    """Hierarchical refinement gets closer to the minimum than the coarse grid alone."""
    opt = np.log([300.0, 35.0])

    def evaluate(kp, kv, ki):
        err = float(np.sum((np.log([kp, kv]) - opt) ** 2) + 1e-3 * ki)
        return GainResult(kp, kv, ki, err, ok=kp < 5e3)   # "saturates" above 5000

    grid = dict(kp_grid=[10.0, 100.0, 1000.0, 1e4], kv_grid=[3.0, 10.0, 30.0, 100.0],
                ki_grid=[0.0, 10.0])
    coarse = grid_search_pid(evaluate, **grid, levels=0)
    fine = grid_search_pid(evaluate, **grid, levels=3, start=(10.0, 3.0, 0.0))
    assert fine.best.error < coarse.best.error
    assert fine.best.Kp < 5e3 and fine.best.Ki == 0.0
    assert abs(math.log(fine.best.Kp / 300.0)) < math.log(10) / 8
    assert fine.start.gains == (10.0, 3.0, 0.0) and fine.best.error <= fine.start.error
    assert not any(r.reason == "routh-hurwitz" for r in fine.history)   # Ki small here
    with pytest.raises(RuntimeError, match="no feasible"):
        grid_search_pid(lambda kp, kv, ki: GainResult(kp, kv, ki, 1.0, ok=False, reason="x"),
                        [1.0], [1.0], [0.0])


def test_grid_search_on_the_arm_improves_and_respects_limits(arm, endpoints):
    """Real simulation: the search beats its start gains and never returns saturating gains."""
    q0, q1 = endpoints
    flight, window, dt = 0.4, 0.15, 1e-3
    ref = Reference.step(q1, flight, window, dt)
    limit = arm.effort_limit
    max_sat = 0.01
    log = {}

    def evaluate(kp, kv, ki):
        ctc = CTC(kp, kv, ki, ref, arm)
        Q, TAU = run(arm, ctc, q0, ref.steps, noise=1.0, seed=7)
        frac = ctc.saturation_count / (ref.steps * arm.n)
        log[(kp, kv, ki)] = (frac, np.abs(TAU).max(axis=0))
        mask = ref.window
        err = float(np.sum((Q[:-1][mask] - q1) ** 2) * dt)
        if not np.all(np.isfinite(Q)) or np.abs(Q - q1).max() > 5:
            return GainResult(kp, kv, ki, math.inf, ok=False, reason="unstable")
        if frac > max_sat:
            return GainResult(kp, kv, ki, math.inf, ok=False, reason="saturation")
        return GainResult(kp, kv, ki, err, float(np.sum(TAU**2) * dt))

    res = grid_search_pid(evaluate, [30.0, 300.0, 3000.0], [10.0, 60.0], [0.0], levels=1,
                          start=(10.0, 5.0, 0.0))
    assert res.best.error < res.start.error
    assert res.best.ok and log[res.best.gains][0] <= max_sat
    assert np.all(log[res.best.gains][1] <= limit + 1e-9)
    assert any(r.reason == "saturation" for r in res.history)       # Kp = 3000 on a step
    assert all(r.error >= res.best.error for r in res.history if r.ok)
