"""metrics: energies, task error and hand path/speed against hand-computed values."""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core import metrics
from aac_ros.core.model import ArmModel
from aac_ros.core.simulate import simulate


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


def test_energy_constant_torque():
    tau0 = np.array([3.0, -4.0, 1.0])
    dt, steps = 1e-3, 1500
    tau = np.tile(tau0, (steps, 1))
    assert metrics.energy(tau, dt) == pytest.approx(tau0 @ tau0 * steps * dt, rel=1e-12)  # 26·1.5
    assert metrics.energy(tau, dt) == pytest.approx(39.0, rel=1e-12)


def test_energy_piecewise_by_hand():
    tau = np.array([[1.0, 2.0], [0.0, -1.0], [3.0, 0.0]])
    # (1+4) + (0+1) + (9+0) = 15, times dt = 0.01
    assert metrics.energy(tau, 0.01) == pytest.approx(0.15)
    assert metrics.energy(np.array([2.0, 2.0]), 0.5) == pytest.approx(4.0)  # 1 joint, 2 steps
    with pytest.raises(ValueError, match="dt"):
        metrics.energy(tau, 0.0)


def test_energy_without_gravity_by_hand():
    g = np.array([[5.0, 1.0], [5.0, 1.0]])
    tau = g + np.array([[1.0, 0.0], [0.0, -2.0]])
    assert metrics.energy_without_gravity(tau, g, 0.1) == pytest.approx((1 + 4) * 0.1)
    assert metrics.energy_without_gravity(g, g, 0.1) == 0.0
    assert metrics.energy(tau, 0.1) > metrics.energy_without_gravity(tau, g, 0.1)
    with pytest.raises(ValueError, match="same shape"):
        metrics.energy_without_gravity(tau, g[:1], 0.1)


def test_gravity_share_of_a_simulated_hold(arm):
    """Holding the arm still by gravity compensation: all the energy is the gravity share."""
    q0 = np.array([1.2, 0.2, 0.0, 0.9, 0.0, 0.0, 0.0])
    out = simulate(arm, lambda t, q, v: arm.gravity_torque(q), T=0.3, q0=q0)
    e = metrics.energy(out["tau"], 1e-3)
    g0 = arm.gravity_torque(q0)
    assert e == pytest.approx(g0 @ g0 * 0.3, rel=1e-3)
    assert metrics.energy_without_gravity(out["tau"], out["gravity"], 1e-3) < 1e-20


def test_task_error_by_hand():
    dt = 0.01
    xi = np.array([0.5, -0.2])
    q = np.tile(xi + np.array([0.1, 0.2]), (100, 1))      # constant error (0.1, 0.2) rad
    mask = np.zeros(100, dtype=bool)
    mask[70:] = True                                       # 0.3 s window
    assert metrics.task_error(q, xi, mask, dt) == pytest.approx((0.01 + 0.04) * 0.3)
    assert metrics.task_error(q, xi, mask, dt, weight=[2.0, 0.0]) == pytest.approx(0.02 * 0.3)
    assert metrics.task_error(q, xi, np.zeros(100), dt) == 0.0
    # per-step targets equal to q: no error
    assert metrics.task_error(q, q, mask, dt) == 0.0
    # one joint, per-step targets
    assert metrics.task_error(np.ones(4), np.zeros(4), [0, 1, 1, 0], 0.5) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="window_mask"):
        metrics.task_error(q, xi, mask[:50], dt)
    with pytest.raises(ValueError, match="target"):
        metrics.task_error(q, np.zeros(3), mask, dt)


def test_hand_path_matches_model(arm):
    rng = np.random.default_rng(0)
    q = rng.uniform(arm.position_lower, arm.position_upper, size=(5, 7))
    path = metrics.hand_path(arm, q)
    assert path.shape == (5, 3)
    for row, p in zip(q, path):
        np.testing.assert_allclose(p, arm.hand_position(row))
    with pytest.raises(ValueError, match="joints"):
        metrics.hand_path(arm, np.zeros((3, 6)))


def test_speed_of_a_shoulder_swing_is_omega_times_radius(arm):
    """Only shoulder flexion at ω: the hand moves on a circle of radius R = hand distance."""
    dt, omega = 1e-3, 1.5
    t = np.arange(500) * dt
    q = np.zeros((500, 7))
    q[:, 0] = omega * t
    path = metrics.hand_path(arm, q)
    radius = np.linalg.norm(arm.hand_position(np.zeros(7)))
    speed = metrics.speed_profile(path, dt)
    np.testing.assert_allclose(speed, omega * radius, rtol=1e-5)


def test_minimum_jerk_speed_profile_is_bell_shaped():
    dt, duration = 1e-3, 0.8
    a, b = np.array([0.1, -0.2, 0.0]), np.array([0.4, 0.2, 0.0])
    tn = np.arange(int(duration / dt) + 1) * dt / duration
    shape = 10 * tn ** 3 - 15 * tn ** 4 + 6 * tn ** 5
    xyz = a + shape[:, None] * (b - a)
    speed = metrics.speed_profile(xyz, dt)
    dist = np.linalg.norm(b - a)                          # 0.5 m
    exact = dist / duration * (30 * tn ** 2 - 60 * tn ** 3 + 30 * tn ** 4)
    np.testing.assert_allclose(speed, exact, atol=3e-5)  # O(dt²) difference error
    t_peak, v_peak = metrics.speed_peak(speed, dt)
    assert t_peak == pytest.approx(duration / 2, abs=dt)
    assert v_peak == pytest.approx(1.875 * dist / duration, rel=1e-5)
    s, d = metrics.project_on_line(xyz, a, b)
    np.testing.assert_allclose(s, shape, atol=1e-12)
    np.testing.assert_allclose(d, 0.0, atol=1e-12)


def test_project_on_line_off_line_point():
    s, d = metrics.project_on_line([[1.0, 2.0, 0.0]], [0, 0, 0], [2, 0, 0])
    assert s[0] == pytest.approx(0.5) and d[0] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="coincide"):
        metrics.project_on_line([[0, 0, 0]], [1, 1, 1], [1, 1, 1])
    with pytest.raises(ValueError, match="3 samples"):
        metrics.speed_profile(np.zeros((2, 3)), 0.01)
