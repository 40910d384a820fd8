r"""Integrating the arm's stochastic rigid-body dynamics at a fixed step (RK4 or Gauss–Legendre).

The simulated system (SI units: rad, rad/s, N·m, s) is

.. math::
    \tilde M(\theta)\,\ddot\theta = \tau - \big(\tilde C(\theta,\dot\theta)\dot\theta
        + \tilde g(\theta)\big) + \tau_{stop}(\theta,\dot\theta) - b\,\dot\theta
        + \tau_{c} + \sum_k J_k(\theta)^\top w_k(t) \;(+\;W),

with the actuator torque ``tau`` held constant over each step (zero-order hold), ``b`` a viscous
friction coefficient (N·m·s/rad) and ``tau_stop`` the joint-limit stops (below). The noise is the
paper's additive ``c dB`` in the velocity row of the SDE: after the deterministic step the
velocity receives ``c * sqrt(dt) * N(0, I)`` (Euler–Maruyama for the additive noise; in torque
terms ``W = M c dB/dt``).

Model mismatch and disturbances (all off by default; then the simulation is bit-identical to
one without these options):

* ``M̃, C̃, g̃`` are those of the *simulated plant* (:attr:`Simulator.plant`), a separate copy
  of the nominal Pinocchio model with every joint body's mass **and** rotational inertia about
  its centre of mass multiplied by ``mass_scale`` (centre of mass unchanged: a uniformly denser
  or lighter body), plus a point mass ``payload_mass`` rigidly attached to the hand frame
  (at ``payload_offset`` in the hand frame's axes). The nominal model (``Simulator.model``,
  what a controller or planner uses) is never modified.
* ``τ_c`` is Coulomb friction ``τ_c,i ∈ −f_i Sgn(θ̇_i)`` (``coulomb_friction`` f, N·m):
  ``−f_i sign(θ̇_i)`` while joint i slides, any value in ``[−f_i, f_i]`` that keeps it at rest
  (stiction) otherwise. It is *not* smoothed: a ``tanh(θ̇/ε)`` law is stiff near rest (rate
  ``f/(ε M_ii)`` ≈ 1e4 1/s on the light wrist for f = 0.1 N·m, ε = 0.01 rad/s) and explicit
  RK4 at 1 ms then chatters around zero velocity instead of sticking. It is integrated
  implicitly once per step (Moreau time-stepping): with ``(q*, v*)`` the state
  after the smooth step and the noise, and ``M = M̃(q*)``,

  .. math::
      v^+ = \arg\min_v \tfrac12 (v - v^*)^\top M (v - v^*) + \Delta t \sum_i f_i |v_i|,
      \qquad q^+ = q^* + \tfrac{\Delta t}{2} (v^+ - v^*),

  i.e. ``M (v⁺ − v*) = Δt τ_c`` with ``τ_c`` as above at ``v⁺`` (coupled through ``M``; solved
  exactly by an active-set method). Stuck joints end with ``v⁺_i = 0.0`` exactly and move by
  ``Δt/2 · θ̇_i(t)`` (so a joint at rest that stiction holds stays exactly in place); the
  position correction spreads the impulse over the step, so a sliding joint under constant
  forces follows the exact closed form. First order in Δt for the coupling (the impulse uses
  ``M(q*)``); it resists the noise increment too. ``last_coulomb = Δt⁻¹ M (v⁺ − v*)``.
* ``w_k`` are scheduled pushes (:class:`Push`): a force (N) and torque (N·m) in world axes at a
  frame's origin, ``J_k`` that frame's 6 × n Jacobian (``LOCAL_WORLD_ALIGNED``); applied as
  Pinocchio external forces in the local frame of the frame's parent joint. Over each
  integrator step ``h`` a push is held at its average over the step (wrench × overlap / h):
  its impulse is exact whatever its alignment with the steps, its edges are resolved to h.

Joint-limit stops (``joint_limit_stop=True``, the default): outside ``[lower, upper]`` a stiff
one-sided spring–damper acts on the joint,

.. math::
    \tau_{stop,i} = \begin{cases}
      \min\big(0,\, -k_i p_i - d_i r_i \dot\theta_i\big) & p_i = \theta_i - \theta^{hi}_i > 0\\
      \max\big(0,\, -k_i p_i - d_i r_i \dot\theta_i\big) & p_i = \theta_i - \theta^{lo}_i < 0\\
      0 & \text{otherwise}
    \end{cases}

with the damper ramp :math:`r_i = \min(1, |p_i| / \varepsilon_s)` (``ε_s`` = 1e-4 rad: no
torque jump at contact). It pushes back, never pulls the joint into the stop. The gains follow
the joint's current diagonal inertia ``m_i = M_ii(θ)`` (of the simulated plant; computed only
while some joint is outside its range):

.. math::
    k_i = \max\big(\omega_s^2 m_i,\; \tau^{max}_i / \delta_s\big), \qquad
    d_i = 2 \zeta_s \sqrt{k_i m_i},

so a joint alone in its stop rings at least at ``ω_s`` (default 200 rad/s ≈ 32 Hz,
``ω_s·dt = 0.2``), is critically damped (``ζ_s = 1``), and its full effort ``τ_max`` pushes it
at most ``δ_s`` (default 0.02 rad ≈ 1.1°) past the limit in steady state. A joint hitting its
stop at 10 rad/s overshoots by a few degrees at most.

Known limit of the model: near 90° shoulder abduction (gimbal lock of the flexion–abduction–
rotation chain) the joint-space direction "flexion minus rotation" has only the small inertia of
the intermediate links; torques in that direction (not produced by ``TorqueMap``-style
``τ = M u + …`` with moderate ``u``) give very large accelerations and fast coordinate spin;
the step refinement (``refine_threshold``) resolves such transients in substeps.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.linalg

from aac_ros.core.model import ArmModel, _vec

__all__ = ["Push", "Simulator", "plant_model", "simulate"]

_SQ3 = np.sqrt(3.0)
#: 2-stage Gauss–Legendre (order 4) Butcher tableau.
GL4_A = np.array([[0.25, 0.25 - _SQ3 / 6.0], [0.25 + _SQ3 / 6.0, 0.25]])
GL4_B = np.array([0.5, 0.5])
#: A push's overlap with an integrator step shorter than this fraction of the step is ignored
#: (floating-point slack at the edges: a step that ends exactly at ``start`` gets no push).
_PUSH_EDGE_RTOL = 1e-9


@dataclass(frozen=True)
class Push:
    """A scheduled external wrench on one frame of the simulated arm.

    Over ``[start, start + duration)`` (simulated time, s, counted from the simulator's last
    :meth:`Simulator.reset`) the force ``force`` (N) and the torque ``torque`` (N·m), both in
    **world** (root-frame) axes, act on the body carrying ``frame``, the force at the frame's
    origin (a force at another point ``r`` of the body: give ``torque = (r − origin) × force``).
    The wrench stays fixed in world axes while the body moves. Its generalized force is
    ``J(θ)ᵀ [force; torque]`` with ``J`` the frame's 6 × n ``LOCAL_WORLD_ALIGNED`` Jacobian.

    Parameters
    ----------
    frame : str
        Name of a Pinocchio frame of the model (a link such as ``"forearm"``, or ``"hand"``).
    force : array_like (3,)
        N, world axes.
    start : float
        s, >= 0.
    duration : float
        s, > 0.
    torque : array_like (3,)
        N·m, world axes (default zero).
    """

    frame: str
    force: tuple[float, float, float]
    start: float
    duration: float
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        force = np.asarray(self.force, dtype=np.float64)
        torque = np.asarray(self.torque, dtype=np.float64)
        if force.shape != (3,) or torque.shape != (3,):
            raise ValueError(f"Push on {self.frame!r}: force and torque must have 3 components")
        if not (np.isfinite(force).all() and np.isfinite(torque).all()):
            raise ValueError(f"Push on {self.frame!r}: force and torque must be finite")
        if not (np.isfinite(self.start) and self.start >= 0):
            raise ValueError(f"Push on {self.frame!r}: start must be finite and >= 0 s")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"Push on {self.frame!r}: duration must be finite and > 0 s")
        object.__setattr__(self, "force", tuple(float(x) for x in force))
        object.__setattr__(self, "torque", tuple(float(x) for x in torque))
        object.__setattr__(self, "start", float(self.start))
        object.__setattr__(self, "duration", float(self.duration))

    @property
    def end(self) -> float:
        """``start + duration`` (s)."""
        return self.start + self.duration

    @property
    def wrench(self) -> np.ndarray:
        """``[force; torque]`` (6,), N and N·m, world axes."""
        return np.concatenate([self.force, self.torque])


def _per_joint(x, n: int, what: str) -> np.ndarray:
    """A scalar or an (n,) vector as a new float64 (n,) array (else ValueError naming it)."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape not in ((), (n,)):
        raise ValueError(f"Simulator: {what} must be a scalar or have {n} values (one per "
                         f"joint), got shape {a.shape}")
    return np.broadcast_to(a, (n,)).copy()


def _as_push(p) -> Push:
    if isinstance(p, Push):
        return p
    if isinstance(p, Mapping):
        return Push(**p)
    raise TypeError(f"Simulator: a push must be a Push or a mapping with keys frame, force, "
                    f"start, duration[, torque], got {type(p).__name__}")


def plant_model(model: ArmModel, mass_scale: float | np.ndarray = 1.0,
                payload_mass: float = 0.0, payload_offset=(0.0, 0.0, 0.0)) -> pin.Model:
    """A copy of ``model.model`` with scaled inertias and a point-mass payload at the hand.

    Joint body ``i`` (the links moved by joint ``i`` and by no later joint, in ``q`` order) gets
    mass ``s_i m_i`` and rotational inertia about its centre of mass ``s_i I_c,i`` (centre of
    mass ``c_i`` unchanged: the body's density scaled by ``s_i``). Then a point mass
    ``payload_mass`` (kg, no rotational inertia of its own) is added at the point
    ``payload_offset`` (m, in the axes of the hand frame ``model.hand_frame``, relative to its
    origin) to the body carrying the hand frame (Pinocchio's ``Inertia`` sum: parallel-axis
    theorem). The scale does not apply to the payload. ``model`` is not modified.

    Parameters
    ----------
    model : ArmModel
    mass_scale : float or array_like (n,)
        ``s_i`` > 0, one for all bodies or one per joint body.
    payload_mass : float
        kg, >= 0.
    payload_offset : array_like (3,)
        m, hand-frame axes.
    """
    n = model.n
    scale = _per_joint(mass_scale, n, "mass_scale")
    if not (np.isfinite(scale).all() and np.all(scale > 0)):
        raise ValueError("Simulator: mass_scale must be finite and > 0 (scalar or one per joint)")
    offset = _vec(payload_offset, 3, "payload_offset")
    if not (np.isfinite(payload_mass) and payload_mass >= 0 and np.isfinite(offset).all()):
        raise ValueError("Simulator: payload_mass must be finite and >= 0 kg, payload_offset "
                         "finite")
    pm = model.model.copy()
    for j in range(1, pm.njoints):
        s = float(scale[pm.joints[j].idx_v])
        if s != 1.0:
            body = pm.inertias[j]
            pm.inertias[j] = pin.Inertia(s * body.mass, body.lever.copy(), s * body.inertia)
    if payload_mass > 0:
        frame = pm.frames[model.hand_frame_id]
        jid = int(frame.parentJoint)
        if jid == 0:
            raise ValueError(f"Simulator: hand frame {model.hand_frame!r} is on the fixed base; "
                             "a payload there does not move")
        point = frame.placement.act(offset)       # in the parent joint's frame
        pm.inertias[jid] = pm.inertias[jid] + pin.Inertia(float(payload_mass), point,
                                                          np.zeros((3, 3)))
    return pm


def _friction_impulse(A: np.ndarray, b: np.ndarray, u: np.ndarray,
                      ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Coulomb impulses ``p`` solving ``min ½ pᵀAp − bᵀp`` subject to ``|p_i| <= u_i``.

    This is the dual of the implicit Coulomb step ``min_v ½ (v − b)ᵀ M (v − b) + Σ u_i |v_i|``
    with ``A = M⁻¹`` (restricted to the joints with friction, SPD); the velocity after the
    step is ``v = b − A p``: ``v_i = 0`` (stuck) where ``|p_i| < u_i``, else
    ``sign(v_i) = sign(p_i)``, ``|p_i| = u_i`` (sliding). Primal–dual active set iteration
    (exact linear solves, a few iterations) from the decoupled guess; projected Gauss–Seidel
    then one more active-set solve if it cycles. Returns ``(p, v, used_fallback)``; stuck
    joints have ``v_i = 0.0`` exactly.
    """
    k = len(b)
    diag = np.diag(A).copy()
    c = 1.0 / diag

    def active_set(state: np.ndarray, iters: int):
        for _ in range(iters):
            p = u * state
            stuck = state == 0
            if stuck.any():
                si = np.flatnonzero(stuck)
                rows = A[si]
                # rows @ p with p[stuck] = 0 is A_SF p_F
                p[si] = np.linalg.solve(rows[:, si], b[si] - rows @ p)
            v = b - A @ p
            v[stuck] = 0.0
            lam = p + c * v
            new = np.where(lam > u, 1.0, np.where(lam < -u, -1.0, 0.0))
            if np.array_equal(new, state):
                return p, v, True
            state = new
        return p, v, False

    state0 = np.where(np.abs(b) <= u * diag, 0.0, np.sign(b))
    p, v, ok = active_set(state0, 4 * k + 8)
    if ok:
        return p, v, False
    # fallback (cycling): projected Gauss-Seidel on the box QP, then an exact polish
    p = np.clip(p, -u, u)
    tol = 1e-15 * float(np.max(u))
    for _ in range(20000):
        change = 0.0
        for i in range(k):
            new = min(u[i], max(-u[i], p[i] + (b[i] - A[i] @ p) * c[i]))
            change = max(change, abs(new - p[i]))
            p[i] = new
        if change <= tol:
            break
    state = np.where(p >= u * (1 - 1e-12), 1.0, np.where(p <= -u * (1 - 1e-12), -1.0, 0.0))
    p2, v2, ok = active_set(state, 2 * k + 2)
    if ok:
        return p2, v2, True
    v = b - A @ p
    v[np.abs(p) < u] = 0.0
    return p, v, True


class Simulator:
    """Fixed-step simulator of an :class:`~aac_ros.core.model.ArmModel`.

    Parameters
    ----------
    model : ArmModel
    dt : float
        Step (s); ``tau`` is held over it, noise is sampled once per step.
    integrator : {"rk4", "gl4"}
        Classical explicit Runge–Kutta 4, or the implicit 2-stage Gauss–Legendre method
        (order 4, symplectic, A-stable), solved by fixed-point iteration to a tight tolerance
        (``gl4_tol``) with a Newton fallback (stage Jacobians from Pinocchio's analytic ABA
        derivatives) when the fixed point contracts slowly (stiff stop contacts).
    substeps : int
        Integrator steps per ``dt`` (``h = dt / substeps``).
    noise_c : float or array_like (n,)
        Diagonal of the paper's dispersion ``c`` (rad/s^1.5): the velocity gets
        ``c * sqrt(dt) * N(0, I)`` per step.
    seed : int, optional
        Seed of the numpy ``Generator`` used for the noise.
    q0, v0 : array_like (n,), optional
        Initial state (default zeros).
    joint_limit_stop : bool
        Spring–damper stops outside the joint limits (see the module docstring).
    friction : float or array_like (n,)
        Viscous friction ``b`` (N·m·s/rad), torque ``-b * v``.
    stop_frequency : float
        ``ω_s`` (rad/s): least natural frequency of a joint in its stop.
    stop_damping_ratio : float
        ``ζ_s`` of the stops.
    stop_penetration : float
        ``δ_s`` (rad): largest steady penetration under the joint's full effort.
    stop_damping_ramp : float
        ``ε_s`` (rad): the damper grows linearly over the first ``ε_s`` of penetration, so the
        stop torque is continuous at contact.
    clip_effort : bool
        Clip the commanded torque to ``model.effort_limit`` (the actuators' limit) before
        applying it; ``last_tau`` is the applied torque.
    gl4_tol : float
        Convergence tolerance of the implicit stage equations (max-norm, relative).
    refine_threshold, max_refine : float, int
        A step whose RK4 stage accelerations spread by more than ``refine_threshold`` ·
        (1 + max|v|) / h (or that turns non-finite) is redone as 8 substeps, recursively up
        to ``max_refine`` levels (``max_refine = 0`` turns this off). Free motion does not
        trigger it; stiff stop contacts of the light wrist/forearm joints and fast transients
        such as passing the shoulder's gimbal lock do. Counted in ``refined_steps``.
    mass_scale : float or array_like (n,)
        Model mismatch: every joint body's mass and rotational inertia about its centre of
        mass multiplied by this factor (> 0; one for all bodies, or one per joint body in
        ``q`` order: the links that joint moves and no later joint does) in the simulated
        plant only (see :func:`plant_model`). Default 1.
    payload_mass : float
        Point mass (kg, >= 0) rigidly attached to the hand frame ``model.hand_frame`` of the
        simulated plant (not scaled by ``mass_scale``). Default 0.
    payload_offset : array_like (3,)
        Position of the payload relative to the hand frame's origin, in the hand frame's axes
        (m). Default zeros.
    coulomb_friction : float or array_like (n,)
        Coulomb friction ``f`` (N·m, >= 0): ``τ_c,i = −f_i sign(θ̇_i)`` while the joint
        slides, any ``|τ_c,i| <= f_i`` that keeps it at rest (stiction) otherwise; integrated
        implicitly once per step (law and scheme in the module docstring). Default 0.
    pushes : iterable of Push or mappings
        Scheduled external wrenches (see :class:`Push`; mappings with the same keys are
        accepted). Default none.

    Attributes
    ----------
    t : float
        Simulated time (s).
    q, v : ndarray (n,)
        Current joint angles (rad) and velocities (rad/s), updated in place by :meth:`step`.
    last_tau : ndarray (n,)
        Torque applied over the last step (N·m).
    last_noise : ndarray (n,)
        Velocity increment of the noise in the last step (rad/s).
    gl4_newton_steps, gl4_full_newton_steps : int
        GL4 steps whose stage equations needed the (simplified, then full) Newton fallback.
    refined_steps : int
        Steps (or substeps) redone in 8 substeps.
    steps : int
        Number of steps taken.
    model : ArmModel
        The nominal model (never modified).
    plant : ArmModel
        The simulated arm: ``model`` itself without ``mass_scale``/``payload_mass``, else an
        :class:`ArmModel` on the separate Pinocchio model built by :func:`plant_model`.
    pushes : tuple of Push
    last_coulomb : ndarray (n,)
        Coulomb friction torque averaged over the last step (N·m): the friction impulse / dt.
    coulomb_fallbacks : int
        Steps whose implicit friction problem needed the Gauss–Seidel fallback.
    """

    def __init__(self, model: ArmModel, dt: float = 1e-3, integrator: str = "rk4",
                 substeps: int = 1, noise_c: float | np.ndarray = 0.0, seed: int | None = None,
                 q0=None, v0=None, joint_limit_stop: bool = True,
                 friction: float | np.ndarray = 0.0, *, stop_frequency: float = 200.0,
                 stop_damping_ratio: float = 1.0, stop_penetration: float = 0.02,
                 stop_damping_ramp: float = 1e-4,
                 clip_effort: bool = True, refine_threshold: float = 0.5, max_refine: int = 2,
                 gl4_tol: float = 1e-13, mass_scale: float | np.ndarray = 1.0,
                 payload_mass: float = 0.0, payload_offset=(0.0, 0.0, 0.0),
                 coulomb_friction: float | np.ndarray = 0.0,
                 pushes: Iterable[Push | Mapping] = ()) -> None:
        n = model.n
        if not (dt > 0 and np.isfinite(dt)):
            raise ValueError(f"Simulator: dt must be > 0, got {dt}")
        if integrator not in ("rk4", "gl4"):
            raise ValueError(f"Simulator: integrator must be 'rk4' or 'gl4', got {integrator!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"Simulator: substeps must be a positive integer, got {substeps}")
        self.model = model
        self.mass_scale = _per_joint(mass_scale, n, "mass_scale")
        self.payload_mass = float(payload_mass)
        self.payload_offset = _vec(payload_offset, 3, "payload_offset").copy()
        if not np.isfinite(self.payload_offset).all():
            raise ValueError("Simulator: payload_offset must be finite")
        if np.all(self.mass_scale == 1.0) and self.payload_mass == 0.0:
            self.plant = model                    # no mismatch: the nominal model itself
        else:
            self.plant = ArmModel(plant_model(model, self.mass_scale, self.payload_mass,
                                              self.payload_offset), model.hand_frame,
                                  source=f"{model.source} (simulated plant)")
        self._pm = self.plant.model
        self._pd = self._pm.createData()
        self.n = n
        self.dt = float(dt)
        self.integrator = integrator
        self.substeps = int(substeps)
        self.h = self.dt / self.substeps
        self.noise_c = np.broadcast_to(np.asarray(noise_c, dtype=np.float64), (n,)).copy()
        if np.any(self.noise_c < 0) or not np.all(np.isfinite(self.noise_c)):
            raise ValueError("Simulator: noise_c must be finite and >= 0")
        self._noisy = bool(np.any(self.noise_c > 0))
        self._noise_scale = self.noise_c * np.sqrt(self.dt)
        self.rng = np.random.default_rng(seed)
        self.friction = np.broadcast_to(np.asarray(friction, dtype=np.float64), (n,)).copy()
        if np.any(self.friction < 0):
            raise ValueError("Simulator: friction must be >= 0")
        self._has_friction = bool(np.any(self.friction > 0))
        self.coulomb_friction = _per_joint(coulomb_friction, n, "coulomb_friction")
        if not (np.isfinite(self.coulomb_friction).all() and np.all(self.coulomb_friction >= 0)):
            raise ValueError("Simulator: coulomb_friction must be finite and >= 0 N m")
        self._coulomb_idx = np.flatnonzero(self.coulomb_friction > 0)
        self._has_coulomb = bool(self._coulomb_idx.size)
        self.last_coulomb = np.zeros(n)
        self.coulomb_fallbacks = 0
        self.pushes = tuple(_as_push(p) for p in pushes)
        frames: list[str] = []
        for p in self.pushes:
            if not self._pm.existFrame(p.frame):
                raise ValueError(f"Simulator: push on unknown frame {p.frame!r} (frames: "
                                 f"{', '.join(str(f.name) for f in self._pm.frames)})")
            if int(self._pm.frames[int(self._pm.getFrameId(p.frame))].parentJoint) == 0:
                raise ValueError(f"Simulator: push on frame {p.frame!r} of the fixed base "
                                 "(it would not act)")
            if p.frame not in frames:
                frames.append(p.frame)
        push_frames = [self._pm.frames[int(self._pm.getFrameId(f))] for f in frames]
        self._push_joints = sorted({int(f.parentJoint) for f in push_frames})
        # (parent joint, its row in _push_acc, frame origin in the joint's frame) per frame
        self._push_local = [(int(f.parentJoint), self._push_joints.index(int(f.parentJoint)),
                             np.array(f.placement.translation)) for f in push_frames]
        self._push_acc = np.zeros((len(self._push_joints), 6))   # local wrench per joint
        self._push_slot = [frames.index(p.frame) for p in self.pushes]
        self._push_windows = [(p.start, p.end, p.wrench) for p in self.pushes]
        self._push_held = np.zeros((len(frames), 6))   # wrench per frame held over the step
        self._push_on = False
        self._push_data = self._pm.createData()
        self._fext = pin.StdVec_Force()
        for _ in range(self._pm.njoints):
            self._fext.append(pin.Force.Zero())
        self.clip_effort = bool(clip_effort)
        self.gl4_tol = float(gl4_tol)
        self.q = np.zeros(n)
        self.v = np.zeros(n)
        self.reset(q0, v0)
        self.last_tau = np.zeros(n)
        self.last_noise = np.zeros(n)
        self.lower = model.position_lower.copy()
        self.upper = model.position_upper.copy()
        self.joint_limit_stop = bool(joint_limit_stop)
        self.stop_frequency = float(stop_frequency)
        self.stop_damping_ratio = float(stop_damping_ratio)
        self.stop_penetration = float(stop_penetration)
        # the damper fades in over the first stop_damping_ramp rad of penetration, so that the
        # stop torque has no jump at contact (smooth enough for the implicit solver)
        self.stop_damping_ramp = float(stop_damping_ramp)
        if not (self.stop_frequency > 0 and self.stop_damping_ratio >= 0
                and self.stop_penetration > 0 and self.stop_damping_ramp > 0):
            raise ValueError("Simulator: need stop_frequency > 0, stop_damping_ratio >= 0, "
                             "stop_penetration > 0, stop_damping_ramp > 0")
        eff = model.effort_limit
        self._k_effort = np.where(np.isfinite(eff), eff, 0.0) / self.stop_penetration
        self._k = np.zeros(n)
        self._d = np.zeros(n)
        finite = np.isfinite(self.lower) & np.isfinite(self.upper)   # continuous joints: ±inf
        self._mid = np.where(finite, 0.5 * (np.where(finite, self.lower, 0.0)
                                            + np.where(finite, self.upper, 0.0)), 0.0)
        self._half = np.where(finite, 0.5 * (np.where(finite, self.upper, 0.0)
                                             - np.where(finite, self.lower, 0.0)), np.inf)
        self._tmp = np.zeros(n)
        self._mixed_limits = bool(np.any(np.isfinite(self.lower) != np.isfinite(self.upper)))
        self._tmpb = np.zeros(n, dtype=bool)
        self._tau = np.zeros(n)
        self._ext = np.zeros(n)   # tau + stop - friction, per stage
        self._noise = np.zeros(n)
        self.gl4_newton_steps = 0   # steps that needed the Newton fallback
        self.gl4_full_newton_steps = 0   # ... and, within those, full (not simplified) Newton
        self.refine_threshold = float(refine_threshold)
        self.max_refine = int(max_refine)
        self.refined_steps = 0

    def reset(self, q0=None, v0=None, seed: int | None = None) -> None:
        """Set the state (default zeros) and t = 0; re-seed the noise if ``seed`` is given."""
        n = self.n
        self.q[:] = 0.0 if q0 is None else _vec(q0, n, "q0")
        self.v[:] = 0.0 if v0 is None else _vec(v0, n, "v0")
        if not (np.isfinite(self.q).all() and np.isfinite(self.v).all()):
            raise ValueError("Simulator: q0 and v0 must be finite")
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0.0
        self.steps = 0

    # ------------------------------------------------------------------ helpers
    def stop_gains(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stop stiffness ``k`` (N·m/rad) and damping ``d`` (N·m·s/rad) at posture ``q``.

        ``k_i = max(ω_s² M_ii(q), τ_max,i / δ_s)``, ``d_i = 2 ζ_s sqrt(k_i M_ii(q))``.
        """
        m = np.diag(pin.crba(self._pm, self._pd, np.asarray(q, dtype=np.float64)))
        np.maximum(self.stop_frequency ** 2 * m, self._k_effort, out=self._k)
        np.multiply(2.0 * self.stop_damping_ratio, np.sqrt(self._k * m), out=self._d)
        return self._k, self._d

    def stop_torque(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Joint-limit stop torque (N·m) at ``(q, v)`` (zeros inside the limits or if disabled)."""
        out = np.zeros(self.n)
        if self.joint_limit_stop:
            self._add_stop(q, v, out)
        return out

    def _outside(self, q: np.ndarray) -> bool:
        """Whether any joint is outside its range (one ufunc pass on preallocated buffers)."""
        if self._mixed_limits:
            return bool((q > self.upper).any() or (q < self.lower).any())
        np.subtract(q, self._mid, out=self._tmp)
        np.abs(self._tmp, out=self._tmp)
        return bool(np.greater(self._tmp, self._half, out=self._tmpb).any())

    def _add_stop(self, q: np.ndarray, v: np.ndarray, out: np.ndarray,
                  dq_out: np.ndarray | None = None, dv_out: np.ndarray | None = None) -> None:
        """Add the stop torque to ``out``; optionally its diagonal derivatives d/dq, d/dv."""
        if not self._outside(q):
            return
        over = q > self.upper
        under = q < self.lower
        k, d = self.stop_gains(q)
        eps = self.stop_damping_ramp
        for i in np.flatnonzero(over | under):
            pen = q[i] - (self.upper[i] if over[i] else self.lower[i])   # signed penetration
            ramp = min(1.0, abs(pen) / eps)
            raw = -k[i] * pen - d[i] * ramp * v[i]
            if (raw < 0.0) if over[i] else (raw > 0.0):   # pushing back: active
                out[i] += raw
                if dq_out is not None:
                    dramp = (np.sign(pen) / eps) if abs(pen) < eps else 0.0
                    dq_out[i] -= k[i] + d[i] * v[i] * dramp
                    dv_out[i] -= d[i] * ramp

    def _accel(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """θ̈ = ABA(q, v, τ + τ_stop − b v[, fext]) with the held torque ``self._tau``."""
        if self._push_on:
            return pin.aba(self._pm, self._pd, q, v, self._generalised_force(q, v),
                           self._push_fext(q))
        return pin.aba(self._pm, self._pd, q, v, self._generalised_force(q, v))

    def _hold_pushes(self, t0: float, t1: float) -> None:
        """Hold, per push frame, the pushes' wrench averaged over ``[t0, t1)`` (world axes).

        The average (overlap / (t1 − t0) times the wrench) keeps each push's impulse exact
        whatever its alignment with the steps; its edges are resolved to the step.
        """
        held = self._push_held
        held[:] = 0.0
        span = t1 - t0
        for (start, end, wrench), slot in zip(self._push_windows, self._push_slot):
            overlap = min(t1, end) - max(t0, start)
            if overlap > _PUSH_EDGE_RTOL * span:
                held[slot] += (min(overlap, span) / span) * wrench
        self._push_on = bool(held.any())

    def _hold_pushes_at(self, t: float) -> None:
        """Hold the instantaneous wrench of the pushes active at ``t`` (``start <= t < end``)."""
        held = self._push_held
        held[:] = 0.0
        for (start, end, wrench), slot in zip(self._push_windows, self._push_slot):
            if start <= t < end:
                held[slot] += wrench
        self._push_on = bool(held.any())

    def _push_fext(self, q: np.ndarray) -> pin.StdVec_Force:
        """The held push wrenches at posture ``q`` as Pinocchio external forces.

        A force ``F`` and torque ``T`` (world axes) at the origin of a frame whose position in
        its parent joint's frame is ``p`` act on that joint's body as the spatial force
        ``(Rᵀ F, Rᵀ T + p × Rᵀ F)`` in the joint's local frame (``R`` the joint frame's
        world orientation), which is what ``pin.aba`` expects.
        """
        pm, pdk, fext, acc = self._pm, self._push_data, self._fext, self._push_acc
        pin.forwardKinematics(pm, pdk, q)
        acc[:] = 0.0
        for slot, (jid, row, p) in enumerate(self._push_local):
            w = self._push_held[slot]
            if not w.any():
                continue
            rot = pdk.oMi[jid].rotation
            f = w[:3] @ rot                        # Rᵀ F
            t = w[3:] @ rot
            a = acc[row]
            a[:3] += f
            a[3] += t[0] + p[1] * f[2] - p[2] * f[1]
            a[4] += t[1] + p[2] * f[0] - p[0] * f[2]
            a[5] += t[2] + p[0] * f[1] - p[1] * f[0]
        for row, jid in enumerate(self._push_joints):
            fext[jid] = pin.Force(acc[row, :3], acc[row, 3:])
        return fext

    def acceleration(self, q, v, tau, t: float | None = None) -> np.ndarray:
        """Acceleration (rad/s²) of the simulated plant at ``(q, v)`` under the torque ``tau``.

        ABA of :attr:`plant` with ``tau`` (N·m, as given: not clipped), the joint-limit stops,
        viscous friction and, if ``t`` (s) is given, the instantaneous wrench of the pushes
        active at ``t``. Coulomb friction is not included (it is set-valued at rest and
        applied as an impulse per step, see :meth:`step`); nor is the noise.
        """
        q = _vec(q, self.n, "q")
        v = _vec(v, self.n, "v")
        saved_tau, saved_held, saved_on = self._tau.copy(), self._push_held.copy(), self._push_on
        try:
            self._tau[:] = _vec(tau, self.n, "tau")
            if t is None:
                self._push_on = False
            else:
                self._hold_pushes_at(float(t))
            return self._accel(q, v).copy()
        finally:
            self._tau[:] = saved_tau
            self._push_held[:] = saved_held
            self._push_on = saved_on

    def _generalised_force(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``τ + τ_stop(q, v) − b v`` in the preallocated buffer ``self._ext``."""
        ext = self._ext
        ext[:] = self._tau
        if self.joint_limit_stop:
            self._add_stop(q, v, ext)
        if self._has_friction:
            ext -= self.friction * v
        return ext

    # ------------------------------------------------------------------ stepping
    def step(self, tau) -> None:
        """Advance the state by ``dt`` with the torque ``tau`` (N·m, shape (n,)) held constant.

        Order within a step: the smooth dynamics over ``substeps`` integrator steps of
        ``h = dt / substeps`` (each push's wrench held at its average over each of them), then
        the noise increment of the velocity, then the implicit Coulomb friction over ``dt``
        (module docstring; it resists the noise too).
        """
        tau_in = np.asarray(tau, dtype=np.float64)
        if tau_in.shape != (self.n,):
            raise ValueError(f"Simulator.step: tau must have shape ({self.n},), got {tau_in.shape}")
        if self.clip_effort:
            np.clip(tau_in, -self.model.effort_limit, self.model.effort_limit, out=self._tau)
        else:
            self._tau[:] = tau_in
        self.last_tau[:] = self._tau
        q, v = self.q, self.v
        if self._has_coulomb:
            q_start, v_start = q.copy(), v.copy()
        if self.pushes:
            first = self.steps * self.substeps
            for i in range(self.substeps):
                self._hold_pushes((first + i) * self.h, (first + i + 1) * self.h)
                self._advance(q, v, self.h, 0)
            self._push_on = False
        else:
            for _ in range(self.substeps):
                self._advance(q, v, self.h, 0)
        if self._noisy:
            self.rng.standard_normal(out=self._noise)
            np.multiply(self._noise, self._noise_scale, out=self.last_noise)
            v += self.last_noise
        if self._has_coulomb:
            self._coulomb_step(q, v, q_start, v_start)
        self.steps += 1
        self.t = self.steps * self.dt
        if not (np.isfinite(q).all() and np.isfinite(v).all()):
            raise FloatingPointError(
                f"Simulator: state became non-finite at t = {self.t:.4f} s (torque too large "
                f"for the step, or a singular model)")

    def _coulomb_step(self, q: np.ndarray, v: np.ndarray, q_start: np.ndarray,
                      v_start: np.ndarray) -> None:
        r"""Implicit Coulomb friction over the step (Moreau time-stepping), in place.

        With ``(q*, v*)`` the state after the smooth step and the noise, ``M = M̃(q*)``:

        .. math::
            v^+ = \arg\min_v \tfrac12 (v - v^*)^\top M (v - v^*)
                  + \Delta t \sum_i f_i |v_i|, \qquad
            q^+ = q^* + \tfrac{\Delta t}{2} (v^+ - v^*),

        i.e. ``M (v+ − v*) = Δt τ_c`` with ``τ_c,i = −f_i sign(v+_i)`` where ``v+_i ≠ 0`` and
        ``|τ_c,i| <= f_i`` where ``v+_i = 0`` (exactly: stuck joints are at rest). The
        position correction spreads the friction impulse uniformly over the step, so a joint
        sliding under constant forces follows the exact ``q`` (for constant ``M``). A joint
        that ends the step stuck moves by the trapezoid ``Δt/2 (v_i(t) + 0)`` instead: one
        that was already at rest stays exactly where it is (no creep under a load that
        stiction holds).
        """
        idx = self._coulomb_idx
        minv = pin.computeMinverse(self._pm, self._pd, q)
        minv = np.triu(minv) + np.triu(minv, 1).T
        cols = minv[:, idx] if idx.size < self.n else minv
        p, v_k, fallback = _friction_impulse(cols[idx] if idx.size < self.n else minv,
                                             v[idx], self.dt * self.coulomb_friction[idx])
        self.coulomb_fallbacks += int(fallback)
        dv = -(cols @ p)
        dv[idx] = v_k - v[idx]
        v += dv
        v[idx] = v_k                  # stuck joints exactly 0.0
        q += (0.5 * self.dt) * dv
        stuck = idx[v_k == 0.0]
        q[stuck] = q_start[stuck] + (0.5 * self.dt) * v_start[stuck]
        self.last_coulomb[:] = 0.0
        self.last_coulomb[idx] = -p / self.dt

    def _advance(self, q: np.ndarray, v: np.ndarray, h: float, depth: int) -> None:
        """One integrator step of size h; a step that looks unresolved is redone in 8 substeps.

        Unresolved: non-finite; (RK4) the stage accelerations differ by more than
        ``refine_threshold`` times ``1 + max|v|`` over the step, i.e. the velocity changes on a
        time scale shorter than h (a stiff stop contact of a light joint, fast coordinate spin
        near the shoulder's gimbal lock); (GL4) the stage equations did not converge.
        """
        can_refine = depth < self.max_refine
        if self.max_refine == 0 and self.integrator == "rk4":
            self._rk4(q, v, h)
            return
        q_save, v_save = q.copy(), v.copy()
        if self.integrator == "rk4":
            bad = self._rk4(q, v, h) > self.refine_threshold
        else:
            bad = not self._gl4(q, v, h)
            if bad and not can_refine:
                raise FloatingPointError(
                    f"Simulator (gl4): stage equations did not converge at t = {self.t:.4f} s; "
                    f"use a smaller dt or more substeps")
        bad = bad or not (np.isfinite(q).all() and np.isfinite(v).all())
        if bad and can_refine:
            self.refined_steps += 1
            q[:] = q_save
            v[:] = v_save
            for _ in range(8):
                self._advance(q, v, h / 8.0, depth + 1)

    def _rk4(self, q: np.ndarray, v: np.ndarray, h: float) -> float:
        a1 = self._accel(q, v)
        q2 = q + 0.5 * h * v
        v2 = v + 0.5 * h * a1
        a2 = self._accel(q2, v2)
        q3 = q + 0.5 * h * v2
        v3 = v + 0.5 * h * a2
        a3 = self._accel(q3, v3)
        q4 = q + h * v3
        v4 = v + h * a3
        a4 = self._accel(q4, v4)
        spread = (h * float(np.max(np.abs(a4 - a1) + np.abs(a3 - a2)))
                  / (1.0 + float(np.max(np.abs(v)))))
        q += (h / 6.0) * (v + 2.0 * v2 + 2.0 * v3 + v4)
        v += (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        return spread

    def _gl4(self, q: np.ndarray, v: np.ndarray, h: float) -> bool:
        """One Gauss–Legendre step: K_i = f(y + h Σ_j a_ij K_j), y+ = y + h Σ_i b_i K_i.

        Returns False (state untouched) if neither the fixed point nor Newton converged.
        """
        A = GL4_A
        a0 = self._accel(q, v)
        kq = np.array([v, v])          # stage slopes of q (= stage velocities)
        kv = np.array([a0, a0])        # stage slopes of v (= stage accelerations)
        converged = False
        prev = np.inf
        # in a stop the fixed point contracts slowly (stiff spring-damper): go to Newton directly
        sweeps = 0 if (self.joint_limit_stop and self._outside(q)) else 40
        for it in range(sweeps):
            qs = q + h * (A @ kq)
            vs = v + h * (A @ kv)
            new_kv = np.array([self._accel(qs[0], vs[0]), self._accel(qs[1], vs[1])])
            dq = np.max(np.abs(vs - kq))
            dv = np.max(np.abs(new_kv - kv))
            kq, kv = vs, new_kv
            if (dq <= self.gl4_tol * (1.0 + np.max(np.abs(kq)))
                    and dv <= self.gl4_tol * (1.0 + np.max(np.abs(kv)))):
                converged = True
                break
            # slow contraction (stiff stop contact): Newton is cheaper than many more sweeps
            if it >= 2 and dv > 0.5 * prev:
                break
            prev = dv
        if not converged:
            stages = self._gl4_newton(q, v, h)
            if stages is None:
                return False
            kq, kv = stages
        q += h * (GL4_B @ kq)
        v += h * (GL4_B @ kv)
        return True

    def _stage_jacobian(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Jacobian (2n × 2n) of f(q, v) = (v, θ̈(q, v)) including stops and friction."""
        n = self.n
        if self._push_on:   # (the derivatives take fext as fixed in the joint frames)
            pin.computeABADerivatives(self._pm, self._pd, q, v, self._generalised_force(q, v),
                                      self._push_fext(q))
        else:
            pin.computeABADerivatives(self._pm, self._pd, q, v, self._generalised_force(q, v))
        da_dq = np.array(self._pd.ddq_dq)
        da_dv = np.array(self._pd.ddq_dv)
        minv = np.array(self._pd.Minv)
        minv = np.triu(minv) + np.triu(minv, 1).T
        if self._has_friction:
            da_dv -= minv * self.friction[None, :]
        if self.joint_limit_stop:
            dtq, dtv = np.zeros(self.n), np.zeros(self.n)
            self._add_stop(q, v, np.zeros(self.n), dtq, dtv)
            da_dq += minv * dtq[None, :]
            da_dv += minv * dtv[None, :]
        jf = np.zeros((2 * n, 2 * n))
        jf[:n, n:] = np.eye(n)
        jf[n:, :n] = da_dq
        jf[n:, n:] = da_dv
        return jf

    def _gl4_residual(self, q, v, h, k):
        """G(K) = K − f(y + h (A ⊗ I) K) and the stage points, K = [Kq1, Kv1, Kq2, Kv2]."""
        n, m = self.n, 2 * self.n
        kq_ = np.array([k[:n], k[m:m + n]])
        kv_ = np.array([k[n:m], k[m + n:]])
        qs = q + h * (GL4_A @ kq_)
        vs = v + h * (GL4_A @ kv_)
        f = np.concatenate([vs[0], self._accel(qs[0], vs[0]), vs[1], self._accel(qs[1], vs[1])])
        return k - f, qs, vs

    def _gl4_newton(self, q, v, h) -> tuple[np.ndarray, np.ndarray] | None:
        """Damped Newton on the GL4 stage equations G(K) = K − f(y + h (A ⊗ I) K) = 0.

        Stage Jacobians from Pinocchio's ABA derivatives plus the stop/friction terms;
        backtracking on |G| guards against cycling at the stops' kinks.
        """
        self.gl4_newton_steps += 1
        n, A = self.n, GL4_A
        m = 2 * n
        # restart from the explicit slope: the slowly converging fixed-point iterate is poor
        a0 = self._accel(q, v)
        k = np.concatenate([v, a0, v, a0])
        g, qs, vs = self._gl4_residual(q, v, h, k)
        gnorm = float(np.linalg.norm(g))
        # 1) simplified Newton: one Jacobian at y for both stages, factorised once
        lu = scipy.linalg.lu_factor(np.eye(2 * m) - h * np.kron(A, self._stage_jacobian(q, v)))
        for _ in range(20):
            dk = scipy.linalg.lu_solve(lu, -g)
            k_new = k + dk
            g_new, qs_new, vs_new = self._gl4_residual(q, v, h, k_new)
            g_new_norm = float(np.linalg.norm(g_new))
            if not g_new_norm < gnorm:      # not contracting (contact state changed): full Newton
                break
            k, g, qs, vs, gnorm = k_new, g_new, qs_new, vs_new, g_new_norm
            if np.max(np.abs(dk)) <= self.gl4_tol * (1.0 + np.max(np.abs(k))):
                return (np.array([k[:n], k[m:m + n]]), np.array([k[n:m], k[m + n:]]))
        # 2) full damped Newton with stage Jacobians
        self.gl4_full_newton_steps += 1
        for _ in range(50):
            jac = np.eye(2 * m)
            for i in range(2):   # dG_i/dK_j = δ_ij I − h a_ij f'(Y_i)
                jf = self._stage_jacobian(qs[i], vs[i])
                for j in range(2):
                    jac[i * m:(i + 1) * m, j * m:(j + 1) * m] -= h * A[i, j] * jf
            dk = np.linalg.solve(jac, -g)
            if not np.isfinite(dk).all():
                return None
            alpha = 1.0
            for _ in range(12):
                k_new = k + alpha * dk
                g_new, qs_new, vs_new = self._gl4_residual(q, v, h, k_new)
                g_new_norm = float(np.linalg.norm(g_new))
                if g_new_norm <= (1.0 - 1e-4 * alpha) * gnorm or g_new_norm == 0.0:
                    break
                alpha *= 0.5
            k, g, qs, vs, gnorm = k_new, g_new, qs_new, vs_new, g_new_norm
            if np.max(np.abs(alpha * dk)) <= self.gl4_tol * (1.0 + np.max(np.abs(k))):
                break
        else:
            return None
        return (np.array([k[:n], k[m:m + n]]), np.array([k[n:m], k[m + n:]]))

    # ------------------------------------------------------------------ energy
    def total_energy(self) -> float:
        """Kinetic + potential energy (J) of the simulated plant (stops not included)."""
        return self.plant.kinetic_energy(self.q, self.v) + self.plant.potential_energy(self.q)


def simulate(model: ArmModel, controller: Callable[[float, np.ndarray, np.ndarray], np.ndarray],
             T: float, dt: float = 1e-3, **sim_kw) -> dict[str, np.ndarray]:
    """Run ``controller`` in closed loop with a :class:`Simulator` for ``T`` seconds.

    At each step ``k`` (time ``t_k = k dt``) the controller is called as
    ``tau = controller(t_k, q_k, v_k)`` (it may return a reused buffer) and the simulator
    advances with ``tau`` held over ``[t_k, t_{k+1})``.

    Parameters
    ----------
    model : ArmModel
    controller : callable (t, q, v) -> tau
    T : float
        Duration (s); ``N = round(T / dt)`` steps.
    dt : float
        Step (s).
    **sim_kw
        Passed to :class:`Simulator` (``integrator``, ``noise_c``, ``seed``, ``q0``, ``v0``, ...).

    Returns
    -------
    dict
        ``t`` (N+1,) s; ``q``, ``v`` (N+1, n) rad, rad/s; ``tau`` (N, n) N·m, the applied
        torque on each step; ``gravity`` (N, n) N·m, ``g(q_k)`` on each step (for
        :func:`aac_ros.core.metrics.energy_without_gravity`) of the nominal ``model``
        (not of a mismatched plant: ``sim_kw`` ``mass_scale``, ``payload_mass``).
    """
    if not (T > 0):
        raise ValueError(f"simulate: T must be > 0, got {T}")
    sim = Simulator(model, dt=dt, **sim_kw)
    steps = int(round(T / dt))
    n = model.n
    t = np.arange(steps + 1) * dt
    q = np.empty((steps + 1, n))
    v = np.empty((steps + 1, n))
    tau = np.empty((steps, n))
    grav = np.empty((steps, n))
    q[0], v[0] = sim.q, sim.v
    pm, pd = model.model, model.model.createData()
    for k in range(steps):
        grav[k] = pin.computeGeneralizedGravity(pm, pd, sim.q)
        sim.step(controller(t[k], sim.q.copy(), sim.v.copy()))
        tau[k] = sim.last_tau
        q[k + 1], v[k + 1] = sim.q, sim.v
    return {"t": t, "q": q, "v": v, "tau": tau, "gravity": grav}
