"""The AAC sweep against independent computations.

* a stacked least-squares QP over the whole horizon (every control),
* ``scipy.linalg.solve_discrete_are`` for long horizons with constant weights,
* the dense reference sweep vs the fast kernels, separable vs coupled,
* a Monte-Carlo estimate of the closed-loop cost under noise vs the value function,
* exact ZOH vs the matrix exponential.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from aac_ros.core import riccati as R
from aac_ros.core.aac_problem import (AACProblem, discount_factor, reach_problem, ReachWeights,
                                      SeparableAACProblem, zoh, zoh_joint)
from aac_ros.core.dense import solve_dense
from aac_ros.core.hold import hold_gains, HOLD_WEIGHTS
from aac_ros.core.solution import AACSolution
from aac_ros.core.sweep_kernels import _FUSED_MAX_JOINTS, BackgroundWarmUp, warm_up


def _spd(rng, m, scale=1.0, psd_rank=None):
    X = rng.standard_normal((m, psd_rank or m))
    S = X @ X.T
    if psd_rank is None:
        S += 0.1 * np.eye(m)
    return scale * S


def random_problem(rng, n=2, T=25, dt=0.05, discount=None, with_omega=True, with_k=True,
                   gate=True, noise=False):
    N = 3 * n
    p = np.zeros((T + 1, N, N))
    for t in range(T + 1):
        if rng.random() < 0.5 or t == T:
            p[t] = _spd(rng, N, 10.0, psd_rank=rng.integers(1, N + 1))
    q = np.stack([_spd(rng, n) for _ in range(T)])
    y = rng.standard_normal((T + 1, N))
    omega = rng.standard_normal((T, n)) if with_omega else None
    k = rng.standard_normal((T, N)) if with_k else None
    g = (rng.random(T) < 0.5).astype(float) if gate else None
    c = rng.standard_normal((N, 2)) if noise else None
    return AACProblem(dt, p, q, y, omega, k, g, discount, c=c)


def stacked_qp(pr: AACProblem, x0: np.ndarray) -> np.ndarray:
    """Minimise the deterministic cost over all T controls at once by linear least squares.

    X = F x0 + G U + e (the stacked ZOH dynamics); cost = Σ γ^k h |L_k'(x_k − y_k)|² +
    Σ γ^k h |M_k'(u_k − ω_k)|² with p = L L', q = M M'.
    """
    T, n, h = pr.steps, pr.n, pr.dt
    N = 3 * n
    gam = discount_factor(h, pr.discount)
    # affine map U -> x_k, built step by step
    Xc = [np.zeros((N, T * n))]
    Xo = [x0.astype(float)]
    for t in range(T):
        A, B, D = zoh(h, n, pr.gate[t])
        Ct = A @ Xc[-1]
        Ct[:, t * n:(t + 1) * n] += B
        Xc.append(Ct)
        Xo.append(A @ Xo[-1] + D @ pr.k[t])
    rows, rhs = [], []
    for t in range(T + 1):
        w = np.sqrt(gam ** t * h)
        ev, V = np.linalg.eigh(pr.p[t])
        L = V * np.sqrt(np.clip(ev, 0, None))
        rows.append(w * L.T @ Xc[t])
        rhs.append(-w * L.T @ (Xo[t] - pr.y[t]))
    for t in range(T):
        w = np.sqrt(gam ** t * h)
        M = np.linalg.cholesky(pr.q[t])
        S = np.zeros((n, T * n))
        S[:, t * n:(t + 1) * n] = M.T
        rows.append(w * S)
        rhs.append(w * M.T @ pr.omega[t])
    U, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return U.reshape(T, n)


def rollout_controls(sol: AACSolution, pr: AACProblem, x0):
    X = sol.expected_trajectory(x0)
    return np.stack([sol.control(X[t], t) for t in range(pr.steps)]), X


def deterministic_cost(pr: AACProblem, X, U):
    gam = discount_factor(pr.dt, pr.discount)
    J = 0.0
    for t in range(pr.steps + 1):
        e = X[t] - pr.y[t]
        J += gam ** t * pr.dt * e @ pr.p[t] @ e
    for t in range(pr.steps):
        e = U[t] - pr.omega[t]
        J += gam ** t * pr.dt * e @ pr.q[t] @ e
    return J


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("discount", [None, 0.4])
@pytest.mark.parametrize("extras", [False, True])
def test_sweep_equals_stacked_least_squares_qp(seed, discount, extras):
    rng = np.random.default_rng(seed)
    pr = random_problem(rng, n=2, T=20, discount=discount, with_omega=extras, with_k=extras,
                        gate=extras)
    x0 = rng.standard_normal(3 * pr.n)
    U_qp = stacked_qp(pr, x0)
    for solver in (solve_dense, R.solve):
        sol = solver(pr)
        U, X = rollout_controls(sol, pr, x0)
        rel = np.abs(U - U_qp).max() / np.abs(U_qp).max()
        assert rel <= 1e-8, (solver.__name__, rel)
        # the value function is the optimal cost
        J = deterministic_cost(pr, X, U)
        assert sol.value(x0) == pytest.approx(J, rel=1e-8)


# n = 4 takes the kernel's fused small-n pass, n = 13 (>= _FUSED_MAX_JOINTS) the row passes,
# dgemm into P's upper blocks and the streamed gains
@pytest.mark.parametrize("n", [4, _FUSED_MAX_JOINTS + 1])
def test_fast_coupled_kernel_equals_dense_reference(n):
    rng = np.random.default_rng(42)
    pr = random_problem(rng, n=n, T=60, dt=0.01, discount=0.7, noise=True)
    a, b = solve_dense(pr), R.solve(pr)
    np.testing.assert_allclose(b.w2, a.w2, rtol=1e-9, atol=1e-9 * np.abs(a.w2).max())
    np.testing.assert_allclose(b.w1, a.w1, rtol=1e-9, atol=1e-9 * np.abs(a.w1).max())
    np.testing.assert_allclose(b.s, a.s, rtol=1e-9, atol=1e-9 * np.abs(a.s).max())
    np.testing.assert_allclose(b.P, a.P, rtol=1e-9, atol=1e-9 * np.abs(a.P).max())
    np.testing.assert_allclose(b.const, a.const, rtol=1e-9)
    assert np.array_equal(b.P, b.P.transpose(0, 2, 1))          # mirrored: exactly symmetric
    # the lazily filled P re-runs the same arithmetic: its P_0 is the first run's, bit for bit
    assert np.array_equal(b.P[0], b._P0)


@pytest.mark.parametrize("n", [3, _FUSED_MAX_JOINTS + 2])
def test_fast_coupled_kernel_equals_stacked_qp(n):
    rng = np.random.default_rng(n)
    pr = random_problem(rng, n=n, T=15, discount=0.4)
    x0 = rng.standard_normal(3 * n)
    U_qp = stacked_qp(pr, x0)
    U, _ = rollout_controls(R.solve(pr), pr, x0)
    assert np.abs(U - U_qp).max() / np.abs(U_qp).max() <= 1e-8


def test_zoh_is_the_matrix_exponential():
    n, h = 3, 0.013
    for gate in (0.0, 1.0, 0.5):
        a = np.zeros((3 * n, 3 * n))
        a[:n, 2 * n:] = np.eye(n)
        a[n:2 * n, :n] = gate * np.eye(n)
        A, B, D = zoh(h, n, gate)
        # augmented exponential gives both e^{ah} and ∫e^{as}ds
        M = np.zeros((6 * n, 6 * n))
        M[:3 * n, :3 * n] = a
        M[:3 * n, 3 * n:] = np.eye(3 * n)
        E = scipy.linalg.expm(M * h)
        np.testing.assert_allclose(A, E[:3 * n, :3 * n], atol=1e-14)
        np.testing.assert_allclose(D, E[:3 * n, 3 * n:], atol=1e-14)
        np.testing.assert_allclose(B, D[:, 2 * n:], atol=1e-15)


@pytest.mark.parametrize("coupled", [False, True])
def test_long_horizon_converges_to_dare(coupled):
    rng = np.random.default_rng(3)
    n, dt, T = 2 if coupled else 3, 0.01, 3000
    N = 3 * n
    if coupled:
        Qs, Rs = _spd(rng, N, 5.0), _spd(rng, n)
        pr = AACProblem(dt, np.broadcast_to(Qs, (T + 1, N, N)), np.broadcast_to(Rs, (T, n, n)),
                          np.zeros((T + 1, N)))
        A, B, _ = zoh(dt, n)
        sol = R.solve(pr)
        K0 = -sol.w2[0]
        Pd = scipy.linalg.solve_discrete_are(A, B, dt * Qs, dt * Rs)
        Kd = np.linalg.solve(dt * Rs + B.T @ Pd @ B, B.T @ Pd @ A)
    else:
        w = ReachWeights(p_angle=500.0, p_integral=100.0, p_velocity=10.0, q=0.1)
        pr = SeparableAACProblem(dt, n, np.broadcast_to(w.p_joint(), (T + 1, 1, 3, 3)),
                                   np.full((T, 1), w.q), np.zeros((T + 1, n, 3)))
        sol = R.solve(pr)
        K0 = sol.K_joint[0, 0]
        Kd = hold_gains(dt, w)
        Pd = None
    np.testing.assert_allclose(K0, Kd, rtol=1e-7, atol=1e-9)
    if Pd is not None:
        np.testing.assert_allclose(sol.P[0], Pd, rtol=1e-7, atol=1e-9 * np.abs(Pd).max())


def test_separable_fast_path_equals_coupled_on_paper_weights():
    rng = np.random.default_rng(7)
    n = 7
    start = rng.uniform(-0.5, 0.5, n)
    targets = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    pr = reach_problem(targets, [0.6, 1.0], dt=1e-3, window=0.3, noise_c=10.0, discount=2.0)
    fast = R.solve(pr)
    coupled_pr = pr.to_coupled()
    for ref in (R.solve(coupled_pr), solve_dense(coupled_pr)):
        for name in ("w1", "w2", "P", "s"):
            a, b = getattr(fast, name), getattr(ref, name)
            err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)
            assert err <= 1e-10, (name, err)
        assert np.abs(fast.const - ref.const).max() / np.abs(ref.const).max() <= 1e-10
    x0 = np.concatenate([start, np.zeros(n), np.zeros(n)])
    np.testing.assert_allclose(fast.expected_trajectory(x0), ref.expected_trajectory(x0),
                               atol=1e-10)


def test_retarget_equals_full_solve():
    rng = np.random.default_rng(9)
    n = 7
    a = reach_problem(rng.uniform(-1, 1, (1, n)), [0.5], noise_c=3.0)
    b = reach_problem(rng.uniform(-1, 1, (1, n)), [0.5], noise_c=3.0)
    sol_a = R.solve(a)
    for prob, base in ((b, sol_a), (b.to_coupled(), R.solve(a.to_coupled()))):
        re, full = R.retarget(base, prob), R.solve(prob)
        np.testing.assert_allclose(re.w1, full.w1, rtol=1e-10, atol=1e-10 * np.abs(full.w1).max())
        np.testing.assert_allclose(re.s, full.s, rtol=1e-10, atol=1e-10 * np.abs(full.s).max())
        np.testing.assert_allclose(re.const, full.const, rtol=1e-10)


def _closed_loop_costs(pr: AACProblem, sol: AACSolution, x0, runs, rng):
    """Realised discounted cost of the closed loop under the problem's noise (c, h)."""
    T, n, h = pr.steps, pr.n, pr.dt
    N = 3 * n
    gam = discount_factor(h, pr.discount)
    m = pr.c.shape[1]
    X = np.tile(x0, (runs, 1))
    J = np.zeros(runs)
    w2 = sol.w2
    for t in range(T):
        A, B, D = zoh(h, n, pr.gate[t])
        U = sol.w1[t] + X @ w2[t].T
        e = X - pr.y[t]
        J += gam ** t * h * (np.einsum("ri,ij,rj->r", e, pr.p[t], e)
                             + np.einsum("ri,ij,rj->r", U - pr.omega[t], pr.q[t], U - pr.omega[t]))
        sigma = np.broadcast_to(pr.c, (runs, N, m)).copy()
        if pr.h is not None:
            sigma += np.einsum("rj,jam->ram", U, pr.h)
        eps = rng.standard_normal((runs, m))
        X = X @ A.T + U @ B.T + D @ pr.k[t] + np.sqrt(h) * np.einsum("ram,rm->ra", sigma, eps)
    e = X - pr.y[T]
    J += gam ** T * h * np.einsum("ri,ij,rj->r", e, pr.p[T], e)
    return J


def test_monte_carlo_cost_matches_value_function_additive_noise():
    rng = np.random.default_rng(11)
    pr = random_problem(rng, n=2, T=30, dt=0.05, discount=1.5, noise=True)
    x0 = rng.standard_normal(6)
    sol = R.solve(pr)
    J = _closed_loop_costs(pr, sol, x0, 20000, rng)
    se = J.std(ddof=1) / np.sqrt(J.size)
    assert abs(J.mean() - sol.value(x0)) <= 3 * se, (J.mean(), sol.value(x0), se)
    # the noise matters: without its trace term the prediction would be far off
    assert abs(J.mean() - R.solve(AACProblem(pr.dt, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate,
                                               pr.discount)).value(x0)) > 10 * se


def test_control_dependent_noise_aware_gains_beat_certainty_equivalent():
    rng = np.random.default_rng(5)
    n, T, dt = 2, 40, 0.05
    N = 3 * n
    pr0 = random_problem(rng, n=n, T=T, dt=dt, with_omega=False, with_k=False, gate=False,
                         noise=True)
    hn = np.zeros((n, N, n))
    for j in range(n):
        hn[j, 2 * n + j, j] = 0.3          # multiplicative noise on joint j's own acceleration
    pr = AACProblem(dt, pr0.p, pr0.q, pr0.y, None, None, None, None, c=pr0.c, h=hn)
    aware = R.solve(pr)
    naive = R.solve(AACProblem(dt, pr0.p, pr0.q, pr0.y, None, None, None, None, c=pr0.c))
    x0 = 2 * rng.standard_normal(N)
    Ja = _closed_loop_costs(pr, aware, x0, 20000, np.random.default_rng(1))
    Jn = _closed_loop_costs(pr, naive, x0, 20000, np.random.default_rng(1))
    se_a = Ja.std(ddof=1) / np.sqrt(Ja.size)
    assert abs(Ja.mean() - aware.value(x0)) <= 3 * se_a
    diff = Jn - Ja        # same noise draws: a paired comparison
    assert diff.mean() > 3 * diff.std(ddof=1) / np.sqrt(diff.size)


def test_reach_problem_schedule_and_gate():
    pr = reach_problem(np.array([[1.0, -1.0], [0.5, 0.2]]), [0.2, 0.5], dt=0.01, window=0.1)
    assert pr.steps == 60
    t = np.arange(61) * 0.01
    win = pr.p[:, 0, 0, 0] > 0
    np.testing.assert_array_equal(win, ((t >= 0.2 - 1e-9) & (t <= 0.3 + 1e-9)) | (t >= 0.5 - 1e-9))
    assert pr.y[25, 0, 0] == 1.0 and pr.y[35, 0, 0] == 0.5     # target switches after window 1
    np.testing.assert_array_equal(pr.gate, win[:-1].astype(float))
    np.testing.assert_allclose(pr.k[:, :, 1], -pr.gate[:, None] * pr.y[:-1, :, 0])


@pytest.mark.parametrize("bad, match", [
    (dict(q=-1.0), "positive definite"),
    (dict(p_angle=np.nan), "finite"),
])
def test_bad_weights_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        reach_problem(np.zeros((1, 2)), [0.5], weights=ReachWeights(**bad))


def test_validation_errors_are_specific():
    rng = np.random.default_rng(0)
    pr = random_problem(rng, n=2, T=5)
    with pytest.raises(ValueError, match="positive definite"):
        AACProblem(pr.dt, pr.p, -pr.q, pr.y)
    with pytest.raises(ValueError, match="shape"):
        AACProblem(pr.dt, pr.p[:-1], pr.q, pr.y)
    y = pr.y.copy()
    y[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        AACProblem(pr.dt, pr.p, pr.q, y)
    with pytest.raises(ValueError, match="whole number of steps"):
        reach_problem(np.zeros((1, 2)), [0.5005], dt=1e-3, window=0.3001)
    with pytest.raises(ValueError, match="strictly increasing"):
        reach_problem(np.zeros((2, 2)), [0.5, 0.5])
    with pytest.raises(ValueError, match="semi-definite"):
        p = pr.p.copy()
        p[1] = -np.eye(6)
        AACProblem(pr.dt, p, pr.q, pr.y)


def test_hold_gains_stabilise_and_match_dare():
    w = HOLD_WEIGHTS
    K = hold_gains(1e-3, w)
    A3, B3, _ = zoh_joint(1e-3)
    Acl = A3 - np.outer(B3, K)
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1.0
    P = scipy.linalg.solve_discrete_are(A3, B3[:, None], 1e-3 * w.p_joint(),
                                        np.array([[1e-3 * w.q]]))
    # DARE residual is zero for the returned gain
    res = A3.T @ P @ A3 - P + 1e-3 * w.p_joint() - (A3.T @ P @ B3[:, None]) @ K[None, :]
    assert np.abs(res).max() <= 1e-8 * np.abs(P).max()


@pytest.mark.parametrize("shared", [True, False])
def test_numpy_path_equals_numba_kernels(shared):
    """``solve(..., fast=False)`` (the numpy sweep a node uses while its kernels compile) gives
    the policy, value and expected trajectory of the separable kernel; also per-joint weights,
    ω, noise and a discount; retarget on a numpy solution stays on numpy."""
    rng = np.random.default_rng(7)
    n = 7
    pr = reach_problem(rng.uniform(-1, 1, (3, n)), [0.4, 0.8, 1.3], dt=1e-3, window=0.3,
                         noise_c=0.2, discount=1.5)
    if not shared:
        scale = rng.uniform(0.5, 2.0, n)
        p = np.broadcast_to(pr.p, (pr.steps + 1, n, 3, 3)) * scale[None, :, None, None]
        q = np.broadcast_to(pr.q, (pr.steps, n)) * rng.uniform(0.5, 2.0, n)
        pr = SeparableAACProblem(pr.dt, n, p, q, pr.y, rng.standard_normal((pr.steps, n)),
                                   pr.k, pr.gate, pr.discount, pr.c)
    fast, slow = R.solve(pr), R.solve(pr, fast=False)
    assert slow._numpy and not fast._numpy

    def close(a, b, rel=1e-9):
        np.testing.assert_allclose(a, b, rtol=0, atol=rel * np.abs(b).max())

    close(slow.w1, fast.w1)
    close(slow.w2, fast.w2)
    close(slow.K_joint, fast.K_joint)
    close(slow.s, fast.s)
    close(slow.const, fast.const)
    x0 = rng.standard_normal(3 * n)
    close(slow.expected_trajectory(x0), fast.expected_trajectory(x0))
    assert abs(slow.value(x0) - fast.value(x0)) <= 1e-9 * abs(fast.value(x0))
    re = R.retarget(slow, pr)
    assert re._numpy
    close(re.w1, fast.w1)
    # the coupled form without numba kernels is the dense reference
    dense = R.solve(pr.to_coupled(), fast=False)
    close(dense.w1, fast.w1, 1e-8)
    close(dense.w2, fast.w2, 1e-8)


def test_background_warm_up_reports_ready():
    warm = BackgroundWarmUp(("separable",))
    assert warm.wait(600)
    assert warm.ready and warm.error is None and warm.seconds >= 0
    with pytest.raises(ValueError, match="unknown kernel group"):
        warm_up(("nope",))
