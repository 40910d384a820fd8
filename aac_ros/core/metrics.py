r"""Performance measures of a simulated or recorded movement (energy, task error, hand path).

Sampling convention: signals are sampled every ``dt`` seconds. Torques are zero-order-hold
sequences, ``tau[k]`` acting over ``[k dt, (k+1) dt)``, so integrals of torque are exact sums
``Σ_k f(tau[k]) dt``. State signals (``q``) are integrated with the left rectangle rule
``Σ_k f(q[k]) dt``, which is what the discrete-time planner optimises.

Units: torque N·m, angles rad, time s, positions m. "Energy" is the paper's measure
:math:`\int \tau^\top\tau\,dt` in N²·m²·s: for DC motors whose torque is proportional to the
current, the dissipated electrical energy is proportional to it (the paper calls it J/Ω).
"""
from __future__ import annotations

import numpy as np

from aac_ros.core.model import ArmModel

__all__ = ["energy", "energy_without_gravity", "task_error", "hand_path", "speed_profile",
           "speed_peak", "project_on_line"]


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    return dt


def _as_2d(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{what}: expected shape (N, n), got {np.shape(x)}")
    return a


def energy(tau, dt: float) -> float:
    r"""Torque energy :math:`E = \int_0^T \tau^\top \tau \, dt = \sum_k |\tau_k|^2 \, dt`.

    Parameters
    ----------
    tau : array_like, shape (N, n) or (N,)
        Applied torques (N·m), ``tau[k]`` held over step k.
    dt : float
        Step (s).

    Returns
    -------
    float
        Energy in N²·m²·s (the paper's "J/Ω").
    """
    t = _as_2d(tau, "tau")
    return float(np.sum(t * t) * _check_dt(dt))


def energy_without_gravity(tau, tau_gravity, dt: float) -> float:
    r"""Torque energy without the gravity share: :math:`\int |\tau - g(\theta)|^2 dt`.

    ``g(θ_k)`` is the torque that would just hold the arm still at ``θ_k``; the rest is the
    torque spent on moving (and on fighting noise).

    Parameters
    ----------
    tau : array_like, shape (N, n)
        Applied torques (N·m).
    tau_gravity : array_like, shape (N, n)
        Gravity torques ``g(q_k)`` (N·m) at the same steps (e.g. ``simulate(...)["gravity"]``).
    dt : float
        Step (s).

    Returns
    -------
    float
        N²·m²·s.
    """
    t = _as_2d(tau, "tau")
    g = _as_2d(tau_gravity, "tau_gravity")
    if t.shape != g.shape:
        raise ValueError(f"tau {t.shape} and tau_gravity {g.shape} must have the same shape")
    d = t - g
    return float(np.sum(d * d) * _check_dt(dt))


def task_error(q, target, window_mask, dt: float, weight=1.0) -> float:
    r"""Task error over the task windows: :math:`\phi = \int \sigma(t)\,(\theta-\xi)^\top W
    (\theta-\xi)\, dt = \sum_k \sigma_k (\theta_k - \xi_k)^\top W (\theta_k - \xi_k)\, dt`.

    With ``W = I`` (default) the unit is rad²·s. The paper does not define the scale of its
    φ (Table I reports e.g. 718); ``weight = 2e5`` (its ``p`` on the angles) gives the error
    term of its cost, so compare shapes and ratios, not absolute numbers.

    Parameters
    ----------
    q : array_like, shape (N, n)
        Joint angles (rad) at the steps.
    target : array_like, shape (n,) or (N, n)
        Target angles ξ (rad): one target, or one per step.
    window_mask : array_like of bool or 0/1, shape (N,)
        σ_k: 1 inside a task window, 0 in flight.
    dt : float
        Step (s).
    weight : float or array_like (n,)
        Diagonal of W.

    Returns
    -------
    float
        φ in rad²·s (times the unit of ``weight``).
    """
    qa = _as_2d(q, "q")
    xi = np.asarray(target, dtype=np.float64)
    if xi.ndim == 1:
        if xi.shape[0] == qa.shape[1]:            # one target for all steps
            xi = np.broadcast_to(xi, qa.shape)
        elif qa.shape[1] == 1 and xi.shape[0] == qa.shape[0]:   # one joint, per-step targets
            xi = xi[:, None]
    xi = _as_2d(xi, "target")
    if xi.shape != qa.shape:
        raise ValueError(f"target {np.shape(target)} does not match q {qa.shape}")
    mask = np.asarray(window_mask, dtype=np.float64).reshape(-1)
    if mask.shape[0] != qa.shape[0]:
        raise ValueError(f"window_mask has {mask.shape[0]} samples, q has {qa.shape[0]}")
    w = np.broadcast_to(np.asarray(weight, dtype=np.float64), (qa.shape[1],))
    e = qa - xi
    return float(np.sum(mask * ((e * e) @ w)) * _check_dt(dt))


def hand_path(model: ArmModel, q) -> np.ndarray:
    """Hand positions (m, root frame) along a joint trajectory.

    Parameters
    ----------
    model : ArmModel
    q : array_like, shape (N, n)

    Returns
    -------
    ndarray, shape (N, 3)
    """
    qa = _as_2d(q, "q")
    if qa.shape[1] != model.n:
        raise ValueError(f"q has {qa.shape[1]} joints, the model {model.n}")
    return np.array([model.hand_position(row) for row in qa])


def speed_profile(hand_xyz, dt: float) -> np.ndarray:
    r"""Hand speed :math:`|\dot x(t)|` (m/s) by second-order central differences.

    Interior samples use :math:`(x_{k+1} - x_{k-1}) / (2\,dt)`, the two ends one-sided
    second-order differences (``numpy.gradient(..., edge_order=2)``).

    Parameters
    ----------
    hand_xyz : array_like, shape (N, 3), N >= 3
    dt : float
        Sample period (s).

    Returns
    -------
    ndarray, shape (N,)
    """
    x = _as_2d(hand_xyz, "hand_xyz")
    if x.shape[0] < 3:
        raise ValueError("speed_profile needs at least 3 samples")
    vel = np.gradient(x, _check_dt(dt), axis=0, edge_order=2)
    return np.linalg.norm(vel, axis=1)


def speed_peak(speed, dt: float, t0: float = 0.0) -> tuple[float, float]:
    """Time (s, from ``t0`` = time of sample 0) and value (m/s) of the largest speed."""
    s = np.asarray(speed, dtype=np.float64).reshape(-1)
    if s.size == 0:
        raise ValueError("speed_peak: empty speed profile")
    k = int(np.argmax(s))
    return t0 + k * _check_dt(dt), float(s[k])


def project_on_line(hand_xyz, start, end) -> tuple[np.ndarray, np.ndarray]:
    r"""Progress along, and distance from, the straight line from ``start`` to ``end``.

    :math:`s_k = (x_k - a)\cdot(b - a) / |b - a|^2` (0 at the start, 1 at the end) and
    :math:`d_k = |x_k - a - s_k (b - a)|` (m) — the paper's Fig. 1 (left) and Fig. 2.

    Returns
    -------
    s : ndarray (N,), dimensionless
    d : ndarray (N,), m
    """
    x = _as_2d(hand_xyz, "hand_xyz")
    a = np.asarray(start, dtype=np.float64).reshape(3)
    b = np.asarray(end, dtype=np.float64).reshape(3)
    u = b - a
    length2 = float(u @ u)
    if length2 == 0.0:
        raise ValueError("project_on_line: start and end coincide")
    rel = x - a
    s = rel @ u / length2
    d = np.linalg.norm(rel - s[:, None] * u[None, :], axis=1)
    return s, d
