"""Simulator: energy conservation, analytic pendulum/ZOH/friction solutions, stops, noise."""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core.model import ArmModel
from aac_ros.core.simulate import Simulator, simulate

G = 9.81
MASS, LEVER, I_COM = 2.0, 0.5, 0.01   # pendulum bob: kg, m (pivot to centre of mass), kg m^2

PENDULUM = """<?xml version="1.0"?>
<robot name="pendulum">
  <link name="base"/>
  <joint name="swing" type="{jtype}">
    <parent link="base"/><child link="bob"/>
    <origin xyz="0 0 0"/><axis xyz="{axis}"/>
    <limit lower="{lo}" upper="{hi}" effort="{effort}" velocity="10"/>
  </joint>
  <link name="bob">
    <inertial><origin xyz="{com}"/><mass value="{mass}"/>
      <inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>
  </link>
</robot>
"""


def _pendulum(tmp_path, axis="0 1 0", jtype="revolute", lo=-3.0, hi=3.0, effort=50.0):
    p = tmp_path / f"pendulum_{axis.replace(' ', '')}_{jtype}.urdf"
    # horizontal axis: bob hangs below the pivot; vertical axis: bob beside it (no gravity torque)
    com = f"{LEVER} 0 0" if axis == "0 0 1" else f"0 0 {-LEVER}"
    p.write_text(PENDULUM.format(jtype=jtype, axis=axis, lo=lo, hi=hi, effort=effort,
                                 com=com, mass=MASS, i=I_COM))
    return ArmModel.from_urdf(p)


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


def _zero_crossing_period(t: np.ndarray, x: np.ndarray) -> float:
    """Mean period from upward zero crossings (linear interpolation)."""
    idx = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    tc = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    assert len(tc) >= 3
    return float(np.mean(np.diff(tc)))


@pytest.mark.parametrize("integrator", ["rk4", "gl4"])
def test_passive_arm_conserves_energy(arm, integrator):
    q0 = np.array([0.8, 0.4, 0.3, 1.0, 0.2, 0.3, -0.1])
    v0 = np.array([1.0, -1.0, 2.0, 1.0, 3.0, -2.0, 1.0])
    sim = Simulator(arm, dt=1e-3, integrator=integrator, q0=q0, v0=v0, joint_limit_stop=False)
    e0 = sim.total_energy()
    energies, kinetic = [], []
    for _ in range(2000):
        sim.step(np.zeros(7))
        energies.append(sim.total_energy())
        kinetic.append(arm.kinetic_energy(sim.q, sim.v))
    assert sim.t == pytest.approx(2.0)
    drift = np.max(np.abs(np.array(energies) - e0))
    scale = max(abs(e0), max(kinetic))
    assert max(kinetic) > 0.1                  # the arm really moved
    assert np.ptp(sim.q - q0) > 0.5
    assert drift / scale <= 1e-6, (drift, scale)
    assert drift / max(kinetic) <= 1e-6


@pytest.mark.parametrize("integrator", ["rk4", "gl4"])
def test_pendulum_small_angle_period(tmp_path, integrator):
    model = _pendulum(tmp_path)
    inertia = I_COM + MASS * LEVER ** 2
    period = 2 * np.pi * np.sqrt(inertia / (MASS * G * LEVER))
    assert model.mass_matrix([0.0])[0, 0] == pytest.approx(inertia)
    out = simulate(model, lambda t, q, v: np.zeros(1), T=3.2 * period, dt=1e-3,
                   integrator=integrator, q0=[0.01])
    measured = _zero_crossing_period(out["t"], out["q"][:, 0])
    assert measured == pytest.approx(period, rel=2e-5)
    # the residual is the finite-amplitude correction 1 + θ0²/16 (= 1 + 6.25e-6 at 0.01 rad)
    assert measured == pytest.approx(period * (1 + 0.01 ** 2 / 16), rel=2e-7)


@pytest.mark.parametrize("integrator", ["rk4", "gl4"])
def test_constant_torque_zoh_exact(tmp_path, integrator):
    """Vertical axis: no gravity torque, so θ(t) = τ t² / (2 I) exactly."""
    model = _pendulum(tmp_path, axis="0 0 1", jtype="continuous")
    inertia = I_COM + MASS * LEVER ** 2
    assert np.allclose(model.gravity_torque([0.4]), 0.0)
    sim = Simulator(model, integrator=integrator, substeps=2)
    for _ in range(500):
        sim.step(np.array([0.3]))
    assert sim.q[0] == pytest.approx(0.3 * 0.5 ** 2 / (2 * inertia), rel=1e-10)
    assert sim.v[0] == pytest.approx(0.3 * 0.5 / inertia, rel=1e-10)
    np.testing.assert_array_equal(sim.last_tau, [0.3])


@pytest.mark.parametrize("integrator", ["rk4", "gl4"])
def test_viscous_friction_decay(tmp_path, integrator):
    model = _pendulum(tmp_path, axis="0 0 1", jtype="continuous")
    inertia = I_COM + MASS * LEVER ** 2
    b = 0.2
    sim = Simulator(model, integrator=integrator, v0=[2.0], friction=b)
    for _ in range(1000):
        sim.step(np.zeros(1))
    assert sim.v[0] == pytest.approx(2.0 * np.exp(-b * 1.0 / inertia), rel=1e-8)
    assert sim.q[0] == pytest.approx(2.0 * inertia / b * (1 - np.exp(-b / inertia)), rel=1e-8)


def test_effort_clipping(tmp_path):
    model = _pendulum(tmp_path, axis="0 0 1", jtype="continuous", effort=1.5)
    sim = Simulator(model)
    sim.step(np.array([10.0]))
    np.testing.assert_array_equal(sim.last_tau, [1.5])
    sim2 = Simulator(model, clip_effort=False)
    sim2.step(np.array([10.0]))
    np.testing.assert_array_equal(sim2.last_tau, [10.0])
    assert sim2.v[0] == pytest.approx(sim.v[0] * 10 / 1.5)


def test_joint_limit_stop_holds_at_the_limit(tmp_path):
    """Constant torque into the upper stop: static penetration τ / k; no stop: passes through."""
    model = _pendulum(tmp_path, axis="0 0 1", lo=-0.5, hi=0.5)
    inertia = I_COM + MASS * LEVER ** 2
    sim = Simulator(model, q0=[0.4])
    k, d = sim.stop_gains(np.array([0.5]))
    assert k[0] == pytest.approx(200.0 ** 2 * inertia)      # > effort/δ = 50 / 0.02
    assert d[0] == pytest.approx(2 * np.sqrt(k[0] * inertia))
    k = k[0]
    qs = []
    for _ in range(3000):
        sim.step(np.array([5.0]))
        qs.append(sim.q[0])
    assert sim.q[0] == pytest.approx(0.5 + 5.0 / k, rel=1e-6)
    assert abs(sim.v[0]) < 1e-6
    # critically damped: overshoot about (v_impact/ω)·e⁻¹ beyond the static penetration
    v_impact = np.sqrt(2 * 5.0 * 0.1 / inertia)
    assert max(qs) - 0.5 < v_impact / 200.0 / np.e * 1.2 + 5.0 / k   # 1.2: damper ramp-in
    free = Simulator(model, q0=[0.4], joint_limit_stop=False)
    for _ in range(3000):
        free.step(np.array([5.0]))
    assert free.q[0] > 5.0


def test_joint_limit_stop_pushes_but_never_pulls(tmp_path):
    model = _pendulum(tmp_path, axis="0 0 1", lo=-0.5, hi=0.5)
    sim = Simulator(model)
    k, d = (float(x[0]) for x in sim.stop_gains(np.array([0.5])))
    assert sim.stop_torque(np.array([0.49]), np.array([3.0]))[0] == 0.0
    assert sim.stop_torque(np.array([0.51]), np.array([0.0]))[0] == pytest.approx(-k * 0.01)
    # leaving the stop fast: the damper would pull, the stop gives zero instead
    assert sim.stop_torque(np.array([0.501]), np.array([-5.0]))[0] == 0.0
    assert sim.stop_torque(np.array([-0.52]), np.array([-1.0]))[0] == pytest.approx(k * 0.02 + d)


def test_human_arm_stops_keep_joints_near_limits(arm):
    """Gravity compensation plus half the effort of one joint, toward either limit, for 1 s.

    Every joint stays within a few degrees of its range (static penetration under full effort
    is at most δ_s = 0.02 rad; the rest is the impact overshoot).
    """
    q0 = np.array([0.5, 0.3, 0.0, 0.8, 0.0, 0.0, 0.0])
    reached = 0
    for i in range(7):
        for sign in (1.0, -1.0):
            sim = Simulator(arm, q0=q0)
            push = np.zeros(7)
            push[i] = sign * 0.5 * arm.effort_limit[i]
            worst = 0.0
            for _ in range(1000):
                sim.step(arm.gravity_torque(sim.q) + push)
                over = np.maximum(sim.q - arm.position_upper, arm.position_lower - sim.q)
                worst = max(worst, float(over.max()))
            assert worst < np.radians(6), (i, sign, np.degrees(worst))
            limit = arm.position_upper[i] if sign > 0 else arm.position_lower[i]
            reached += abs(sim.q[i] - limit) < np.radians(6)
    assert reached >= 10   # most pushed joints end at their stop


def test_human_arm_bang_bang_stays_finite(arm):
    """Full-effort bang-bang (unphysically violent, passes the shoulder's gimbal lock): the
    step refinement keeps the state finite and the joints within ~15° of their ranges."""
    sim = Simulator(arm, q0=np.array([0.3, 0.2, 0.0, 0.5, 0.0, 0.0, 0.0]))
    worst = 0.0
    for k in range(1000):
        sign = 1.0 if (k // 250) % 2 == 0 else -1.0
        sim.step(sign * arm.effort_limit)
        over = np.maximum(sim.q - arm.position_upper, arm.position_lower - sim.q)
        worst = max(worst, float(over.max()))
    assert np.isfinite(sim.q).all() and np.isfinite(sim.v).all()
    assert sim.refined_steps > 0
    assert worst < np.radians(15)


def test_stiff_stop_gl4_newton_and_rk4_refinement(tmp_path):
    """ω_s·dt = 3 (beyond RK4's real stability bound 2.79): the bob hits the stop at 1 rad/s.

    A dissipative stop must not return it faster than it came. Plain RK4 does (energy gain);
    GL4 (A-stable; the fixed point diverges there, the Newton fallback solves the stages) and
    RK4 with step refinement do not.
    """
    model = _pendulum(tmp_path, axis="0 0 1", lo=-0.5, hi=0.5)

    def rebound(**kw) -> tuple[float, Simulator]:
        sim = Simulator(model, q0=[0.45], v0=[1.0], stop_frequency=3000.0, **kw)
        for _ in range(200):
            sim.step(np.array([0.0]))
        assert sim.q[0] < 0.5          # left the stop again
        return -sim.v[0], sim

    v_gl4, sim = rebound(integrator="gl4")
    assert sim.gl4_newton_steps > 0
    assert 0 < v_gl4 < 1.0
    v_plain, _ = rebound(integrator="rk4", max_refine=0)
    assert v_plain > 1.5
    v_refined, sim = rebound(integrator="rk4")
    assert sim.refined_steps > 0
    assert 0 < v_refined < 0.3   # critically damped contact: restitution ≈ 0.15


def test_noise_statistics_and_seed(tmp_path):
    model = _pendulum(tmp_path, axis="0 0 1", jtype="continuous")
    c, dt, steps = 10.0, 1e-3, 20000
    sim = Simulator(model, noise_c=c, seed=7)
    v = np.empty(steps + 1)
    noise = np.empty(steps)
    v[0] = sim.v[0]
    tau = np.zeros(1)
    for k in range(steps):
        sim.step(tau)
        v[k + 1] = sim.v[0]
        noise[k] = sim.last_noise[0]
    inc = np.diff(v)
    np.testing.assert_allclose(inc, noise, atol=1e-12)   # no force: the noise is all that acts
    sd = c * np.sqrt(dt)
    assert np.std(inc) == pytest.approx(sd, rel=0.03)
    assert abs(np.mean(inc)) < 4 * sd / np.sqrt(steps)
    # reproducible for a seed, different for another
    a = Simulator(model, noise_c=c, seed=3)
    b = Simulator(model, noise_c=c, seed=3)
    d = Simulator(model, noise_c=c, seed=4)
    for _ in range(10):
        for s in (a, b, d):
            s.step(np.zeros(1))
    assert a.v[0] == b.v[0] and a.v[0] != d.v[0]


def test_noise_per_joint_vector(arm):
    c = np.array([0, 0, 0, 5.0, 0, 0, 0])
    sim = Simulator(arm, noise_c=c, seed=1, q0=np.array([0, 0, 0, 0.5, 0, 0, 0]))
    sim.step(np.zeros(7))
    assert sim.last_noise[3] != 0 and np.all(sim.last_noise[[0, 1, 2, 4, 5, 6]] == 0)


def test_simulate_convenience(arm):
    calls = []
    q0 = np.array([0.2, 0.1, 0.0, 0.6, 0.0, 0.0, 0.0])

    def gravity_comp(t, q, v):
        calls.append(t)
        return arm.gravity_torque(q)

    out = simulate(arm, gravity_comp, T=0.2, q0=q0)
    assert out["t"].shape == (201,) and out["q"].shape == (201, 7) and out["v"].shape == (201, 7)
    assert out["tau"].shape == (200, 7) and out["gravity"].shape == (200, 7)
    np.testing.assert_allclose(calls, out["t"][:-1])
    np.testing.assert_allclose(out["q"][0], q0)
    np.testing.assert_allclose(out["gravity"][50], arm.gravity_torque(out["q"][50]))
    # gravity compensation: the arm barely moves (ZOH error only)
    assert np.max(np.abs(out["q"] - q0)) < 1e-3
    # without it, the arm falls
    fall = simulate(arm, lambda t, q, v: np.zeros(7), T=0.2, q0=q0)
    assert np.max(np.abs(fall["q"][-1] - q0)) > 0.05


def test_bad_arguments(arm):
    with pytest.raises(ValueError, match="integrator"):
        Simulator(arm, integrator="euler")
    with pytest.raises(ValueError, match="dt"):
        Simulator(arm, dt=0.0)
    sim = Simulator(arm)
    with pytest.raises(ValueError, match="tau"):
        sim.step(np.zeros(6))


def test_reset_and_state_validation(arm):
    sim = Simulator(arm, noise_c=2.0, seed=5, q0=np.full(7, 0.1))
    for _ in range(20):
        sim.step(np.zeros(7))
    first = sim.q.copy()
    sim.reset(np.full(7, 0.1), seed=5)
    assert sim.t == 0.0 and sim.steps == 0 and np.all(sim.v == 0)
    for _ in range(20):
        sim.step(np.zeros(7))
    np.testing.assert_array_equal(sim.q, first)
    with pytest.raises(ValueError, match="q0"):
        Simulator(arm, q0=np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        sim.reset(np.full(7, np.nan))
