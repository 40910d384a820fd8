r"""The fast Riccati sweep kernels (numba) and their pure-numpy twins, and their warm-up.

The law is the recursion of :mod:`aac_ros.core.riccati`; here are the loops that run it fast:

* the separable kernel (a :class:`~aac_ros.core.aac_problem.SeparableAACProblem`: per-joint
  3×3 blocks, scalar control per joint) — with weights shared by all joints the gains are
  computed once; gains and feed-forward run in one call and ``s`` is written directly in
  stacked order; its numpy twin :func:`_sweep_separable_numpy` runs the same per-joint formulas
  as array products (a Python loop over the steps only), and the expected-trajectory rollout
  has a numpy twin too;
* the coupled kernel (full ``p``, ``q``; ``c`` but no ``g``/``h``) exploits ``A = A3 ⊗ I``,
  uses BLAS (dgemm, called through its address with the intrinsics of
  :mod:`aac_ros.core._blas`) for the O(N² n) products and skips ``p`` on steps where it is zero;
  it keeps only ``P_0``, and :func:`coupled_value_hessians` re-runs it to fill the full ``P``
  (and ``Quu``) lazily. Its numpy twin is :func:`aac_ros.core.dense.solve_dense`.

The entry points (:func:`sweep_separable`, :func:`feedforward_separable`,
:func:`coupled_source`, :func:`sweep_coupled`, :func:`coupled_value_hessians`,
:func:`rollout_separable`) take problems and arrays and return arrays; wrapping them in an
:class:`~aac_ros.core.solution.AACSolution` is :mod:`aac_ros.core.riccati`'s job.

**numba's role.** numba is a declared dependency (setup.py, package.xml) and, when it imports,
the speed path: the kernels are compiled with ``cache=True`` (compiled once, loaded from
numba's cache by later processes; :func:`warm_up`, :class:`BackgroundWarmUp`). It is never
required for correctness: the numpy path is a supported, tested fallback (the same policy to
rounding, test/test_no_numba.py runs the planner side with numba unimportable). It runs while
the planner's kernels compile (``solve(..., fast=False)``) and whenever numba does not import:
then ``solve`` takes the numpy separable sweep or ``solve_dense``, ``warm_up`` returns 0 and the
kernel entry points that have no twin (:func:`sweep_coupled`, :func:`feedforward_separable`,
:func:`coupled_value_hessians`) raise RuntimeError instead of being called.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from aac_ros.core.aac_problem import (AACProblem, SeparableAACProblem, discount_factor,
                                      reach_problem, zoh_joint)

try:  # numba is a dependency of the package; without it the numpy twins run (module docstring)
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

    def _njit(f):
        return f

    _njit_kernel = _njit


#: Whether the numba kernels can run (numba imports); if not, only the numpy twins do.
HAVE_NUMBA = numba is not None


# --------------------------------------------------------------------------------------------
# Entry points (problems and arrays in, arrays out)
# --------------------------------------------------------------------------------------------

def _require_numba(what: str) -> None:
    if not HAVE_NUMBA:
        raise RuntimeError(f"{what} needs numba, which does not import (use the numpy path)")


def sweep_separable(pr: SeparableAACProblem, fast: bool = True) -> tuple:
    """Gains and feed-forward of a separable problem: ``(P, K, Quu, s, const, kff)``.

    ``fast`` (and numba importable): the kernel :func:`_sweep_separable`; otherwise its numpy
    twin :func:`_sweep_separable_numpy`. Raises FloatingPointError at a diverging step.
    """
    h = pr.dt
    gamma = discount_factor(h, pr.discount)
    if not (fast and HAVE_NUMBA):
        return _sweep_separable_numpy(h, gamma, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate, pr.c)
    out = _separable_outputs(pr.steps, pr.n, pr.q.shape[1])
    bad, bad_ff = _sweep_separable(h, gamma, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate, pr.c,
                                   *out)
    if bad >= 0:
        raise FloatingPointError(f"the Riccati sweep diverged at step {bad}")
    if bad_ff >= 0:
        raise FloatingPointError(f"the feed-forward pass diverged at step {bad_ff}")
    return out


def feedforward_separable(pr: SeparableAACProblem, P_joint: np.ndarray, K_joint: np.ndarray,
                          Quu: np.ndarray) -> tuple:
    """The feed-forward pass alone (kernel) with the gains of a solved separable problem:
    ``(s, const, kff)``. Raises FloatingPointError at a diverging step."""
    _require_numba("the separable feed-forward kernel")
    T, n, h = pr.steps, pr.n, pr.dt
    gamma = discount_factor(h, pr.discount)
    s = np.empty((T + 1, 3 * n))
    kff = np.empty((T, n))
    const = np.empty(T + 1)
    bad = _sweep_separable_feedforward(h, gamma, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate, pr.c,
                                       P_joint, K_joint, Quu, s, const, kff)
    if bad >= 0:
        raise FloatingPointError(f"the feed-forward pass diverged at step {bad}")
    return s, const, kff


def rollout_separable(h, xj, K, kff, kj, gate, fast: bool = True) -> np.ndarray:
    """Mean per-joint trajectory (T+1, n, 3) under ``u = kff − K·x``: the kernel
    :func:`_rollout_separable` if ``fast`` and numba imports, else its numpy twin."""
    rollout = _rollout_separable if fast and HAVE_NUMBA else _rollout_separable_numpy
    return rollout(h, xj, K, kff, kj, gate)



# --------------------------------------------------------------------------------------------
# Separable sweep: the numba kernels and their numpy twins
# --------------------------------------------------------------------------------------------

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
# The coupled kernel, then the separable kernels (gains, feed-forward, both in one call)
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
                    Quu[r, c] = h * q[t, r, c] + (b0 * brow[c] + b1 * brow[nn + c]
                                                  + b2 * brow[n2 + c])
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
        if not small:             # (small: M is in Pd already)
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
                    vrow[nn + c] = gamma * (a02 * Ps[r, nn + c] + a12 * Ps[nn + r, nn + c]
                                            + Ps[a, nn + c])
                for c in range(r, nn):
                    vrow[n2 + c] = gamma * (a02 * Ps[r, n2 + c] + a12 * Ps[nn + r, n2 + c]
                                            + Ps[a, n2 + c])
                for c in range(r, nn):
                    Pd[a, n2 + c] = a02 * vrow[c] + a12 * vrow[nn + c] + vrow[n2 + c]
        if pnz:
            for a in range(NN):
                for b in range(a, NN):
                    Pd[a, b] += h * p[t, a, b]
        if small:
            # Pd += Qux'G (Fortran views: F(Pd) += F(G) F(Qux)ᵀ)
            call_dgemm(dgemm, cN, cT, pN, pN, pn, pone, G.ctypes.data, pN, Qux.ctypes.data, pN,
                       pone, Pd.ctypes.data, pN)
        else:
            # only P's upper blocks need Qux'G: block row 0 (n × N) and blocks 11, 12, 22
            # (2n × 2n). Fortran views: F(Pd_IJ) += F(G_J) F(Qux_I)ᵀ, leading dimension N.
            call_dgemm(dgemm, cN, cT, pN, pn, pn, pone, G.ctypes.data, pN, Qux.ctypes.data, pN,
                       pone, Pd.ctypes.data, pN)
            call_dgemm(dgemm, cN, cT, pn2, pn2, pn, pone, G.ctypes.data + nn * f64, pN,
                       Qux.ctypes.data + nn * f64, pN, pone,
                       Pd.ctypes.data + (nn * NN + nn) * f64, pN)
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
def _shared_noise(h, gamma, Pj, cc00, cc01, cc02, cc11, cc12, cc22):  # pragma: no cover
    """The shared noise term ``h Tr(P̃ Σ_j c_j c_j')`` of one step, ``P̃ = γ Pj`` (3×3, symmetric)."""
    p00 = gamma * Pj[0, 0]
    p01 = gamma * Pj[0, 1]
    p02 = gamma * Pj[0, 2]
    p11 = gamma * Pj[1, 1]
    p12 = gamma * Pj[1, 2]
    p22 = gamma * Pj[2, 2]
    return h * (cc00 * p00 + cc11 * p11 + cc22 * p22
                + 2.0 * (cc01 * p01 + cc02 * p02 + cc12 * p12))


@_njit_kernel
def _sweep_separable_feedforward(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s, const,
                                 kff):  # pragma: no cover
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
            qj = q[t, u0]
            quu = Quu[t, u0]
            k0, k1, k2 = K[t, u0, 0], K[t, u0, 1], K[t, u0, 2]
            c0 += _shared_noise(h, gamma, P[t1, u0], cc00, cc01, cc02, cc11, cc12, cc22)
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
                       + d0 * pd0 + d1 * pd1 + d2 * pd2 - 2.0 * (s0 * d0 + s1 * d1 + s2 * d2)
                       - qu * ff)
                if not shared:
                    cj0, cj1, cj2 = c[j, 0], c[j, 1], c[j, 2]
                    c0 += h * (cj0 * (p00 * cj0 + p01 * cj1 + p02 * cj2)
                               + cj1 * (p01 * cj0 + p11 * cj1 + p12 * cj2)
                               + cj2 * (p02 * cj0 + p12 * cj1 + p22 * cj2))
            if shared:
                c0 += _shared_noise(h, gamma, P[t1, u0], cc00, cc01, cc02, cc11, cc12, cc22)
        const[t] = c0
        if not np.isfinite(c0):
            return ti
    return -1


@_njit_kernel
def _sweep_separable(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s, const,
                     kff):  # pragma: no cover
    """Gains then feed-forward in one call. Returns (−1, −1), or the failing step of either pass."""
    bad = _sweep_separable_gains(h, gamma, p, q, gate, P, K, Quu)
    if bad >= 0:
        return bad, -1
    for j in range(P.shape[1]):
        for a in range(3):
            for b in range(3):
                if not np.isfinite(P[0, j, a, b]):
                    return 0, -1
    return -1, _sweep_separable_feedforward(h, gamma, p, q, y, omega, k, gate, c, P, K, Quu, s,
                                            const, kff)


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


def coupled_source(pr: AACProblem) -> tuple:
    """The arguments of :func:`_sweep_coupled` that define the solution (kept for the lazy P)."""
    CC = pr.c @ pr.c.T if pr.c is not None else np.zeros((0, 0))
    p_active = _task_steps(pr.p, np.empty(pr.p.shape[0], dtype=np.bool_))
    return (pr.dt, discount_factor(pr.dt, pr.discount), pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate,
            CC, p_active, pr.n < _FUSED_MAX_JOINTS)


def coupled_value_hessians(src: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Re-run the coupled sweep storing every P_k and Quu_k (same arithmetic as the first run)."""
    _require_numba("the coupled kernel")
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


def sweep_coupled(src: tuple) -> tuple:
    """The coupled kernel on :func:`coupled_source` ``src``: ``(s, const, w1, w2, P0)`` (P_0
    only; :func:`coupled_value_hessians` fills every ``P_k``). Raises FloatingPointError at a
    step whose Quu is not positive definite (or NaN)."""
    _require_numba("the coupled kernel")
    h, gamma, p, q, y, omega, k, gate, CC, p_active, small = src
    T, n = q.shape[0], q.shape[1]
    N = 3 * n
    s = np.empty((T + 1, N))
    const = np.empty(T + 1)
    w1 = np.empty((T, n))
    w2 = np.empty((T, n, N))
    P0 = np.empty((N, N))
    bad = _sweep_coupled(h, gamma, p, q, y, omega, k, gate, CC, p_active, np.empty((0, N, N)),
                         s, const, w1, w2, np.empty((0, n, n)), P0, False, True, small,
                         dgemm_address())
    if bad >= 0:
        raise FloatingPointError(f"the Riccati sweep failed at step {bad} "
                                 "(Quu not positive definite or NaN)")
    return s, const, w1, w2, P0



# --------------------------------------------------------------------------------------------
# Warm-up (compile or load the cache)
# --------------------------------------------------------------------------------------------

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
    if not HAVE_NUMBA:
        return 0.0
    pr = reach_problem(np.zeros((1, 2)), [0.01], dt=1e-3, window=0.005)
    if "separable" in kernels:   # what solve, expected_trajectory and retarget call
        P, K, Quu, _, _, kff = sweep_separable(pr)
        T, n = pr.steps, pr.n
        K_all = np.ascontiguousarray(np.broadcast_to(K, (T, n, 3)))
        rollout_separable(pr.dt, np.zeros((n, 3)), K_all, kff, pr.k, pr.gate)
        feedforward_separable(pr, P, K, Quu)
    if "coupled" in kernels:
        sweep_coupled(coupled_source(pr.to_coupled()))
    return time.perf_counter() - t0


class BackgroundWarmUp:
    """:func:`warm_up` in a daemon thread, so that a node can start (and plan with
    ``riccati.solve(..., fast=False)``) while numba compiles or loads its cache.

    Attributes
    ----------
    ready : bool
        The kernels are compiled: ``riccati.solve(..., fast=True)`` will not compile.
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
