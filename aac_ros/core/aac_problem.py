r"""The AAC problem and its discretisation: what the sweep (:mod:`aac_ros.core.riccati`) solves.

State ``x = [θ, θ̄, θ̇]`` (3n, stacked by kind: all angles, then all integral states, then all
velocities), control ``u = E[θ̈]`` (n). Continuous model (paper eqs. 6–7, with a task gate σ_t
on the integrator, see below)::

    ẋ = a_t x + b u + k_t,   a_t = [[0, 0, I], [σ_t I, 0, 0], [0, 0, 0]],   b = [0; 0; I]

``a_t`` is nilpotent (a³ = 0), so the exact zero-order-hold discretisation at step ``h`` is::

    A = I + a h + a² h²/2,   D = I h + a h²/2 + a² h³/6,   B = D b
    x_{k+1} = A_k x_k + B_k u_k + D_k k_k + (c + Σ_i g_i x_i + Σ_j h_j u_j) √h ε_k,  ε_k ~ N(0, I)

Cost (discounted with γ = exp(−h/λ), λ the paper's temporal discount)::

    J = E Σ_{k<T} γ^k h [(x_k − y_k)' p_k (x_k − y_k) + (u_k − ω_k)' q_k (u_k − ω_k)]
        + γ^T h (x_T − y_T)' p_T (x_T − y_T)

The integral state θ̄ is ``∫ σ(t)(θ − ξ(t)) dt``: the tracking error integrated over the task
windows only (σ = 1 there, 0 in flight), starting from 0 when the plan starts, target 0. The
drift ``k_t = −σ_t [0; ξ_t; 0]`` carries the ``−ξ`` term.

This module holds the ZOH matrices (:func:`zoh_joint`, :func:`zoh`), the discount, the input
checks, the problem containers (:class:`AACProblem`, :class:`SeparableAACProblem`) and the
paper's reach problem (:class:`ReachWeights`, :func:`reach_schedule`, :func:`reach_problem`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


# --------------------------------------------------------------------------------------------
# Discretisation
# --------------------------------------------------------------------------------------------

def zoh_joint(dt: float, gate: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH matrices of one joint's ``[θ, θ̄, θ̇]`` triple-integrator chain.

    Parameters
    ----------
    dt : float
        Step h in seconds.
    gate : float
        σ, the integrator gate (1 inside a task window, 0 in flight).

    Returns
    -------
    A3 : (3, 3) ndarray
        ``e^{a h} = I + a h + a² h²/2 = [[1, 0, h], [σh, 1, σh²/2], [0, 0, 1]]``.
    B3 : (3,) ndarray
        ``[h²/2, σh³/6, h]``.
    D3 : (3, 3) ndarray
        ``∫₀ʰ e^{a s} ds = I h + a h²/2 + a² h³/6``, the map of a drift held over the step.
    """
    h, s = float(dt), float(gate)
    A3 = np.array([[1.0, 0.0, h], [s * h, 1.0, s * h * h / 2], [0.0, 0.0, 1.0]])
    D3 = np.array([[h, 0.0, h * h / 2], [s * h * h / 2, h, s * h ** 3 / 6], [0.0, 0.0, h]])
    return A3, D3[:, 2].copy(), D3


def zoh(dt: float, n: int, gate: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH ``(A, B, D)`` of the stacked state ``[θ, θ̄, θ̇]`` of n joints (``A3 ⊗ I_n``)."""
    A3, B3, D3 = zoh_joint(dt, gate)
    eye = np.eye(n)
    return np.kron(A3, eye), np.kron(B3[:, None], eye), np.kron(D3, eye)


def joint_to_state_index(n: int) -> np.ndarray:
    """Permutation ``perm`` with ``x_stacked[perm] = x_per_joint`` (``[θ_j, θ̄_j, θ̇_j]`` per
    joint)."""
    return (np.arange(3)[None, :] * n + np.arange(n)[:, None]).ravel()


def discount_factor(dt: float, discount: Optional[float]) -> float:
    """γ = exp(−h/λ); ``None`` or ``inf`` means no discount (γ = 1)."""
    if discount is None or np.isinf(discount):
        return 1.0
    if not discount > 0:
        raise ValueError(f"discount λ must be > 0 seconds (or None), got {discount!r}")
    return float(np.exp(-dt / discount))


# --------------------------------------------------------------------------------------------
# Problems
# --------------------------------------------------------------------------------------------

def _finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")


def _shape(name: str, a: np.ndarray, shape: tuple) -> None:
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}")


def _check_spd(name: str, mats: np.ndarray, strict: bool) -> None:
    """Raise ValueError unless every matrix in ``mats`` (…, m, m) is symmetric PD (or PSD)."""
    atol = 1e-12 * max(1.0, np.abs(mats).max(initial=0))
    if not np.allclose(mats, np.swapaxes(mats, -1, -2), rtol=1e-10, atol=atol):
        raise ValueError(f"{name} is not symmetric")
    flat = mats.reshape((-1,) + mats.shape[-2:])
    uniq = np.unique(flat, axis=0) if flat.shape[0] > 1 else flat
    eig = np.linalg.eigvalsh(uniq)
    scale = max(1.0, float(np.abs(eig).max(initial=0.0)))
    if strict and not np.all(eig > 1e-12 * scale):
        raise ValueError(f"{name} is not positive definite (smallest eigenvalue {eig.min():.3g})")
    if not strict and not np.all(eig > -1e-9 * scale):
        raise ValueError(f"{name} is not positive semi-definite "
                         f"(smallest eigenvalue {eig.min():.3g})")


def steps_for(duration: float, dt: float) -> int:
    """Number of steps in ``duration`` seconds; ValueError unless it is a whole number of ``dt``."""
    if not (np.isfinite(duration) and np.isfinite(dt)) or dt <= 0 or duration <= 0:
        raise ValueError(f"horizon {duration!r} s and step {dt!r} s must be finite and positive")
    steps = int(round(duration / dt))
    if abs(steps * dt - duration) > 1e-9 * max(1.0, duration):
        raise ValueError(f"horizon {duration} s is not a whole number of steps of {dt} s")
    return steps


@dataclass
class AACProblem:
    """A coupled AAC problem over T steps of n joints (state dimension N = 3n).

    Parameters
    ----------
    dt : float
        Step h (s).
    p : (T+1, N, N) ndarray
        Symmetric PSD task weights (zero outside the task windows); ``p[T]`` is terminal.
    q : (T, n, n) ndarray
        Symmetric PD acceleration weights.
    y : (T+1, N) ndarray
        State targets (θ target ξ, θ̄ target 0, θ̇ target).
    omega : (T, n) ndarray, optional
        Desired accelerations ω (default 0).
    k : (T, N) ndarray, optional
        Drift held over each step (default 0).
    gate : (T,) ndarray, optional
        Integrator gate σ per step (default 1: θ̄ integrates θ everywhere, the paper's model).
    discount : float, optional
        λ in seconds (γ = exp(−h/λ)); None = no discount.
    c : (N, m) ndarray, optional
        Additive noise dispersion.
    g : (N, N, m) ndarray, optional
        State-dependent noise: ``g[i]`` multiplies x_i.
    h : (n, N, m) ndarray, optional
        Control-dependent noise: ``h[j]`` multiplies u_j.
    validate : bool
        Check shapes, finiteness and definiteness (ValueError with the reason).
    """

    dt: float
    p: np.ndarray
    q: np.ndarray
    y: np.ndarray
    omega: Optional[np.ndarray] = None
    k: Optional[np.ndarray] = None
    gate: Optional[np.ndarray] = None
    discount: Optional[float] = None
    c: Optional[np.ndarray] = None
    g: Optional[np.ndarray] = None
    h: Optional[np.ndarray] = None
    validate: bool = field(default=True, repr=False)

    def __post_init__(self) -> None:
        self.p = np.ascontiguousarray(self.p, dtype=float)
        self.q = np.ascontiguousarray(self.q, dtype=float)
        self.y = np.ascontiguousarray(self.y, dtype=float)
        if self.p.ndim != 3 or self.q.ndim != 3:
            raise ValueError("p must be (T+1, 3n, 3n) and q (T, n, n)")
        T, n = self.q.shape[0], self.q.shape[1]
        N = 3 * n
        if T < 1:
            raise ValueError("the horizon must have at least one step")
        self.omega = (np.zeros((T, n)) if self.omega is None
                      else np.ascontiguousarray(self.omega, float))
        self.k = np.zeros((T, N)) if self.k is None else np.ascontiguousarray(self.k, float)
        self.gate = np.ones(T) if self.gate is None else np.ascontiguousarray(self.gate, float)
        if self.c is not None:
            self.c = np.ascontiguousarray(self.c, float)
            if self.c.ndim == 1:
                self.c = self.c[:, None]
        if self.g is not None:
            self.g = np.ascontiguousarray(self.g, float)
        if self.h is not None:
            self.h = np.ascontiguousarray(self.h, float)
        if not self.validate:
            return
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {self.dt!r}")
        _shape("p", self.p, (T + 1, N, N))
        _shape("q", self.q, (T, n, n))
        _shape("y", self.y, (T + 1, N))
        _shape("omega", self.omega, (T, n))
        _shape("k", self.k, (T, N))
        _shape("gate", self.gate, (T,))
        for name in ("p", "q", "y", "omega", "k", "gate", "c", "g", "h"):
            if getattr(self, name) is not None:
                _finite(name, getattr(self, name))
        if self.c is not None and (self.c.ndim != 2 or self.c.shape[0] != N):
            raise ValueError(f"c has shape {self.c.shape}, expected ({N}, m)")
        m = None if self.c is None else self.c.shape[1]
        if self.g is not None:
            if self.g.ndim != 3 or self.g.shape[:2] != (N, N) or \
                    (m is not None and self.g.shape[2] != m):
                raise ValueError(f"g has shape {self.g.shape}, expected ({N}, {N}, m)")
            m = self.g.shape[2]
        if self.h is not None:
            if self.h.ndim != 3 or self.h.shape[:2] != (n, N) or \
                    (m is not None and self.h.shape[2] != m):
                raise ValueError(f"h has shape {self.h.shape}, expected ({n}, {N}, m)")
        discount_factor(self.dt, self.discount)
        _check_spd("q", self.q, strict=True)
        _check_spd("p", self.p, strict=False)

    @property
    def steps(self) -> int:
        """T, the number of control steps."""
        return self.q.shape[0]

    @property
    def n(self) -> int:
        """Number of joints."""
        return self.q.shape[1]


@dataclass
class SeparableAACProblem:
    """An AAC problem that splits into n independent 3-state problems (one per joint).

    Per-joint quantities are in per-joint order ``[θ_j, θ̄_j, θ̇_j]``. A joint axis of size 1
    (``p``, ``q``) means the same weights for every joint: the gains are then solved once.

    Parameters
    ----------
    dt : float
        Step h (s).
    n : int
        Number of joints.
    p : (T+1, J, 3, 3) ndarray
        PSD per-joint task weights, J = n or 1 (shared).
    q : (T, J) ndarray
        Positive per-joint acceleration weights, J = n or 1.
    y : (T+1, n, 3) ndarray
        Per-joint state targets.
    omega : (T, n) ndarray, optional
    k : (T, n, 3) ndarray, optional
    gate : (T,) ndarray, optional
    discount : float, optional
    c : (n, 3) ndarray, optional
        Joint j's own noise source loads its triple with ``c[j]`` (diagonal-per-joint noise).
    """

    dt: float
    n: int
    p: np.ndarray
    q: np.ndarray
    y: np.ndarray
    omega: Optional[np.ndarray] = None
    k: Optional[np.ndarray] = None
    gate: Optional[np.ndarray] = None
    discount: Optional[float] = None
    c: Optional[np.ndarray] = None
    validate: bool = field(default=True, repr=False)

    def __post_init__(self) -> None:
        self.p = np.ascontiguousarray(self.p, dtype=float)
        self.q = np.ascontiguousarray(self.q, dtype=float)
        self.y = np.ascontiguousarray(self.y, dtype=float)
        n = int(self.n)
        if self.q.ndim != 2:
            raise ValueError("q must be (T, n) or (T, 1) for a separable problem")
        T = self.q.shape[0]
        if T < 1:
            raise ValueError("the horizon must have at least one step")
        self.omega = (np.zeros((T, n)) if self.omega is None
                      else np.ascontiguousarray(self.omega, float))
        self.k = np.zeros((T, n, 3)) if self.k is None else np.ascontiguousarray(self.k, float)
        self.gate = np.ones(T) if self.gate is None else np.ascontiguousarray(self.gate, float)
        self.c = np.zeros((n, 3)) if self.c is None else np.ascontiguousarray(self.c, float)
        if not self.validate:
            return
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite number of seconds, got {self.dt!r}")
        J = self.q.shape[1]
        if J not in (1, n):
            raise ValueError(f"q has {J} joints, expected {n} or 1")
        _shape("p", self.p, (T + 1, J, 3, 3))
        _shape("y", self.y, (T + 1, n, 3))
        _shape("omega", self.omega, (T, n))
        _shape("k", self.k, (T, n, 3))
        _shape("gate", self.gate, (T,))
        _shape("c", self.c, (n, 3))
        for name in ("p", "q", "y", "omega", "k", "gate", "c"):
            _finite(name, getattr(self, name))
        discount_factor(self.dt, self.discount)
        if not np.all(self.q > 0):
            raise ValueError(f"q is not positive definite (smallest weight {self.q.min():.3g})")
        _check_spd("p", self.p, strict=False)

    @property
    def steps(self) -> int:
        """T, the number of control steps."""
        return self.q.shape[0]

    @property
    def shared_weights(self) -> bool:
        """True when every joint has the same p and q (gains computed once)."""
        return self.q.shape[1] == 1

    def to_coupled(self) -> AACProblem:
        """The same problem as a dense :class:`AACProblem` (for tests and the baseline)."""
        n, T = self.n, self.steps
        N = 3 * n
        perm = joint_to_state_index(n)
        p_j = np.broadcast_to(self.p, (T + 1, n, 3, 3))
        p = np.zeros((T + 1, N, N))
        for j in range(n):
            idx = perm[3 * j:3 * j + 3]
            p[:, idx[:, None], idx[None, :]] = p_j[:, j]
        q = np.zeros((T, n, n))
        q[:, np.arange(n), np.arange(n)] = np.broadcast_to(self.q, (T, n))
        y = np.empty((T + 1, N))
        y[:, perm] = self.y.reshape(T + 1, N)
        k = np.empty((T, N))
        k[:, perm] = self.k.reshape(T, N)
        c = None
        if np.any(self.c):
            c = np.zeros((N, n))
            for j in range(n):
                c[perm[3 * j:3 * j + 3], j] = self.c[j]
        return AACProblem(self.dt, p, q, y, self.omega.copy(), k, self.gate.copy(), self.discount,
                          c=c)


# --------------------------------------------------------------------------------------------
# The paper's reach problem
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ReachWeights:
    """The paper's weights (section VI): ``p`` on angles / integrals / velocities in the task
    window (zero in flight), ``q`` on accelerations throughout. Units: p_angle in 1/(rad²·s),
    q in s³/rad² — only ratios matter for the policy, scale for the value."""

    p_angle: float = 2.0e5
    p_integral: float = 500.0
    p_velocity: float = 500.0
    q: float = 1.0

    def p_joint(self) -> np.ndarray:
        """Per-joint 3×3 window weight, order [θ, θ̄, θ̇]."""
        return np.diag([self.p_angle, self.p_integral, self.p_velocity])

    def validate(self) -> None:
        for name in ("p_angle", "p_integral", "p_velocity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (np.isfinite(self.q) and self.q > 0):
            raise ValueError(f"q must be a finite number > 0 (positive definite), got {self.q!r}")


@dataclass
class ReachSchedule:
    """Per-step schedule of a multi-point goal: which steps are in a task window and the
    target angles ξ_k in force at each step."""

    dt: float
    steps: int              # T
    in_window: np.ndarray   # (T+1,) bool
    xi: np.ndarray          # (T+1, n)

    @property
    def gate(self) -> np.ndarray:
        """σ_k for the control steps (T,)."""
        return self.in_window[:-1].astype(float)


def reach_schedule(targets: np.ndarray, times: np.ndarray, window: float,
                   dt: float) -> ReachSchedule:
    """Schedule of target pairs ``(ξ_i, t_i)``: point i is in force until ``t_i + window``;
    steps with ``t_i ≤ t ≤ t_i + window`` are in its task window. The horizon ends at
    ``t_last + window`` and must be a whole number of steps.
    """
    targets = np.atleast_2d(np.asarray(targets, float))
    times = np.atleast_1d(np.asarray(times, float))
    if targets.shape[0] != times.shape[0] or targets.shape[0] == 0:
        raise ValueError(f"{targets.shape[0]} targets but {times.shape[0]} times")
    _finite("targets", targets)
    _finite("times", times)
    if window < 0 or not np.isfinite(window):
        raise ValueError(f"task window must be >= 0 s, got {window!r}")
    if times[0] < 0 or np.any(np.diff(times) <= 0):
        raise ValueError("target times must be non-negative and strictly increasing")
    T = steps_for(times[-1] + window, dt)
    t = np.arange(T + 1) * dt
    eps = 1e-9
    seg = np.searchsorted(times + window + eps, t, side="left")   # first i with t <= t_i + window
    seg = np.minimum(seg, len(times) - 1)
    in_window = t >= times[seg] - eps
    return ReachSchedule(dt, T, in_window, targets[seg])


def reach_problem(targets: np.ndarray, times: np.ndarray, dt: float = 1e-3, window: float = 0.3,
                  weights: ReachWeights = ReachWeights(), noise_c: float | np.ndarray = 0.0,
                  discount: Optional[float] = None) -> SeparableAACProblem:
    """The paper's point-to-point problem as a separable AAC problem.

    Parameters
    ----------
    targets : (P, n) array
        Target joint angles ξ_i (rad).
    times : (P,) array
        Time t_i (s, from the plan start) at which ξ_i must be reached.
    dt, window : float
        Step and task-window length (s).
    weights : ReachWeights
        ``p = diag(p_angle, p_integral, p_velocity)`` per joint inside windows, 0 in flight;
        ``q`` on accelerations.
    noise_c : float or (n,) array
        Additive acceleration noise per joint (enters the velocity row): changes the value
        constant, not the gains.
    discount : float, optional
        λ (s).
    """
    weights.validate()
    sched = reach_schedule(targets, times, window, dt)
    n = sched.xi.shape[1]
    T = sched.steps
    p = np.zeros((T + 1, 1, 3, 3))
    p[sched.in_window, 0] = weights.p_joint()
    q = np.full((T, 1), weights.q)
    y = np.zeros((T + 1, n, 3))
    y[:, :, 0] = sched.xi
    gate = sched.gate
    k = np.zeros((T, n, 3))
    k[:, :, 1] = -gate[:, None] * sched.xi[:-1]
    c = np.zeros((n, 3))
    c[:, 2] = np.broadcast_to(np.asarray(noise_c, float), (n,))
    return SeparableAACProblem(dt, n, p, q, y, None, k, gate, discount, c, validate=False)
