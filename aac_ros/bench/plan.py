"""``aac-ros bench plan``: speed of the AAC sweep, with a dense numpy sweep as same-run baseline.

Cases (1 ms steps, 1.0 s flight + 0.3 s task window = 1300 steps):

* ``7dof_separable`` — the paper's weights on the 7-DOF arm (per-joint fast path);
* ``7dof_coupled`` — the same with a random full SPD 21×21 task weight (coupled kernel);
* ``30dof_coupled`` — a 30-DOF coupled problem (90 states);
* ``retarget`` — 7-DOF, same weights and timing, a new target: only the feed-forward pass.

BLAS is pinned to one thread (threadpoolctl): multithreaded BLAS makes these small problems
slower. Numba compilation (or cache load) is timed separately as ``warmup_s``.

Baseline (``baseline_median_s``): :func:`dense_sweep`, the plain way to write the sweep in
numpy — full matrix products with the ZOH matrices, ``np.linalg.solve`` per step, no noise
terms (the cases have none). It is leaner than ``dense.solve_dense`` (the tests' reference,
which carries every noise term and SciPy's checked Cholesky), so the speed-ups are not inflated
by a slow reference. Each case also checks that the fast solve's gains equal the baseline's
(``baseline_max_rel_diff``).
"""
from __future__ import annotations

import argparse
import time
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from aac_ros.bench.common import machine, progress, time_runs, versions, write_json
from aac_ros.core import aac_problem
from aac_ros.core import riccati as R
from aac_ros.core.sweep_kernels import warm_up

TARGETS_S = {"7dof_separable": 0.2e-3, "7dof_coupled": 2e-3, "30dof_coupled": 40e-3,
             "retarget": 0.2e-3}


def dense_sweep(pr: aac_problem.AACProblem) -> tuple[np.ndarray, np.ndarray]:
    """The AAC sweep written plainly in numpy (no noise terms): ``(w1, w2)``.

    Per step, with ``P̃ = γ P_{k+1}``, ``s̃ = γ s_{k+1}``, ``d = D k``: ``Quu = h q + B'P̃B``,
    ``Qux = B'P̃A``, ``K = Quu⁻¹ Qux``, ``kff = Quu⁻¹ (B'(s̃ − P̃d) + h q ω)``,
    ``P_k = h p + A'P̃A − Qux'K`` (symmetrised), ``s_k = h p y + A'(s̃ − P̃d) − Qux' kff``.
    """
    T, n, h = pr.steps, pr.n, pr.dt
    gamma = aac_problem.discount_factor(h, pr.discount)
    w1 = np.empty((T, n))
    w2 = np.empty((T, n, 3 * n))
    P = h * pr.p[T]
    s = P @ pr.y[T]
    zoh: dict[float, tuple] = {}
    for t in range(T - 1, -1, -1):
        sigma = float(pr.gate[t])
        if sigma not in zoh:
            zoh[sigma] = aac_problem.zoh(h, n, sigma)
        A, B, D = zoh[sigma]
        Pt, st = gamma * P, gamma * s
        z = st - Pt @ (D @ pr.k[t])
        BtP = B.T @ Pt
        Quu = h * pr.q[t] + BtP @ B
        Qux = BtP @ A
        K = np.linalg.solve(Quu, Qux)
        kff = np.linalg.solve(Quu, B.T @ z + h * pr.q[t] @ pr.omega[t])
        P = h * pr.p[t] + A.T @ Pt @ A - Qux.T @ K
        P = 0.5 * (P + P.T)
        s = h * pr.p[t] @ pr.y[t] + A.T @ z - Qux.T @ kff
        w1[t], w2[t] = kff, -K
    return w1, w2


def _coupled_case(n: int, rng: np.random.Generator, dt: float, flight: float,
                  window: float) -> aac_problem.AACProblem:
    pr = aac_problem.reach_problem(rng.uniform(-1, 1, (1, n)), [flight], dt=dt,
                                   window=window).to_coupled()
    X = rng.standard_normal((3 * n, 3 * n))
    S = X @ X.T / (3 * n) + np.eye(3 * n)
    S *= 2e5 / np.abs(S).max()
    pr.p[pr.p.any(axis=(1, 2))] = S
    # validates the new p
    return aac_problem.AACProblem(pr.dt, pr.p, pr.q, pr.y, pr.omega, pr.k, pr.gate)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="aac-ros bench plan", description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    ap.add_argument("--runs", type=int, default=21, help="timed solves per case (>= 5)")
    ap.add_argument("--baseline-runs", type=int, default=5,
                    help="timed baseline solves per case (>= 5)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.runs < 5 or args.baseline_runs < 5:
        ap.error("--runs and --baseline-runs must be >= 5")
    dt, flight, window = 1e-3, 1.0, 0.3
    rng = np.random.default_rng(args.seed)
    cases = []
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        warm_up()
        warmup_s = time.perf_counter() - t0
        progress(f"bench plan: numba warm-up {warmup_s:.3f} s")
        sep = aac_problem.reach_problem(rng.uniform(-1, 1, (1, 7)), [flight], dt=dt, window=window)
        sep_sol = R.solve(sep)
        new = aac_problem.reach_problem(rng.uniform(-1, 1, (1, 7)), [flight], dt=dt, window=window)
        specs = [
            ("7dof_separable", 7, False, lambda: R.solve(sep), sep.to_coupled()),
            ("7dof_coupled", 7, True, None, _coupled_case(7, rng, dt, flight, window)),
            ("30dof_coupled", 30, True, None, _coupled_case(30, rng, dt, flight, window)),
            ("retarget", 7, False, lambda: R.retarget(sep_sol, new), new.to_coupled()),
        ]
        for i, (name, dof, coupled, func, dense_problem) in enumerate(specs, 1):
            if func is None:
                def func(pr=dense_problem):
                    return R.solve(pr)
            progress(f"bench plan: [{i}/{len(specs)}] {name}: {args.runs} solves")
            times = time_runs(func, args.runs)
            progress(f"bench plan: [{i}/{len(specs)}] {name}: "
                     f"{args.baseline_runs} dense baseline solves")
            base = time_runs(lambda pr=dense_problem: dense_sweep(pr), args.baseline_runs)
            fast, (bw1, bw2) = func(), dense_sweep(dense_problem)
            diff = max(float(np.abs(fast.w2 - bw2).max() / np.abs(bw2).max()),
                       float(np.abs(fast.w1 - bw1).max() / max(np.abs(bw1).max(), 1e-300)))
            med, bmed = float(np.median(times)), float(np.median(base))
            cases.append({
                "name": name, "dof": dof, "steps": dense_problem.steps, "coupled": coupled,
                "median_s": med, "min_s": float(times.min()), "runs": int(times.size),
                "baseline_median_s": bmed, "baseline_runs": int(base.size),
                "baseline_max_rel_diff": diff,
                "speedup_vs_baseline": bmed / med, "target_s": TARGETS_S[name],
                "meets_target": med <= TARGETS_S[name],
            })
            progress(f"bench plan:   median {med * 1e3:.3f} ms (baseline {bmed * 1e3:.1f} ms, "
                     f"x{bmed / med:.0f}); target {TARGETS_S[name] * 1e3:g} ms")
        blas = [{k: d.get(k) for k in ("internal_api", "num_threads", "architecture")}
                for d in threadpool_info()]
    result = {"cases": cases, "warmup_s": warmup_s, "settings": {"dt": dt, "flight_s": flight,
              "window_s": window, "blas_threads": 1, "seed": args.seed},
              "machine": {**machine(), "blas": blas}, "versions": versions()}
    write_json(result, args.json)
    return 0
