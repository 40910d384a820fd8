"""Baseline controllers of the paper's comparison: computed-torque control (CTC) and minimum jerk.

Computed-torque control (paper eq. 29), with ``e = ξ − θ``, ``ė = ξ̇ − θ̇`` and ``ē`` the
integral of the error::

    τ = M(θ) (ξ̈ + Kp e + Kv ė + Ki ē) − N(θ, θ̇)  =  rnea(θ, θ̇, ξ̈ + Kp e + Kv ė + Ki ē)

(Pinocchio's ``rnea(q, v, a) = M a + C v + g`` and the paper's ``N = −(C v + g)``), clipped
joint-wise to the effort limits ``|τ_i| ≤ τ_max,i``. Without saturation the closed-loop error
obeys ``ë + Kv ė + Kp e + Ki ē = −(noise acceleration)`` exactly, joint by joint, which is
stable iff ``Kp, Kv > 0`` and ``0 ≤ Ki < Kp Kv`` (Routh–Hurwitz of ``s³ + Kv s² + Kp s + Ki``).

Integral windup. The paper's eq. 32 integrates from ``t = 0``; for a step reference (plain CTC:
``ξ_t`` = the end angles from the start) the error during the flight is large and of one sign,
so the integral winds up and then overshoots in the task window (a grid search then picks
``Ki = 0``). Our default, ``integral="window"``, integrates only inside the task window,
``ē = ∫ σ(t) e dt`` with ``σ = 1`` in the window — the same convention as AAC's integral
state θ̄ (docs/CONTRACT.md) — so both controllers carry the same kind of integral action.
``integral="full"`` is eq. 32 literally, optionally clamped (``|ē_i| ≤ integral_limit``, a
plain anti-windup clamp).

Minimum jerk (Flash & Hogan 1985): ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵`` with ``τ = t/T``, which has zero
velocity and acceleration at both ends; :func:`minimum_jerk` applies it in joint space and
:func:`hand_line_minimum_jerk` along a straight hand line, mapped to joints by IK at every sample
(the previous solution is the seed and the posture, so the joint path is continuous).

:func:`grid_search_pid` is a hierarchical grid search over isotropic PID gains (the same scalar
gain on every joint, natural here: after feedback linearisation every joint has the same error
dynamics in acceleration space).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

__all__ = [
    "Reference", "CTC", "minimum_jerk", "minimum_jerk_scalar", "hand_line_minimum_jerk",
    "JointPath", "GainResult", "GridSearchResult", "grid_search_pid", "routh_hurwitz_stable",
]


# --------------------------------------------------------------------------------------------
# minimum jerk
# --------------------------------------------------------------------------------------------
def minimum_jerk_scalar(T: float,
                        t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The normalised minimum-jerk profile and its time derivatives.

    ``s(t) = 10τ³ − 15τ⁴ + 6τ⁵``, ``τ = clip(t/T, 0, 1)``; ``ṡ = (30τ² − 60τ³ + 30τ⁴)/T``,
    ``s̈ = (60τ − 180τ² + 120τ³)/T²`` (zero outside ``[0, T]``).

    Parameters
    ----------
    T : float
        Movement duration, s (> 0).
    t : array_like
        Times, s.

    Returns
    -------
    s, s_dot, s_ddot : np.ndarray
        Same shape as ``t``; ``s`` in [0, 1], ``s_dot`` in 1/s, ``s_ddot`` in 1/s².
    """
    if not T > 0:
        raise ValueError(f"minimum jerk: duration T must be > 0, got {T!r}")
    t = np.asarray(t, dtype=float)
    tau = np.clip(t / T, 0.0, 1.0)
    inside = (t >= 0.0) & (t <= T)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    sd = np.where(inside, 30.0 * tau**2 * (1.0 - tau) ** 2 / T, 0.0)
    sdd = np.where(inside, 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / T**2, 0.0)
    return s, sd, sdd


def minimum_jerk(q0: np.ndarray, q1: np.ndarray, T: float,
                 t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint-space minimum-jerk path ``q(t) = q0 + s(t) (q1 − q0)`` and its derivatives.

    Parameters
    ----------
    q0, q1 : np.ndarray
        Start and end joint angles (n,), rad.
    T : float
        Duration, s; before 0 the path stays at ``q0``, after ``T`` at ``q1``.
    t : array_like
        Sample times (m,) or a scalar, s.

    Returns
    -------
    q, qd, qdd : np.ndarray
        (m, n) (or (n,) for a scalar ``t``): rad, rad/s, rad/s².
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    if q0.shape != q1.shape or q0.ndim != 1:
        raise ValueError(f"minimum jerk: q0 {q0.shape} and q1 {q1.shape} must be equal 1-D shapes")
    s, sd, sdd = minimum_jerk_scalar(T, t)
    d = q1 - q0
    s, sd, sdd = (np.asarray(x)[..., None] for x in (s, sd, sdd))
    return q0 + s * d, sd * d, sdd * d


@dataclass
class JointPath:
    """A sampled joint trajectory ``t_k = k dt``, k = 0..K (inclusive of both ends).

    Attributes
    ----------
    t : (K+1,) s;  q, qd, qdd : (K+1, n) rad, rad/s, rad/s²;
    hand : (K+1, 3) the hand positions the path was built for (world frame, m), or None.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    hand: np.ndarray | None = None


def hand_line_minimum_jerk(model: Any, q0: np.ndarray, hand0: np.ndarray | None,
                           hand1: np.ndarray, T: float, dt: float, *,
                           posture_weight: float = 1e-6, tol: float = 1e-10,
                           max_iter: int = 100) -> JointPath:
    """Minimum-jerk straight hand line mapped to joint space by IK at every sample.

    The hand follows ``h(t) = h0 + s(t) (h1 − h0)`` (``s`` from :func:`minimum_jerk_scalar`);
    the joint angles at sample k are ``model.inverse_kinematics(h(t_k), q_{k−1})`` (the previous
    solution is both the seed and the posture, so the redundant 7-DOF path is continuous).
    Velocities and accelerations are second-order finite differences of the joint samples
    (``np.gradient``), the end velocities set to exactly zero (the hand is at rest there). The
    IK tolerance is tight (``tol``) so that the differences are smooth.

    Parameters
    ----------
    model : ArmModel
        Needs ``hand_position(q)`` and ``inverse_kinematics(xyz, q_posture, ...)``.
    q0 : np.ndarray
        Start joint angles (n,), rad.
    hand0 : np.ndarray or None
        Start hand position (3,), m; None = ``model.hand_position(q0)``.
    hand1 : np.ndarray
        End hand position (3,), m.
    T, dt : float
        Duration and sample step, s.

    Returns
    -------
    JointPath
        ``round(T/dt) + 1`` samples.
    """
    if not dt > 0 or not T > 0:
        raise ValueError(f"hand_line_minimum_jerk: T ({T!r}) and dt ({dt!r}) must be > 0")
    q_prev = np.asarray(q0, dtype=float).copy()
    h0 = np.asarray(model.hand_position(q_prev) if hand0 is None else hand0, dtype=float)
    h1 = np.asarray(hand1, dtype=float)
    steps = int(round(T / dt))
    t = np.arange(steps + 1) * dt
    s, _, _ = minimum_jerk_scalar(T, t)
    hand = h0[None, :] + s[:, None] * (h1 - h0)[None, :]
    q = np.empty((steps + 1, q_prev.size))
    for k in range(steps + 1):
        q_prev = np.asarray(model.inverse_kinematics(hand[k], q_prev, posture_weight=posture_weight,
                                                     tol=tol, max_iter=max_iter), dtype=float)
        q[k] = q_prev
    qd = np.gradient(q, dt, axis=0, edge_order=2)
    qd[0] = 0.0
    qd[-1] = 0.0
    qdd = np.gradient(qd, dt, axis=0, edge_order=2)
    return JointPath(t=t, q=q, qd=qd, qdd=qdd, hand=hand)


# --------------------------------------------------------------------------------------------
# reference and CTC
# --------------------------------------------------------------------------------------------
@dataclass
class Reference:
    """Joint reference for CTC, sampled at ``t_k = k dt`` (k = 0..K−1).

    ``window[k]`` is True inside the task window (where the integral accumulates with
    ``integral="window"``). Beyond the last sample the reference holds its last angles with
    zero velocity and acceleration.
    """

    dt: float
    xi: np.ndarray
    xi_dot: np.ndarray
    xi_ddot: np.ndarray
    window: np.ndarray

    def __post_init__(self) -> None:
        self.xi = np.ascontiguousarray(self.xi, dtype=float)
        K, n = self.xi.shape
        self.xi_dot = np.ascontiguousarray(self.xi_dot, dtype=float)
        self.xi_ddot = np.ascontiguousarray(self.xi_ddot, dtype=float)
        self.window = np.asarray(self.window, dtype=bool)
        if self.xi_dot.shape != (K, n) or self.xi_ddot.shape != (K, n) or self.window.shape != (K,):
            raise ValueError("Reference: xi, xi_dot, xi_ddot must be (K, n) and window (K,)")
        if not self.dt > 0:
            raise ValueError(f"Reference: dt must be > 0, got {self.dt!r}")
        self._zero = np.zeros(n)

    @property
    def steps(self) -> int:
        return self.xi.shape[0]

    @property
    def n(self) -> int:
        return self.xi.shape[1]

    @classmethod
    def step(cls, q_target: np.ndarray, flight: float, window: float, dt: float) -> "Reference":
        """Plain CTC reference: ``ξ_t = q_target`` from t = 0 (a step), window after ``flight``."""
        steps = int(round((flight + window) / dt))
        q_target = np.asarray(q_target, dtype=float)
        xi = np.tile(q_target, (steps, 1))
        return cls(dt, xi, np.zeros_like(xi), np.zeros_like(xi), _window_mask(steps, flight, dt))

    @classmethod
    def from_path(cls, path: JointPath, flight: float, window: float, dt: float) -> "Reference":
        """CTC/MJ reference: the path for ``t < flight``, then its end point held."""
        steps = int(round((flight + window) / dt))
        n = path.q.shape[1]
        xi = np.empty((steps, n))
        xd = np.zeros((steps, n))
        xdd = np.zeros((steps, n))
        m = min(steps, path.q.shape[0])
        xi[:m] = path.q[:m]
        xd[:m] = path.qd[:m]
        xdd[:m] = path.qdd[:m]
        xi[m:] = path.q[-1]
        return cls(dt, xi, xd, xdd, _window_mask(steps, flight, dt))

    @classmethod
    def minimum_jerk(cls, q0: np.ndarray, q1: np.ndarray, flight: float, window: float,
                     dt: float) -> "Reference":
        """Joint-space minimum-jerk reference from ``q0`` to ``q1`` in ``flight`` s, then hold."""
        steps = int(round((flight + window) / dt))
        q, qd, qdd = minimum_jerk(q0, q1, flight, np.arange(steps) * dt)
        return cls(dt, q, qd, qdd, _window_mask(steps, flight, dt))

    def sample(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(ξ_k, ξ̇_k, ξ̈_k, in_window)`` for step index k (held after the end, start before 0)."""
        if k >= self.steps:
            return self.xi[-1], self._zero, self._zero, bool(self.window[-1])
        k = max(k, 0)
        return self.xi[k], self.xi_dot[k], self.xi_ddot[k], bool(self.window[k])


def _window_mask(steps: int, flight: float, dt: float) -> np.ndarray:
    k0 = int(round(flight / dt))
    mask = np.zeros(steps, dtype=bool)
    mask[k0:] = True
    return mask


def routh_hurwitz_stable(Kp: float, Kv: float, Ki: float) -> bool:
    """True if ``s³ + Kv s² + Kp s + Ki`` (Ki = 0: ``s² + Kv s + Kp``) is Hurwitz."""
    if Ki == 0.0:
        return Kp > 0.0 and Kv > 0.0
    return Kp > 0.0 and Kv > 0.0 and Ki > 0.0 and Kp * Kv > Ki


class CTC:
    """Computed-torque PID controller (paper eq. 29) with effort saturation.

    ``τ = clip(rnea(θ, θ̇, ξ̈ + Kp e + Kv ė + Ki ē), ±τ_max)``, ``e = ξ − θ``, ``ė = ξ̇ − θ̇``.

    The integral is a plain rectangle sum with the fixed step ``dt`` (no clock):
    ``ē ← ē + σ_k e_k dt`` before the torque of step k is computed, with ``σ_k = 1`` in the
    task window (``integral="window"``, default) or always (``integral="full"``, the paper's
    eq. 32), then clamped to ``±integral_limit`` if given.

    Parameters
    ----------
    Kp, Kv, Ki : float or np.ndarray
        Proportional (1/s²), derivative (1/s) and integral (1/s³) gains; scalar or (n,) diagonal.
    reference : Reference
        The joint reference (its ``dt`` is the controller step).
    model : ArmModel
        For ``inverse_dynamics`` (rnea) and the default effort limits.
    effort_limit : np.ndarray, optional
        (n,) N·m; default ``model.effort_limit``; ``np.inf`` disables saturation.
    integral : {"window", "full"}
        Where the integral accumulates (see the module docstring).
    integral_limit : float, optional
        Anti-windup clamp on ``|ē_i|`` (rad·s).

    Attributes
    ----------
    saturated_last : int
        Joints saturated in the last call.
    saturation_count : int
        Cumulative saturated (tick, joint) pairs.
    ticks : int
        Calls since the last :meth:`reset`.
    """

    def __init__(self, Kp: float | np.ndarray, Kv: float | np.ndarray, Ki: float | np.ndarray,
                 reference: Reference, model: Any, *, effort_limit: np.ndarray | None = None,
                 integral: str = "window", integral_limit: float | None = None) -> None:
        n = reference.n
        if integral not in ("window", "full"):
            raise ValueError(f"CTC: integral must be 'window' or 'full', got {integral!r}")
        self.Kp = np.broadcast_to(np.asarray(Kp, dtype=float), (n,)).copy()
        self.Kv = np.broadcast_to(np.asarray(Kv, dtype=float), (n,)).copy()
        self.Ki = np.broadcast_to(np.asarray(Ki, dtype=float), (n,)).copy()
        if np.any(self.Kp < 0) or np.any(self.Kv < 0) or np.any(self.Ki < 0):
            raise ValueError("CTC: gains must be >= 0")
        self.reference = reference
        self.model = model
        lim = model.effort_limit if effort_limit is None else effort_limit
        self.effort_limit = np.broadcast_to(np.asarray(lim, dtype=float), (n,)).copy()
        self.integral = integral
        self.integral_limit = integral_limit
        self.dt = float(reference.dt)
        self._e = np.zeros(n)
        self._ed = np.zeros(n)
        self._u = np.zeros(n)
        self._tau = np.zeros(n)
        self.e_bar = np.zeros(n)
        self.reset()

    def reset(self) -> None:
        """Zero the integral and the counters (start of a new reference)."""
        self.e_bar[:] = 0.0
        self.saturated_last = 0
        self.saturation_count = 0
        self.ticks = 0

    def acceleration(self, k: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Commanded acceleration ``ξ̈ + Kp e + Kv ė + Ki ē`` at step k (updates ē); a view."""
        xi, xd, xdd, in_window = self.reference.sample(k)
        np.subtract(xi, q, out=self._e)
        np.subtract(xd, v, out=self._ed)
        if self.integral == "full" or in_window:
            self.e_bar += self._e * self.dt
            if self.integral_limit is not None:
                np.clip(self.e_bar, -self.integral_limit, self.integral_limit, out=self.e_bar)
        u = self._u
        np.multiply(self.Kp, self._e, out=u)
        u += self.Kv * self._ed
        u += self.Ki * self.e_bar
        u += xdd
        return u

    def step(self, k: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Torque for step index k (a view of an internal buffer), saturated to the limits."""
        u = self.acceleration(k, q, v)
        tau = np.asarray(self.model.inverse_dynamics(q, v, u), dtype=float)
        over = np.abs(tau) > self.effort_limit
        self.saturated_last = int(over.sum())
        self.saturation_count += self.saturated_last
        self.ticks += 1
        np.clip(tau, -self.effort_limit, self.effort_limit, out=self._tau)
        return self._tau

    def __call__(self, t: float, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Torque at time ``t`` (s since the reference start; step index ``round(t/dt)``)."""
        return self.step(int(round(t / self.dt)), q, v)


# --------------------------------------------------------------------------------------------
# hierarchical grid search
# --------------------------------------------------------------------------------------------
@dataclass
class GainResult:
    """Outcome of evaluating one gain set on the training trials.

    ``error`` is the objective (mean task error); ``ok`` False means rejected (``reason`` says
    why: "unstable", "saturation", "routh-hurwitz"); ``energy`` the mean ∫τ'τ dt.
    """

    Kp: float
    Kv: float
    Ki: float
    error: float
    energy: float = float("nan")
    ok: bool = True
    reason: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def gains(self) -> tuple[float, float, float]:
        return (self.Kp, self.Kv, self.Ki)


@dataclass
class GridSearchResult:
    """Best gains, the evaluated start gains and every evaluated point (for Pareto plots)."""

    best: GainResult
    start: GainResult | None
    history: list[GainResult]

    def to_dict(self) -> dict:
        def row(r: GainResult) -> dict:
            return {"Kp": r.Kp, "Kv": r.Kv, "Ki": r.Ki, "error": r.error, "energy": r.energy,
                    "ok": r.ok, "reason": r.reason}
        return {"best": row(self.best), "start": None if self.start is None else row(self.start),
                "evaluated": len(self.history),
                "rejected": sum(not r.ok for r in self.history)}


def _refine_axis(best: float, axis: Sequence[float], factor: float,
                 bounded: bool = True) -> list[float]:
    """Log-spaced values around ``best`` (ratio ``factor``), inside ``[min, max]`` of the coarse
    axis when ``bounded``; a best of 0 refines to {0, smallest/factor², smallest/factor}."""
    if best == 0.0:
        positive = [a for a in axis if a > 0]
        if not positive:
            return [0.0]
        return [0.0, min(positive) / factor ** 2, min(positive) / factor]
    vals = [best / factor, best, best * factor]
    if bounded:
        lo, hi = min(axis), max(axis)
        vals = [v for v in vals if lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9) or v == best]
    return vals


def grid_search_pid(evaluate: Callable[[float, float, float], GainResult],
                    kp_grid: Sequence[float], kv_grid: Sequence[float], ki_grid: Sequence[float],
                    *, levels: int = 2, start: tuple[float, float, float] | None = None,
                    check_stability: bool = True, bounded: bool = True,
                    progress: Callable[[GainResult], None] | None = None) -> GridSearchResult:
    """Hierarchical grid search of isotropic PID gains minimising the mean task error.

    Level 0 evaluates the full coarse grid ``kp_grid × kv_grid × ki_grid`` (log-spaced; ``Ki``
    may contain 0). Each further level evaluates a 3×3×3 grid around the best feasible point so
    far with the log spacing halved (``factor ← sqrt(factor)``), kept inside the coarse grid's
    box when ``bounded`` (the search space is the coarse grid's range). Gain sets that violate the
    Routh–Hurwitz condition of the linearised error dynamics are rejected without simulation;
    ``evaluate`` rejects those that saturate beyond its limit or go unstable (``ok=False``).

    Parameters
    ----------
    evaluate : callable
        ``evaluate(Kp, Kv, Ki) -> GainResult`` on the training trials (fixed training seeds,
        the same for every gain set: common random numbers make the ranking less noisy).
    kp_grid, kv_grid, ki_grid : sequence of float
        Coarse grids (ascending).
    levels : int
        Refinement levels after the coarse grid.
    start : tuple, optional
        Starting gains, evaluated first and reported (the search never returns worse gains).
    progress : callable, optional
        Called after every evaluation.

    Returns
    -------
    GridSearchResult
        Raises ``RuntimeError`` if no gain set is feasible.
    """
    cache: dict[tuple[float, float, float], GainResult] = {}
    history: list[GainResult] = []

    def run(kp: float, kv: float, ki: float) -> GainResult:
        key = (float(f"{kp:.6g}"), float(f"{kv:.6g}"), float(f"{ki:.6g}"))
        if key in cache:
            return cache[key]
        if check_stability and not routh_hurwitz_stable(*key):
            res = GainResult(*key, error=float("inf"), ok=False, reason="routh-hurwitz")
        else:
            res = evaluate(*key)
        cache[key] = res
        history.append(res)
        if progress is not None:
            progress(res)
        return res

    start_res = run(*start) if start is not None else None

    def best_so_far() -> GainResult | None:
        ok = [r for r in history if r.ok and math.isfinite(r.error)]
        return min(ok, key=lambda r: r.error) if ok else None

    for kp, kv, ki in itertools.product(kp_grid, kv_grid, ki_grid):
        run(kp, kv, ki)

    def ratio(axis: Sequence[float]) -> float:
        pos = sorted(a for a in axis if a > 0)
        if len(pos) < 2:
            return 2.0
        return float(np.exp(np.mean(np.diff(np.log(pos)))))

    factors = [math.sqrt(ratio(kp_grid)), math.sqrt(ratio(kv_grid)), math.sqrt(ratio(ki_grid))]
    for _ in range(levels):
        best = best_so_far()
        if best is None:
            break
        axes = [_refine_axis(best.Kp, kp_grid, factors[0], bounded),
                _refine_axis(best.Kv, kv_grid, factors[1], bounded),
                _refine_axis(best.Ki, ki_grid, factors[2], bounded)]
        for kp, kv, ki in itertools.product(*axes):
            run(kp, kv, ki)
        factors = [math.sqrt(f) for f in factors]
    best = best_so_far()
    if best is None:
        reasons = sorted({r.reason for r in history})
        raise RuntimeError(f"grid search: no feasible gain set among {len(history)} "
                           f"(rejected: {reasons})")
    return GridSearchResult(best=best, start=start_res, history=history)
