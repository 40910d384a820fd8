"""The compiled per-tick kernels (aac_ros/core/tick.py) against the laws written out in numpy."""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core import tick

H = 1e-3


@pytest.mark.parametrize("n, sigma", [(1, 0.0), (3, 1.0), (7, 0.35)])
def test_track_step_is_the_affine_law_and_the_zoh_integral(n, sigma):
    rng = np.random.default_rng(n)
    w1, w2 = rng.normal(size=n), rng.normal(size=(n, 3 * n))
    xi, q, v = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    integral = rng.normal(size=n)
    x = np.concatenate([np.full(n, np.nan), integral, np.full(n, np.nan)])  # θ, θ̇ get written
    u = np.full(n, np.nan)
    tick.track_step(w1, w2, xi, sigma, H, q, v, x, u)
    x_ref = np.concatenate([q, integral, v])
    u_ref = w1 + w2 @ x_ref
    np.testing.assert_allclose(u, u_ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(x[:n], q)
    np.testing.assert_array_equal(x[2 * n:], v)
    integral_ref = integral + sigma * (H * (q - xi) + H**2 / 2 * v + H**3 / 6 * u_ref)
    np.testing.assert_allclose(x[n:2 * n], integral_ref, rtol=1e-14, atol=1e-16)


def test_hold_step_is_the_regulator_with_a_clamped_integral():
    rng = np.random.default_rng(1)
    n, (K0, K1, K2), limit = 5, (447.0, 1000.0, 31.0), 0.01
    q, v, target = rng.normal(size=n), rng.normal(size=n), rng.normal(size=n)
    integral = np.array([0.0, 0.009, -0.009, 0.5, -0.5])  # two already beyond the clamp
    ib = integral.copy()
    u = np.zeros(n)
    tick.hold_step(K0, K1, K2, H, limit, q, v, target, ib, u)
    e = q - target
    u_ref = -K0 * e - K1 * integral - K2 * v
    np.testing.assert_allclose(u, u_ref, rtol=1e-14)
    ib_ref = np.clip(integral + H * e + H**2 / 2 * v + H**3 / 6 * u_ref, -limit, limit)
    np.testing.assert_allclose(ib, ib_ref, rtol=1e-14, atol=1e-18)
    assert np.abs(ib).max() <= limit


def test_midstep_state_and_clip_count():
    rng = np.random.default_rng(2)
    q, v, u = rng.normal(size=4), rng.normal(size=4), rng.normal(size=4) * 100
    qm, vm = np.zeros(4), np.zeros(4)
    tick.midstep_state(H, q, v, u, qm, vm)
    np.testing.assert_allclose(qm, q + H / 2 * v + H**2 / 8 * u, rtol=1e-15)
    np.testing.assert_allclose(vm, v + H / 2 * u, rtol=1e-15)
    raw = np.array([-5.0, -1.0, 0.5, 2.0, 1.5])
    lo, hi = np.full(5, -1.5), np.full(5, 1.5)
    out = np.zeros(5)
    k = tick.clip_count(raw, lo, hi, out)
    assert k == 2  # -5 and 2; the bound itself is not clipped
    np.testing.assert_array_equal(out, np.clip(raw, lo, hi))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_clip_count_refuses_non_finite_torque(bad):
    """NaN compares false with both bounds: the clip must not let it (or ±inf) through."""
    raw = np.array([0.5, bad, 3.0])
    out = np.full(3, 7.0)
    assert tick.clip_count(raw, np.full(3, -1.0), np.full(3, 1.0), out) == -1
    np.testing.assert_array_equal(out, 0.0)


def test_state_check_classifies_like_numpy():
    rng = np.random.default_rng(3)
    n = 6
    lo, hi, vmax = np.full(n, -1.0), np.full(n, 2.0), np.full(n, 5.0)
    for _ in range(500):
        q = rng.uniform(-1.5, 2.5, n)
        v = rng.uniform(-6, 6, n)
        if rng.random() < 0.2:
            bad = rng.choice([np.nan, np.inf, -np.inf])
            (q if rng.random() < 0.5 else v)[rng.integers(n)] = bad
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            ref = tick.STATE_NOT_FINITE
        elif ((q < lo) | (q > hi)).any():
            ref = tick.STATE_POSITION_OUT_OF_RANGE
        elif (np.abs(v) > vmax).any():
            ref = tick.STATE_VELOCITY_OUT_OF_RANGE
        else:
            ref = tick.STATE_OK
        assert tick.state_check(q, v, lo, hi, vmax) == ref
