r"""The AAC sweep: a discrete-time, time-varying LQ tracking problem in joint-acceleration space.

The problem (state ``x = [θ, θ̄, θ̇]``, control ``u = E[θ̈]``, the exact ZOH model
``x_{k+1} = A_k x_k + B_k u_k + D_k k_k + noise`` and the discounted quadratic cost with state
weight ``p``, control weight ``q``, targets ``y``, ``ω`` and ``γ = exp(−h/λ)``) is written out
in :mod:`aac_ros.core.aac_problem`; this module solves it.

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

Three solvers, one contract (an :class:`~aac_ros.core.solution.AACSolution`):

* :func:`~aac_ros.core.dense.solve_dense` — a straightforward dense numpy sweep of the formulas
  above; supports every term (noise ``g``, ``h``). It is the reference and the benchmark
  baseline.
* the coupled numba kernel (full ``p``, ``q``; ``c`` but no ``g``/``h``) and
* the separable numba kernel (a :class:`~aac_ros.core.aac_problem.SeparableAACProblem`) or its
  numpy twin, both in :mod:`aac_ros.core.sweep_kernels` (which also says what numba is for:
  the speed path; without it everything runs on numpy).

:func:`solve` picks the fastest applicable one. :func:`retarget` reuses the gains of a solution
for a new target (the gains do not depend on ``y``, ``ω``, ``k``, ``c``): only the feed-forward
pass runs again. :func:`replan` is the re-solve from a state measured at step m: neither pass
depends on the state, so it is the tail of the solution (no sweep runs).
"""
from __future__ import annotations

from typing import Union

import numpy as np

from aac_ros.core.aac_problem import AACProblem, SeparableAACProblem, discount_factor, zoh
from aac_ros.core.dense import solve_dense
from aac_ros.core.solution import AACSolution
from aac_ros.core.sweep_kernels import (HAVE_NUMBA, coupled_source, feedforward_separable,
                                        sweep_coupled, sweep_separable)


# --------------------------------------------------------------------------------------------
# Kernel results as solutions
# --------------------------------------------------------------------------------------------

def _solve_separable(pr: SeparableAACProblem, fast: bool) -> AACSolution:
    P, K, Quu, s, const, kff = sweep_separable(pr, fast)
    return AACSolution(pr.dt, pr.n, kff, s, const, pr.gate, None, K_joint=K, P_joint=P, _Quu=Quu,
                       _k_joint=pr.k, _numpy=not fast)


def _feedforward_separable(pr: SeparableAACProblem, sol: AACSolution) -> AACSolution:
    if sol._numpy or not HAVE_NUMBA:
        return _solve_separable(pr, fast=False)   # gains and feed-forward: cheap in numpy
    s, const, kff = feedforward_separable(pr, sol.P_joint, sol.K_joint, sol._Quu)
    return AACSolution(pr.dt, pr.n, kff, s, const, pr.gate, None, K_joint=sol.K_joint,
                       P_joint=sol.P_joint, _Quu=sol._Quu, _k_joint=pr.k)


def _solve_coupled(pr: AACProblem) -> AACSolution:
    src = coupled_source(pr)
    s, const, w1, w2, P0 = sweep_coupled(src)
    return AACSolution(pr.dt, pr.n, w1, s, const, pr.gate, pr.k, _w2=w2, _P0=P0, _P_source=src)


# --------------------------------------------------------------------------------------------
# The public solve API
# --------------------------------------------------------------------------------------------

Problem = Union[AACProblem, SeparableAACProblem]


def solve(problem: Problem, fast: bool = True) -> AACSolution:
    """Solve an AAC problem with the fastest applicable sweep.

    A :class:`SeparableAACProblem` takes the per-joint kernel; an :class:`AACProblem` with
    noise ``g`` or ``h`` takes :func:`solve_dense`; any other the coupled kernel.

    ``fast=False`` (or numba not installed) uses no numba kernel, so nothing compiles: a
    separable problem takes the numpy version of its sweep (the same formulas, vectorised over
    the joints; the policy equals the kernel's to rounding), a coupled one :func:`solve_dense`.
    This is what a node uses while
    :class:`~aac_ros.core.sweep_kernels.BackgroundWarmUp` compiles the kernels.
    """
    fast = fast and HAVE_NUMBA
    if isinstance(problem, SeparableAACProblem):
        return _solve_separable(problem, fast)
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

    def sl(a):
        return None if a is None else a[m:]

    return AACSolution(
        solution.dt, solution.n, solution.w1[m:], solution.s[m:], solution.const[m:],
        solution.gate[m:], sl(solution._k), _w2=sl(solution._w2), _P=sl(solution._P),
        K_joint=sl(solution.K_joint), P_joint=sl(solution.P_joint), _Quu=sl(solution._Quu),
        _P0=solution._P0 if m == 0 else None,
        _P_source=src, _k_joint=sl(solution._k_joint), _numpy=solution._numpy)
