"""The controller's safety layer in process (aac_ros/core/safety.py): state gate, policy checks,
and the command invariant under random and hostile inputs (hypothesis).

The invariant: every command :meth:`SafeController.command` returns is finite and within the
saturation limits; ``None`` (nothing sent) otherwise.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aac_ros.core import safety
from aac_ros.core.model import ArmModel, TorqueMap
from aac_ros.core.policy import Policy, PolicyTracker
from aac_ros.core.aac_problem import ReachWeights, reach_problem
from aac_ros.core.hold import hold_gains
from aac_ros.core.riccati import solve
from aac_ros.core.safety import PolicyRejected, SafeController, SafetyLimits, StateGate
from aac_ros.core.simulate import Simulator

DT = 1e-3
MS = 1_000_000


@pytest.fixture(scope="module")
def arm():
    return ArmModel.default()


@pytest.fixture(scope="module")
def reach(arm):
    """A valid 0.5 s reach policy (per-joint) towards 30 % of the range, starting at t = 0."""
    target = arm.position_lower + 0.3 * (arm.position_upper - arm.position_lower)
    problem = reach_problem(target[None, :], np.array([0.5]), dt=DT, window=0.3,
                            weights=ReachWeights())
    sol = solve(problem)
    return Policy.from_solution(sol, problem.y[:, :, 0], target, 7, 0)


def make(arm, effort_scale=1.0, **kw):
    limits = SafetyLimits.for_model(arm, effort_scale, dt=DT, **kw)
    K = hold_gains(DT, ReachWeights(p_angle=2e5, p_integral=1e6, p_velocity=500, q=1))
    tracker = PolicyTracker(arm.n, K, dt=DT)
    torque = TorqueMap(arm, limits.effort, midstep_dt=DT)
    faults = []
    ctl = SafeController(tracker, torque, limits, on_fault=lambda r, t: faults.append(r))
    return ctl, faults


def within_limits(tau, limits) -> bool:
    return bool(np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= limits.effort))


def rest(arm):
    return np.clip(np.zeros(arm.n), arm.position_lower, arm.position_upper), np.zeros(arm.n)


# ---- the state gate ----------------------------------------------------------------------------

def test_gate_accepts_a_steady_timeline_and_answers_repeats(arm):
    gate = StateGate(SafetyLimits.for_model(arm, dt=DT))
    q, v = rest(arm)
    assert gate.check(0, q, v) == StateGate.ACCEPT
    assert gate.check(MS, q, v) == StateGate.ACCEPT
    for _ in range(gate.limits.max_repeated_stamps):
        assert gate.check(MS, q, v) == StateGate.REPEAT
    assert gate.check(MS, q, v) == StateGate.REJECT and gate.reason == safety.STAMP_FROZEN
    assert gate.check(2 * MS, q, v) == StateGate.ACCEPT  # advancing again: trusted


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_gate_rejects_non_finite_states(arm, bad):
    gate = StateGate(SafetyLimits.for_model(arm, dt=DT))
    q, v = rest(arm)
    gate.check(0, q, v)
    for arr in ("q", "v"):
        qq, vv = q.copy(), v.copy()
        (qq if arr == "q" else vv)[3] = bad
        assert gate.check(MS, qq, vv) == StateGate.REJECT
        assert gate.reason == safety.STATE_NOT_FINITE and "joint 3" in gate.detail
    assert gate.last_ns == 0  # the timeline is untouched by the rejected samples


def test_gate_rejects_out_of_range_states(arm):
    limits = SafetyLimits.for_model(arm, dt=DT)
    gate = StateGate(limits)
    q, v = rest(arm)
    gate.check(0, q, v)
    far = q.copy()
    far[1] = arm.position_upper[1] + limits.position_margin + 0.01
    assert gate.check(MS, far, v) == StateGate.REJECT and gate.reason == safety.STATE_OUT_OF_RANGE
    near = q.copy()
    near[1] = arm.position_upper[1] + limits.position_margin - 0.01  # in a joint stop: fine
    assert gate.check(MS, near, v) == StateGate.ACCEPT
    fast = v.copy()
    fast[5] = 1.01 * limits.velocity_factor * arm.velocity_limit[5]
    assert gate.check(2 * MS, q, fast) == StateGate.REJECT
    assert gate.reason == safety.STATE_OUT_OF_RANGE


def test_gate_ignores_a_single_odd_stamp_and_confirms_a_restarted_clock(arm):
    limits = SafetyLimits.for_model(arm, dt=DT)
    gate = StateGate(limits)
    q, v = rest(arm)
    for k in range(5):
        gate.check(5000 * MS + k * MS, q, v)
    # one state an hour ahead, then the old timeline again: only that sample is refused
    assert gate.check(5004 * MS + 3600 * 10**9, q, v) == StateGate.REJECT
    assert gate.reason == safety.STAMP_LEAP
    assert gate.check(5005 * MS, q, v) == StateGate.ACCEPT
    # one state from the past
    assert gate.check(1000 * MS, q, v) == StateGate.REJECT and gate.reason == safety.STAMP_BACKWARDS
    assert gate.check(5006 * MS, q, v) == StateGate.ACCEPT
    # a clock that restarts at 0 and continues: the new timeline after the confirmation
    verdicts = [gate.check(k * MS, q, v) for k in range(limits.stamp_confirm_ticks)]
    assert verdicts[:-1] == [StateGate.REJECT] * (limits.stamp_confirm_ticks - 1)
    assert verdicts[-1] == StateGate.NEW_TIMELINE and gate.reason == safety.CLOCK_RESTARTED
    assert gate.check(limits.stamp_confirm_ticks * MS, q, v) == StateGate.ACCEPT


# ---- policy checks -----------------------------------------------------------------------------

def test_valid_policy_passes(arm, reach):
    ctl, _ = make(arm)
    assert ctl.offer_policy(ctl.parse_policy(reach.to_array())) is None


def _mutated(reach, **changes):
    p = Policy(reach.plan_id, reach.start_sec, reach.start_nanosec, reach.dt, reach.w1.copy(),
               reach.w2.copy(), reach.xi.copy(), reach.gate.copy(), reach.final_target.copy())
    for k, fn in changes.items():
        setattr(p, k, fn(getattr(p, k)))
    return p


@pytest.mark.parametrize("case, change, reason", [
    ("target above the limit", dict(xi=lambda a: a + 10.0), "target_out_of_limits"),
    ("final target below", dict(final_target=lambda a: a - 10.0), "target_out_of_limits"),
    ("huge gain", dict(w2=lambda a: a * 1e300), "bounds"),
    ("huge feed-forward", dict(w1=lambda a: a + 1e300), "bounds"),
    ("another dt", dict(dt=lambda d: 2e-3), "dt"),
    ("denormal dt", dict(dt=lambda d: 5e-324), "dt"),
    ("bad gate", dict(gate=lambda g: g + 2.0), "bounds"),
])
def test_hostile_policies_are_rejected(arm, reach, case, change, reason):
    ctl, _ = make(arm)
    bad = _mutated(reach, **change)
    with pytest.raises(PolicyRejected) as err:
        ctl.parse_policy(bad.to_array("full"))
    assert err.value.reason == reason, case


def test_header_fields_out_of_bounds_are_rejected(arm, reach):
    ctl, _ = make(arm, max_policy_horizon=1.0)
    data = reach.to_array()
    for index, value in ((5, 6.0), (6, 1e9), (0, 9.0), (4, float("nan"))):
        d = data.copy()
        d[index] = value
        with pytest.raises(PolicyRejected):
            ctl.parse_policy(d)
    long = Policy.from_solution(solve(reach_problem(reach.final_target[None, :], np.array([1.0]),
                                                    dt=DT, window=0.3, weights=ReachWeights())),
                                np.tile(reach.final_target, (1300, 1)), reach.final_target, 1, 0)
    with pytest.raises(PolicyRejected) as err:
        ctl.parse_policy(long.to_array())
    assert err.value.reason == "horizon"


def test_byte_cap_is_the_longest_acceptable_policy(arm, reach):
    """The cap is the length of a full-row policy of exactly ``max_policy_horizon``: that one
    passes the structural checks, one step more is too long."""
    ctl, _ = make(arm, max_policy_horizon=0.5)
    steps = int(round(0.5 / DT))
    longest = _mutated(reach, w1=lambda w: np.resize(w, (steps,) + w.shape[1:]),
                       w2=lambda w: np.resize(w, (steps,) + w.shape[1:]),
                       xi=lambda x: np.resize(x, (steps,) + x.shape[1:]),
                       gate=lambda g: np.resize(g, (steps,)))
    data = longest.to_array("full")
    assert ctl.limits.max_policy_values == data.size
    ctl.parse_policy(data)  # accepted: no exception
    one_more = _mutated(longest, w1=lambda w: np.concatenate([w, w[-1:]]),
                        w2=lambda w: np.concatenate([w, w[-1:]]),
                        xi=lambda x: np.concatenate([x, x[-1:]]),
                        gate=lambda g: np.concatenate([g, g[-1:]]))
    assert one_more.to_array("full").size > ctl.limits.max_policy_values


def test_policy_that_started_longer_ago_than_the_lateness_is_refused(arm, reach):
    """A restarted controller finds the latched plan of a move in progress: the arm has not
    been following it, so it is refused (and the posture held); a plan a little late is
    entered at its current step."""
    assert reach.steps * reach.dt > 0.2
    ctl, _ = make(arm, max_policy_lateness=0.2)
    q, v = rest(arm)
    assert ctl.command(10**9, q, v) is not None  # a timeline at t = 1 s, holding
    late = _mutated(reach, plan_id=lambda i: 21, start_sec=lambda s: 0,
                    start_nanosec=lambda s: 700_000_000)          # started 0.3 s ago
    problem = ctl.offer_policy(late)
    assert problem and "max_policy_lateness" in problem and problem.startswith("start_time")
    recent = _mutated(reach, plan_id=lambda i: 22, start_sec=lambda s: 0,
                      start_nanosec=lambda s: 900_000_000)        # 0.1 s ago
    assert ctl.offer_policy(recent) is None
    assert ctl.command(10**9 + MS, q, v) is not None
    assert ctl.tracker.policy is recent and ctl.tracker.mode == "tracking"


def test_a_replan_of_a_move_begun_long_ago_is_refused_unless_it_continues_the_plan(arm, reach):
    """With re-planning on, the latched policy is a recent re-plan of a move. A controller that
    has not been following the move (restarted) refuses it by the move's origin, once: its
    later re-plans are ignored. A controller following the plan takes re-plans whose origin
    is any age."""
    ctl, _ = make(arm, max_policy_lateness=0.2)
    q, v = rest(arm)
    t0 = 10**9
    assert ctl.command(t0, q, v) is not None             # restarted: a timeline at 1 s, holding
    move = _mutated(reach, plan_id=lambda i: 31, start_nanosec=lambda s: 500_000_000)
    replan = move.tail(450)                              # starts 0.05 s ago, the move 0.5 s ago
    assert replan.start_ns == t0 - 50 * MS and replan.origin_ns == move.start_ns
    problem = ctl.offer_policy(replan)
    assert problem and problem.startswith("start_time") and "began 0.5 s" in problem, problem
    rejected = ctl.rejected_policies
    assert ctl.offer_policy(move.tail(460)) is None      # the next re-plan: ignored, no error
    assert ctl.rejected_policies == rejected and ctl.ignored_replans == 1
    assert ctl.command(t0 + MS, q, v) is not None and ctl.tracker.mode == "holding"
    assert ctl.tracker.policy is None

    # following the plan from its start: its re-plans are taken however long ago it began
    ctl, _ = make(arm, max_policy_lateness=0.2)
    assert ctl.command(t0, q, v) is not None
    move = _mutated(reach, plan_id=lambda i: 32, start_sec=lambda s: 1)   # starts at 1 s
    assert ctl.offer_policy(move) is None
    x = (q.copy(), v.copy())
    for k in range(1, 601):
        tau = ctl.command(t0 + k * MS, *x)
        assert tau is not None and ctl.tracker.mode == "tracking"
    replan = move.tail(600)                              # the move began 0.6 s ago
    assert ctl.offer_policy(replan) is None
    tau = ctl.command(t0 + 601 * MS, *x)
    assert tau is not None and ctl.replans == 1 and ctl.rejected_policies == 0
    assert ctl.tracker.policy.first_step == 600

    # a re-plan of the followed plan that arrives late is refused alone: the next one is taken
    problem = ctl.offer_policy(move.tail(350))          # started 0.25 s ago
    assert problem and "max_policy_lateness" in problem and "started 0.25" in problem, problem
    assert ctl.offer_policy(move.tail(602)) is None
    assert ctl.command(t0 + 602 * MS, *x) is not None
    assert ctl.replans == 2 and ctl.ignored_replans == 0 and ctl.tracker.policy.first_step == 602


def test_policy_start_far_ahead_or_over_is_rejected_and_the_plan_stays(arm, reach):
    ctl, _ = make(arm)
    q, v = rest(arm)
    ctl.offer_policy(reach)
    assert ctl.command(0, q, v) is not None and ctl.tracker.mode == "tracking"
    late = _mutated(reach, plan_id=lambda i: 8, start_sec=lambda s: 10**9)
    problem = ctl.offer_policy(late)  # there is a timeline: the time is checked at once
    assert problem and "start_time" in problem
    tau = ctl.command(MS, q, v)
    assert tau is not None and ctl.tracker.policy is reach  # the active plan is kept
    end = reach.steps
    for k in range(2, end + 5):
        ctl.command(k * MS, q, v)
    problem = ctl.offer_policy(_mutated(reach, plan_id=lambda i: 10))  # started at 0: over
    assert problem and "ended" in problem
    ctl.command((end + 5) * MS, q, v)
    assert ctl.tracker.mode == "holding"
    # without a timeline yet, the time is checked at the first trusted state
    fresh, _ = make(arm)
    assert fresh.offer_policy(_mutated(reach, plan_id=lambda i: 11)) is None
    fresh.command((end + 5) * MS, q, v)
    assert fresh.policy_error and "ended" in fresh.policy_error


def test_redelivered_plan_is_not_rerun_and_cancel_drops_the_plan(arm, reach):
    ctl, _ = make(arm)
    q, v = rest(arm)
    ctl.offer_policy(reach)
    ctl.command(0, q, v)
    assert ctl.tracker.mode == "tracking"
    ctl.tracker.drop_plan()
    ctl.offer_policy(reach)  # the same plan again (a transient-local re-delivery)
    ctl.command(MS, q, v)
    assert ctl.tracker.mode == "holding"
    ctl.offer_policy(_mutated(reach, plan_id=lambda i: 11))
    ctl.command(2 * MS, q, v)
    assert ctl.tracker.mode == "tracking"
    ctl.offer_policy(Policy.cancel(12, arm.n, 0))
    ctl.command(3 * MS, q, v)
    assert ctl.tracker.mode == "holding" and ctl.tracker.policy is None
    np.testing.assert_array_equal(ctl.tracker.hold_target, q)


# ---- the controller in closed loop --------------------------------------------------------------

def _run(ctl, sim, t0_ns, ticks, feed=None):
    """Closed loop; ``feed(k, t, q, v)`` may replace what the controller sees. Returns taus."""
    out = []
    t = t0_ns
    for k in range(ticks):
        seen = (t, sim.q.copy(), sim.v.copy()) if feed is None else feed(k, t, sim.q.copy(),
                                                                             sim.v.copy())
        tau = ctl.command(*seen)
        if tau is not None:
            assert within_limits(tau, ctl.limits), tau
            out.append(tau.copy())
            sim.step(tau.copy())
        t += MS
    return out


def test_nan_state_mid_move_drops_the_plan_and_holds_the_next_trusted_posture(arm, reach):
    ctl, faults = make(arm)
    sim = Simulator(arm, dt=DT, q0=rest(arm)[0])
    ctl.offer_policy(reach)
    _run(ctl, sim, 0, 200)
    assert ctl.tracker.mode == "tracking"

    def feed(k, t, q, v):
        if k == 0:
            q[2] = np.nan
        return t, q, v
    _run(ctl, sim, 200 * MS, 1, feed)
    assert ctl.fault == safety.STATE_NOT_FINITE and faults == [safety.STATE_NOT_FINITE]
    q_resume = sim.q.copy()
    _run(ctl, sim, 201 * MS, 1500)
    assert ctl.fault == "" and ctl.tracker.mode == "holding" and ctl.faults == 1
    np.testing.assert_array_equal(ctl.tracker.hold_target, q_resume)
    assert np.abs(sim.q - q_resume).max() < 0.05  # held near the posture (the arm was moving)
    assert np.all(np.isfinite(ctl.tracker._hold_integral))


def test_state_an_hour_ahead_does_not_jump_to_the_end_of_the_plan(arm, reach):
    ctl, _ = make(arm)
    sim = Simulator(arm, dt=DT, q0=rest(arm)[0])
    ctl.offer_policy(reach)
    taus = _run(ctl, sim, 0, 100)
    assert ctl.tracker.step == 99
    assert ctl.command(100 * MS + 3600 * 10**9, sim.q, sim.v) is None  # refused, not step T-1
    assert ctl.tracker.step == 99 and len(taus) == 100


def test_frozen_stamps_stop_the_commands(arm, reach):
    ctl, _ = make(arm)
    sim = Simulator(arm, dt=DT, q0=rest(arm)[0])
    ctl.offer_policy(reach)
    _run(ctl, sim, 0, 100)
    answered = [ctl.command(99 * MS, sim.q, sim.v) is not None for _ in range(50)]
    assert answered == [True] * ctl.limits.max_repeated_stamps + [False] * (
        50 - ctl.limits.max_repeated_stamps)
    assert ctl.fault == safety.STAMP_FROZEN and ctl.tracker.policy is None


def test_clock_restart_drops_the_plan_and_holds(arm, reach):
    ctl, faults = make(arm)
    sim = Simulator(arm, dt=DT, q0=rest(arm)[0])
    ctl.offer_policy(reach)
    _run(ctl, sim, 0, 300)
    out = _run(ctl, sim, 0, 50)  # the clock starts again at 0
    assert faults[0] == safety.STAMP_BACKWARDS and safety.CLOCK_RESTARTED in faults
    assert len(out) == 50 - (ctl.limits.stamp_confirm_ticks - 1)
    assert ctl.tracker.policy is None and ctl.tracker.mode == "holding"


def test_torque_beyond_limits_is_saturated_never_above(arm, reach):
    ctl, _ = make(arm, effort_scale=0.03)
    sim = Simulator(arm, dt=DT, q0=rest(arm)[0])
    ctl.offer_policy(reach)
    taus = np.array(_run(ctl, sim, 0, 400))
    assert np.all(np.abs(taus) <= ctl.limits.effort)
    assert np.any(np.isclose(np.abs(taus), ctl.limits.effort))  # some at the limit


def test_exception_inside_the_law_is_a_fault_not_a_crash(arm, reach):
    ctl, faults = make(arm)
    q, v = rest(arm)
    ctl.offer_policy(_mutated(reach))
    ctl.command(0, q, v)
    ctl.tracker.policy.w2 = None  # corrupt the active plan (a copy)
    assert ctl.command(MS, q, v) is None
    assert faults == [safety.INTERNAL_ERROR] and ctl.tracker.policy is None
    tau = ctl.command(2 * MS, q, v)
    assert tau is not None and within_limits(tau, ctl.limits)


# ---- hypothesis: random states, stamps and policies ---------------------------------------------

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.floats(-10, 10), st.just(0.0))


@st.composite
def hostile_policy(draw, arm, reach):
    """Valid plans, mangled plans, and plans with random numbers in every field."""
    kind = draw(st.sampled_from(["valid", "scaled", "random_header", "random_body"]))
    data = reach.to_array(draw(st.sampled_from(["full", "per_joint"]))).copy()
    data[1] = draw(st.integers(0, 10**6))
    if kind == "scaled":
        data[16:] *= draw(st.sampled_from([1e3, 1e6, 1e300, -1.0, 0.0]))
    elif kind == "random_header":
        i = draw(st.integers(0, 15))
        data[i] = draw(floats)
    elif kind == "random_body":
        for _ in range(draw(st.integers(1, 5))):
            data[draw(st.integers(16, data.size - 1))] = draw(floats)
    if draw(st.booleans()):
        data[2] = draw(st.integers(-5, 5))  # start (s) near the stamps used
    return data


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_invariant_holds_for_random_states_stamps_and_policies(arm, reach, data):
    ctl, _ = make(arm, effort_scale=data.draw(st.sampled_from([1.0, 0.5, 0.01])))
    t = data.draw(st.integers(0, 10**10))
    q0, v0 = rest(arm)
    first = ctl.command(t, q0, v0)  # a trusted state with no plan: always answered (holding)
    assert first is not None and within_limits(first, ctl.limits)
    for _ in range(data.draw(st.integers(5, 60))):
        action = data.draw(st.sampled_from(["tick", "tick", "tick", "policy", "odd"]))
        if action == "policy":
            try:
                policy = ctl.parse_policy(data.draw(hostile_policy(arm, reach)))
            except PolicyRejected as exc:
                policy = exc
            ctl.offer_policy(policy)
            continue
        q, v = q0.copy(), v0.copy()
        if action == "odd":
            q = np.array([data.draw(floats) for _ in range(arm.n)])
            v = np.array([data.draw(floats) for _ in range(arm.n)])
            t += data.draw(st.sampled_from([0, -MS, -10**12, 10**12, 2**62 - t, MS]))
        else:
            q = q0 + np.array(data.draw(st.lists(st.floats(-0.5, 0.5), min_size=arm.n,
                                                 max_size=arm.n)))
            t += MS
        tau = ctl.command(t, q, v)
        if tau is not None:
            assert within_limits(tau, ctl.limits), (tau, ctl.limits.effort)


# ---- found by an adversarial review --------------------------------------------------------------

def test_repeated_state_after_a_lower_effort_limit_is_clipped_to_it(arm):
    ctl, _ = make(arm)
    q, v = rest(arm)
    v = v + 50.0  # fast (but plausible): the hold saturates
    tau = ctl.command(0, q, v).copy()
    assert np.any(np.abs(tau) >= ctl.limits.effort - 1e-9)
    low = 0.1 * ctl.limits.effort
    ctl.set_effort_limit(low)
    again = ctl.command(0, q, v)  # the same stamp: a re-published state
    assert again is not None and np.all(np.abs(again) <= low + 1e-12), (again, low)


@pytest.mark.parametrize("index, value", [(2, 1e300), (2, -1e300), (3, 1e300), (3, -1.0),
                                          (3, 1e9), (3, 0.5), (1, 5.9), (1, -3.0), (2, 2.0**31)])
def test_header_start_and_id_must_be_whole_and_in_range(arm, reach, index, value):
    ctl, _ = make(arm)
    d = reach.to_array()
    d[index] = value
    with pytest.raises(PolicyRejected) as err:
        ctl.parse_policy(d)
    assert err.value.reason == "malformed"


def test_negative_stamps_are_not_a_timeline(arm):
    ctl, faults = make(arm)
    q, v = rest(arm)
    answered = [ctl.command(-5 * 10**9, q, v) is not None for _ in range(20)]
    answered += [ctl.command(-5 * 10**9 - k * 10**8, q, v) is not None for k in range(20)]
    assert not any(answered) and faults == [safety.STAMP_BACKWARDS]
    assert ctl.command(0, q, v) is not None  # ROS time 0 onwards is a timeline


def test_a_fault_drops_a_plan_waiting_to_be_taken(arm, reach):
    ctl, _ = make(arm)
    q, v = rest(arm)
    ctl.command(0, q, v)
    ctl.offer_policy(_mutated(reach, plan_id=lambda i: 21))
    bad = q.copy()
    bad[0] = np.nan
    assert ctl.command(MS, bad, v) is None
    ctl.command(2 * MS, q, v)
    assert ctl.tracker.policy is None and ctl.tracker.mode == "holding"


def test_a_policy_failing_its_time_check_does_not_displace_a_waiting_one(arm, reach):
    ctl, _ = make(arm)
    q, v = rest(arm)
    ctl.command(0, q, v)
    good = _mutated(reach, plan_id=lambda i: 31)
    assert ctl.offer_policy(good) is None
    assert ctl.offer_policy(_mutated(reach, plan_id=lambda i: 32, start_sec=lambda s: 10**6))
    ctl.command(MS, q, v)
    assert ctl.tracker.policy is good
