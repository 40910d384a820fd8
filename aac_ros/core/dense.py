"""The dense reference sweep: :func:`solve_dense`, every term of the law written out plainly.

The independent truth of the tests (the kernels of :mod:`aac_ros.core.sweep_kernels` are
checked against it) and the solver of the problems no kernel takes (noise ``g``, ``h``; a
coupled problem without numba or with ``fast=False``). The law is the Riccati recursion of
:mod:`aac_ros.core.riccati`.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from aac_ros.core.aac_problem import AACProblem, SeparableAACProblem, discount_factor, zoh
from aac_ros.core.solution import AACSolution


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
