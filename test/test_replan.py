"""Receding-horizon re-planning (issue 13): the law, its message, the controller's swap.

The law (:func:`aac_ros.core.riccati.replan`): neither the gains nor the feed-forward of the
AAC sweep depend on the initial state, so re-solving the remaining problem from a measured
state returns the tail of the plan, bit for bit. The tests check that against an independent
re-solve (:func:`~aac_ros.core.riccati.tail_problem` + :func:`~aac_ros.core.riccati.solve`),
in the exact ZOH model (1) and on the nonlinear arm after a push (2), with negative controls
that show the comparisons can fail (a re-plan that resets θ̄, a re-plan one step off).
"""
from __future__ import annotations

import numpy as np
import pytest

from aac_ros.core import riccati as R
from aac_ros.core.aac_problem import reach_problem
from aac_ros.core.hold import hold_gains
from aac_ros.core.model import ArmModel, TorqueMap
from aac_ros.core.policy import Policy, PolicyTracker, tail_array, tail_of
from aac_ros.core.safety import SafeController, SafetyLimits
from aac_ros.core.simulate import Push, Simulator

DT = 1e-3
MS = 1_000_000
Q0 = np.array([0.3, 0.4, 0.0, 1.3, 0.0, 0.0, 0.0])  # config/sim_arm.yaml initial_positions


@pytest.fixture(scope="module")
def arm():
    return ArmModel.default()


def _reach_target():
    target = Q0.copy()
    target[[0, 3, 5]] = [0.7, 0.9, 0.2]
    return target


def _multi_point(n=3):
    """Two targets with a flight between their windows: θ̄ is non-zero from the first window."""
    rng = np.random.default_rng(3)
    targets = rng.uniform(-0.8, 0.8, (2, n))
    return reach_problem(targets, [0.4, 0.9], dt=DT, window=0.3), targets


def _mpc_policy(problem, m, plan_id, start_ns, final_target):
    """Re-plan by an independent re-solve of the remaining problem (what MPC does)."""
    sol = R.solve(R.tail_problem(problem, m))
    return Policy.from_solution(sol, problem.y[m:, :, 0], final_target, plan_id,
                                start_ns + m * MS)


# ---- the law --------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["separable", "separable_numpy", "coupled"])
def test_replan_is_the_independent_resolve_of_the_remaining_problem(kind):
    problem, _ = _multi_point()
    if kind == "coupled":
        problem = problem.to_coupled()
    fast = kind != "separable_numpy"
    sol = R.solve(problem, fast=fast)
    x = np.random.default_rng(0).normal(size=3 * problem.n)
    for m in (0, 1, 350, 600, sol.steps - 1):
        cheap = R.replan(sol, m)
        again = R.solve(R.tail_problem(problem, m), fast=fast)
        assert cheap.steps == again.steps == sol.steps - m
        np.testing.assert_array_equal(cheap.w1, again.w1)   # bit for bit: no sweep ran
        np.testing.assert_array_equal(cheap.w2, again.w2)
        np.testing.assert_array_equal(cheap.P, again.P)
        np.testing.assert_array_equal(cheap.s, again.s)
        assert cheap.value(x) == again.value(x) == sol.value(x, m)
    with pytest.raises(ValueError):
        R.replan(sol, sol.steps)
    with pytest.raises(ValueError):
        R.tail_problem(problem, -1)


def test_feedforward_does_not_depend_on_the_state_but_on_the_targets():
    """What w1 depends on: the targets (retarget changes it), never x0 (solve takes none)."""
    problem, targets = _multi_point()
    sol = R.solve(problem)
    other = R.retarget(sol, reach_problem(targets + 0.1, [0.4, 0.9], dt=DT, window=0.3))
    assert np.abs(other.w1 - sol.w1).max() > 1.0          # new targets: new feed-forward
    np.testing.assert_array_equal(other.K_joint, sol.K_joint)  # the same gains


# ---- the message ----------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["full", "per_joint"])
def test_tail_array_is_the_tail_policy(layout):
    problem, targets = _multi_point()
    pol = Policy.from_solution(R.solve(problem), problem.y[:, :, 0], targets[-1], 7,
                               12_999_500_000)
    data = pol.to_array(layout)
    for m in (0, 1, 501, pol.steps - 1):
        tail = Policy.from_array(tail_array(data, m))
        ref = pol.tail(m)
        assert (tail.plan_id, tail.start_ns, tail.steps) == (7, pol.start_ns + m * MS,
                                                             pol.steps - m)
        assert (tail.start_ns, tail.first_step) == (ref.start_ns, m)
        assert tail.origin_ns == pol.start_ns           # the move began at the plan's start
        for name in ("w1", "w2", "xi", "gate", "final_target"):
            np.testing.assert_array_equal(getattr(tail, name), getattr(ref, name))
        # the rows of the re-plan's step j are the plan's step m + j at the same time
        t = pol.start_ns + (m + 3) * MS if m + 3 < pol.steps else pol.start_ns + m * MS
        assert pol.step_index(t) - tail.step_index(t) == m
    for bad in (-1, pol.steps):
        with pytest.raises(ValueError):
            tail_array(data, bad)
        with pytest.raises(ValueError):
            pol.tail(bad)


@pytest.mark.parametrize("layout", ["full", "per_joint"])
def test_tail_of_recognises_exactly_the_tails_of_a_checked_policy(layout):
    """The controller's fast path: a re-plan that is bitwise a tail is that policy's tail."""
    problem, targets = _multi_point()
    pol = Policy.from_solution(R.solve(problem), problem.y[:, :, 0], targets[-1], 7, 3 * 10**9)
    data = pol.to_array(layout)
    parsed = Policy.from_array(data)
    for m in (0, 1, 640, pol.steps - 1):
        got = tail_of(tail_array(data, m), data, parsed)
        assert got is not None and got.start_ns == pol.start_ns + m * MS
        assert got.first_step == m
        ref = pol.tail(m)
        for name in ("w1", "w2", "xi", "gate", "final_target"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))
    # a chain: the tail of a tail
    d1 = tail_array(data, 100)
    p1 = tail_of(d1, data, parsed)
    p2 = tail_of(tail_array(d1, 50), d1, p1)
    assert (p2.start_ns, p2.first_step) == (pol.start_ns + 150 * MS, 150)
    base = tail_array(data, 10)
    H = pol.header_size
    for what, edit in [("one row changed", lambda d: d.__setitem__(H + 5, d[H + 5] + 1e-12)),
                       ("NaN", lambda d: d.__setitem__(-1, np.nan)),
                       ("another plan id", lambda d: d.__setitem__(1, 8.0)),
                       ("start off by 1 ns", lambda d: d.__setitem__(3, d[3] + 1)),
                       ("another final target", lambda d: d.__setitem__(8, d[8] + 1e-9)),
                       ("a step too many", lambda d: d.__setitem__(6, d[6] + 1)),
                       ("another first step", lambda d: d.__setitem__(H - 1, d[H - 1] + 1))]:
        d = base.copy()
        edit(d)
        assert tail_of(d, data, parsed) is None, what
    assert tail_of(base[:-1], data, parsed) is None
    other = pol.to_array("full" if layout == "per_joint" else "per_joint")
    assert tail_of(tail_array(other, 10), data, parsed) is None   # another layout: parse it
    legacy = np.delete(data, H - 1)                               # versions 1, 2: no m0
    legacy[0] -= 2.0
    assert Policy.from_array(tail_array(legacy, 10)).first_step == 0
    assert tail_of(tail_array(legacy, 10), legacy, Policy.from_array(legacy)) is None


# ---- (1) no disturbance: the re-plan from the predicted state gives the original commands ----

def _zoh_closed_loop(tracker, policy, steps, offers=None, t0_ns=0, kick=None):
    """Exact ZOH model of the planner closed by ``tracker``; ``offers[k]`` = a policy handed
    to the tracker before tick k (a re-plan arriving then). Returns the commands (steps, n)."""
    n = policy.n
    q, v = np.zeros(n), np.zeros(n)
    U = np.empty((steps, n))
    for k in range(steps):
        if offers and k in offers:
            tracker.set_policy(offers[k])
        if kick is not None and k == kick[0]:
            q = q + kick[1]
        u = tracker.acceleration(t0_ns + k * MS, q, v).copy()
        U[k] = u
        q, v = q + DT * v + DT * DT / 2 * u, v + DT * u
    return U


def test_replanned_policy_from_the_predicted_state_gives_the_original_commands():
    problem, targets = _multi_point()
    sol = R.solve(problem)
    start = 5 * 10**9
    pol = Policy.from_solution(sol, problem.y[:, :, 0], targets[-1], 4, start)
    T, K = pol.steps, hold_gains(DT)
    # the plan's own prediction from x0 = 0: commands and states (θ̄ non-zero after 0.4 s)
    X = sol.expected_trajectory(np.zeros(3 * problem.n))
    U_plan = sol.w1 + np.einsum("kij,kj->ki", sol.w2, X[:-1])
    assert np.abs(X[450:, problem.n:2 * problem.n]).max() > 1e-6

    # every 10 steps a re-plan anchored at step m arrives 0..4 ticks later
    rng = np.random.default_rng(1)
    anchors = range(10, T - 1, 10)
    data = pol.to_array()
    cheap = {m + int(rng.integers(0, 5)): Policy.from_array(tail_array(data, m)) for m in anchors}
    mpc = {m: _mpc_policy(problem, m, 4, start, targets[-1]) for m in anchors}
    tr0, tr_cheap, tr_mpc = (PolicyTracker(problem.n, K, dt=DT) for _ in range(3))
    for tr in (tr0, tr_cheap, tr_mpc):
        tr.set_policy(pol)
    U0 = _zoh_closed_loop(tr0, pol, T, t0_ns=start)
    U1 = _zoh_closed_loop(tr_cheap, pol, T, cheap, t0_ns=start)
    U2 = _zoh_closed_loop(tr_mpc, pol, T, mpc, t0_ns=start)
    assert np.abs(U0 - U_plan).max() <= 1e-9 * np.abs(U_plan).max()   # the tracker = the plan
    assert np.abs(U1 - U0).max() <= 1e-9 and np.abs(U2 - U0).max() <= 1e-9
    assert tr_cheap.swaps == len(cheap) and tr_mpc.swaps == len(mpc)
    assert tr_cheap.max_swap_jump == 0.0 and tr_mpc.max_swap_jump == 0.0

    # the re-solve from each predicted state, rolled out alone, predicts the same commands
    for m in (1, 300, 420, 800):
        tail = R.solve(R.tail_problem(problem, m))
        Xm = tail.expected_trajectory(X[m])
        Um = tail.w1 + np.einsum("kij,kj->ki", tail.w2, Xm[:-1])
        assert np.abs(Um - U_plan[m:]).max() <= 1e-9

    # negative controls: the comparison detects a re-plan that re-anchors θ̄ at 0 (a new plan
    # id: the tracker pre-empts, θ̄ restarts) and one whose start is one step off
    reset = {m: pol.tail(m, plan_id=100 + m) for m in anchors}
    tr = PolicyTracker(problem.n, K, dt=DT)
    tr.set_policy(pol)
    assert np.abs(_zoh_closed_loop(tr, pol, T, reset, t0_ns=start) - U0).max() > 1e-7
    off = {m: Policy(4, *divmod(start + (m + 1) * MS, 10**9), DT, pol.w1[m:], pol.w2[m:],
                     pol.xi[m:], pol.gate[m:], pol.final_target) for m in anchors}
    tr = PolicyTracker(problem.n, K, dt=DT)
    tr.set_policy(pol)
    assert np.abs(_zoh_closed_loop(tr, pol, T, off, t0_ns=start) - U0).max() > 1e-3
    assert tr.max_swap_jump > 1e-3   # the swap measure sees it too


# ---- (2) after a perturbation: re-planning from the perturbed state --------------------------

def _arm_run(arm, policy, problem, *, replan, every=10, push=True):
    """The 7-DOF arm (Pinocchio, RK4) under PolicyTracker + TorqueMap (mid-step), pushed on the
    forearm at 0.3 s for 50 ms; re-plans anchored at the measured state every ``every`` ticks:
    ``replan`` = None (the original policy), "tail", "mpc" (independent re-solve) or
    "reset_integral" (the tail as a new plan: θ̄ re-anchored at 0)."""
    pushes = [Push("forearm", (0.0, 0.0, 15.0), 0.3, 0.05)] if push else []
    sim = Simulator(arm, dt=DT, q0=Q0, pushes=pushes)
    tracker = PolicyTracker(arm.n, hold_gains(DT), dt=DT)
    tracker.set_policy(policy)
    tmap = TorqueMap(arm, midstep_dt=DT)
    data = policy.to_array()
    for k in range(policy.steps):
        if replan and k and k % every == 0:
            if replan == "tail":
                tracker.set_policy(Policy.from_array(tail_array(data, k)))
            elif replan == "mpc":
                tracker.set_policy(_mpc_policy(problem, k, policy.plan_id, policy.start_ns,
                                               policy.final_target))
            else:
                tracker.set_policy(policy.tail(k, plan_id=1000 + k))
        u = tracker.acceleration(policy.start_ns + k * MS, sim.q, sim.v)
        sim.step(tmap(sim.q, sim.v, u).copy())
    return sim.q.copy(), tracker


def test_replanning_after_a_push_gives_the_original_policy_final_error(arm):
    """The issue asked for a *smaller* final error after a perturbation. For this problem that
    is impossible: the original affine policy is already the optimum from every state, so MPC
    re-solving from the perturbed state returns it (bit for bit) and reaches the target with
    exactly the same error. This checks that equality on the nonlinear arm after a push, and
    that re-anchoring θ̄ (the one thing a re-plan could change here) is no real gain."""
    target = _reach_target()
    problem = reach_problem(target[None], [0.8], dt=DT, window=0.3)
    policy = Policy.from_solution(R.solve(problem), problem.y[:, :, 0], target, 5, 0)
    calm, _ = _arm_run(arm, policy, problem, replan=None, push=False)
    q0, _ = _arm_run(arm, policy, problem, replan=None)
    e_calm, e0 = (float(np.abs(q - target).max()) for q in (calm, q0))
    assert e0 > 2 * e_calm   # the push left a larger error at the end: not a vacuous test
    for how in ("tail", "mpc"):
        q, tracker = _arm_run(arm, policy, problem, replan=how)
        e = float(np.abs(q - target).max())
        assert tracker.swaps == policy.steps // 10 - (policy.steps % 10 == 0)
        assert tracker.max_swap_jump == 0.0
        assert abs(e - e0) <= 1e-9 and np.abs(q - q0).max() <= 1e-9, (how, e, e0)
    q, _ = _arm_run(arm, policy, problem, replan="reset_integral")
    e = float(np.abs(q - target).max())
    assert 0 < np.abs(q - q0).max() and abs(e - e0) < 1e-6, (e, e0)   # measured: 3e-8 rad


# ---- the tracker's swap ---------------------------------------------------------------------

def _simple_policy(plan_id=9, start_ns=10 * 10**9):
    target = np.array([0.3, -0.2])
    problem = reach_problem(target[None], [0.2], dt=DT, window=0.1)
    return Policy.from_solution(R.solve(problem), problem.y[:, :, 0], target, plan_id, start_ns)


def test_a_replan_waits_for_its_start_and_carries_the_integral():
    pol = _simple_policy()
    tr = PolicyTracker(2, hold_gains(DT), dt=DT)
    tr.set_policy(pol)
    q, v = np.array([0.29, -0.21]), np.zeros(2)
    for k in range(250):   # into the window: θ̄ integrates
        tr.acceleration(pol.start_ns + k * MS, q, v)
    integral = tr._integral.copy()
    assert np.abs(integral).max() > 0
    later = pol.tail(260)
    assert tr.set_policy(later) is True            # a re-plan: the active plan runs on
    for k in range(250, 260):
        tr.acceleration(pol.start_ns + k * MS, q, v)
        assert tr.policy is pol and not tr.swapped
    tr.acceleration(pol.start_ns + 260 * MS, q, v)
    assert tr.policy is later and tr.swapped and tr.swaps == 1 and tr.swap_delay_ns == 0
    assert tr.swap_jump == 0.0 and tr.step == 0 and tr.mode == "tracking"
    assert np.abs(tr._integral).min() > 0 and np.sign(tr._integral) @ np.sign(integral) == 2
    # a re-plan whose start has passed is taken at the next tick, entered at its step
    tr.set_policy(pol.tail(262))
    tr.acceleration(pol.start_ns + 265 * MS, q, v)
    assert tr.swapped and tr.swap_delay_ns == 3 * MS and tr.step == 3 and tr.swap_jump == 0.0
    # a changed re-plan: the swap measures the jump of the command
    changed = pol.tail(270)
    changed.w1 = changed.w1 + 0.5
    tr.set_policy(changed)
    tr.acceleration(pol.start_ns + 270 * MS, q, v)
    assert tr.swapped and abs(tr.swap_jump - 0.5) < 1e-12 and abs(tr.max_swap_jump - 0.5) < 1e-12
    # another plan id pre-empts (θ̄ restarts), a dropped plan forgets its waiting re-plan
    assert tr.set_policy(pol.tail(280, plan_id=10)) is False
    assert tr.policy.plan_id == 10 and not np.any(tr._integral)
    tr.set_policy(tr.policy.tail(1))
    tr.drop_plan()
    assert tr._next is None and tr.policy is None


def test_safe_controller_takes_replans_and_ignores_those_of_a_faulted_or_finished_plan(arm):
    limits = SafetyLimits.for_model(arm, dt=DT)
    target = _reach_target()
    problem = reach_problem(target[None], [0.3], dt=DT, window=0.1)
    pol = Policy.from_solution(R.solve(problem), problem.y[:, :, 0], target, 3, 0)
    ctl = SafeController(PolicyTracker(arm.n, hold_gains(DT), dt=DT),
                         TorqueMap(arm, limits.effort, midstep_dt=DT), limits)
    q, v = Q0.copy(), np.zeros(arm.n)
    assert ctl.offer_policy(pol) is None
    ctl.command(0, q, v)
    assert ctl.activated is pol and not ctl.activated_replan
    for k in range(1, 50):
        ctl.command(k * MS, q, v)
    assert ctl.offer_policy(pol.tail(50)) is None
    ctl.command(50 * MS, q, v)
    assert ctl.activated_replan and ctl.replans == 1 and ctl.tracker.swaps == 1
    # a fault drops the plan; its later re-plans are not taken (not an error either)
    bad = q.copy()
    bad[0] = np.nan
    assert ctl.command(51 * MS, bad, v) is None
    ctl.command(52 * MS, q, v)
    assert ctl.offer_policy(pol.tail(60)) is None
    ctl.command(60 * MS, q, v)
    assert ctl.tracker.policy is None and ctl.tracker.mode == "holding"
    assert ctl.ignored_replans == 1 and ctl.rejected_policies == 0
    # a new plan moves again; a re-plan arriving after its plan ended is dropped quietly
    pol2 = Policy.from_solution(R.solve(problem), problem.y[:, :, 0], target, 4, 100 * MS)
    assert ctl.offer_policy(pol2) is None
    for k in range(100, 100 + pol2.steps + 5):
        ctl.command(k * MS, q, v)
    assert ctl.offer_policy(pol2.tail(pol2.steps - 1)) is None
    assert ctl.ignored_replans == 2 and ctl.rejected_policies == 0 and not ctl.last_policy_error
