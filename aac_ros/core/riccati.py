r"""The AAC sweep: a discrete-time, time-varying LQ tracking problem in joint-acceleration space.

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

Value ``V_k(x) = x' P_k x − 2 s_k' x + c_k``; with ``P̃ = γ P_{k+1}``, ``s̃ = γ s_{k+1}``::

    Quu = h q + B'P̃B + h Ĥ           Ĥ_jl = Tr(h_j' P̃ h_l)
    Qux = B'P̃A + h F                  F_ji = Tr(h_j' P̃ g_i)
    Qxx = h p + A'P̃A + h Ĝ            Ĝ_il = Tr(g_i' P̃ g_l)
    qu  = B's̃ + h q ω − B'P̃d − h h̄    h̄_j = Tr(h_j' P̃ c),  d = D k
    qx  = h p y + A's̃ − A'P̃d − h ḡ    ḡ_i = Tr(g_i' P̃ c)
    u*  = kff − K x,   K = Quu⁻¹ Qux,   kff = Quu⁻¹ qu          (w1 = kff, w2 = −K)
    P_k = Qxx − Qux'K,   s_k = qx − Qux' kff,
    c_k = h y'py + h ω'qω + d'P̃d − 2 s̃'d + γ c_{k+1} + h Tr(c'P̃c) − qu' kff

This is the paper's eqs. 13–24 derived in discrete time; it does not reproduce the printed
typos (eq. 22 ``−2αa`` is ``−(αa + a'α)``; eq. 20 ``w2 = −q̄(…)`` is ``−q̄⁻¹(…)``). Additive
noise ``c`` only changes the constant (certainty equivalence); ``g`` and ``h`` change the gains.

The integral state θ̄ is ``∫ σ(t)(θ − ξ(t)) dt``: the tracking error integrated over the task
windows only (σ = 1 there, 0 in flight), starting from 0 when the plan starts, target 0. The
drift ``k_t = −σ_t [0; ξ_t; 0]`` carries the ``−ξ`` term.

Three solvers, one contract:

* :func:`solve_dense` — a straightforward dense numpy sweep of the formulas above; supports every
  term (noise ``g``, ``h``). It is the reference and the benchmark baseline.
* the coupled numba kernel (full ``p``, ``q``; ``c`` but no ``g``/``h``) exploits ``A = A3 ⊗ I``,
  uses BLAS (dgemm) for the O(N² n) products and skips ``p`` on steps where it is zero; it
  keeps only ``P_0`` and fills the full ``P`` (and ``Quu``) lazily on first access.
* the separable numba kernel (a :class:`SeparableAACProblem`: per-joint 3×3 blocks, scalar
  control per joint) — with weights shared by all joints the gains are computed once; gains
  and feed-forward run in one call and ``s`` is written directly in stacked order.

:func:`solve` picks the fastest applicable one. :func:`retarget` reuses the gains of a solution
for a new target (the gains do not depend on ``y``, ``ω``, ``k``, ``c``): only the feed-forward
pass runs again. :func:`replan` is the re-solve from a state measured at step m: neither pass
depends on the state, so it is the tail of the solution (no sweep runs).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Union

import numpy as np
import scipy.linalg

try:  # numba is a hard dependency of the package, but keep the module importable without it
    import numba

    from aac_ros.core._blas import call_dgemm, dgemm_address, store_fence, stream_f64

    _njit = numba.njit(cache=True, fastmath=False, nogil=True)
    # Re-association lets LLVM vectorise the reductions; NaN/inf semantics are kept (no
    # 'nnan'/'ninf') so the divergence checks stay meaningful. The sweep kernels divide only by
    # checked-positive pivots: the numpy error model drops the ZeroDivisionError branches that
    # keep loops from vectorising.
    _njit_kernel = numba.njit(cache=True, nogil=True, error_model="numpy",
                              fastmath={"reassoc", "contract", "nsz", "arcp"})
except ImportError:  # pragma: no cover
    numba = None
    dgemm_address = None  # the coupled kernel needs numba: solve() takes solve_dense instead

    def _njit(f):
        return f

    _njit_kernel = _njit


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
    """Permutation ``perm`` with ``x_stacked[perm] = x_per_joint`` (``[θ_j, θ̄_j, θ̇_j]`` per joint)."""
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
    if not np.allclose(mats, np.swapaxes(mats, -1, -2), rtol=1e-10, atol=1e-12 * max(1.0, np.abs(mats).max(initial=0))):
        raise ValueError(f"{name} is not symmetric")
    flat = mats.reshape((-1,) + mats.shape[-2:])
    uniq = np.unique(flat, axis=0) if flat.shape[0] > 1 else flat
    eig = np.linalg.eigvalsh(uniq)
    scale = max(1.0, float(np.abs(eig).max(initial=0.0)))
    if strict and not np.all(eig > 1e-12 * scale):
        raise ValueError(f"{name} is not positive definite (smallest eigenvalue {eig.min():.3g})")
    if not strict and not np.all(eig > -1e-9 * scale):
        raise ValueError(f"{name} is not positive semi-definite (smallest eigenvalue {eig.min():.3g})")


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
        self.omega = np.zeros((T, n)) if self.omega is None else np.ascontiguousarray(self.omega, float)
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
            if self.g.ndim != 3 or self.g.shape[:2] != (N, N) or (m is not None and self.g.shape[2] != m):
                raise ValueError(f"g has shape {self.g.shape}, expected ({N}, {N}, m)")
            m = self.g.shape[2]
        if self.h is not None:
            if self.h.ndim != 3 or self.h.shape[:2] != (n, N) or (m is not None and self.h.shape[2] != m):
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
        self.omega = np.zeros((T, n)) if self.omega is None else np.ascontiguousarray(self.omega, float)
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
        return AACProblem(self.dt, p, q, y, self.omega.copy(), k, self.gate.copy(), self.discount, c=c)


# --------------------------------------------------------------------------------------------
# Solutions
# --------------------------------------------------------------------------------------------

@dataclass
class AACSolution:
    """Policy ``u_k = w1_k + w2_k x`` and value ``V_k(x) = x'P_k x − 2 s_k'x + c_k``.

    For a separable problem the gains are kept compact (``K_joint`` (T, J, 3) in per-joint
    order, ``P_joint`` (T+1, J, 3, 3)); ``w2`` and ``P`` expand them on first use.

    The coupled kernel does not store the T+1 value Hessians (84 MB at n = 30) nor ``Quu``
    while sweeping: it keeps ``P_0`` and, on the first access of ``P`` or ``Quu``, re-runs the
    same sweep on the problem's arrays (kept by reference, like ``gate`` and ``k``) to fill
    them — bit-identical to storing them the first time. Do not modify the problem's arrays in
    place before reading ``P``.
    """

    dt: float
    n: int
    w1: np.ndarray                       # (T, n)
    s: np.ndarray                        # (T+1, 3n) stacked order
    const: np.ndarray                    # (T+1,)
    gate: np.ndarray                     # (T,)
    _k: Optional[np.ndarray]             # (T, 3n) drift, stacked order (None: from _k_joint)
    _w2: Optional[np.ndarray] = None     # (T, n, 3n)
    _P: Optional[np.ndarray] = None      # (T+1, 3n, 3n)
    K_joint: Optional[np.ndarray] = None  # (T, J, 3)
    P_joint: Optional[np.ndarray] = None  # (T+1, J, 3, 3)
    _Quu: Optional[np.ndarray] = None    # (T, n, n) coupled, or (T, J) separable
    _P0: Optional[np.ndarray] = field(default=None, repr=False)        # (3n, 3n) P_0 when P is lazy
    _P_source: Optional[tuple] = field(default=None, repr=False)       # coupled sweep inputs for P
    _k_joint: Optional[np.ndarray] = field(default=None, repr=False)   # (T, n, 3) drift, per joint
    _numpy: bool = field(default=False, repr=False)  # from the numpy path: no kernel on its methods

    @property
    def steps(self) -> int:
        return self.w1.shape[0]

    @property
    def separable(self) -> bool:
        return self.K_joint is not None

    @property
    def w2(self) -> np.ndarray:
        """Feedback gains (T, n, 3n), ``w2 = −K``."""
        if self._w2 is None:
            T, n = self.steps, self.n
            w2 = np.zeros((T, n, 3 * n))
            K = np.broadcast_to(self.K_joint, (T, n, 3))
            j = np.arange(n)
            for c in range(3):
                w2[:, j, c * n + j] = -K[:, :, c]
            self._w2 = w2
        return self._w2

    @property
    def k(self) -> np.ndarray:
        """Drift held over each step (T, 3n), stacked order."""
        if self._k is None:
            self._k = _stacked(self._k_joint, self.n)
        return self._k

    def _fill_lazy(self) -> None:
        if self._P_source is not None and (self._P is None or self._Quu is None):
            self._P, self._Quu = _coupled_value_hessians(self._P_source)

    @property
    def Quu(self) -> Optional[np.ndarray]:
        """``h q + B'P̃B`` per step: (T, n, n) coupled, (T, J) separable (for the feed-forward)."""
        if self._Quu is None:
            self._fill_lazy()
        return self._Quu

    @property
    def P(self) -> np.ndarray:
        """Value Hessians (T+1, 3n, 3n)."""
        if self._P is None:
            self._fill_lazy()
        if self._P is None:
            T, n = self.steps, self.n
            perm = joint_to_state_index(n)
            P = np.zeros((T + 1, 3 * n, 3 * n))
            Pj = np.broadcast_to(self.P_joint, (T + 1, n, 3, 3))
            for j in range(n):
                idx = perm[3 * j:3 * j + 3]
                P[:, idx[:, None], idx[None, :]] = Pj[:, j]
            self._P = P
        return self._P

    def value(self, x: np.ndarray, step: int = 0) -> float:
        """Expected cost-to-go ``V_k(x)`` from state x at step k."""
        x = np.asarray(x, float)
        T = self.steps
        if self._P is None and self._P0 is not None and step in (0, -(T + 1)):
            Pk = self._P0                      # no need to fill the lazy P for the initial value
        else:
            Pk = self.P[step]
        return float(x @ Pk @ x - 2 * self.s[step] @ x + self.const[step])

    def control(self, x: np.ndarray, step: int) -> np.ndarray:
        """``u_k = w1_k + w2_k x``."""
        return self.w1[step] + self.w2[step] @ np.asarray(x, float)

    def expected_trajectory(self, x0: np.ndarray) -> np.ndarray:
        """Mean state trajectory (T+1, 3n) from ``x0`` under the policy (noise has zero mean)."""
        x0 = np.asarray(x0, float)
        n, T = self.n, self.steps
        if x0.shape != (3 * n,):
            raise ValueError(f"x0 has shape {x0.shape}, expected ({3 * n},)")
        if self.separable:
            perm = joint_to_state_index(n)
            xj = x0[perm].reshape(n, 3)
            K = np.ascontiguousarray(np.broadcast_to(self.K_joint, (T, n, 3)))
            if self._k_joint is not None:
                kj = self._k_joint
            else:
                kj = np.ascontiguousarray(self.k[:, perm].reshape(T, n, 3))
            rollout = (_rollout_separable_numpy if self._numpy or numba is None
                       else _rollout_separable)
            out = rollout(self.dt, xj, K, self.w1, kj, self.gate)
            X = np.empty((T + 1, 3 * n))
            X[:, perm] = out.reshape(T + 1, 3 * n)
            return X
        return _rollout_coupled(self.dt, x0, self.w1, self.w2, self.k, self.gate)


@_njit
def _rollout_separable(h, xj, K, kff, kj, gate):  # pragma: no cover - numba
    T, n = kff.shape
    out = np.empty((T + 1, n, 3))
    out[0] = xj
    for t in range(T):
        s = gate[t]
        for j in range(n):
            th, ib, v = out[t, j, 0], out[t, j, 1], out[t, j, 2]
            u = kff[t, j] - (K[t, j, 0] * th + K[t, j, 1] * ib + K[t, j, 2] * v)
            k0, k1, k2 = kj[t, j, 0], kj[t, j, 1], kj[t, j, 2]
            out[t + 1, j, 0] = th + h * v + h * h / 2 * u + h * k0 + h * h / 2 * k2
            out[t + 1, j, 1] = (ib + s * h * th + s * h * h / 2 * v + s * h ** 3 / 6 * u
                                + s * h * h / 2 * k0 + h * k1 + s * h ** 3 / 6 * k2)
            out[t + 1, j, 2] = v + h * u + h * k2
    return out


def _rollout_coupled(h, x0, w1, w2, k, gate):
    T, n = w1.shape
    X = np.empty((T + 1, 3 * n))
    X[0] = x0
    cache: dict[float, tuple] = {}
    for t in range(T):
        g = float(gate[t])
        if g not in cache:
            cache[g] = zoh(h, n, g)
        A, B, D = cache[g]
        u = w1[t] + w2[t] @ X[t]
        X[t + 1] = A @ X[t] + B @ u + D @ k[t]
    return X


# --------------------------------------------------------------------------------------------
# Dense reference sweep (and benchmark baseline)
# --------------------------------------------------------------------------------------------

def solve_dense(problem: AACProblem) -> AACSolution:
    """Straightforward dense numpy sweep of the module's equations, every term included.

    Costs O(T N³) with full matrix products per step; the reference for tests and the
    baseline of ``aac-ros bench plan``.
    """
    if isinstance(problem, SeparableAACProblem):
        problem = problem.to_coupled()
    pr = problem
    T, n = pr.steps, pr.n
    N, h = 3 * n, pr.dt
    gamma = discount_factor(h, pr.discount)
    P = np.empty((T + 1, N, N))
    s = np.empty((T + 1, N))
    const = np.empty(T + 1)
    w1 = np.empty((T, n))
    w2 = np.empty((T, n, N))
    Quu_all = np.empty((T, n, n))
    P[T] = h * pr.p[T]
    s[T] = h * pr.p[T] @ pr.y[T]
    const[T] = h * pr.y[T] @ pr.p[T] @ pr.y[T]
    zoh_cache: dict[float, tuple] = {}
    for t in range(T - 1, -1, -1):
        sigma = float(pr.gate[t])
        if sigma not in zoh_cache:
            zoh_cache[sigma] = zoh(h, n, sigma)
        A, B, D = zoh_cache[sigma]
        Pt, st = gamma * P[t + 1], gamma * s[t + 1]
        d = D @ pr.k[t]
        Quu = h * pr.q[t] + B.T @ Pt @ B
        Qux = B.T @ Pt @ A
        Qxx = h * pr.p[t] + A.T @ Pt @ A
        qu = B.T @ st + h * pr.q[t] @ pr.omega[t] - B.T @ Pt @ d
        qx = h * pr.p[t] @ pr.y[t] + A.T @ st - A.T @ Pt @ d
        c0 = (h * pr.y[t] @ pr.p[t] @ pr.y[t] + h * pr.omega[t] @ pr.q[t] @ pr.omega[t]
              + d @ Pt @ d - 2 * st @ d + gamma * const[t + 1])
        if pr.c is not None:
            c0 += h * np.trace(pr.c.T @ Pt @ pr.c)
        if pr.h is not None:
            HP = np.einsum("jam,ab->jbm", pr.h, Pt)              # h_j' P̃ (as (j, b, m))
            Quu += h * np.einsum("jbm,lbm->jl", HP, pr.h)
            if pr.g is not None:
                Qux += h * np.einsum("jbm,ibm->ji", HP, pr.g)
            if pr.c is not None:
                qu -= h * np.einsum("jbm,bm->j", HP, pr.c)
        if pr.g is not None:
            GP = np.einsum("iam,ab->ibm", pr.g, Pt)
            Qxx += h * np.einsum("ibm,lbm->il", GP, pr.g)
            if pr.c is not None:
                qx -= h * np.einsum("ibm,bm->i", GP, pr.c)
        Quu = 0.5 * (Quu + Quu.T)
        try:
            cho = scipy.linalg.cho_factor(Quu, lower=True)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"Quu is not positive definite at step {t}") from exc
        K = scipy.linalg.cho_solve(cho, Qux)
        kff = scipy.linalg.cho_solve(cho, qu)
        Pk = Qxx - Qux.T @ K
        P[t] = 0.5 * (Pk + Pk.T)
        s[t] = qx - Qux.T @ kff
        const[t] = c0 - qu @ kff
        w1[t], w2[t], Quu_all[t] = kff, -K, Quu
    if not (np.all(np.isfinite(P[0])) and np.all(np.isfinite(s[0]))):
        raise FloatingPointError("the Riccati sweep diverged (NaN/inf in the value function)")
    return AACSolution(h, n, w1, s, const, pr.gate, pr.k, _w2=w2, _P=P, _Quu=Quu_all)


# --------------------------------------------------------------------------------------------
# Plain numpy path of the separable sweep (no compilation: usable while the kernels compile)
# --------------------------------------------------------------------------------------------

def _separable_outputs(T: int, n: int, J: int) -> tuple:
    """Empty ``(P, K, Quu, s, const, kff)`` of a separable sweep (T steps, n joints, J weights)."""
    return (np.empty((T + 1, J, 3, 3)), np.empty((T, J, 3)), np.empty((T, J)),
            np.empty((T + 1, 3 * n)), np.empty(T + 1), np.empty((T, n)))


def _sweep_separable_numpy(h, gamma, p, q, y, omega, k, gate, c):
    """The separable sweep of :func:`_sweep_separable` in numpy: the same per-joint formulas as
    3×3 / (n, 3) array products per step (a Python loop over the steps only).

    Returns ``(P, K, Quu, s, const, kff)`` like the kernel's output arrays; raises
    FloatingPointError where the kernel reports a failing step.
    """
    T, n = omega.shape
    J = q.shape[1]
    P, K, Quu, s, const, kff = _separable_outputs(T, n, J)
    hps = h * 0.5 * (p + np.swapaxes(p, -1, -2))   # the kernel reads p's upper triangle symmetrised
    mats: dict[float, tuple] = {}
    P[T] = h * p[T]
    for t in range(T - 1, -1, -1):
        sg = float(gate[t])
        if sg not in mats:
            mats[sg] = zoh_joint(h, sg)
        A3, B3, _ = mats[sg]
        Pt = gamma * P[t + 1]                     # (J, 3, 3)
        PA = Pt @ A3
        u = B3 @ PA                               # Qux (J, 3)
        quu = h * q[t] + (Pt @ B3) @ B3           # (J,)
        if not np.all(quu > 0.0):
            raise FloatingPointError(f"the Riccati sweep diverged at step {t}")
        Kt = u / quu[:, None]
        X = hps[t] + np.swapaxes(A3.T @ PA, -1, -2) - u[:, :, None] * Kt[:, None, :]
        P[t] = 0.5 * (X + np.swapaxes(X, -1, -2))
        Quu[t], K[t] = quu, Kt
    if not np.all(np.isfinite(P[0])):
        raise FloatingPointError("the Riccati sweep diverged at step 0")
    # feed-forward, per joint rows (n, 3); J = 1 broadcasts over the joints
    py = (p @ y[..., None])[..., 0]             # p y per joint (T+1, n, 3)
    s[T] = (h * py[T]).T.ravel()
    const[T] = float(np.sum(y[T] * h * py[T]))
    for t in range(T - 1, -1, -1):
        A3, B3, D3 = mats[float(gate[t])]
        S = gamma * s[t + 1].reshape(3, n).T      # s̃ per joint (n, 3)
        Pt = gamma * P[t + 1]
        D = k[t] @ D3.T                           # d = D k per joint
        PD = (Pt @ D[:, :, None])[:, :, 0]
        Z = S - PD
        qu = Z @ B3 + h * q[t] * omega[t]
        quu = Quu[t]
        ff = qu / quu
        kff[t] = ff
        st = h * py[t] + Z @ A3 - (quu * ff)[:, None] * K[t]
        s[t] = st.T.ravel()
        noise = h * float(np.sum((Pt @ c[:, :, None])[:, :, 0] * c))
        c0 = (gamma * const[t + 1] + h * float(np.sum(y[t] * py[t]))
              + h * float(np.sum(q[t] * omega[t] * omega[t])) + float(np.sum(D * PD))
              - 2.0 * float(np.sum(S * D)) - float(qu @ ff) + noise)
        const[t] = c0
        if not np.isfinite(c0):
            raise FloatingPointError(f"the feed-forward pass diverged at step {t}")
    return P, K, Quu, s, const, kff


def _rollout_separable_numpy(h, xj, K, kff, kj, gate):
    """:func:`_rollout_separable` in numpy (vectorised over the joints)."""
    T, n = kff.shape
    out = np.empty((T + 1, n, 3))
    out[0] = xj
    for t in range(T):
        s = gate[t]
        th, ib, v = out[t, :, 0], out[t, :, 1], out[t, :, 2]
        u = kff[t] - (K[t, :, 0] * th + K[t, :, 1] * ib + K[t, :, 2] * v)
        k0, k1, k2 = kj[t, :, 0], kj[t, :, 1], kj[t, :, 2]
        out[t + 1, :, 0] = th + h * v + h * h / 2 * u + h * k0 + h * h / 2 * k2
        out[t + 1, :, 1] = (ib + s * h * th + s * h * h / 2 * v + s * h ** 3 / 6 * u
                            + s * h * h / 2 * k0 + h * k1 + s * h ** 3 / 6 * k2)
        out[t + 1, :, 2] = v + h * u + h * k2
    return out


# --------------------------------------------------------------------------------------------
# Fast kernels
# --------------------------------------------------------------------------------------------

#: Below this many joints the coupled kernel computes A'P̃A, Qux and Quu in one fused pass over
#: the n×n block index (fewer, longer loops); from it on, in row passes that LLVM vectorises.
_FUSED_MAX_JOINTS = 12


@_njit_kernel
def _sweep_coupled(h, gamma, p, q, y, omega, k, gate, CC, p_active, P, s, const, w1, w2, Quu_out,
                   P0, store_P, write_gains, small, dgemm):  # pragma: no cover - numba
    """Coupled backward sweep exploiting A = A3 ⊗ I, B = B3 ⊗ I (n×n blocks of P).

    Per step, with P̃ = γ P_{k+1}:

    * ``Qux = (B'P̃) A`` by rows (each row of P̃ is three n-blocks),
      ``Quu = h q + (B'P̃) B``;
    * ``Quu = L L'`` (Cholesky; a non-positive pivot means Quu is not positive definite),
      ``Quu⁻¹ = L⁻ᵀ L⁻¹``, ``−K = −Quu⁻¹ Qux`` (written to ``w2``);
    * ``P_k = h p + A'P̃A − Qux'K`` on the upper triangle, mirrored (exactly symmetric): the
      ``−Qux'K`` term is added by BLAS ``dgemm`` (address ``dgemm``, beta = 1) straight into P's
      upper blocks; a step with ``p_active[t]`` false has p = 0 and does not read p;
      ``s_k = h p y + A'(s̃ − P̃d) − Qux' kff``, ``c_k = … − qu' kff``.

    For large n (not ``small``) −K is computed in a scratch block and streamed into ``w2`` with
    non-temporal stores: the gains are written once and not read again here.

    ``P`` (T+1, N, N) is written only when ``store_P`` (otherwise two N×N buffers alternate);
    ``P0`` always receives P_0; ``Quu_out`` is written with ``P``. ``w2`` receives −K only when
    ``write_gains``. Loop indices are
    unsigned so that no negative-index wrap-around blocks vectorisation. Returns −1, or the
    step at which Quu is not positive definite or the value turned NaN/inf.
    """
    T = w1.shape[0]
    n = w1.shape[1]
    N = 3 * n
    u1 = np.uint64(1)
    nn = np.uint64(n)
    n2 = np.uint64(2 * n)
    NN = np.uint64(N)
    bufA = np.zeros((N, N))   # dgemm adds into whole blocks, lower entries included (mirrored
    bufB = np.zeros((N, N))   # over afterwards): keep them finite
    vrow = np.empty(N)
    Qux = np.empty((n, N))
    brow = np.empty(N)
    Kscratch = np.empty((n, N))
    Quu = np.empty((n, n))
    L = np.empty((n, n))
    Li = np.zeros((n, n))
    Qi = np.empty((n, n))
    st = np.empty(N)
    d = np.empty(N)
    Ptd = np.empty(N)
    py = np.empty(N)
    sv = np.empty(N)
    tmp = np.empty(n)
    qu = np.empty(n)
    ff = np.empty(n)
    has_c = CC.shape[0] == N
    stream_gains = write_gains and not small
    # dgemm's by-address scalars: dims N, n, 2n; alpha/beta 1, −1, 0; 'N', 'T'
    dims = np.array([N, n, 2 * n], dtype=np.int32)
    scal = np.array([1.0, -1.0, 0.0])
    trans = np.array([ord("N"), ord("T")], dtype=np.uint8)
    pN, pn, pn2 = dims.ctypes.data, dims.ctypes.data + 4, dims.ctypes.data + 8
    pone, pmone, pzero = scal.ctypes.data, scal.ctypes.data + 8, scal.ctypes.data + 16
    cN, cT = trans.ctypes.data, trans.ctypes.data + 1
    f64 = np.uint64(8)
    # terminal: P_T = h p_T, s_T = h p_T y_T, c_T = y_T' s_T
    tT = np.uint64(T)
    Pcur = P[tT] if store_P else bufA
    for a in range(NN):
        acc = 0.0
        for b in range(NN):
            Pcur[a, b] = h * p[tT, a, b]
            acc += p[tT, a, b] * y[tT, b]
        s[tT, a] = h * acc
    ct = 0.0
    for a in range(NN):
        ct += y[tT, a] * s[tT, a]
    const[tT] = ct
    for ti in range(T - 1, -1, -1):
        t = np.uint64(ti)
        t1 = t + u1
        Ps = Pcur
        if store_P:
            Pd = P[t]
        elif (T - 1 - ti) % 2 == 0:
            Pd = bufB
        else:
            Pd = bufA
        G = w2[t] if write_gains and not stream_gains else Kscratch
        sg = gate[t]
        a02, a10, a12 = h, sg * h, sg * h * h / 2   # A3 = [[1,0,h],[σh,1,σh²/2],[0,0,1]]
        b0, b1, b2 = h * h / 2, sg * h ** 3 / 6, h  # B3
        # d = D k, D3 = [[h,0,h²/2],[σh²/2,h,σh³/6],[0,0,h]]
        has_d = False
        for i in range(nn):
            k0, k1, k2 = k[t, i], k[t, nn + i], k[t, n2 + i]
            d[i] = h * k0 + h * h / 2 * k2
            d[nn + i] = sg * h * h / 2 * k0 + h * k1 + sg * h ** 3 / 6 * k2
            d[n2 + i] = h * k2
            if k0 != 0.0 or k1 != 0.0 or k2 != 0.0:
                has_d = True
        for a in range(NN):
            st[a] = gamma * s[t1, a]
        # P̃ d and Tr(P̃ CC) (CC = c c' symmetric)
        dPd = 0.0
        if has_d:
            for a in range(NN):
                acc = 0.0
                for b in range(NN):
                    acc += Ps[a, b] * d[b]
                Ptd[a] = gamma * acc
                dPd += d[a] * Ptd[a]
        else:
            for a in range(NN):
                Ptd[a] = 0.0
        trc = 0.0
        if has_c:
            for a in range(NN):
                acc = 0.0
                for b in range(NN):
                    acc += Ps[a, b] * CC[a, b]
                trc += acc
            trc *= gamma
        if small:
            # small n: one pass over the local index (r, c) of the blocks P̃_ab[r, c] gives
            # M = A'(P̃A) (blocks IJ, I ≤ J) in Pd, Qux and B'P̃B; R_aJ = (P̃A)_aJ below
            for r in range(nn):
                for c in range(nn):
                    p00 = gamma * Ps[r, c]
                    p01 = gamma * Ps[r, nn + c]
                    p02 = gamma * Ps[r, n2 + c]
                    p10 = gamma * Ps[nn + r, c]
                    p11 = gamma * Ps[nn + r, nn + c]
                    p12 = gamma * Ps[nn + r, n2 + c]
                    p20 = gamma * Ps[n2 + r, c]
                    p21 = gamma * Ps[n2 + r, nn + c]
                    p22 = gamma * Ps[n2 + r, n2 + c]
                    r00 = p00 + a10 * p01
                    r02 = a02 * p00 + a12 * p01 + p02
                    r10 = p10 + a10 * p11
                    r12 = a02 * p10 + a12 * p11 + p12
                    r20 = p20 + a10 * p21
                    r22 = a02 * p20 + a12 * p21 + p22
                    Pd[r, c] = r00 + a10 * r10
                    Pd[r, nn + c] = p01 + a10 * p11
                    Pd[r, n2 + c] = r02 + a10 * r12
                    Pd[nn + r, nn + c] = p11
                    Pd[nn + r, n2 + c] = r12
                    Pd[n2 + r, n2 + c] = a02 * r02 + a12 * r12 + r22
                    Qux[r, c] = b0 * r00 + b1 * r10 + b2 * r20
                    Qux[r, nn + c] = b0 * p01 + b1 * p11 + b2 * p21
                    Qux[r, n2 + c] = b0 * r02 + b1 * r12 + b2 * r22
                    Quu[r, c] = h * q[t, r, c] + (b0 * (b0 * p00 + b1 * p01 + b2 * p02)
                                                  + b1 * (b0 * p10 + b1 * p11 + b2 * p12)
                                                  + b2 * (b0 * p20 + b1 * p21 + b2 * p22))
        else:
            # row r of B'P̃ → Qux[r] = (B'P̃)[r] A, Quu[r] = h q[r] + (B'P̃)[r] B
            for r in range(nn):
                for b in range(NN):
                    brow[b] = gamma * (b0 * Ps[r, b] + b1 * Ps[nn + r, b] + b2 * Ps[n2 + r, b])
                for c in range(nn):
                    Qux[r, c] = brow[c] + a10 * brow[nn + c]
                for c in range(nn):
                    Qux[r, nn + c] = brow[nn + c]
                for c in range(nn):
                    Qux[r, n2 + c] = a02 * brow[c] + a12 * brow[nn + c] + brow[n2 + c]
                for c in range(nn):
                    Quu[r, c] = h * q[t, r, c] + (b0 * brow[c] + b1 * brow[nn + c] + b2 * brow[n2 + c])
        for i in range(nn):
            for j in range(i):
                m = 0.5 * (Quu[i, j] + Quu[j, i])
                Quu[i, j] = m
                Quu[j, i] = m
        if store_P:
            for i in range(nn):
                for j in range(nn):
                    Quu_out[t, i, j] = Quu[i, j]
        # qu = B'(s̃ − P̃d) + h q ω ; the ω'qω term of the constant
        c0 = gamma * const[t1]
        for i in range(nn):
            acc = 0.0
            for j in range(nn):
                acc += q[t, i, j] * omega[t, j]
            c0 += h * omega[t, i] * acc
            qu[i] = (h * acc + b0 * (st[i] - Ptd[i]) + b1 * (st[nn + i] - Ptd[nn + i])
                     + b2 * (st[n2 + i] - Ptd[n2 + i]))
        # Cholesky Quu = L L'
        for j in range(nn):
            acc = Quu[j, j]
            for m in range(j):
                acc -= L[j, m] * L[j, m]
            if not acc > 0.0:
                return ti
            ljj = np.sqrt(acc)
            L[j, j] = ljj
            for i in range(j + u1, nn):
                acc = Quu[i, j]
                for m in range(j):
                    acc -= L[i, m] * L[j, m]
                L[i, j] = acc / ljj
        # Li = L⁻¹ (lower; its upper triangle stays 0), Qi = −Quu⁻¹ = −Li' Li
        for i in range(nn):
            for j in range(i):
                tmp[j] = 0.0
            for m in range(i):
                lim = L[i, m]
                for j in range(i):          # Li[m, j] = 0 for j > m
                    tmp[j] += lim * Li[m, j]
            lii = L[i, i]
            for j in range(i):
                Li[i, j] = -tmp[j] / lii
            Li[i, i] = 1.0 / lii
        # Fortran views: F(Qi) = Qi (symmetric) = −F(Li) F(Li)ᵀ
        call_dgemm(dgemm, cN, cT, pn, pn, pn, pmone, Li.ctypes.data, pn, Li.ctypes.data, pn, pzero,
                   Qi.ctypes.data, pn)
        # kff = Quu⁻¹ qu ; −K = Qi Qux (into w2)
        qk = 0.0
        for i in range(nn):
            acc = 0.0
            for j in range(nn):
                acc -= Qi[i, j] * qu[j]
            ff[i] = acc
            w1[t, i] = acc
            qk += qu[i] * acc
        np.dot(Qi, Qux, G)
        # P_k = h p + A'P̃A − Qux'K on the upper triangle, then mirrored. p is symmetric PSD, so
        # a zero diagonal means p_k = 0 (|p_ab|² ≤ p_aa p_bb): such steps (flight) never read p.
        pnz = p_active[t]
        if small:                 # M is in Pd already
            if pnz:
                for a in range(NN):
                    for b in range(a, NN):
                        Pd[a, b] += h * p[t, a, b]
            # Pd += Qux'G (Fortran views: F(Pd) += F(G) F(Qux)ᵀ)
            call_dgemm(dgemm, cN, cT, pN, pN, pn, pone, G.ctypes.data, pN, Qux.ctypes.data, pN, pone,
                       Pd.ctypes.data, pN)
        else:
            # A'P̃A on the upper triangle, row by row: row a of A'P̃ (a combination of P̃'s rows,
            # A' = A3' ⊗ I) times A, whose column blocks are [v0 + σh v1, v1, h v0 + σh²/2 v1 + v2].
            # (Every inner loop stores to one array only, so that LLVM vectorises it.)
            for r in range(nn):           # block row 0: v = P̃_0r + σh P̃_1r
                a = r
                for b in range(NN):
                    vrow[b] = gamma * (Ps[r, b] + a10 * Ps[nn + r, b])
                for c in range(r, nn):
                    Pd[a, c] = vrow[c] + a10 * vrow[nn + c]
                for c in range(nn):
                    Pd[a, nn + c] = vrow[nn + c]
                for c in range(nn):
                    Pd[a, n2 + c] = a02 * vrow[c] + a12 * vrow[nn + c] + vrow[n2 + c]
            for r in range(nn):           # block row 1: v = P̃_1r
                a = nn + r
                for c in range(r, nn):
                    Pd[a, nn + c] = gamma * Ps[a, nn + c]
                for c in range(nn):
                    Pd[a, n2 + c] = gamma * (a02 * Ps[a, c] + a12 * Ps[a, nn + c] + Ps[a, n2 + c])
            for r in range(nn):           # block row 2: v = h P̃_0r + σh²/2 P̃_1r + P̃_2r
                a = n2 + r
                for c in range(r, nn):
                    vrow[c] = gamma * (a02 * Ps[r, c] + a12 * Ps[nn + r, c] + Ps[a, c])
                for c in range(r, nn):
                    vrow[nn + c] = gamma * (a02 * Ps[r, nn + c] + a12 * Ps[nn + r, nn + c] + Ps[a, nn + c])
                for c in range(r, nn):
                    vrow[n2 + c] = gamma * (a02 * Ps[r, n2 + c] + a12 * Ps[nn + r, n2 + c] + Ps[a, n2 + c])
                for c in range(r, nn):
                    Pd[a, n2 + c] = a02 * vrow[c] + a12 * vrow[nn + c] + vrow[n2 + c]
            if pnz:
                for a in range(NN):
                    for b in range(a, NN):
                        Pd[a, b] += h * p[t, a, b]
            # only P's upper blocks need Qux'G: block row 0 (n × N) and blocks 11, 12, 22
            # (2n × 2n). Fortran views: F(Pd_IJ) += F(G_J) F(Qux_I)ᵀ, leading dimension N.
            call_dgemm(dgemm, cN, cT, pN, pn, pn, pone, G.ctypes.data, pN, Qux.ctypes.data, pN, pone,
                       Pd.ctypes.data, pN)
            call_dgemm(dgemm, cN, cT, pn2, pn2, pn, pone, G.ctypes.data + nn * f64, pN,
                       Qux.ctypes.data + nn * f64, pN, pone, Pd.ctypes.data + (nn * NN + nn) * f64, pN)
            if stream_gains:
                gt = w2[t].ctypes.data
                for i in range(nn):
                    for c in range(NN):
                        stream_f64(gt + (i * NN + c) * f64, G[i, c])
        for a in range(NN):
            for b in range(a + u1, NN):
                Pd[b, a] = Pd[a, b]
        # p y from the upper triangle (rows of p are still in cache)
        for a in range(NN):
            py[a] = 0.0
        if pnz:
            for a in range(NN):
                ya = y[t, a]
                acc = p[t, a, a] * ya
                for b in range(a + u1, NN):
                    acc += p[t, a, b] * y[t, b]
                for b in range(a + u1, NN):
                    py[b] += p[t, a, b] * ya
                py[a] += acc
        # s_k = h p y + A'(s̃ − P̃d) − Qux' kff ; A'z blocks: [z0 + σh z1, z1, h z0 + σh²/2 z1 + z2]
        for a in range(NN):
            sv[a] = 0.0
        for m in range(nn):
            fm = ff[m]
            for a in range(NN):
                sv[a] += fm * Qux[m, a]
        for i in range(nn):
            z0, z1, z2 = st[i] - Ptd[i], st[nn + i] - Ptd[nn + i], st[n2 + i] - Ptd[n2 + i]
            s[t, i] = z0 + a10 * z1
            s[t, nn + i] = z1
            s[t, n2 + i] = a02 * z0 + a12 * z1 + z2
        for a in range(NN):
            s[t, a] += h * py[a] - sv[a]
            c0 += h * y[t, a] * py[a] - 2.0 * st[a] * d[a]
        c0 += dPd + h * trc
        const[t] = c0 - qk
        if not np.isfinite(const[t]):
            return ti
        Pcur = Pd
    if stream_gains:
        store_fence()
    for a in range(NN):
        for b in range(NN):
            P0[a, b] = Pcur[a, b]
    return -1


@_njit
def _sweep_separable_gains(h, gamma, p, q, gate, P, K, Quu_out):  # pragma: no cover
    """Per-joint 3×3 Riccati recursion (gains only). p (T+1, J, 3, 3), q (T, J)."""
    T, J = q.shape
    for j in range(J):
        for a in range(3):
            for b in range(3):
                P[T, j, a, b] = h * p[T, j, a, b]
    for t in range(T - 1, -1, -1):
        sg = gate[t]
        a02, a10, a12 = h, sg * h, sg * h * h / 2
        b0, b1, b2 = h * h / 2, sg * h ** 3 / 6, h
        for j in range(J):
            p00 = gamma * P[t + 1, j, 0, 0]
            p01 = gamma * P[t + 1, j, 0, 1]
            p02 = gamma * P[t + 1, j, 0, 2]
            p11 = gamma * P[t + 1, j, 1, 1]
            p12 = gamma * P[t + 1, j, 1, 2]
            p22 = gamma * P[t + 1, j, 2, 2]
            # PA columns (P symmetric)
            pa00 = p00 + a10 * p01
            pa10 = p01 + a10 * p11
            pa20 = p02 + a10 * p12
            pa01, pa11, pa21 = p01, p11, p12
            pa02 = a02 * p00 + a12 * p01 + p02
            pa12 = a02 * p01 + a12 * p11 + p12
            pa22 = a02 * p02 + a12 * p12 + p22
            # A'PA
            m00 = pa00 + a10 * pa10
            m01 = pa01 + a10 * pa11
            m02 = pa02 + a10 * pa12
            m11 = pa11
            m12 = pa12
            m22 = a02 * pa02 + a12 * pa12 + pa22
            # Qux = B'PA (1×3), Quu = h q + B'PB
            u0 = b0 * pa00 + b1 * pa10 + b2 * pa20
            u1 = b0 * pa01 + b1 * pa11 + b2 * pa21
            u2 = b0 * pa02 + b1 * pa12 + b2 * pa22
            pb0 = p00 * b0 + p01 * b1 + p02 * b2
            pb1 = p01 * b0 + p11 * b1 + p12 * b2
            pb2 = p02 * b0 + p12 * b1 + p22 * b2
            quu = h * q[t, j] + b0 * pb0 + b1 * pb1 + b2 * pb2
            if not quu > 0.0:
                return t
            Quu_out[t, j] = quu
            k0, k1, k2 = u0 / quu, u1 / quu, u2 / quu
            K[t, j, 0] = k0
            K[t, j, 1] = k1
            K[t, j, 2] = k2
            P[t, j, 0, 0] = h * p[t, j, 0, 0] + m00 - u0 * k0
            v01 = h * 0.5 * (p[t, j, 0, 1] + p[t, j, 1, 0]) + m01 - u0 * k1
            v02 = h * 0.5 * (p[t, j, 0, 2] + p[t, j, 2, 0]) + m02 - u0 * k2
            v12 = h * 0.5 * (p[t, j, 1, 2] + p[t, j, 2, 1]) + m12 - u1 * k2
            P[t, j, 0, 1] = v01
            P[t, j, 1, 0] = v01
            P[t, j, 0, 2] = v02
            P[t, j, 2, 0] = v02
            P[t, j, 1, 2] = v12
            P[t, j, 2, 1] = v12
            P[t, j, 1, 1] = h * p[t, j, 1, 1] + m11 - u1 * k1
            P[t, j, 2, 2] = h * p[t, j, 2, 2] + m22 - u2 * k2
    return -1


@_njit_kernel
def _sweep_separable_feedforward(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s, const, kff):  # pragma: no cover
    """Feed-forward pass (s, constant, kff) given the gains. Per-joint inputs, J ∈ {1, n};
    ``s`` (T+1, 3n) is written in stacked order ``s[t, a n + j]``.

    With shared weights (J = 1) the per-step scalars (P̃, K, Quu, q, p) are loaded once, the
    noise term is ``h Tr(P̃ Σ_j c_j c_j')`` and steps with ``p = 0`` and ``k = 0`` (flight) take
    a short loop over the joints (the general formulas with ``p y = 0``, ``d = 0``).
    """
    T, n = omega.shape
    J = q.shape[1]
    shared = J == 1
    nn = np.uint64(n)
    n2 = np.uint64(2 * n)
    # Σ_j c_j c_j' for the shared noise term
    cc00 = cc01 = cc02 = cc11 = cc12 = cc22 = 0.0
    for j in range(nn):
        cj0, cj1, cj2 = c[j, 0], c[j, 1], c[j, 2]
        cc00 += cj0 * cj0
        cc01 += cj0 * cj1
        cc02 += cj0 * cj2
        cc11 += cj1 * cj1
        cc12 += cj1 * cj2
        cc22 += cj2 * cj2
    ct = 0.0
    tT = np.uint64(T)
    for j in range(nn):
        jj = j if J > 1 else np.uint64(0)
        for a in range(3):
            acc = 0.0
            for b in range(3):
                acc += p[tT, jj, a, b] * y[tT, j, b]
            s[tT, np.uint64(a) * nn + j] = h * acc
            ct += y[tT, j, a] * h * acc
    const[tT] = ct
    u0 = np.uint64(0)
    for ti in range(T - 1, -1, -1):
        t = np.uint64(ti)
        t1 = t + np.uint64(1)
        sg = gate[t]
        a02, a10, a12 = h, sg * h, sg * h * h / 2
        b0, b1, b2 = h * h / 2, sg * h ** 3 / 6, h
        c0 = gamma * const[t1]
        quiet = False
        if shared:
            quiet = True
            for a in range(3):
                for b in range(3):
                    if p[t, u0, a, b] != 0.0:
                        quiet = False
            for j in range(nn):
                if k[t, j, 0] != 0.0 or k[t, j, 1] != 0.0 or k[t, j, 2] != 0.0:
                    quiet = False
        if quiet:
            p00 = gamma * P[t1, u0, 0, 0]
            p01 = gamma * P[t1, u0, 0, 1]
            p02 = gamma * P[t1, u0, 0, 2]
            p11 = gamma * P[t1, u0, 1, 1]
            p12 = gamma * P[t1, u0, 1, 2]
            p22 = gamma * P[t1, u0, 2, 2]
            qj = q[t, u0]
            quu = Quu[t, u0]
            k0, k1, k2 = K[t, u0, 0], K[t, u0, 1], K[t, u0, 2]
            c0 += h * (cc00 * p00 + cc11 * p11 + cc22 * p22 + 2.0 * (cc01 * p01 + cc02 * p02 + cc12 * p12))
            for j in range(nn):
                z0, z1, z2 = gamma * s[t1, j], gamma * s[t1, nn + j], gamma * s[t1, n2 + j]
                om = omega[t, j]
                qu = b0 * z0 + b1 * z1 + b2 * z2 + h * qj * om
                ff = qu / quu
                kff[t, j] = ff
                s[t, j] = z0 + a10 * z1 - quu * k0 * ff
                s[t, nn + j] = z1 - quu * k1 * ff
                s[t, n2 + j] = a02 * z0 + a12 * z1 + z2 - quu * k2 * ff
                c0 += h * qj * om * om - qu * ff
        else:
            for j in range(nn):
                jj = j if J > 1 else u0
                s0, s1, s2 = gamma * s[t1, j], gamma * s[t1, nn + j], gamma * s[t1, n2 + j]
                kk0, kk1, kk2 = k[t, j, 0], k[t, j, 1], k[t, j, 2]
                d0 = h * kk0 + h * h / 2 * kk2
                d1 = sg * h * h / 2 * kk0 + h * kk1 + sg * h ** 3 / 6 * kk2
                d2 = h * kk2
                p00 = gamma * P[t1, jj, 0, 0]
                p01 = gamma * P[t1, jj, 0, 1]
                p02 = gamma * P[t1, jj, 0, 2]
                p11 = gamma * P[t1, jj, 1, 1]
                p12 = gamma * P[t1, jj, 1, 2]
                p22 = gamma * P[t1, jj, 2, 2]
                pd0 = p00 * d0 + p01 * d1 + p02 * d2
                pd1 = p01 * d0 + p11 * d1 + p12 * d2
                pd2 = p02 * d0 + p12 * d1 + p22 * d2
                z0, z1, z2 = s0 - pd0, s1 - pd1, s2 - pd2
                qj = q[t, jj]
                om = omega[t, j]
                qu = b0 * z0 + b1 * z1 + b2 * z2 + h * qj * om
                quu = Quu[t, jj]
                ff = qu / quu
                kff[t, j] = ff
                k0, k1, k2 = K[t, jj, 0], K[t, jj, 1], K[t, jj, 2]
                y0, y1, y2 = y[t, j, 0], y[t, j, 1], y[t, j, 2]
                py0 = p[t, jj, 0, 0] * y0 + p[t, jj, 0, 1] * y1 + p[t, jj, 0, 2] * y2
                py1 = p[t, jj, 1, 0] * y0 + p[t, jj, 1, 1] * y1 + p[t, jj, 1, 2] * y2
                py2 = p[t, jj, 2, 0] * y0 + p[t, jj, 2, 1] * y1 + p[t, jj, 2, 2] * y2
                # s_k = h p y + A'z − Qux' kff, Qux' = quu K'
                s[t, j] = h * py0 + z0 + a10 * z1 - quu * k0 * ff
                s[t, nn + j] = h * py1 + z1 - quu * k1 * ff
                s[t, n2 + j] = h * py2 + a02 * z0 + a12 * z1 + z2 - quu * k2 * ff
                c0 += (h * (y0 * py0 + y1 * py1 + y2 * py2)
                       + h * qj * om * om
                       + d0 * pd0 + d1 * pd1 + d2 * pd2 - 2.0 * (s0 * d0 + s1 * d1 + s2 * d2) - qu * ff)
                if not shared:
                    cj0, cj1, cj2 = c[j, 0], c[j, 1], c[j, 2]
                    c0 += h * (cj0 * (p00 * cj0 + p01 * cj1 + p02 * cj2)
                               + cj1 * (p01 * cj0 + p11 * cj1 + p12 * cj2)
                               + cj2 * (p02 * cj0 + p12 * cj1 + p22 * cj2))
            if shared:
                p00 = gamma * P[t1, u0, 0, 0]
                p01 = gamma * P[t1, u0, 0, 1]
                p02 = gamma * P[t1, u0, 0, 2]
                p11 = gamma * P[t1, u0, 1, 1]
                p12 = gamma * P[t1, u0, 1, 2]
                p22 = gamma * P[t1, u0, 2, 2]
                c0 += h * (cc00 * p00 + cc11 * p11 + cc22 * p22 + 2.0 * (cc01 * p01 + cc02 * p02 + cc12 * p12))
        const[t] = c0
        if not np.isfinite(c0):
            return ti
    return -1


@_njit_kernel
def _sweep_separable(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s, const, kff):  # pragma: no cover
    """Gains then feed-forward in one call. Returns (−1, −1), or the failing step of either pass."""
    bad = _sweep_separable_gains(h, gamma, p, q, gate, P, K, Quu)
    if bad >= 0:
        return bad, -1
    for j in range(P.shape[1]):
        for a in range(3):
            for b in range(3):
                if not np.isfinite(P[0, j, a, b]):
                    return 0, -1
    return -1, _sweep_separable_feedforward(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s, const, kff)


def _stacked(arr_joint: np.ndarray, n: int) -> np.ndarray:
    """(T, n, 3) per-joint order → (T, 3n) stacked order."""
    return np.ascontiguousarray(np.swapaxes(arr_joint, 1, 2)).reshape(arr_joint.shape[0], 3 * n)


def _solve_separable_numpy(pr: SeparableAACProblem) -> AACSolution:
    gamma = discount_factor(pr.dt, pr.discount)
    P, K, Quu, s, const, kff = _sweep_separable_numpy(pr.dt, gamma, pr.p, pr.q, pr.y, pr.omega,
                                                      pr.k, pr.gate, pr.c)
    return AACSolution(pr.dt, pr.n, kff, s, const, pr.gate, None, K_joint=K, P_joint=P, _Quu=Quu,
                       _k_joint=pr.k, _numpy=True)


def _solve_separable(pr: SeparableAACProblem) -> AACSolution:
    T, n, h = pr.steps, pr.n, pr.dt
    gamma = discount_factor(h, pr.discount)
    J = pr.q.shape[1]
    P, K, Quu, s, const, kff = _separable_outputs(T, n, J)
    bad, bad_ff = _sweep_separable(h, gamma, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate, pr.c,
                                   P, K, Quu, s, const, kff)
    if bad >= 0:
        raise FloatingPointError(f"the Riccati sweep diverged at step {bad}")
    if bad_ff >= 0:
        raise FloatingPointError(f"the feed-forward pass diverged at step {bad_ff}")
    return AACSolution(h, n, kff, s, const, pr.gate, None, K_joint=K, P_joint=P, _Quu=Quu,
                       _k_joint=pr.k)


def _feedforward_separable(pr: SeparableAACProblem, sol: AACSolution) -> AACSolution:
    if sol._numpy or numba is None:
        return _solve_separable_numpy(pr)   # gains and feed-forward: the gains are cheap in numpy
    T, n, h = pr.steps, pr.n, pr.dt
    gamma = discount_factor(h, pr.discount)
    s = np.empty((T + 1, 3 * n))
    kff = np.empty((T, n))
    const = np.empty(T + 1)
    bad = _sweep_separable_feedforward(h, gamma, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate, pr.c,
                                       sol.P_joint, sol.K_joint, sol._Quu, s, const, kff)
    if bad >= 0:
        raise FloatingPointError(f"the feed-forward pass diverged at step {bad}")
    return AACSolution(h, n, kff, s, const, pr.gate, None, K_joint=sol.K_joint, P_joint=sol.P_joint,
                       _Quu=sol._Quu, _k_joint=pr.k)


@_njit
def _task_steps(p, out):  # pragma: no cover - numba
    """``out[t]`` = whether ``p[t]`` ≠ 0. p is PSD, so p_t = 0 exactly when its diagonal is 0
    (|p_ab|² ≤ p_aa p_bb). One pass before the sweep: the kernel's per-step strided check cost
    ~4 % of the 30-DOF sweep, numpy's ``diagonal().any()`` 4× this loop."""
    for t in range(p.shape[0]):
        nz = False
        for a in range(p.shape[1]):
            if p[t, a, a] != 0.0:
                nz = True
                break
        out[t] = nz
    return out


def _coupled_source(pr: AACProblem) -> tuple:
    """The arguments of :func:`_sweep_coupled` that define the solution (kept for the lazy P)."""
    CC = pr.c @ pr.c.T if pr.c is not None else np.zeros((0, 0))
    p_active = _task_steps(pr.p, np.empty(pr.p.shape[0], dtype=np.bool_))
    return (pr.dt, discount_factor(pr.dt, pr.discount), pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate,
            CC, p_active, pr.n < _FUSED_MAX_JOINTS)


def _coupled_value_hessians(src: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Re-run the coupled sweep storing every P_k and Quu_k (same arithmetic as the first run)."""
    h, gamma, p, q, y, omega, k, gate, CC, p_active, small = src
    T, n = q.shape[0], q.shape[1]
    N = 3 * n
    P = np.zeros((T + 1, N, N))   # the kernel's dgemm adds into lower entries too (then mirrored)
    Quu = np.empty((T, n, n))
    bad = _sweep_coupled(h, gamma, p, q, y, omega, k, gate, CC, p_active, P, np.empty((T + 1, N)),
                         np.empty(T + 1), np.empty((T, n)), np.empty((1, n, N)), Quu,
                         np.empty((N, N)), True, False, small, dgemm_address())
    if bad >= 0:  # pragma: no cover - the first run succeeded on the same data
        raise FloatingPointError(f"the Riccati sweep failed at step {bad} while filling P")
    return P, Quu


def _solve_coupled(pr: AACProblem) -> AACSolution:
    T, n = pr.steps, pr.n
    N = 3 * n
    src = _coupled_source(pr)
    h, gamma, p, q, y, omega, k, gate, CC, p_active, small = src
    s = np.empty((T + 1, N))
    const = np.empty(T + 1)
    w1 = np.empty((T, n))
    w2 = np.empty((T, n, N))
    P0 = np.empty((N, N))
    bad = _sweep_coupled(h, gamma, p, q, y, omega, k, gate, CC, p_active, np.empty((0, N, N)), s, const,
                         w1, w2, np.empty((0, n, n)), P0, False, True, small, dgemm_address())
    if bad >= 0:
        raise FloatingPointError(f"the Riccati sweep failed at step {bad} (Quu not positive definite or NaN)")
    return AACSolution(h, n, w1, s, const, pr.gate, pr.k, _w2=w2, _P0=P0, _P_source=src)


Problem = Union[AACProblem, SeparableAACProblem]


def solve(problem: Problem, fast: bool = True) -> AACSolution:
    """Solve an AAC problem with the fastest applicable sweep.

    A :class:`SeparableAACProblem` takes the per-joint kernel; an :class:`AACProblem` with
    noise ``g`` or ``h`` takes :func:`solve_dense`; any other the coupled kernel.

    ``fast=False`` (or numba not installed) uses no numba kernel, so nothing compiles: a
    separable problem takes the numpy version of its sweep (the same formulas, vectorised over
    the joints; the policy equals the kernel's to rounding), a coupled one :func:`solve_dense`.
    This is what a node uses while :class:`BackgroundWarmUp` compiles the kernels.
    """
    fast = fast and numba is not None
    if isinstance(problem, SeparableAACProblem):
        return _solve_separable(problem) if fast else _solve_separable_numpy(problem)
    if not fast or problem.g is not None or problem.h is not None:
        return solve_dense(problem)
    return _solve_coupled(problem)


def retarget(solution: AACSolution, problem: Problem) -> AACSolution:
    """Re-run only the feed-forward pass for a problem that differs from the solved one in
    ``y``, ``ω``, ``k`` or ``c`` only (same dt, weights, gate and discount: same gains).

    The caller vouches that the weights are unchanged; this is what makes re-targeting cheap.
    """
    if isinstance(problem, SeparableAACProblem) and solution.separable:
        return _feedforward_separable(problem, solution)
    # Coupled: the feed-forward recursion needs P and K only (see module docstring).
    pr = problem.to_coupled() if isinstance(problem, SeparableAACProblem) else problem
    if pr.g is not None or pr.h is not None:
        return solve_dense(pr)
    T, n, h = pr.steps, pr.n, pr.dt
    gamma = discount_factor(h, pr.discount)
    P, w2 = solution.P, solution.w2
    s = np.empty((T + 1, 3 * n))
    const = np.empty(T + 1)
    w1 = np.empty((T, n))
    s[T] = h * pr.p[T] @ pr.y[T]
    const[T] = pr.y[T] @ s[T]
    CC = pr.c @ pr.c.T if pr.c is not None else None
    for t in range(T - 1, -1, -1):
        A, B, D = zoh(h, n, pr.gate[t])
        Pt, st = gamma * P[t + 1], gamma * s[t + 1]
        d = D @ pr.k[t]
        z = st - Pt @ d
        Quu = solution.Quu[t]
        qu = B.T @ z + h * pr.q[t] @ pr.omega[t]
        kff = np.linalg.solve(Quu, qu)
        py = pr.p[t] @ pr.y[t]
        s[t] = h * py + A.T @ z + w2[t].T @ (Quu @ kff)   # −Qux'kff = w2'·Quu·kff
        c0 = (h * pr.y[t] @ py + h * pr.omega[t] @ pr.q[t] @ pr.omega[t] + d @ Pt @ d
              - 2 * st @ d + gamma * const[t + 1] - qu @ kff)
        if CC is not None:
            c0 += h * np.sum(Pt * CC)
        const[t], w1[t] = c0, kff
    return AACSolution(h, n, w1, s, const, pr.gate, pr.k, _w2=w2, _P=P, _Quu=solution.Quu)


def tail_problem(problem: Problem, step: int) -> Problem:
    """The remaining problem of ``problem`` from step ``m = step`` on: steps ``m … T``.

    Every stage quantity (``p``, ``q``, ``y``, ``ω``, ``k``, ``σ``) of steps ``k ≥ m`` and the
    terminal data are those of ``problem``; dt, discount and noise are unchanged. Its step 0 is
    the original step m, and its state is the original state ``x = [θ, θ̄, θ̇]`` — in particular
    θ̄ keeps counting from the original plan's start (re-anchoring θ̄ at 0 would be a different
    problem: see :func:`replan`). The cost of the tail is the original cost-to-go from m
    divided by ``γ^m`` (a constant factor: the same minimiser). The arrays are views.

    Raises
    ------
    ValueError
        ``step`` not in ``[0, T)``.
    """
    T = problem.steps
    m = int(step)
    if not 0 <= m < T:
        raise ValueError(f"step {step!r} is not in [0, {T}): nothing remains to re-plan")
    if isinstance(problem, SeparableAACProblem):
        return SeparableAACProblem(problem.dt, problem.n, problem.p[m:], problem.q[m:],
                                   problem.y[m:], problem.omega[m:], problem.k[m:],
                                   problem.gate[m:], problem.discount, problem.c, validate=False)
    return AACProblem(problem.dt, problem.p[m:], problem.q[m:], problem.y[m:], problem.omega[m:],
                      problem.k[m:], problem.gate[m:], problem.discount, problem.c, problem.g,
                      problem.h, validate=False)


def replan(solution: AACSolution, step: int) -> AACSolution:
    r"""Re-plan from the state measured at step ``m = step``: the solution of
    :func:`tail_problem` ``(problem, m)``, at no cost (no sweep runs).

    **The law.** Receding-horizon (MPC) re-planning re-solves the remaining problem from the
    measured state ``x̂_m = [θ̂_m, θ̄_m, θ̂̇_m]`` and applies its first controls. For this problem
    nothing in the sweep depends on the state:

    * the gains ``w2_k = −Quu_k⁻¹ Qux_k`` and ``P_k`` come from the Riccati recursion over
      ``p``, ``q``, ``σ``, γ and the noise (``g``, ``h``) only;
    * the feed-forward ``w1_k = Quu_k⁻¹ qu_k`` and ``s_k``, ``c_k`` from the affine pass over
      the targets ``y``, ``ω``, the drift ``k = −σ[0; ξ; 0]`` and ``c`` (see the module
      docstring) — the initial state x₀ never enters: it only selects which value ``V_0(x₀)``
      and which expected trajectory are realised.

    Both recursions run backwards from T, and for the steps ``k ≥ m`` they read only data of
    steps ``≥ m``. The tail problem therefore has, exactly (bit for bit with the same solver),

    .. math::
        w1'_j = w1_{m+j},\quad w2'_j = w2_{m+j},\quad P'_j = P_{m+j},\quad
        s'_j = s_{m+j},\quad c'_j = c_{m+j},\qquad 0 \le j \le T - m,

    whatever ``x̂_m`` is, and the re-planned control ``u = w1'_0 + w2'_0 x̂_m`` is the
    control the original policy already gives at ``x̂_m`` (Bellman's principle of optimality:
    the time-varying affine law is the closed-loop optimum from every state; MPC with the exact
    model reproduces it). Hence: with no disturbance the re-planned policy gives the original
    commands; after a perturbation it gives the original policy's commands too — it cannot
    reach the target with a smaller error, since the original policy already minimises the
    expected cost from the perturbed state.

    **What re-planning can change** is what the law above keeps fixed: the targets or weights
    (a new goal: :func:`retarget` / :func:`solve`), the horizon, the model (a drift ``k``
    estimated from measurements: :func:`retarget`), or the origin of the integral state.
    Re-anchoring θ̄ at 0 at step m (as a new plan does) changes the commands by
    ``Δu_k = −K_{θ̄,k} θ̄_m`` at the re-plan step (``K_{θ̄}`` the gains on θ̄, ``w2_k = −K_k``):
    it forgives the tracking error integrated so far, i.e. optimises another cost; with the
    paper's ``p_integral = 500`` the effect on the final error is below 1e-7 rad. The exact
    re-plan keeps θ̄ counting (the controller carries it across the swap).

    Parameters
    ----------
    solution : AACSolution
        The solved plan (T steps).
    step : int
        m, the step of the measured state, ``0 ≤ m < T``.

    Returns
    -------
    AACSolution
        The plan of the remaining ``T − m`` steps (arrays are views of ``solution``'s).
    """
    T = solution.steps
    m = int(step)
    if not 0 <= m < T:
        raise ValueError(f"step {step!r} is not in [0, {T}): nothing remains to re-plan")
    src = solution._P_source
    if solution._P is None and src is not None:
        # the coupled kernel's lazy P: the same sweep over the tail's arrays fills it
        h, gamma, p, q, y, omega, k, gate, CC, p_active, small = src
        src = (h, gamma, p[m:], q[m:], y[m:], omega[m:], k[m:], gate[m:], CC, p_active[m:],
               small)
    else:
        src = None
    sl = (lambda a: None if a is None else a[m:])
    return AACSolution(
        solution.dt, solution.n, solution.w1[m:], solution.s[m:], solution.const[m:],
        solution.gate[m:], sl(solution._k), _w2=sl(solution._w2), _P=sl(solution._P),
        K_joint=sl(solution.K_joint), P_joint=sl(solution.P_joint), _Quu=sl(solution._Quu),
        _P0=solution._P0 if m == 0 else None,
        _P_source=src, _k_joint=sl(solution._k_joint), _numpy=solution._numpy)


# --------------------------------------------------------------------------------------------
# The paper's reach problem and the holding regulator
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


def reach_schedule(targets: np.ndarray, times: np.ndarray, window: float, dt: float) -> ReachSchedule:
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


#: Default weights of the holding regulator: the paper's angle/velocity weights, but a much larger
#: integral weight than the paper's 500 — with 500 the integral mode of the steady-state loop
#: has a 20 s time constant (pole at −0.05 /s), so a transient leaves a slowly decaying offset;
#: 1e6 puts it at −2.25 /s.
HOLD_WEIGHTS = ReachWeights(p_angle=2.0e5, p_integral=1.0e6, p_velocity=500.0, q=1.0)


def hold_gains(dt: float, weights: ReachWeights = HOLD_WEIGHTS) -> np.ndarray:
    """Steady-state (infinite-horizon) regulator for holding a posture, per joint.

    Solves the discrete algebraic Riccati equation of one joint's ``[θ − ξ, θ̄, θ̇]`` chain
    (integrator on, σ = 1) with state weight ``h·diag(p_angle, p_integral, p_velocity)`` and
    control weight ``h·q`` (``scipy.linalg.solve_discrete_are``).

    Returns
    -------
    K : (3,) ndarray
        ``u_j = −K · [θ_j − ξ_j, θ̄_j, θ̇_j]`` for every joint.
    """
    weights.validate()
    if weights.p_angle <= 0:
        raise ValueError("holding needs p_angle > 0")
    A3, B3, _ = zoh_joint(dt, 1.0)
    B = B3[:, None]
    Q = dt * weights.p_joint()
    R = np.array([[dt * weights.q]])
    P = scipy.linalg.solve_discrete_are(A3, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A3)
    return K.ravel()


#: Kernel groups of :func:`warm_up`: ``separable`` (the reach problem: sweep, feed-forward,
#: expected trajectory) and ``coupled`` (the coupled sweep and its lazy P).
KERNEL_GROUPS = ("separable", "coupled")


def warm_up(kernels: tuple[str, ...] = KERNEL_GROUPS) -> float:
    """Compile (or load from cache) the numba kernels of ``kernels`` (see :data:`KERNEL_GROUPS`)
    on a tiny problem; returns seconds. Without numba there is nothing to compile (0 s)."""
    import time

    unknown = set(kernels) - set(KERNEL_GROUPS)
    if unknown:
        raise ValueError(f"unknown kernel group(s) {sorted(unknown)}; known: {KERNEL_GROUPS}")
    t0 = time.perf_counter()
    if numba is None:  # pragma: no cover
        return 0.0
    pr = reach_problem(np.zeros((1, 2)), [0.01], dt=1e-3, window=0.005)
    if "separable" in kernels:
        sol = solve(pr)
        sol.expected_trajectory(np.zeros(6))
        retarget(sol, pr)
    if "coupled" in kernels:
        solve(pr.to_coupled())
    return time.perf_counter() - t0


class BackgroundWarmUp:
    """:func:`warm_up` in a daemon thread, so that a node can start (and plan with
    ``solve(..., fast=False)``) while numba compiles or loads its cache.

    Attributes
    ----------
    ready : bool
        The kernels are compiled: ``solve(..., fast=True)`` will not compile.
    seconds : float or None
        How long the warm-up took (None while it runs).
    error : BaseException or None
        Why it failed (the numpy path stays in use then).
    """

    def __init__(self, kernels: tuple[str, ...] = KERNEL_GROUPS, on_done=None) -> None:
        import threading

        self.kernels = tuple(kernels)
        self.seconds: Optional[float] = None
        self.error: Optional[BaseException] = None
        self._on_done = on_done
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="aac-numba-warm-up", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import time

        t0 = time.perf_counter()
        try:
            self.seconds = warm_up(self.kernels)
        except BaseException as exc:  # noqa: BLE001 - reported through .error and on_done
            self.error = exc
            self.seconds = time.perf_counter() - t0
        self._done.set()
        if self._on_done is not None:
            try:
                self._on_done(self)
            except Exception:  # noqa: BLE001 - a logging callback must not kill the thread
                pass

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def ready(self) -> bool:
        return self._done.is_set() and self.error is None

    def wait(self, timeout: Optional[float] = None) -> bool:
        """Wait until the warm-up finished (successfully or not); returns :attr:`ready`."""
        self._done.wait(timeout)
        return self.ready
