"""The holding regulator: steady-state gains that hold a posture between (and after) plans.

:func:`hold_gains` solves the infinite-horizon problem of one joint's chain with the default
weights :data:`HOLD_WEIGHTS`; the controller evaluates it each tick with
:func:`aac_ros.core.tick.hold_step` (through :class:`aac_ros.core.policy.PolicyTracker`).
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from aac_ros.core.aac_problem import ReachWeights, zoh_joint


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
