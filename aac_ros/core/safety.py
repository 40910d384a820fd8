r"""The controller's safety contract, enforced where the command is made.

**Invariant.** Every command :meth:`SafeController.command` returns is finite and within
``±effort_scale × τ_max`` (the URDF effort limits), whatever it is fed; it returns ``None``
(send nothing) when it has no command it can stand behind.

What it trusts, and what it does otherwise (README "Safety"):

* **A joint state** ``(t, θ, θ̇)`` is trusted when every value is finite, each
  ``θ_j ∈ [lower_j − margin, upper_j + margin]`` and ``|θ̇_j| ≤ velocity_factor · v_max_j``, and
  its stamp continues the current timeline: ``0 < t − t_last ≤ max_stamp_gap`` (or
  ``t = t_last``, a re-published state, at most ``max_repeated_stamps`` times in a row: it gets
  the same command again). A stamp that goes back or leaps ahead is not used; when
  ``stamp_confirm_ticks`` states in a row continue from it, the clock has restarted or jumped
  and that is the new timeline. See :class:`StateGate`.
* **A policy** is used when it passes :func:`check_policy` (joint count, ``dt`` equal to the
  controller's, horizon, every gain and feed-forward finite and bounded, every target inside
  the URDF limits) and :func:`check_policy_time` (its start at most ``max_policy_start_delay``
  after the controller's time, the newest trusted stamp; the plan begun at most
  ``max_policy_lateness`` before it, unless it continues the active plan; not already over).
  A plan rejected as begun too long ago is void: its later re-plans are ignored. A rejected
  policy never replaces the active one. A **re-plan** (the plan id of a plan taken before;
  :mod:`aac_ros.core.policy`) is handed to the tracker, which swaps it in at its start; a
  re-plan of a plan that is over, that a fault dropped, or that was refused as not followed
  is not taken and not an error (counted in :attr:`SafeController.ignored_replans`): a fault
  ends the move.

**Fault** — an untrusted state, a clock restart or leap, a non-finite torque, an exception:
the active plan is dropped, the sample gets no command, :attr:`SafeController.fault` holds
the reason code and the ``on_fault`` callback is called (the node reports ERROR on
``/diagnostics`` at once). This is the safe state: the controller sends nothing for untrusted
data, so the robot's own safe action applies (``sim_arm`` in real time: gravity compensation
and damping; in lockstep it waits). It leaves the safe state on the next trusted state, by
**holding that state's posture** with the steady-state regulator; only a new policy moves the
arm again.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from aac_ros.core import tick
from aac_ros.core.policy import HEADER_FIXED, Policy, PolicyTracker, message_values
# reason codes (README "Safety"; on /diagnostics as `fault` / `reason`): the contract's
from aac_ros.topics import (CLOCK_JUMPED, CLOCK_RESTARTED, INTERNAL_ERROR, STAMP_BACKWARDS,
                            STAMP_FROZEN, STAMP_LEAP, STATE_NOT_FINITE, STATE_OUT_OF_RANGE,
                            TORQUE_NOT_FINITE)

_STATE_REASONS = {tick.STATE_NOT_FINITE: (STATE_NOT_FINITE, "non-finite position or velocity"),
                  tick.STATE_POSITION_OUT_OF_RANGE: (STATE_OUT_OF_RANGE,
                                                     "position outside the joint limits"),
                  tick.STATE_VELOCITY_OUT_OF_RANGE: (STATE_OUT_OF_RANGE,
                                                     "velocity above the plausible bound")}


class PolicyRejected(ValueError):
    """A policy that fails validation; ``reason`` is a short code, the text says why;
    ``not_followed``: the plan began too long ago for the arm to have been following it."""

    def __init__(self, reason: str, text: str, not_followed: bool = False) -> None:
        super().__init__(text)
        self.reason = reason
        self.not_followed = not_followed


@dataclass(frozen=True)
class SafetyLimits:
    """Bounds of what the controller trusts (see the module docstring).

    Attributes
    ----------
    lower, upper : (n,) ndarray
        URDF position limits (rad).
    velocity : (n,) ndarray
        URDF velocity limits (rad/s; inf where the URDF gives none).
    effort : (n,) ndarray
        Saturation limits of the commands, ``effort_scale × τ_max`` (N·m).
    dt : float
        The controller's tick (s); a policy's step must equal it.
    position_margin : float
        How far (rad) a measured angle may lie outside the limits (joint stops give).
    velocity_factor : float
        ``|θ̇_j| ≤ velocity_factor · velocity_j``.
    max_stamp_gap : float
        Largest accepted step of the state stamps (s).
    max_repeated_stamps : int
        Re-published states (same stamp) answered in a row before the stamps count as frozen.
    stamp_confirm_ticks : int
        States in a row that make a jumped or restarted clock the new timeline.
    max_policy_horizon : float
        Longest accepted policy (s).
    max_policy_start_delay : float
        Latest accepted policy start after the controller's time (s).
    max_policy_lateness : float
        Earliest accepted policy start before the controller's time (s), when the policy is
        offered (and again when it is taken).
    max_policy_gain, max_policy_feedforward : float
        Bounds of ``|w2|`` and ``|w1|``.
    """

    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    dt: float = 1e-3
    position_margin: float = 0.2
    velocity_factor: float = 100.0
    max_stamp_gap: float = 0.5
    max_repeated_stamps: int = 10
    stamp_confirm_ticks: int = 3
    max_policy_horizon: float = 60.0
    max_policy_start_delay: float = 15.0
    max_policy_lateness: float = 1.0
    max_policy_gain: float = 1e6
    max_policy_feedforward: float = 1e9

    @classmethod
    def for_model(cls, model, effort_scale: float = 1.0, **kw) -> "SafetyLimits":
        """Limits from an :class:`~aac_ros.core.model.ArmModel` (URDF position, velocity and
        effort limits; ``effort_scale`` ∈ (0, 1])."""
        if not (0.0 < effort_scale <= 1.0):
            raise ValueError(f"effort_scale must be in (0, 1], got {effort_scale!r}")
        vel = np.asarray(getattr(model, "velocity_limit", np.full(model.n, np.inf)), float)
        vel = np.where(vel > 0, vel, np.inf)
        return cls(lower=np.asarray(model.position_lower, float),
                   upper=np.asarray(model.position_upper, float), velocity=vel,
                   effort=np.asarray(model.effort_limit, float) * effort_scale, **kw)

    @property
    def max_policy_steps(self) -> int:
        return int(round(self.max_policy_horizon / self.dt))

    @property
    def max_policy_values(self) -> int:
        """The byte cap (÷ 8) of a policy message: the length of the longest acceptable one,
        ``max_policy_steps`` of full rows for this arm (:func:`~aac_ros.core.policy.
        message_values`). A longer message is refused unread."""
        return message_values(len(self.lower), self.max_policy_steps)


#: Bytes a policy message may carry beyond its values (CDR header and ``layout``).
POLICY_LAYOUT_BYTES = 4096


def check_policy_size(values: int, limits: SafetyLimits, message_bytes: int = 0) -> None:
    """The byte cap: a message longer than the longest acceptable policy
    (:attr:`SafetyLimits.max_policy_values` float64 values; ``message_bytes``, if given, the
    whole message, at most :data:`POLICY_LAYOUT_BYTES` more) raises :class:`PolicyRejected`
    ``size``."""
    cap = limits.max_policy_values
    if values > cap or message_bytes > 8 * cap + POLICY_LAYOUT_BYTES:
        size = max(8 * values, message_bytes)
        raise PolicyRejected("size", f"{size} bytes, more than the {8 * cap} of the "
                             f"longest acceptable policy (max_policy_horizon "
                             f"{limits.max_policy_horizon:g} s, {len(limits.lower)} joints)")


def check_policy_header(data: np.ndarray, limits: SafetyLimits) -> None:
    """Checks on the flat message before its body is read: the byte cap, the joint count and
    the horizon the header claims. (A body is expanded into ``(T, n, 3n)`` gains: a small
    per-joint message that claims 1000 joints would otherwise need gigabytes.)

    Raises
    ------
    PolicyRejected
        ``size``, ``joint_count`` or ``horizon``.
    """
    check_policy_size(data.size, limits)
    if data.size < HEADER_FIXED:
        return  # too short: the parser says so
    n, steps = data[5], data[6]
    if n != len(limits.lower):
        raise PolicyRejected("joint_count", f"policy has {n:g} joints, the arm has "
                             f"{len(limits.lower)}")
    if not steps <= limits.max_policy_steps:
        raise PolicyRejected("horizon", f"policy has {steps:g} steps, more than "
                             f"max_policy_horizon {limits.max_policy_horizon:g} s allows")


def check_policy(policy: Policy, limits: SafetyLimits) -> None:
    """Structural validation of a parsed policy (no clock needed).

    Raises
    ------
    PolicyRejected
        Wrong joint count or step, too long, a gain or feed-forward not finite or above its
        bound, a target outside the URDF limits.
    """
    n = limits.lower.shape[0]
    if policy.n != n:
        raise PolicyRejected("joint_count", f"policy has {policy.n} joints, the arm has {n}")
    if policy.is_cancel:
        return
    if not abs(policy.dt - limits.dt) <= 1e-9 * limits.dt:
        raise PolicyRejected("dt", f"policy step {policy.dt!r} s differs from the controller's "
                             f"dt {limits.dt:g} s")
    if policy.steps > limits.max_policy_steps:
        raise PolicyRejected("horizon", f"policy lasts {policy.duration:g} s, more than "
                             f"max_policy_horizon {limits.max_policy_horizon:g} s")
    for name, arr, bound in (("gain", policy.w2, limits.max_policy_gain),
                             ("feed-forward", policy.w1, limits.max_policy_feedforward)):
        peak = float(np.max(np.abs(arr))) if arr.size else 0.0
        if not peak <= bound:  # also catches NaN
            raise PolicyRejected("bounds", f"policy {name} {peak:.3g} exceeds the bound {bound:g}")
    if not (np.all(np.isfinite(policy.gate)) and np.all((policy.gate >= 0) & (policy.gate <= 1))):
        raise PolicyRejected("bounds", "policy gate outside [0, 1]")
    tol = 1e-9
    for name, xi in (("target", policy.xi), ("final target", policy.final_target[None, :])):
        bad = np.flatnonzero(np.any((xi < limits.lower - tol) | (xi > limits.upper + tol)
                                    | ~np.isfinite(xi), axis=0))
        if bad.size:
            j = int(bad[0])
            raise PolicyRejected("target_out_of_limits", f"policy {name} of joint {j} outside "
                                 f"its limits [{limits.lower[j]:g}, {limits.upper[j]:g}] rad")


def check_policy_time(policy: Policy, now_ns: int, limits: SafetyLimits,
                      continues: bool = False) -> None:
    """Temporal validation against the controller's time ``now_ns`` (newest trusted stamp).

    The lateness is that of the plan's origin (:attr:`Policy.origin_ns`: for a re-plan, when
    the move began), unless ``continues`` (a re-plan of the plan the controller has been
    following): then that of the policy's own start.

    Raises
    ------
    PolicyRejected
        Start more than ``max_policy_start_delay`` ahead, begun more than
        ``max_policy_lateness`` ago (the arm has not been following it: a restarted
        controller, a plan delivered late), or the plan already over.
    """
    if policy.is_cancel:
        return
    ahead_ns = policy.start_ns - now_ns  # integers: no overflow whatever the header says
    if ahead_ns > int(limits.max_policy_start_delay * 1e9):
        raise PolicyRejected("start_time", f"policy starts {ahead_ns / 1e9:.6g} s after the "
                             "controller's time (max_policy_start_delay "
                             f"{limits.max_policy_start_delay:g} s): another clock or a "
                             "restarted one?")
    begun_ns = policy.start_ns if continues else policy.origin_ns
    if now_ns - begun_ns > int(limits.max_policy_lateness * 1e9):
        what = "started" if begun_ns == policy.start_ns else "re-plans a move that began"
        raise PolicyRejected("start_time", f"policy {what} {(now_ns - begun_ns) / 1e9:.6g} s "
                             "before the controller's time (max_policy_lateness "
                             f"{limits.max_policy_lateness:g} s): the arm has not been "
                             "following it", not_followed=not continues)
    end_ns = policy.start_ns + int(round(policy.steps * policy.dt * 1e9))
    if end_ns <= now_ns:
        raise PolicyRejected("start_time", f"policy ended {(now_ns - end_ns) / 1e9:.6g} s "
                             "before the controller's time")


class StateGate:
    """Decides per joint state whether it can be trusted (see the module docstring).

    :meth:`check` returns one of :data:`ACCEPT` (use it), :data:`REPEAT` (the same stamp as
    the last accepted state: answer as before), :data:`REJECT` (do not use; :attr:`reason`,
    :attr:`detail` say why) or :data:`NEW_TIMELINE` (accepted, but the clock restarted or
    jumped: :attr:`reason` says which; plans of the old timeline are void).
    """

    ACCEPT, REPEAT, REJECT, NEW_TIMELINE = range(4)

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self._q_lo = limits.lower - limits.position_margin
        self._q_hi = limits.upper + limits.position_margin
        self._v_max = limits.velocity * limits.velocity_factor
        self._gap_ns = int(round(limits.max_stamp_gap * 1e9))
        self.last_ns = -1          # stamp of the newest accepted state (ns)
        self.repeats = 0
        self._candidate_ns = -1    # a jumped timeline waiting for confirmation
        self._candidate_count = 0
        self.reason = ""
        self.detail = ""

    def reset(self) -> None:
        """Forget the timeline (the next state is accepted as the first)."""
        self.last_ns, self.repeats, self._candidate_ns, self._candidate_count = -1, 0, -1, 0

    def _describe(self, code: int, q: np.ndarray, v: np.ndarray) -> tuple[str, str]:
        """Reason code and text of a state :func:`~aac_ros.core.tick.state_check` refused."""
        reason, text = _STATE_REASONS[code]
        if code == tick.STATE_NOT_FINITE:
            j = int(np.flatnonzero(~(np.isfinite(q) & np.isfinite(v)))[0])
            return reason, f"{text} (joint {j}: θ = {q[j]!r}, θ̇ = {v[j]!r})"
        if code == tick.STATE_POSITION_OUT_OF_RANGE:
            j = int(np.flatnonzero((q < self._q_lo) | (q > self._q_hi))[0])
            return reason, (f"{text} (joint {j}: θ = {q[j]:.6g} rad, trusted "
                            f"[{self._q_lo[j]:.6g}, {self._q_hi[j]:.6g}])")
        j = int(np.flatnonzero(np.abs(v) > self._v_max)[0])
        return reason, f"{text} (joint {j}: |θ̇| = {abs(v[j]):.6g} > {self._v_max[j]:.6g} rad/s)"

    def check(self, t_ns: int, q: np.ndarray, v: np.ndarray) -> int:
        code = tick.state_check(q, v, self._q_lo, self._q_hi, self._v_max)
        if code != tick.STATE_OK:
            self.reason, self.detail = self._describe(code, q, v)
            return self.REJECT
        if t_ns < 0:  # ROS time starts at 0: a negative stamp is no time at all
            self.reason, self.detail = STAMP_BACKWARDS, f"negative stamp {t_ns / 1e9:.6g} s"
            return self.REJECT
        last = self.last_ns
        if last < 0:  # no timeline yet (stamps are >= 0 from here on)
            self.last_ns = t_ns
            return self.ACCEPT
        d = t_ns - last
        if d == 0:
            self.repeats += 1
            if self.repeats > self.limits.max_repeated_stamps:
                self.reason = STAMP_FROZEN
                self.detail = f"the same stamp {self.repeats} times in a row"
                return self.REJECT
            return self.REPEAT
        if 0 < d <= self._gap_ns:
            self.last_ns, self.repeats, self._candidate_ns = t_ns, 0, -1
            return self.ACCEPT
        # back in time or a leap: a new timeline only once it is confirmed
        c = t_ns - self._candidate_ns
        if self._candidate_ns >= 0 and 0 <= c <= self._gap_ns:
            self._candidate_count += 1
        else:
            self._candidate_count = 1
        self._candidate_ns = t_ns
        if self._candidate_count >= self.limits.stamp_confirm_ticks:
            self.reason = CLOCK_RESTARTED if d < 0 else CLOCK_JUMPED
            self.detail = f"stamps continue {d * 1e-9:+.6g} s from the last trusted one"
            self.last_ns, self.repeats, self._candidate_ns = t_ns, 0, -1
            return self.NEW_TIMELINE
        self.reason = STAMP_BACKWARDS if d < 0 else STAMP_LEAP
        self.detail = f"stamp {d * 1e-9:+.6g} s from the last trusted one"
        return self.REJECT


FaultCallback = Callable[[str, str], None]


class SafeController:
    """:class:`PolicyTracker` + :class:`~aac_ros.core.model.TorqueMap` behind the state gate
    and the policy checks; the command invariant (see the module docstring).

    Parameters
    ----------
    tracker : PolicyTracker
    torque : TorqueMap
        Its effort limits must be ``limits.effort``.
    limits : SafetyLimits
    on_fault : callable(reason, text), optional
        Called when a fault begins (not per sample while it lasts).
    """

    SEEN_POLICIES = 64  # (plan id, start) pairs remembered: a re-delivered plan is not re-run

    def __init__(self, tracker: PolicyTracker, torque, limits: SafetyLimits,
                 on_fault: Optional[FaultCallback] = None) -> None:
        self.tracker = tracker
        self.torque = torque
        self.limits = limits
        self.gate = StateGate(limits)
        self.on_fault = on_fault
        n = tracker.n
        self._out = np.zeros(n)
        self._have_command = False
        self.fault = ""            # reason code while in the safe state, else ""
        self.fault_text = ""
        self.last_fault = ""       # reason and text of the latest fault (kept after recovery)
        self.last_fault_stamp_ns = -1  # the newest trusted stamp when it began
        self.faults = 0
        self.rejected_states = 0
        self.repeated_states = 0
        self.policies = 0
        self.rejected_policies = 0
        self.last_policy_error = ""
        self._pending: Optional[Policy] = None
        self._seen: OrderedDict[tuple[int, int], None] = OrderedDict()
        self._lineage = -1   # plan id of the newest plan taken (its re-plans keep the id)
        self._void: OrderedDict[int, None] = OrderedDict()  # plan ids a fault dropped
        self.replans = 0          # re-plans taken (swapped in at their start by the tracker)
        self.ignored_replans = 0  # re-plans of a plan over, dropped by a fault, not followed

    # ---- policies ---------------------------------------------------------------------------
    def parse_policy(self, data) -> Policy:
        """Parse a flat policy message and check its structure (:func:`check_policy`).

        Touches no state of this object: may run in another thread (a large policy is then
        parsed without stalling the control loop). Raises :class:`PolicyRejected`.
        """
        data = np.asarray(data, dtype=float)
        check_policy_header(data, self.limits)
        try:
            policy = Policy.from_array(data)
        except ValueError as exc:
            raise PolicyRejected("malformed", str(exc)) from None
        check_policy(policy, self.limits)
        return policy

    def offer_policy(self, policy: Policy | PolicyRejected) -> Optional[str]:
        """Queue a checked policy (its time is checked at the next trusted state).

        ``policy`` is what :meth:`parse_policy` returned or raised. Returns None if queued
        (or a re-delivery of a plan already handled), else the rejection text; a rejected
        policy leaves the active plan untouched.
        """
        if isinstance(policy, PolicyRejected):
            return self._reject_policy(policy)
        key = (policy.plan_id, policy.start_ns)
        if key in self._seen and not policy.is_cancel:
            return None  # the same plan delivered again (transient local): already handled
        if self._ignored_replan(policy):
            return None
        if self.gate.last_ns >= 0:  # a timeline: check the time now, so that a policy
            try:                     # that fails it never displaces a good one waiting
                check_policy_time(policy, self.gate.last_ns, self.limits,
                                  continues=policy.plan_id == self._lineage)
            except PolicyRejected as exc:
                return self._reject_late(policy, exc)
            except Exception as exc:  # noqa: BLE001 - a policy that breaks the check
                return self._reject_policy(PolicyRejected("malformed",
                                                          f"{type(exc).__name__}: {exc}"))
        self._seen[key] = None
        while len(self._seen) > self.SEEN_POLICIES:
            self._seen.popitem(last=False)
        self._pending = policy
        return None

    def set_effort_limit(self, effort_limit: np.ndarray) -> None:
        """New saturation limits (N·m, > 0) from the next command on; a command kept for
        re-published states is clipped to them at once."""
        self.torque.set_effort_limit(effort_limit)
        tick.clip_count(self._out.copy(), self.torque._lo, self.torque._hi, self._out)

    def _reject_policy(self, exc: PolicyRejected) -> str:
        self.rejected_policies += 1
        self.last_policy_error = f"{exc.reason}: {exc}"
        return self.last_policy_error

    def _reject_late(self, policy: Policy, exc: PolicyRejected) -> str:
        """Reject a policy that failed its time check. One begun too long ago is a move the arm
        has not been following: its plan id becomes void, so that its later re-plans are
        ignored (not one rejection per re-plan)."""
        if exc.not_followed:
            self._void[policy.plan_id] = None
            while len(self._void) > self.SEEN_POLICIES:
                self._void.popitem(last=False)
        return self._reject_policy(exc)

    def _ignored_replan(self, policy: Policy) -> bool:
        """Whether ``policy`` is a re-plan not to take: of a plan a fault dropped, or over."""
        if policy.is_cancel:
            return False
        pid = policy.plan_id
        over = (pid == self._lineage and self.gate.last_ns >= 0 and policy.start_ns
                + int(round(policy.steps * policy.dt * 1e9)) <= self.gate.last_ns)
        if pid in self._void or over:
            self.ignored_replans += 1
            return True
        return False

    def _activate_pending(self) -> Optional[str]:
        policy, self._pending = self._pending, None
        if self._ignored_replan(policy):
            return None
        try:
            check_policy_time(policy, self.gate.last_ns, self.limits,
                              continues=policy.plan_id == self._lineage)
        except PolicyRejected as exc:
            return self._reject_late(policy, exc)
        except Exception as exc:  # noqa: BLE001 - a policy that breaks the check is rejected
            return self._reject_policy(PolicyRejected("malformed", f"{type(exc).__name__}: {exc}"))
        self.activated_replan = self.tracker.set_policy(policy)
        self.replans += self.activated_replan
        self._lineage = policy.plan_id if not policy.is_cancel else -1
        self.policies += 1
        self.activated = policy
        return None

    # ---- the tick ---------------------------------------------------------------------------
    def command(self, t_ns: int, q: np.ndarray, v: np.ndarray) -> Optional[np.ndarray]:
        """The torque (N·m, URDF joint order) for the state ``(t_ns, q, v)``, or ``None``.

        Returns a view of an internal buffer, valid until the next call. A policy whose time
        check fails is reported through :attr:`policy_error` (set, not raised).
        """
        gate = self.gate
        verdict = gate.check(t_ns, q, v)
        if verdict == StateGate.REPEAT:
            self.repeated_states += 1
            return self._out if self._have_command and not self.fault else None  # (clipped)
        if verdict == StateGate.REJECT:
            self.rejected_states += 1
            self._enter_fault(gate.reason, gate.detail)
            return None
        if verdict == StateGate.NEW_TIMELINE:
            self._enter_fault(gate.reason, gate.detail)
            self._pending = None
        if self.fault:  # trusted data again: leave the safe state by holding this posture
            self.fault = self.fault_text = ""
        self.policy_error = self.activated = None
        self.activated_replan = False
        if self._pending is not None:
            self.policy_error = self._activate_pending()
        try:
            tau = self.torque(q, v, self.tracker.acceleration(t_ns, q, v))
            if self.torque.nonfinite_last:
                self._enter_fault(TORQUE_NOT_FINITE, "the policy gave a non-finite torque")
                self.fault = self.fault_text = ""  # the state is good: hold it at once
                tau = self.torque(q, v, self.tracker.acceleration(t_ns, q, v))
                if self.torque.nonfinite_last:
                    raise FloatingPointError("non-finite holding torque")
        except Exception as exc:  # noqa: BLE001 - whatever goes wrong, nothing is sent
            self._enter_fault(INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
            self._have_command = False
            return None
        np.copyto(self._out, tau)
        self._have_command = True
        return self._out

    #: set by :meth:`command`: the rejection text of a policy whose time check failed, or the
    #: policy that became active, during this call (else None)
    policy_error: Optional[str] = None
    activated: Optional[Policy] = None
    activated_replan: bool = False  #: ... and it was a re-plan of the active plan

    def fail(self, reason: str, text: str) -> None:
        """Enter the safe state from outside (e.g. the node's callback failed): see
        :meth:`_enter_fault`."""
        self._enter_fault(reason, text)

    def _enter_fault(self, reason: str, text: str) -> None:
        """Drop the plan (and one waiting to start); report once per fault (not per sample).

        Their plan ids become void: later re-plans of them are not taken (a fault ends the move).
        """
        for p in (self.tracker.policy, self._pending):
            if p is not None and not p.is_cancel:
                self._void[p.plan_id] = None
        while len(self._void) > self.SEEN_POLICIES:
            self._void.popitem(last=False)
        self.tracker.drop_plan()
        self._pending = None
        self._have_command = False
        if self.fault == reason:
            return
        self.fault, self.fault_text = reason, text
        self.last_fault = f"{reason}: {text}"
        self.last_fault_stamp_ns = self.gate.last_ns
        self.faults += 1
        if self.on_fault is not None:
            self.on_fault(reason, text)

    @property
    def mode(self) -> str:
        """``fault`` while in the safe state, else the tracker's mode (idle/holding/tracking)."""
        return "fault" if self.fault else self.tracker.mode
