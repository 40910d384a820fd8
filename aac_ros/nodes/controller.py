"""``controller`` — evaluates the active AAC policy on every joint state and sends torques.

Per joint state (``/joint_states``, stamped t):

0. **Trust** (:class:`aac_ros.core.safety.SafeController`, README "Safety"): the state must be
   finite, inside the joint limits (± ``state_position_margin``) and below
   ``state_velocity_factor`` × the URDF velocity limits, and its stamp must continue the
   timeline (``0 < t − t_last ≤ max_stamp_gap``; the same stamp again — a re-published state —
   at most ``max_repeated_stamps`` times in a row, answered with the same command). Otherwise:
   **fault** — the plan is dropped, no command is sent for the sample, ``/diagnostics`` gets
   an ERROR with the reason at once; the next trusted state ends the fault and is held.
   A clock that restarts or jumps is accepted as the new timeline after
   ``stamp_confirm_ticks`` states (a fault: plans dropped, the posture held).
1. ``u = w1_k + w2_k x`` with ``k = round((t − start)/dt)`` and ``x = [θ, θ̄, θ̇]``
   (:class:`aac_ros.core.policy.PolicyTracker`; θ̄ is advanced exactly as the planner's ZOH
   model). A plan whose start has passed is entered at step k. Before a plan starts, after it
   ends, and with no plan at all the tracker *holds*: ``u_j = −K·[θ_j − ξ_j, θ̄_j, θ̇_j]`` with
   the steady-state regulator (:func:`aac_ros.core.hold.hold_gains`); ξ is the posture
   when the new plan arrived (until it starts), the plan's final target (after it), or the
   first posture received (no plan ever, or after a fault).
2. ``τ = clip(rnea(θ, θ̇, u), ±effort_scale·τ_max)`` — feedback linearisation, the paper's
   ``τ = M u − N`` (with ``torque_at_midstep``, default on, evaluated at the mid-step state of
   the ZOH model ``(θ + h/2 θ̇ + h²/8 u, θ̇ + h/2 u)``), saturated at the URDF effort limits
   (:class:`aac_ros.core.model.TorqueMap`; saturated (tick, joint) pairs are counted and
   reported on ``/diagnostics``). A non-finite torque is never sent (fault
   ``torque_not_finite``, the posture is held).
3. Publish ``/effort_controller/commands`` (Float64MultiArray, joint order = ``joints``; its
   CDR bytes written in place and published raw, :class:`aac_ros.cdr.Float64ArrayEncoder`) with
   ``layout.data_offset`` = :func:`~aac_ros.nodes.common.stamp_key` of the state's stamp (the
   lockstep handshake of ``sim_arm``; ros2_control ignores it).

Policies (``/aac/policy``, transient local, raw CDR) longer than the byte cap
(:func:`aac_ros.core.safety.check_policy_size`) are refused in the callback; the others are
parsed and checked in a worker thread, one waiting at most (a newer one replaces it: a long
plan does not stall the 1 kHz loop; :func:`~aac_ros.core.safety.check_policy_header` first,
then :func:`aac_ros.core.safety.check_policy`: joint count,
``dt``, ``max_policy_horizon``, gains ≤ ``max_policy_gain``, feed-forward ≤
``max_policy_feedforward``, targets inside the limits), and their start is checked against the
newest trusted stamp (≤ ``max_policy_start_delay`` ahead; the move begun ≤ ``max_policy_lateness``
ago, re-plans by their origin unless they continue the followed plan). A
rejected policy is reported (ERROR) and never replaces the active one. A cancel (T = 0)
drops the plan.

Watchdog (steady clock): no joint state for ``state_timeout`` → ``/diagnostics``
``fault: no joint states``. Per tick the compute time (callback entry to the command ready)
and the callback time (to after the publish) are kept in ring buffers; medians and p99 go to
``/diagnostics`` (``compute_*_us``, ``callback_*_us``). No callback exception ends the node:
one in the state callback is a fault (``internal_error``), one elsewhere is logged.

Re-plans (planner ``replan_rate``; :mod:`aac_ros.core.policy`): a policy with the active
plan's id and a later start is swapped in at its start, θ̄ carried (not logged, unlike a new
plan). At each swap the torque the replaced plan would have sent for the same state is
computed too (a second :class:`~aac_ros.core.model.TorqueMap`); diagnostics:
``replans_taken`` (swaps), ``replans_received``, ``replans_ignored`` (of a plan that is over,
that a fault dropped, or refused as not followed), ``replans_within_10ms`` (swaps at most
10 ms of ROS time after the state the re-plan was anchored at), ``replan_delay_median_ms`` /
``_p99_ms`` (that delay), ``replan_accel_jump_max`` (rad/s²) and
``replan_torque_jump_max_nm`` (the largest ``max_j |τ_j − τ_replaced_j|`` at a swap; 0 for
the planner's re-plans, which are the plan's own rows).

With ``wait_for_plan`` the controller sends nothing until its first plan is taken (states
before it are counted as ``waiting_states``), as a ros2_control forward controller sends nothing
before its first command.

Parameters that can change at run time: ``effort_scale``, ``state_timeout``. All others are
read at start-up (``ros2 param set`` refuses them with the reason).
"""
from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from aac_ros import topics
from aac_ros.cdr import Float64ArrayEncoder, JointStateDecoder, float64_array_values
from aac_ros.errors import UserError
from aac_ros.nodes.common import (ClockCheck, Diagnostics, ERROR, JointStateView, LATCHED_QOS, OK,
                                  OnDemandSimTime, STATE_PUB_QOS, STATE_QOS, WARN, declare_model,
                                  stamp_key_ns, stamp_to_ns, steady_clock)
from aac_ros.nodes.params import (between, declare, declare_cpu_affinity, declare_realtime_priority,
                                  non_negative, positive, topic_name)
from aac_ros.nodes.runtime import quiet_on_shutdown, run_node

RING = 4096  # compute-time samples kept for the statistics
FAULT_REPORT_PERIOD_NS = 200_000_000  # at most this often an immediate fault report (steady)
#: After a rejected policy the periodic status stays ERROR "bad policy: ..." this long (steady
#: clock; a subscriber that missed the immediate report still sees it), unless one is taken.
REJECTION_REPORT_NS = 3_000_000_000


def unit_fraction(v: float) -> str | None:
    """Check: in (0, 1]."""
    return None if 0.0 < v <= 1.0 else "must be in (0, 1]"


def at_least_one(v: int) -> str | None:
    """Check: ≥ 1."""
    return None if v >= 1 else "must be >= 1"


class Controller(Node):
    """The AAC controller node (see the module docstring)."""

    NODE_NAME = "controller"
    PREFER_EVENTS_EXECUTOR = True  # see aac_ros.nodes.runtime.make_executor

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        joints = declare(self, "joints", [], "joint order of the commands ([] = URDF order)",
                         kind=list, item=str)
        dt = declare(self, "dt", 1e-3, "nominal tick, s (integral-state updates; a policy's "
                     "step must equal it)", check=positive)
        self.state_timeout = declare(self, "state_timeout", 0.5, "watchdog: fault when no joint "
                                     "state arrived for this long (wall), s, in [0.01, 3600]",
                                     check=between(0.01, 3600.0, "s"),
                                     on_change=self._set_state_timeout)
        hp = declare(self, "hold_p_angle", 2.0e5, "holding regulator: angle weight",
                     check=positive)
        hi = declare(self, "hold_p_integral", 1.0e6, "holding regulator: integral weight",
                     check=non_negative)
        hv = declare(self, "hold_p_velocity", 500.0, "holding regulator: velocity weight",
                     check=non_negative)
        hq = declare(self, "hold_q", 1.0, "holding regulator: acceleration weight",
                     check=positive)
        hlim = declare(self, "hold_integral_limit", 0.01, "anti-windup clamp of the hold "
                       "integral, rad s", check=positive)
        midstep = declare(self, "torque_at_midstep", True, "evaluate rnea at the mid-step state "
                          "of the ZOH model (q + dt/2 v + dt^2/8 u, v + dt/2 u) instead of the "
                          "measured one: the held torque then gives the mean acceleration u "
                          "to O(dt^2)")
        self.wait_for_plan = declare(self, "wait_for_plan", False, "send no command until the "
                                     "first plan has been taken (the sim or robot applies its "
                                     "own idle action meanwhile); lockstep studies use it so "
                                     "the plan starts at t = 0 whatever arrives first")
        effort_scale = declare(self, "effort_scale", 1.0, "fraction (0, 1] of the URDF effort "
                               "limits the commands are saturated at", check=unit_fraction,
                               on_change=self._set_effort_scale)
        safety = dict(
            position_margin=declare(self, "state_position_margin", 0.2, "a joint state further "
                                    "than this outside the URDF position limits is not "
                                    "trusted, rad", check=non_negative),
            velocity_factor=declare(self, "state_velocity_factor", 100.0, "a joint state faster "
                                    "than this times the URDF velocity limit is not trusted",
                                    check=positive),
            max_stamp_gap=declare(self, "max_stamp_gap", 0.5, "largest trusted step between "
                                  "joint-state stamps, s, in [0.001, 3600]",
                                  check=between(1e-3, 3600.0, "s")),
            max_repeated_stamps=declare(self, "max_repeated_stamps", 10, "re-published states "
                                        "(same stamp) answered in a row before the stamps "
                                        "count as frozen", check=non_negative),
            stamp_confirm_ticks=declare(self, "stamp_confirm_ticks", 3, "states in a row that "
                                        "make a restarted or jumped clock the new timeline",
                                        check=at_least_one),
            max_policy_horizon=declare(self, "max_policy_horizon", 60.0, "longest accepted "
                                       "policy, s, in [0.001, 3600] (the byte cap follows "
                                       "from it)", check=between(1e-3, 3600.0, "s")),
            max_policy_start_delay=declare(self, "max_policy_start_delay", 15.0, "latest "
                                           "accepted policy start after the newest state "
                                           "stamp, s, in [0, 3600]",
                                           check=between(0.0, 3600.0, "s")),
            max_policy_lateness=declare(self, "max_policy_lateness", 1.0, "longest a plan "
                                        "may have run before the newest state stamp (its "
                                        "origin, for a re-plan), s, in [0, 3600]: the arm has "
                                        "not been following a move that began longer ago (a "
                                        "restarted controller); a re-plan of the plan being "
                                        "followed is checked by its own start",
                                        check=between(0.0, 3600.0, "s")),
            max_policy_gain=declare(self, "max_policy_gain", 1e6, "bound of a policy's "
                                    "feedback gains |w2|", check=positive),
            max_policy_feedforward=declare(self, "max_policy_feedforward", 1e9, "bound of a "
                                           "policy's feed-forward |w1|, rad/s^2",
                                           check=positive),
        )
        state_topic = declare(self, "joint_states_topic", topics.JOINT_STATES, "subscribed state",
                              check=topic_name)
        cmd_topic = declare(self, "command_topic", topics.COMMANDS,
                            "published torques", check=topic_name)
        policy_topic = declare(self, "policy_topic", topics.POLICY, "subscribed AAC policy "
                               "(transient local)", check=topic_name)
        diag_rate = declare(self, "diagnostics_rate", 1.0, "diagnostics rate, Hz, in "
                            "[0.01, 1000]", check=between(0.01, 1000.0, "Hz"))
        self.realtime_priority = declare_realtime_priority(self)
        self.cpu_affinity = declare_cpu_affinity(self)

        from aac_ros.core import tick
        from aac_ros.core.model import TorqueMap
        from aac_ros.core.policy import PolicyTracker
        from aac_ros.core.aac_problem import ReachWeights
        from aac_ros.core.hold import hold_gains
        from aac_ros.core.safety import SafeController, SafetyLimits

        t_warm = time.perf_counter()
        tick.warm_up()  # compile / load the per-tick kernels now, not on the first state
        t_warm = time.perf_counter() - t_warm

        self.model, source = declare_model(self)
        self.get_logger().info(f"model: {source} ({self.model.n} joints)")
        names = list(self.model.joint_names)
        if joints:
            bad = [j for j in joints if j not in names]
            if bad or len(joints) != len(names) or len(set(joints)) != len(joints):
                raise UserError(f"{self.NODE_NAME}: parameter 'joints' must list each URDF joint "
                                f"once ({', '.join(names)}), got {joints}")
            # Commands in `joints` order; the model works in URDF order.
            self._cmd_order = np.array([names.index(j) for j in joints])
        else:
            joints = names
            self._cmd_order = np.arange(len(names))
        self.joints = joints
        n = self.n = self.model.n
        try:
            weights = ReachWeights(p_angle=hp, p_integral=hi, p_velocity=hv, q=hq)
            K = hold_gains(dt, weights)
        except ValueError as exc:
            raise UserError(f"{self.NODE_NAME}: holding regulator: {exc}") from None
        limits = SafetyLimits.for_model(self.model, effort_scale, dt=dt, **safety)
        self.tracker = PolicyTracker(n, K, dt=dt, hold_integral_limit=hlim)
        self.torque = TorqueMap(self.model, limits.effort, midstep_dt=dt if midstep else 0.0)
        self.safe = SafeController(self.tracker, self.torque, limits, on_fault=self._on_fault)
        self._rejected_at_ns: int | None = None   # steady time of the last rejected policy
        self._policies_at_rejection = 0           # policies taken by then
        # re-plan swaps: the replaced plan's torque at the same state, delays (ROS time)
        self._jump_torque = TorqueMap(self.model, limits.effort, midstep_dt=dt if midstep else 0.0)
        self._swap_delay_ns = np.zeros(RING, dtype=np.int64)
        self._swaps_seen = 0
        self.replans_within_10ms = 0
        self.replan_torque_jump_max = 0.0

        # Preallocated per-tick state.
        # /joint_states are read from their CDR bytes (aac_ros.cdr), in URDF order; the
        # regular deserialiser + JointStateView is the fallback for anything else
        self._decoder = JointStateDecoder(self.model.joint_names)
        self._state = JointStateView(self.model.joint_names)
        self._q, self._v = self._decoder.q, self._decoder.v
        # the command is written into its CDR bytes and published raw (aac_ros.cdr)
        cmd = Float64MultiArray()
        cmd.layout.dim = [MultiArrayDimension(label="joint", size=n, stride=n)]
        cmd.data = [0.0] * n
        self._cmd = Float64ArrayEncoder(cmd)
        self._compute_ns = np.zeros(RING, dtype=np.int64)   # state in -> command ready
        self._callback_ns = np.zeros(RING, dtype=np.int64)  # ... -> published
        self.ticks = 0
        self.unanswered = 0   # states that got no command (faults)
        self.waiting_states = 0  # states not answered before the first plan (wait_for_plan)
        self.plan_id = -1
        self.fault = False    # watchdog: no joint states
        self._ticks_at_check = 0
        self._silent_checks = 0
        self._last_report_ns = 0
        # policies are parsed and checked in a worker thread; the result is handed over here.
        # The worker holds the GIL while numpy copies; with the default 5 ms switch interval a
        # tick could wait that long for it (4 ms measured with a 5 s plan; 0.2 ms at 0.1 ms)
        sys.setswitchinterval(1e-4)
        # One message waits for the parser at most: a newer one replaces it (counted), so a
        # flood of policies neither queues up memory nor delays the newest.
        self._parser = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy_parser")
        self._parsed_lock = threading.Lock()
        self._parsed: list = []
        self._waiting_policy = None     # the message data the parser will take next
        self.superseded_policies = 0    # replaced while waiting for the parser, never parsed
        self._last_parsed = None  # (flat array, policy) of the last good one (parser thread)

        self._cmd_pub = self.create_publisher(Float64MultiArray, cmd_topic, STATE_PUB_QOS)
        self.create_subscription(Float64MultiArray, policy_topic, self._on_policy, LATCHED_QOS,
                                 raw=True)
        self.create_subscription(JointState, state_topic, self._on_state, STATE_QOS, raw=True)
        self.diag = Diagnostics(self, topics.DIAG_CONTROLLER)
        # the clock only stamps diagnostics: no callback per /clock message (sim time)
        self._sim_time = OnDemandSimTime(self)
        self._clock_check = ClockCheck(self, self.diag)  # /clock vs use_sim_time: warn once
        steady = steady_clock()
        self._check_period = self.state_timeout / 4.0
        self._watchdog_timer = self.create_timer(self._check_period,
                                                 quiet_on_shutdown(self, self._watchdog),
                                                 clock=steady)
        self.create_timer(1.0 / diag_rate, quiet_on_shutdown(self, self._publish_diagnostics),
                          clock=steady)
        self.create_timer(0.05, self._take_parsed, clock=steady)  # also when no states flow
        self.get_logger().info(f"controlling {n} joints ({', '.join(joints)}); hold gains "
                               f"K = [{K[0]:.4g}, {K[1]:.4g}, {K[2]:.4g}]; kernels ready in "
                               f"{t_warm:.2f} s")

    # ---- runtime parameters -------------------------------------------------------------------
    def _set_effort_scale(self, scale: float) -> None:
        self.safe.set_effort_limit(np.asarray(self.model.effort_limit, float) * scale)
        self._jump_torque.set_effort_limit(np.asarray(self.model.effort_limit, float) * scale)

    def _set_state_timeout(self, timeout: float) -> None:
        timer = self.create_timer(timeout / 4.0, quiet_on_shutdown(self, self._watchdog),
                                  clock=steady_clock())
        old, self._watchdog_timer = self._watchdog_timer, timer  # the new one first: if it
        self.destroy_timer(old)                                    # failed, the old one stays
        self.state_timeout, self._check_period = timeout, timeout / 4.0
        self._silent_checks = 0

    # ---- callbacks --------------------------------------------------------------------------
    def _on_policy(self, raw: bytes) -> None:
        """Raw CDR: the values are a view of the bytes rclpy took (rclpy's deserialiser, a
        second copy of a plan, only for a message this reader does not know)."""
        from aac_ros.core.safety import PolicyRejected, check_policy_size

        try:  # the byte cap: refused before its layout is read (no copy, no parse)
            check_policy_size(0, self.safe.limits, len(raw))
            values = float64_array_values(raw)
            check_policy_size(0 if values is None else values.size, self.safe.limits)
        except Exception as exc:  # noqa: BLE001 - a PolicyRejected, or malformed bytes
            rejected = (PolicyRejected(exc.reason, str(exc)) if isinstance(exc, PolicyRejected)
                        else PolicyRejected("malformed", f"{type(exc).__name__}: {exc}"))
            with self._parsed_lock:  # reported at once (before older ones still parsing)
                self._parsed.append(rejected)
            return
        with self._parsed_lock:
            queued = self._waiting_policy is not None
            self._waiting_policy = raw if values is None else values
            self.superseded_policies += queued
        if not queued:
            future = self._parser.submit(self._parse_waiting)
            future.add_done_callback(self._parsed_done)

    def _parse_waiting(self):
        with self._parsed_lock:
            data, self._waiting_policy = self._waiting_policy, None
        return self._parse(data)

    def _parse(self, data):
        """Worker thread: parse and check the structure; returns the policy or the rejection.

        A re-plan that is bitwise the tail of the last policy parsed here
        (:func:`aac_ros.core.policy.tail_of`) is that policy's tail, already checked: no parse
        (3 ms for the first re-plans of a 1.3 s 7-DOF plan, 0.1 ms this way).
        """
        from aac_ros.core.policy import tail_of
        from aac_ros.core.safety import PolicyRejected

        try:
            arr = (np.asarray(deserialize_message(data, Float64MultiArray).data, np.float64)
                   if isinstance(data, bytes) else data)
            last = self._last_parsed
            policy = tail_of(arr, *last) if last is not None else None
            if policy is None:
                policy = self.safe.parse_policy(arr)
            self._last_parsed = None if policy.is_cancel else (arr, policy)
            return policy
        except PolicyRejected as exc:  # a new one: no traceback that keeps the parse's arrays
            return PolicyRejected(exc.reason, str(exc))
        except Exception as exc:  # noqa: BLE001 - anything else is a malformed message too
            return PolicyRejected("malformed", f"{type(exc).__name__}: {exc}")

    def _parsed_done(self, future) -> None:
        with self._parsed_lock:
            self._parsed.append(future.result())

    def _take_parsed(self) -> None:
        """Hand parsed policies to the safety layer (executor thread); report rejections."""
        if not self._parsed:
            return
        from aac_ros.core.safety import PolicyRejected

        with self._parsed_lock:
            parsed, self._parsed = self._parsed, []
        for policy in parsed:
            try:
                problem = self.safe.offer_policy(policy)
            except Exception as exc:  # noqa: BLE001 - a policy must never cost the others
                problem = self.safe.offer_policy(PolicyRejected(
                    "malformed", f"{type(exc).__name__}: {exc}"))
            if problem:
                self._report_policy_rejected(problem)
            elif self.wait_for_plan and not policy.is_cancel:
                self.wait_for_plan = False
                self.get_logger().info(f"plan {policy.plan_id} taken: commanding from now on")

    def _report_policy_rejected(self, problem: str) -> None:
        self._rejected_at_ns = time.monotonic_ns()
        self._policies_at_rejection = self.safe.policies
        self.get_logger().error(f"rejected policy: {problem}")
        self._sim_time.update()
        self.diag.publish(ERROR, f"bad policy: {problem}",
                          {"bad_policies": self.safe.rejected_policies, "reason": problem})

    def _on_state(self, data: bytes) -> None:
        t0 = time.perf_counter_ns()
        try:
            dec = self._decoder
            if not dec.decode(data) and not self._decode_slowly(data):
                self.unanswered += 1
                self.safe.fail(topics.STATE_UNUSABLE, "a joint state without every joint of "
                               "the arm, with arrays of the wrong length, or undecodable")
                return
            if self._parsed:
                self._take_parsed()
            if self.wait_for_plan:  # no command before the first plan (parameter)
                self.waiting_states += 1
                return
            t_ns = dec.stamp_ns
            safe = self.safe
            tau = safe.command(t_ns, self._q, self._v)
            if safe.policy_error:
                self._report_policy_rejected(safe.policy_error)
            elif safe.activated is not None and not safe.activated_replan:
                self._log_plan(safe.activated)
            if tau is None:  # fault: nothing is sent for this state (reported by _on_fault)
                self.unanswered += 1
                return
            if self.tracker.swaps != self._swaps_seen:
                self._note_swap(tau)
            cmd = self._cmd
            np.take(tau, self._cmd_order, out=cmd.values)
            cmd.set_data_offset(stamp_key_ns(t_ns))
            payload = cmd.payload()
            t1 = time.perf_counter_ns()
            self._cmd_pub.publish(payload)
        except Exception as exc:  # noqa: BLE001 - never a dead node: fault, nothing sent
            if not self.context.ok():
                return  # SIGINT/SIGTERM shut the context down during the publish
            self.unanswered += 1
            self.safe.fail(topics.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
            return
        slot = self.ticks % RING
        self._compute_ns[slot] = t1 - t0
        self._callback_ns[slot] = time.perf_counter_ns() - t0
        self.ticks += 1

    def _note_swap(self, tau: np.ndarray) -> None:
        """A re-plan took over on this tick: its delay and the torque jump (100 Hz, not 1 kHz)."""
        tr = self.tracker
        self._swaps_seen = tr.swaps
        delay = tr.swap_delay_ns
        self._swap_delay_ns[(tr.swaps - 1) % RING] = delay
        self.replans_within_10ms += delay <= 10_000_000
        if tr.swap_jump == tr.swap_jump:  # the replaced plan had a step here (not NaN)
            old = self._jump_torque(self._q, self._v, tr.u_replaced)
            jump = float(np.max(np.abs(tau - old)))
            if not jump <= self.replan_torque_jump_max:
                self.replan_torque_jump_max = jump

    def replan_delay_ms(self) -> tuple[float, float]:
        """Median and p99 (ms of ROS time) of anchor state → swap over the last swaps."""
        k = min(self.tracker.swaps, RING)
        if k == 0:
            return float("nan"), float("nan")
        d = self._swap_delay_ns[:k] * 1e-6
        return float(np.median(d)), float(np.percentile(d, 99))

    def _log_plan(self, policy) -> None:
        """A plan was taken (not a re-plan of it): logged, and its id kept for the reports
        (a plan can start and end between two of them)."""
        self.plan_id = policy.plan_id
        if policy.is_cancel:
            self.get_logger().info(f"plan {policy.plan_id}: cancel; holding the posture")
        else:
            self.get_logger().info(f"plan {policy.plan_id}: {policy.steps} steps from "
                                   f"t = {policy.start_time:.3f} s")

    def _on_fault(self, reason: str, text: str) -> None:
        """A fault began (1 kHz path: rate-limited log and immediate ERROR on /diagnostics)."""
        now = time.monotonic_ns()
        if now - self._last_report_ns < FAULT_REPORT_PERIOD_NS:
            return  # counted; the periodic diagnostics show it
        self._last_report_ns = now
        if not self.context.ok():
            return
        self.get_logger().error(f"fault {reason}: {text}; plan dropped, no command for "
                                "untrusted states, holding the next trusted posture")
        self._publish_diagnostics()

    def _decode_slowly(self, data: bytes) -> bool:
        """The regular deserialiser, for what the CDR fast path refuses (e.g. big-endian)."""
        try:
            msg = deserialize_message(data, JointState)
        except Exception:  # noqa: BLE001 - rclpy raises assorted errors on bad bytes
            msg = None
        if msg is None or not self._state.read(msg):
            if msg is None:
                self._state.bad += 1
            if self._state.bad == 1:
                names = list(msg.name) if msg is not None else "(undecodable bytes)"
                self.get_logger().error(f"unusable joint states (need {self.model.joint_names},"
                                        f" matching lengths), got names {names}")
            return False
        dec = self._decoder
        np.copyto(dec.q, self._state.q)
        np.copyto(dec.v, self._state.v)
        dec.stamp_ns = stamp_to_ns(msg.header.stamp)
        return True

    def _watchdog(self) -> None:
        received = self.ticks + self.unanswered
        if received != self._ticks_at_check:
            self._ticks_at_check = received
            self._silent_checks = 0
            if self.fault:
                self.fault = False
                self.get_logger().info("joint states are back: resuming")
                self._publish_diagnostics()
            return
        self._silent_checks += 1
        if (not self.fault and self._silent_checks * self._check_period >= self.state_timeout
                and received > 0):
            self.fault = True
            self.get_logger().warn(f"no joint states for {self.state_timeout:g} s")
            self._publish_diagnostics()

    # ---- diagnostics ------------------------------------------------------------------------
    def compute_stats_us(self, publish: bool = False) -> tuple[float, float]:
        """Median and 99th percentile (µs, wall) per tick over the last ``RING`` ticks.

        Compute: callback entry (state message in hand) to the command ready — reading the
        state, the checks, the policy law, the torque map. With ``publish=True``: to after the
        DDS publish (serialisation and hand-over to the transport) instead.
        """
        k = min(self.ticks, RING)
        if k == 0:
            return float("nan"), float("nan")
        samples = (self._callback_ns if publish else self._compute_ns)[:k] * 1e-3
        return float(np.median(samples)), float(np.percentile(samples, 99))

    def close(self) -> None:
        """Stop the policy parser; destroy the on-demand ``/clock`` reader (``run_node``)."""
        self._parser.shutdown(wait=False, cancel_futures=True)
        self._sim_time.destroy()

    def _rejection_recent(self, safe) -> bool:
        """Whether a policy was rejected in the last ``REJECTION_REPORT_NS`` and none taken
        since."""
        if self._rejected_at_ns is None:
            return False
        if safe.policies > self._policies_at_rejection:
            self._rejected_at_ns = None  # a policy was taken after it
            return False
        if time.monotonic_ns() - self._rejected_at_ns >= REJECTION_REPORT_NS:
            self._rejected_at_ns = None
            return False
        return True

    def _publish_diagnostics(self) -> None:
        self._sim_time.update()
        med, p99 = self.compute_stats_us()
        cb_med, cb_p99 = self.compute_stats_us(publish=True)
        d_med, d_p99 = self.replan_delay_ms()
        safe = self.safe
        policy = self.tracker.policy
        if policy is not None:
            self.plan_id = policy.plan_id
        if self.fault:
            level, message = ERROR, "fault: no joint states"
        elif safe.fault:
            level, message = ERROR, (f"fault: {safe.fault}: {safe.fault_text}; no command for "
                                     "untrusted states")
        elif self._rejection_recent(safe):
            level, message = ERROR, f"bad policy: {safe.last_policy_error}"
        elif self.wait_for_plan:
            level, message = OK, "waiting for the first plan (wait_for_plan): no commands"
        elif self.ticks == 0:
            level, message = WARN, "idle: waiting for joint states"
        else:
            mode = self.tracker.mode
            level, message = OK, mode
            if self.torque.saturated_last:
                level, message = WARN, f"{mode}; saturating {self.torque.saturated_last} joints"
        self.diag.publish(level, message, {
            "state": "fault" if self.fault else safe.mode, "plan_id": self.plan_id,
            "step": self.tracker.step, "ticks": self.ticks,
            "fault": "no_joint_states" if self.fault else safe.fault,
            "last_fault": safe.last_fault, "last_fault_stamp_ns": safe.last_fault_stamp_ns,
            "faults": safe.faults,
            "unanswered_states": self.unanswered, "waiting_states": self.waiting_states,
            "rejected_states": safe.rejected_states,
            "republished_states": safe.repeated_states, "bad_states": self._state.bad,
            "saturation_count": self.torque.saturation_count,
            "saturated_last": self.torque.saturated_last,
            "effort_scale": float(self.get_parameter("effort_scale").value),
            "compute_median_us": med, "compute_p99_us": p99,
            "callback_median_us": cb_med, "callback_p99_us": cb_p99,
            "realtime_priority": self.realtime_priority,
            "cpu_affinity": ",".join(map(str, self.cpu_affinity)) or "all",
            "policies": safe.policies, "bad_policies": safe.rejected_policies,
            "last_policy_error": safe.last_policy_error,
            "superseded_policies": self.superseded_policies,
            "replans_taken": self.tracker.swaps, "replans_received": safe.replans,
            "replans_ignored": safe.ignored_replans,
            "replans_within_10ms": self.replans_within_10ms,
            "replan_delay_median_ms": d_med, "replan_delay_p99_ms": d_p99,
            "replan_accel_jump_max": self.tracker.max_swap_jump,
            "replan_torque_jump_max_nm": self.replan_torque_jump_max,
        })


def main(args: list[str] | None = None) -> int:
    """Run the ``controller`` node."""
    return run_node(Controller, args)


if __name__ == "__main__":
    raise SystemExit(main())
