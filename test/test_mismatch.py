"""Simulator model mismatch and disturbances: mass/inertia scale, payload, Coulomb friction,
scheduled pushes; each against an independent Pinocchio computation or a closed form."""
from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from aac_ros.core.model import ArmModel
from aac_ros.core.simulate import Push, Simulator, _friction_impulse, plant_model

from test_simulate import I_COM, LEVER, MASS, _pendulum

G = 9.81
Q_TEST = np.array([0.6, 0.5, -0.3, 1.1, 0.4, 0.3, -0.2])   # inside the human arm's limits


@pytest.fixture(scope="module")
def arm() -> ArmModel:
    return ArmModel.default()


def _inertias(model: pin.Model) -> list[tuple[float, np.ndarray, np.ndarray]]:
    return [(b.mass, b.lever.copy(), b.inertia.copy()) for b in model.inertias]


def _point_jacobian(arm: ArmModel, q: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """World-axes linear Jacobian (3 × n) of the point ``offset`` (hand-frame axes) of the hand,
    from the nominal model's LOCAL_WORLD_ALIGNED frame Jacobian: v_p = v_o + ω × (R r)."""
    data = arm.model.createData()
    pin.framesForwardKinematics(arm.model, data, q)
    r_world = data.oMf[arm.hand_frame_id].rotation @ offset
    jac = pin.computeFrameJacobian(arm.model, data, q, arm.hand_frame_id,
                                   pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return jac[:3] - pin.skew(r_world) @ jac[3:]


def _point_height(arm: ArmModel, q: np.ndarray, offset: np.ndarray) -> float:
    data = arm.model.createData()
    pin.framesForwardKinematics(arm.model, data, q)
    return float(data.oMf[arm.hand_frame_id].act(offset)[2])


# ---------------------------------------------------------------------------- 1. defaults
@pytest.mark.parametrize("integrator, steps", [("rk4", 400), ("gl4", 150)])
def test_neutral_options_are_bit_identical(arm, integrator, steps):
    """Scale 1, payload 0, no Coulomb friction, no pushes: the very same floating-point
    trajectory as a simulator built without the options (torques that drive the arm into its
    stops, noise, viscous friction)."""
    rng = np.random.default_rng(11)
    taus = rng.normal(0.0, 4.0, (steps, 7))
    common = dict(integrator=integrator, noise_c=3.0, seed=5, friction=0.2,
                  q0=np.array([0.3, 0.2, 0.1, 0.2, 0.0, 0.1, 0.0]))
    plain = Simulator(arm, **common)
    moved = 0.0
    neutral = Simulator(arm, **common, mass_scale=np.ones(7), payload_mass=0.0,
                        payload_offset=np.zeros(3), coulomb_friction=0.0, pushes=[])
    assert neutral.plant is arm
    for k in range(steps):
        tau = arm.gravity_torque(plain.q) + taus[k]
        plain.step(tau)
        neutral.step(tau)
        assert np.array_equal(plain.q, neutral.q) and np.array_equal(plain.v, neutral.v), k
        moved = max(moved, float(np.abs(plain.q - common["q0"]).max()))
    assert plain.refined_steps + plain.gl4_newton_steps > 0   # the stops were exercised
    assert moved > 0.3


def test_nominal_model_is_never_modified(arm):
    before = _inertias(arm.model)
    sim = Simulator(arm, mass_scale=[1.5, 0.5, 2.0, 1.2, 0.8, 1.1, 3.0], payload_mass=2.0,
                    payload_offset=[0.0, 0.05, -0.02])
    for (m0, c0, i0), (m1, c1, i1) in zip(before, _inertias(arm.model)):
        assert m0 == m1 and np.array_equal(c0, c1) and np.array_equal(i0, i1)
    assert sim.plant is not arm and sim.plant.model is not arm.model
    assert sim.model is arm
    # the plant really differs
    assert not np.allclose(sim.plant.gravity_torque(Q_TEST), arm.gravity_torque(Q_TEST))


# ---------------------------------------------------------------------------- 2. payload
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.03, -0.05, -0.08)])
def test_payload_gravity_and_inertia(arm, offset):
    """A point mass m at the hand (or offset from it): g changes by exactly J_pᵀ [0, 0, m g]
    and M by m J_pᵀ J_p (J_p the point's linear Jacobian from the nominal model)."""
    m, r = 1.7, np.array(offset)
    sim = Simulator(arm, payload_mass=m, payload_offset=r)
    gvec = -np.array(arm.model.gravity.linear)        # (0, 0, 9.81)
    assert gvec[2] == pytest.approx(G)
    rng = np.random.default_rng(3)
    for q in [Q_TEST, np.zeros(7), rng.uniform(arm.position_lower, arm.position_upper)]:
        jp = _point_jacobian(arm, q, r)
        dg = sim.plant.gravity_torque(q) - arm.gravity_torque(q)
        np.testing.assert_allclose(dg, jp.T @ (m * gvec), rtol=0, atol=1e-9)
        dm = sim.plant.mass_matrix(q) - arm.mass_matrix(q)
        np.testing.assert_allclose(dm, m * jp.T @ jp, rtol=0, atol=1e-9)
        # and g = ∇V: central differences of the payload's potential energy m g z_p(q)
        eps = 1e-6
        fd = np.array([(_point_height(arm, q + eps * e, r) - _point_height(arm, q - eps * e, r))
                       / (2 * eps) for e in np.eye(7)]) * m * G
        np.testing.assert_allclose(dg, fd, rtol=0, atol=1e-6)
    assert np.abs(jp.T @ (m * gvec)).max() > 1.0        # a sizeable change


def test_payload_acts_in_the_simulation(arm):
    """Holding torque g_nom + J_pᵀ m g keeps the loaded arm still; nominal g lets it sag."""
    m, q0 = 2.0, Q_TEST
    hold = arm.gravity_torque(q0) + _point_jacobian(arm, q0, np.zeros(3)).T @ [0, 0, m * G]
    sim = Simulator(arm, q0=q0, payload_mass=m, joint_limit_stop=False)
    for _ in range(100):
        sim.step(hold)
    assert np.abs(sim.q - q0).max() < 1e-9
    sag = Simulator(arm, q0=q0, payload_mass=m, joint_limit_stop=False)
    for _ in range(100):
        sag.step(arm.gravity_torque(q0))
    assert np.abs(sag.q - q0).max() > 1e-3


# ---------------------------------------------------------------------------- 3. mass scale
def test_uniform_mass_scale(arm):
    """Scale s on every body: g, M and C v of the plant are s × nominal; the acceleration the
    simulator computes for τ = s·rnea_nom(q, v, a) is a."""
    s = 1.35
    sim = Simulator(arm, mass_scale=s, joint_limit_stop=False)
    q, v, a = Q_TEST, np.array([0.5, -1.0, 0.7, 1.2, -0.4, 0.9, 0.3]), np.linspace(-2, 2, 7)
    np.testing.assert_allclose(sim.plant.gravity_torque(q), s * arm.gravity_torque(q),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sim.plant.mass_matrix(q), s * arm.mass_matrix(q),
                               rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sim.plant.nonlinear_effects(q, v),
                               s * arm.nonlinear_effects(q, v), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sim.acceleration(q, v, s * arm.inverse_dynamics(q, v, a)), a,
                               rtol=0, atol=1e-8)
    # the controller's nominal gravity compensation no longer holds the heavier arm
    sim.reset(q)
    for _ in range(100):
        sim.step(arm.gravity_torque(sim.q))
    assert np.abs(sim.q - q).max() > 1e-3


def test_per_body_mass_scale(arm):
    """One factor per joint body: M and g are linear in the inertial parameters, so they equal
    Σ_j s_j (M, g) of the nominal model with only body j kept."""
    scale = np.array([1.5, 0.5, 2.0, 1.2, 0.8, 1.1, 3.0])
    sim = Simulator(arm, mass_scale=scale)
    q = Q_TEST
    m_sum, g_sum = np.zeros((7, 7)), np.zeros(7)
    for j in range(1, arm.model.njoints):
        only = arm.model.copy()
        for k in range(1, only.njoints):
            if k != j:
                only.inertias[k] = pin.Inertia.Zero()
        data = only.createData()
        mj = pin.crba(only, data, q)
        m_sum += scale[j - 1] * (np.triu(mj) + np.triu(mj, 1).T)
        g_sum += scale[j - 1] * pin.computeGeneralizedGravity(only, data, q)
    np.testing.assert_allclose(sim.plant.mass_matrix(q), m_sum, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sim.plant.gravity_torque(q), g_sum, rtol=1e-12, atol=1e-12)
    for j in range(1, 8):
        nom, pl = arm.model.inertias[j], sim.plant.model.inertias[j]
        assert pl.mass == pytest.approx(scale[j - 1] * nom.mass, rel=1e-15)
        np.testing.assert_array_equal(pl.lever, nom.lever)
        np.testing.assert_allclose(pl.inertia, scale[j - 1] * nom.inertia, rtol=1e-15)


def test_bad_mismatch_arguments(arm):
    with pytest.raises(ValueError, match="mass_scale"):
        Simulator(arm, mass_scale=0.0)
    with pytest.raises(ValueError, match="mass_scale"):
        plant_model(arm, mass_scale=[1.0, 2.0])
    with pytest.raises(ValueError, match="payload"):
        Simulator(arm, payload_mass=-1.0)
    with pytest.raises(ValueError, match="payload_offset"):
        Simulator(arm, payload_mass=1.0, payload_offset=[0.0, 0.0])
    with pytest.raises(ValueError, match="coulomb"):
        Simulator(arm, coulomb_friction=-0.1)
    with pytest.raises(ValueError, match="fixed base"):
        Simulator(arm, pushes=[Push("base_link", (1, 0, 0), 0.0, 0.1)])
    with pytest.raises(ValueError, match="unknown frame"):
        Simulator(arm, pushes=[Push("nowhere", (1, 0, 0), 0.0, 0.1)])
    with pytest.raises(ValueError, match="duration"):
        Push("hand", (1, 0, 0), 0.0, 0.0)
    with pytest.raises(ValueError, match="3 components"):
        Push("hand", (1, 0), 0.0, 0.1)
    with pytest.raises(TypeError, match="push"):
        Simulator(arm, pushes=[("hand", (1, 0, 0), 0.0, 0.1)])


# ---------------------------------------------------------------------------- 4. Coulomb
def test_coulomb_sliding_and_stopping_closed_form(tmp_path):
    """Bob on a vertical axis (no gravity, I = I_c + m l²) with Coulomb friction f.

    Sliding at v0 > 0, τ = f holds the velocity exactly (zero acceleration) and τ = f + δ
    accelerates at δ/I; unactuated it decelerates at exactly f/I, stops at t* = I v0 / f and
    then stays at rest (v = 0.0 exactly): q ends at q0 + I v0² / (2 f). At rest, |τ| < f
    is held by stiction (last_coulomb = −τ), |τ| > f slides at (|τ| − f)/I.
    """
    model = _pendulum(tmp_path, axis="0 0 1", jtype="continuous")
    inertia = I_COM + MASS * LEVER ** 2
    f, v0, dt = 0.5, 2.0, 1e-3
    hold = Simulator(model, v0=[v0], coulomb_friction=f)
    for _ in range(200):
        hold.step(np.array([f]))
        assert hold.v[0] == pytest.approx(v0, abs=1e-12)
    assert hold.q[0] == pytest.approx(v0 * 0.2, abs=1e-11)
    np.testing.assert_allclose(hold.last_coulomb, [-f])
    push = Simulator(model, v0=[v0], coulomb_friction=f)
    for _ in range(100):
        push.step(np.array([f + 0.3]))
    assert push.v[0] == pytest.approx(v0 + 0.3 / inertia * 0.1, abs=1e-11)

    sim = Simulator(model, v0=[v0], coulomb_friction=f)
    t_stop = inertia * v0 / f                         # 2.04 s
    n_stop = int(np.floor(t_stop / dt))
    for k in range(1, n_stop + 1):
        sim.step(np.zeros(1))
        assert sim.v[0] == pytest.approx(v0 - f / inertia * k * dt, abs=1e-10)
    for _ in range(300):
        sim.step(np.zeros(1))
        assert sim.v[0] == 0.0
    assert sim.q[0] == pytest.approx(inertia * v0 ** 2 / (2 * f), abs=v0 * dt)
    assert sim.last_coulomb[0] == 0.0
    rest = sim.q[0]
    sim.step(np.array([0.8 * f]))                     # stiction holds
    assert sim.v[0] == 0.0 and sim.q[0] == pytest.approx(rest, abs=1e-15)
    assert sim.last_coulomb[0] == pytest.approx(-0.8 * f, rel=1e-12)
    sim.step(np.array([-1.5 * f]))                    # breaks away
    assert sim.v[0] == pytest.approx(-0.5 * f / inertia * dt, rel=1e-9)
    assert sim.last_coulomb[0] == pytest.approx(f, rel=1e-12)


def test_coulomb_pendulum_comes_to_rest(tmp_path):
    """A pendulum released from 1.2 rad with Coulomb friction f = 0.3 m g l and nothing else
    dissipating stops in finite time (v = 0.0 exactly from then on) where stiction can hold it,
    |m g l sin q| <= f; without the friction it keeps swinging."""
    model = _pendulum(tmp_path)
    f = 0.3 * MASS * G * LEVER
    sim = Simulator(model, q0=[1.2], coulomb_friction=f)
    free = Simulator(model, q0=[1.2])
    v, q = np.empty(2000), np.empty(2000)
    for k in range(2000):
        sim.step(np.zeros(1))
        free.step(np.zeros(1))
        v[k], q[k] = sim.v[0], sim.q[0]
    moving = np.flatnonzero(v != 0.0)
    # (a swing's turning point may stick for a step where the velocity passes zero)
    last_move = int(moving[-1])
    assert last_move < 1700 and np.sum(v == 0.0) > 250   # at rest from ≈ 1.5 s on
    assert np.ptp(q[last_move + 1:]) < 1e-12                 # at rest, not creeping
    assert abs(MASS * G * LEVER * np.sin(q[-1])) <= f * (1 + 1e-9)
    assert abs(MASS * G * LEVER * np.sin(q[-1])) > 0.1 * f   # held by stiction, off-centre
    assert np.abs(q[:200]).max() > 1.0
    assert abs(free.v[0]) + abs(free.q[0]) > 0.5


def test_coulomb_torque_on_the_arm(arm):
    """7 joints sliding: τ + f∘sign(v) with Coulomb friction f gives the same step as τ
    without it. The implicit impulse Δt M(q⁺)⁻¹ f uses the end-of-step inertia; the
    difference is O(Δt |v| |∂M⁻¹/∂q| Δt f), < 2e-3 of the friction's velocity change."""
    q = Q_TEST
    v = np.array([0.5, -0.7, 0.6, 0.8, -0.9, 0.6, 0.7])
    f = np.array([0.5, 0.5, 0.4, 0.3, 0.1, 0.1, 0.1])
    tau = arm.inverse_dynamics(q, v, np.zeros(7))
    with_f = Simulator(arm, q0=q, v0=v, coulomb_friction=f, joint_limit_stop=False)
    without = Simulator(arm, q0=q, v0=v, joint_limit_stop=False)
    with_f.step(tau + f * np.sign(v))
    without.step(tau)
    dv_friction = 1e-3 * np.linalg.solve(arm.mass_matrix(q), f * np.sign(v))
    err = np.abs(with_f.v - without.v).max()
    assert err < 2e-3 * np.abs(dv_friction).max(), err
    np.testing.assert_allclose(with_f.last_coulomb, -f * np.sign(v), rtol=1e-12)
    # ... and a lack of compensation shows: the step differs by about the friction's Δv
    bare = Simulator(arm, q0=q, v0=v, coulomb_friction=f, joint_limit_stop=False)
    bare.step(tau)
    np.testing.assert_allclose(without.v - bare.v, dv_friction, rtol=0,
                               atol=2e-3 * np.abs(dv_friction).max())


def test_friction_impulse_against_enumeration(arm):
    """The active-set solution of the implicit Coulomb step equals the one sign pattern (of
    3^k: stuck, +, −) that satisfies the KKT conditions, on M⁻¹ of the arm (incl. near the
    shoulder's gimbal lock, cond(M) ~ 1e4)."""
    rng = np.random.default_rng(8)
    postures = [Q_TEST, np.array([0.2, 1.55, 0.3, 0.8, 0.1, 0.0, 0.0])]
    postures += [rng.uniform(arm.position_lower, arm.position_upper) for _ in range(4)]
    fallbacks = 0
    for q in postures:
        minv = np.linalg.inv(arm.mass_matrix(q))
        for idx in ([0, 2, 3, 5], [3, 4, 5, 6], [1, 4]):
            a = minv[np.ix_(idx, idx)]
            for _ in range(6):
                b = rng.normal(0.0, 1.0, len(idx))
                u = rng.uniform(0.0, 2.0, len(idx)) * np.abs(b) / np.diag(a)
                p, v, fb = _friction_impulse(a, b, u)
                fallbacks += fb
                found = []
                for pattern in itertools.product((0, 1, -1), repeat=len(idx)):
                    st = np.array(pattern, dtype=float)
                    pp = u * st
                    s = st == 0
                    if s.any():
                        pp[s] = np.linalg.solve(a[np.ix_(s, s)],
                                                b[s] - a[np.ix_(s, ~s)] @ pp[~s])
                    vv = b - a @ pp
                    tol = 1e-9 * (1 + np.abs(b).max())
                    ok = (np.all(np.abs(pp[s]) <= u[s] * (1 + 1e-9))
                          and np.all(vv[~s] * st[~s] > -tol))
                    if ok:
                        found.append(pp)
                assert found
                np.testing.assert_allclose(p, found[0], rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(v, b - a @ p, atol=1e-9 * (1 + np.abs(b).max()))
                stuck = np.abs(p) < u * (1 - 1e-9)
                assert np.all(v[stuck] == 0.0)
                assert np.all(np.abs(p) <= u * (1 + 1e-12))
    assert fallbacks == 0


# ---------------------------------------------------------------------------- 5. pushes
def test_push_generalized_force_is_jacobian_transpose(arm):
    """A wrench (F, T) in world axes on a frame acts as J_fᵀ [F; T] (the frame's
    LOCAL_WORLD_ALIGNED Jacobian): ABA with the converted external forces against ABA with
    that torque; pushes on the same frame add; outside its window a push does nothing."""
    pushes = [Push("hand", (3.0, -20.0, 12.0), 0.1, 0.05, torque=(0.4, 0.1, -0.3)),
              {"frame": "forearm", "force": (0.0, 5.0, -8.0), "start": 0.12, "duration": 0.01},
              Push("hand", (1.0, 1.0, 1.0), 0.12, 0.01)]
    sim = Simulator(arm, pushes=pushes)
    q, v = Q_TEST, np.array([0.5, -1.0, 0.7, 1.2, -0.4, 0.9, 0.3])
    tau = arm.gravity_torque(q) + 0.3
    data = arm.model.createData()
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def jt(frame: str, wrench) -> np.ndarray:
        j = pin.computeFrameJacobian(arm.model, data, q, arm.model.getFrameId(frame), world)
        return j.T @ np.asarray(wrench, dtype=float)

    w_hand = np.r_[3.0, -20.0, 12.0, 0.4, 0.1, -0.3]
    expect_a = jt("hand", w_hand)
    expect_b = expect_a + jt("forearm", [0, 5, -8, 0, 0, 0]) + jt("hand", [1, 1, 1, 0, 0, 0])
    for t, extra in [(0.105, expect_a), (0.125, expect_b), (0.05, np.zeros(7)),
                     (0.16, np.zeros(7))]:
        np.testing.assert_allclose(sim.acceleration(q, v, tau, t=t),
                                   arm.forward_dynamics(q, v, tau + extra),
                                   rtol=1e-10, atol=1e-9)
    assert np.abs(expect_a).max() > 1.0


@pytest.mark.parametrize("duration, integrator, substeps",
                         [(4e-3, "rk4", 1), (2e-3, "rk4", 1), (3e-3, "gl4", 1), (3e-3, "rk4", 4)])
def test_push_impulse_changes_momentum(arm, duration, integrator, substeps):
    """A force F on the hand over [t0, t0 + d) (not aligned with the 1 ms steps): before t0
    the trajectory is exactly the unpushed one (same noise); afterwards the generalized
    momentum M(q) v differs from the unpushed run's by ∫ J_handᵀ F dt (J along the pushed run,
    trapezoid per step of the overlap). The other terms of d(Mv)/dt = τ + Jᵀ F + ∂T/∂q − g
    differ between the runs only through the push's own effect over the compared span
    s ≈ d + 1 ms: its position change (gravity, J: O(s²), measured 1e-4 to 3e-4 of the
    impulse without noise, scaling as s²) and its velocity change times the noise-driven
    velocity |v| ≈ 0.15 rad/s (∂T/∂q, C v: O(|v| s), measured ≈ 6e-4). Tolerance 5e-3."""
    dt, t0 = 1e-3, 0.1003
    force = np.array([0.0, 25.0, 15.0])
    q0 = Q_TEST
    kw = dict(q0=q0, noise_c=0.5, seed=2, integrator=integrator, substeps=substeps)
    pushed = Simulator(arm, pushes=[Push("hand", force, t0, duration)], **kw)
    plain = Simulator(arm, **kw)
    impulse = np.zeros(7)
    end = t0 + duration
    steps = int(np.ceil(end / dt))
    for k in range(steps):
        a, b = k * dt, (k + 1) * dt
        overlap = max(0.0, min(b, end) - max(a, t0))
        j0 = arm.hand_jacobian(pushed.q)
        pushed.step(arm.gravity_torque(pushed.q))
        plain.step(arm.gravity_torque(plain.q))
        if overlap > 0:
            impulse += overlap * 0.5 * (j0 + arm.hand_jacobian(pushed.q)).T @ force
        if b <= t0:
            assert np.array_equal(pushed.q, plain.q) and np.array_equal(pushed.v, plain.v), k
    assert not np.array_equal(pushed.v, plain.v)
    momentum = arm.mass_matrix(pushed.q) @ pushed.v - arm.mass_matrix(plain.q) @ plain.v
    scale = np.abs(impulse).max()
    assert scale > 0.01
    np.testing.assert_allclose(momentum, impulse, rtol=0, atol=5e-3 * scale)
