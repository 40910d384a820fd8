"""``planner`` — turns goals into AAC policies.

Subscribes ``/aac/goal`` (``trajectory_msgs/JointTrajectory``: each point = target angles ξ_i
and ``time_from_start`` t_i; ``header.stamp`` = start time, zero = now (= when the plan is
published, if solving it took longer than 20 ms); ``header.frame_id`` =
goal id, echoed in the acknowledgement) and ``/joint_states`` (only the newest state is kept
and read when a goal arrives: :class:`~aac_ros.nodes.common.LatestMessage`, no callback per
state).

For each goal:

1. validate it (:func:`aac_ros.core.goal.validate_goal`: joint names, lengths, NaN/inf, joint
   limits, increasing positive times, horizon ≤ ``max_horizon``, start not further in the past
   than ``start_tolerance`` nor more than ``max_start_delay`` after now), and the newest joint
   state it would be planned from (:func:`~aac_ros.core.goal.validate_state`: finite angles
   and velocities; :func:`~aac_ros.core.goal.validate_clock`: its stamp within an hour of the
   planner's clock, else ``clock_mismatch`` — sim time against wall time, see
   ``use_sim_time``); times are rounded to the step ``dt``;
2. solve the paper's reach problem backwards in time
   (:func:`aac_ros.core.planning.plan_goal`: the reach problem +
   :func:`~aac_ros.core.riccati.solve`): minimise
   ``E Σ_k γ^k h [(x_k − y_k)' p_k (x_k − y_k) + u_k' q u_k]`` with
   ``x = [θ, θ̄, θ̇]``, ``p = diag(p_angle, p_integral, p_velocity)`` inside the task windows
   ``[t_i, t_i + task_window]`` and 0 in flight, ``q`` on accelerations, ``γ = exp(−h/λ)``;
3. publish the policy ``u_k = w1_k + w2_k x`` on ``/aac/policy`` (Float64MultiArray,
   :meth:`aac_ros.core.policy.Policy.to_array`, transient-local) starting at the goal's start
   time — a new goal pre-empts the running plan, planned from the current state
   ``x_0 = [θ, 0, θ̇]`` (latest joint state) — and the expected (mean) trajectory from ``x_0``
   on ``/aac/plan`` (JointTrajectory, every ``plan_decimation`` steps);
4. acknowledge on ``/diagnostics``: status ``aac_ros/planner/goal`` with keys ``goal_id``,
   ``result`` (accepted | rejected | superseded) and, if not accepted, ``reason`` (code) —
   level OK and message ``accepted``; level ERROR and message = the reason text (also logged)
   for a rejection; level WARN, reason ``superseded`` and ``superseded_by`` = the newer goal.

Start-up: the node does not wait for numba. Its kernels (the separable sweep and the expected
trajectory; 30–100 s to compile on a fresh install, a few seconds to load from the cache) are
compiled in a background thread (:class:`aac_ros.core.sweep_kernels.BackgroundWarmUp`, logged
"planning kernels compiling in the background (numpy sweep until ready)", then "planning
kernels ready after X s"); until then goals are solved by the numpy version of the same sweep
(``solve(..., fast=False)``: the same policy to rounding, slower). The acceptance carries
``solver`` (numba | numpy), the periodic status ``kernels_ready``.

Every goal gets exactly one answer, also under a flood, and a goal that is not accepted
publishes nothing (the running plan goes on). The subscription callbacks only queue the goal
(the goal QoS keeps up to 1000 in the reader, :data:`~aac_ros.nodes.common.GOAL_QOS`); a
one-shot steady-clock timer (``GOAL_DELAY_S``, started by the first goal of a batch; the
executor runs it after the goal callbacks already queued) takes *all* pending goals and
validates them newest first: rejected ones get their reason, the first acceptable one is
planned, and every older one is ``superseded`` (it would have been pre-empted by the newer one
at once anyway; an invalid goal supersedes nothing, as it does not pre-empt). The answers of
one batch go out in one ``DiagnosticArray`` *before* the solve (a flood of 1000 goals makes a
few arrays, not 1000), then the chosen goal's acknowledgement after its policy is published.
The delivery wait before replacing the latched policy/plan (:meth:`Planner._wait_delivered`) is
bounded by ``delivery_timeout``, and by ``FLOOD_DELIVERY_WAIT_S`` when the batch held more than
one goal, so a goal is answered at most about two solves and two such waits after it arrived.
Reason codes besides :data:`~aac_ros.core.goal.REASONS`: ``no_state``, ``state_not_finite``,
``clock_mismatch``,
``solver`` (the solve failed), ``clock_restarted`` (see below) and ``internal_error`` (any
unexpected exception while handling the goal, its one-line text as the message, logged at
ERROR; the planner stays up).

Time source: the planner and the controller warn once (log WARN and a WARN status
``aac_ros/<node>/time_source``, :class:`~aac_ros.nodes.common.ClockCheck`) when ``/clock``
is published but they run on wall time, or when they have ``use_sim_time`` and nothing has
published ``/clock`` for 5 s.

Clock restarts: the planner reads its ROS clock on every goal batch and diagnostics tick; when
it went back (with ``use_sim_time``: the simulator restarted at 0), the latched ``/aac/policy``
is replaced by a cancel (:meth:`aac_ros.core.policy.Policy.cancel`, T = 0, a new plan id,
start = the new now) and ``/aac/plan`` by an empty trajectory, so no (re)connecting
controller or display gets the plan of the earlier run; a warning is logged and a WARN status
``aac_ros/planner/clock`` ("clock went back …: latched plan cancelled") published. Goals
pending at that moment were stamped on the old clock: they are rejected ``clock_restarted``.

Hand goals: ``/aac/goal_point`` (``geometry_msgs/PointStamped``: the hand target in the
model's root frame, m; ``header.frame_id`` = that frame's name or empty; ``header.stamp`` =
start time, zero = now), reached ``point_goal_duration`` after the start. Inverse kinematics
from the current posture (:func:`aac_ros.core.goal.hand_goal_posture`) gives the joint target,
then the goal is validated and planned as a one-point joint goal. Acknowledged like the others
with ``goal_id`` = ``point-<k>`` (k = 1, 2, … per planner) and the target in ``hand_target``;
extra rejection codes ``unknown_frame`` and ``unreachable``.

Re-planning (``replan_rate`` Hz, 0 = off, the default): during a move the planner re-plans
from the newest joint state about ``replan_rate`` times per second of ROS time (a steady-clock
timer polls at twice the rate; a re-plan is due when the state's step passed the next point
of the grid ``k·P``, ``P = round(1/(replan_rate·dt))`` steps). The law
(:func:`aac_ros.core.riccati.replan`, docs/math.md "Re-planning"): neither the gains nor the
feed-forward depend on the state, so the re-solve of the remaining problem from the state
measured at step m is the tail of the plan, and no sweep runs: the re-plan is the plan's
message with the rows of steps ``m … T−1`` (:func:`aac_ros.core.policy.tail_array`), the
same plan id, start = step m (``start + m·dt``), ``T − m`` steps. The controller swaps it in
at its start with θ̄ carried (:class:`~aac_ros.core.policy.PolicyTracker`): the commands do not
change, bit for bit. A re-plan is published only when every reader acknowledged the previous
policy (no delivery wait: otherwise it is skipped, ``replans_skipped``), and none in the last
P steps of a plan. Diagnostics: ``replans``, ``replans_skipped``, ``replan_latency_median_ms``
/ ``replan_latency_p99_ms`` (state read → policy published, last 4096 re-plans; of which
the ``publish`` call: ``replan_publish_*_ms``),
``replan_deviation_rad`` (max over the joints of the measured angle minus the plan's expected
trajectory at the last re-plan, ``replan_deviation_max_rad`` the largest so far). ``/aac/plan``
is not re-published.

Parameters that can change at run time (``ros2 param set``; checked as at start-up, a bad
value is refused with a reason; they apply from the next goal on): ``p_angle``,
``p_integral``, ``p_velocity``, ``q`` (validated together as
:meth:`~aac_ros.core.aac_problem.ReachWeights.validate`), ``task_window``, ``noise_c``,
``discount``, ``max_horizon``, ``start_tolerance``, ``max_start_delay``, ``plan_decimation``,
``point_goal_duration``, ``delivery_timeout``, ``replan_rate`` (from the next timer tick).
All others (``urdf_path``, ``dt``, the topics,
``diagnostics_rate``, and rclpy's ``use_sim_time``) are read-only: restart the node to change
them (:func:`aac_ros.nodes.params.declare`).
"""
from __future__ import annotations

import array
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration as RclpyDuration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from aac_ros import topics
from aac_ros.core.goal import (Goal, GoalRejected, hand_goal_posture, validate_clock, validate_goal,
                              validate_state)
from aac_ros.errors import UserError
from aac_ros.nodes.common import (ClockCheck, DIAG_QOS, Diagnostics, ERROR, GOAL_QOS,
                                  JointStateView, LATCHED_QOS, LatestMessage, OK, OnDemandSimTime,
                                  STATE_QOS, WARN, declare_model, refuse_second_stack, set_stamp_ns,
                                  stamp_to_ns, steady_clock)
from aac_ros.nodes.params import between, declare, non_negative, positive, set_attribute, topic_name
from aac_ros.nodes.runtime import quiet_on_shutdown, run_node

def first_plan_id(now_ns: int | None = None) -> int:
    """The first plan id of a planner started now: the wall time in ms times 1000. A run
    that makes fewer than 1000 plans per millisecond of its life never reaches the first id
    of a planner started after it; the ids stay below 2^53 (exact in the message's float64)
    until the year 2255."""
    now_ns = time.time_ns() if now_ns is None else now_ns
    return (now_ns // 1_000_000) * 1000 + 1


SLOW_SOLVE_S = 0.02  #: a goal solved slower than this whose start passed starts when published
#: Delay (s, steady clock) of the one-shot goal timer: a goal callback that finds nothing
#: pending starts it, it answers what is pending then (the goals queued behind that one too).
GOAL_DELAY_S = 0.001
#: Longest delivery wait (s) before replacing the latched policy/plan when the goals came in a
#: flood (more than one pending): delivery_timeout would hold up the answers of the next ones.
FLOOD_DELIVERY_WAIT_S = 0.1


@dataclass
class _Pending:
    """A goal received and not answered yet.

    Attributes
    ----------
    seq
        Its plan id (:func:`first_plan_id` + the number of goals received before it).
    goal_id
        The id its acknowledgement carries.
    msg
        The ``JointTrajectory`` or ``PointStamped`` as received.
    extra
        Extra acknowledgement values (a hand goal's ``hand_target``).
    """

    seq: int
    goal_id: str
    msg: Any
    extra: dict | None = None


@dataclass
class _Lineage:
    """The running plan, for its re-plans (module docstring "Re-planning").

    Attributes
    ----------
    plan_id, start_ns, steps
        The plan's id, start (ns of ROS time) and T.
    data
        Its flat ``/aac/policy`` message (re-plans are tails of it).
    expected
        ``(T+1, n)`` expected angles from the state it was planned from (None until computed).
    next_step
        The grid step from which the next re-plan is due.
    """

    plan_id: int
    start_ns: int
    steps: int
    data: np.ndarray
    expected: np.ndarray | None = None
    next_step: int = 0


#: Re-plan latencies kept for the diagnostics' median and p99.
REPLAN_RING = 4096


def replan_range(dt: float):
    """Check of ``replan_rate``: in ``[0, 1/dt]`` Hz (at most one re-plan per step)."""
    top = 1.0 / dt
    return lambda v: None if 0.0 <= v <= top else (f"must be in [0, {top:g}] Hz (0 = off; at "
                                                   "most one re-plan per step dt)")


class Planner(Node):
    """The AAC planner node (see the module docstring)."""

    NODE_NAME = "planner"
    PREFER_EVENTS_EXECUTOR = True  # see aac_ros.nodes.runtime.make_executor

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.dt = declare(self, "dt", 1e-3, "plan step, s (= the control tick)", check=positive)
        # runtime-changeable (on_change): they apply from the next goal on
        self.window = declare(self, "task_window", 0.3, "task window after each target time, s",
                              check=non_negative, on_change=set_attribute(self, "window"))
        p_angle = declare(self, "p_angle", 2.0e5, "task weight on angles in the window",
                          check=non_negative, on_change=lambda v: self._set_weight("p_angle", v))
        p_integral = declare(self, "p_integral", 500.0, "task weight on the integral state",
                             check=non_negative,
                             on_change=lambda v: self._set_weight("p_integral", v))
        p_velocity = declare(self, "p_velocity", 500.0, "task weight on velocities",
                             check=non_negative,
                             on_change=lambda v: self._set_weight("p_velocity", v))
        q = declare(self, "q", 1.0, "weight on accelerations (> 0)", check=positive,
                    on_change=lambda v: self._set_weight("q", v))
        self.noise_c = declare(self, "noise_c", 0.0, "additive acceleration noise c assumed by "
                               "the planner (value only; gains are certainty-equivalent)",
                               check=non_negative, on_change=set_attribute(self, "noise_c"))
        discount = declare(self, "discount", 0.0, "discount time constant lambda, s "
                           "(0 = no discount)", check=non_negative, on_change=self._set_discount)
        self.max_horizon = declare(self, "max_horizon", 10.0, "longest accepted plan "
                                   "(last time + task window), s, in [0.001, 3600]",
                                   check=between(1e-3, 3600.0, "s"),
                                   on_change=set_attribute(self, "max_horizon"))
        self.start_tolerance = declare(self, "start_tolerance", 0.1, "accepted start in the "
                                       "past, s, in [0, 3600]", check=between(0.0, 3600.0, "s"),
                                       on_change=set_attribute(self, "start_tolerance"))
        self.decimation = declare(self, "plan_decimation", 10, "publish every k-th step of the "
                                  "expected trajectory on the plan topic", check=positive,
                                  on_change=set_attribute(self, "decimation"))
        goal_topic = declare(self, "goal_topic", topics.GOAL, "subscribed goals",
                             check=topic_name)
        point_topic = declare(self, "goal_point_topic", topics.GOAL_POINT, "subscribed hand "
                              "goals (PointStamped, the model's root frame)", check=topic_name)
        self.point_duration = declare(self, "point_goal_duration", 1.0, "a hand goal is "
                                      "reached this long after its start, s, in "
                                      "[0.001, 3600]", check=between(1e-3, 3600.0, "s"),
                                      on_change=set_attribute(self, "point_duration"))
        state_topic = declare(self, "joint_states_topic", topics.JOINT_STATES, "subscribed state",
                              check=topic_name)
        policy_topic = declare(self, "policy_topic", topics.POLICY, "published policy",
                               check=topic_name)
        plan_topic = declare(self, "plan_topic", topics.PLAN, "published expected trajectory",
                             check=topic_name)
        diag_rate = declare(self, "diagnostics_rate", 1.0, "diagnostics rate, Hz, in "
                            "[0.01, 1000]", check=between(0.01, 1000.0, "Hz"))
        self.delivery_timeout = declare(
            self, "delivery_timeout", 1.0, "before a new policy/plan replaces the latched one, "
            "wait up to this long (s, wall) until every reader has acknowledged the previous "
            "one; 0 = do not wait; in [0, 60]", check=between(0.0, 60.0, "s"),
            on_change=set_attribute(self, "delivery_timeout"))
        self.max_start_delay = declare(self, "max_start_delay", 10.0, "latest accepted goal "
                                       "start after now, s (later: start_too_late), in "
                                       "[0, 3600]", check=between(0.0, 3600.0, "s"),
                                       on_change=set_attribute(self, "max_start_delay"))
        replan_rate = declare(self, "replan_rate", 0.0, "receding-horizon re-planning during a "
                              "move, Hz of ROS time (0 = off): the remaining plan re-anchored "
                              "at the newest joint state, published with the same plan id and "
                              "start = that state's step (the gains and feed-forward do not "
                              "depend on the state: the commands stay the same)",
                              check=replan_range(self.dt), on_change=self._set_replan_rate)

        from aac_ros.core.aac_problem import ReachWeights
        from aac_ros.core.sweep_kernels import BackgroundWarmUp

        self.weights = ReachWeights(p_angle=p_angle, p_integral=p_integral,
                                    p_velocity=p_velocity, q=q)
        try:
            self.weights.validate()
        except ValueError as exc:
            raise UserError(f"{self.NODE_NAME}: {exc}") from None
        self._set_discount(discount)
        self.model, source = declare_model(self)
        self.get_logger().info(f"model: {source} ({self.model.n} joints)")
        n = self.n = self.model.n
        self._state = JointStateView(self.model.joint_names)
        # Plan ids are unique across planner runs: a controller keeps ids it has dropped or
        # is re-planning, and a restarted planner must never reuse one of them.
        self.plan_id = first_plan_id() - 1
        self.goals_received = 0
        self.accepted = 0
        self.rejected = 0
        self.last_solve_ms = float("nan")
        self.last_solver = ""   # numba | numpy (the background warm-up not done yet)
        self.last_result = ""
        self.undelivered = 0  # previous policy/plan not acknowledged within delivery_timeout
        self.superseded = 0
        self.clock_restarts = 0
        self._pending: list[_Pending] = []  # goals received, not answered yet
        self._clock_ns = -1                  # the ROS clock when last read (back = restart)
        self._latched_plan = False           # a plan (not a cancel) is latched on the topics
        self._lineage: _Lineage | None = None  # the running plan (re-plans)
        self.replans = 0
        self.replans_skipped = 0             # previous policy not acknowledged yet, bad state
        self.replan_deviation = float("nan")
        self.replan_deviation_max = 0.0
        self._replan_latency = np.zeros(REPLAN_RING)   # state read -> published (s)
        self._replan_publish = np.zeros(REPLAN_RING)   # of which the publish call (s)
        self._replan_timer = None
        self._replan_steps = 0

        # one planner per policy topic: another one running in the domain is refused
        refuse_second_stack(self, policy_topic, Float64MultiArray, "planner",
                            alive=lambda: _planner_alive(self))
        # numba compiles (or loads from its cache) the reach-problem kernels in a thread (30-100 s
        # on a fresh install); until then goals are solved by the numpy sweep (same policy)
        self.get_logger().info("planning kernels compiling in the background (numpy sweep "
                               "until ready)")
        self._kernels = BackgroundWarmUp(("separable",), on_done=self._kernels_done)
        self.diag = Diagnostics(self, topics.DIAG_PLANNER)
        self._policy_pub = self.create_publisher(Float64MultiArray, policy_topic, LATCHED_QOS)
        self._plan_pub = self.create_publisher(JointTrajectory, plan_topic, LATCHED_QOS)
        # the state when a goal arrives, not a callback per 1 kHz state (see LatestMessage);
        # likewise /clock in sim time
        self._latest_state = LatestMessage(self, JointState, state_topic, STATE_QOS)
        self._sim_time = OnDemandSimTime(self)
        self._clock_check = ClockCheck(self, self.diag)  # /clock vs use_sim_time: warn once
        self.create_subscription(JointTrajectory, goal_topic,
                                 quiet_on_shutdown(self, self._on_goal), GOAL_QOS)
        self.point_goals = 0                     # hand goals received (their ids: point-<k>)
        self.root_frame = self.model.root_frame  # the frame hand goals are given in
        self.create_subscription(PointStamped, point_topic,
                                 quiet_on_shutdown(self, self._on_goal_point), GOAL_QOS)
        self.create_timer(1.0 / diag_rate, quiet_on_shutdown(self, self._publish_diagnostics),
                          clock=steady_clock())
        self._goal_timer = self.create_timer(GOAL_DELAY_S,
                                             quiet_on_shutdown(self, self._answer_goals),
                                             clock=steady_clock())
        self._goal_timer.cancel()  # one-shot: started by a goal callback (_queue)
        self._set_replan_rate(replan_rate)
        self.get_logger().info(f"ready: {n} joints, task window {self.window:g} s, p_angle "
                               f"{p_angle:g}, q {q:g}, max horizon {self.max_horizon:g} s")

    # ---- run-time parameter changes (declare(..., on_change=...)) ----------------------------
    def _set_weight(self, name: str, value: float) -> None:
        """Use task weight ``name`` (p_angle, p_integral, p_velocity or q) from the next goal.

        Raises
        ------
        ValueError
            The weights together are not valid (:meth:`ReachWeights.validate`): refused.
        """
        import dataclasses

        weights = dataclasses.replace(self.weights, **{name: value})
        weights.validate()
        self.weights = weights

    def _set_discount(self, value: float) -> None:
        """Use the discount time constant ``value`` (s; 0 = none) from the next goal."""
        self.discount = value if value > 0 else None

    def _set_replan_rate(self, rate: float) -> None:
        """Re-plan ``rate`` times per second of ROS time (0 = off): poll at twice the rate."""
        timer = (self.create_timer(0.5 / rate, quiet_on_shutdown(self, self._replan),
                                   clock=steady_clock())
                 if rate > 0 else None)
        old, self._replan_timer = self._replan_timer, timer
        if old is not None:
            self.destroy_timer(old)
        self.replan_rate = rate
        self._replan_steps = max(1, int(round(1.0 / (rate * self.dt)))) if rate > 0 else 0

    # ---- goals: queued by the callbacks, answered by the goal timer ------------------------
    def _read_state(self) -> bool:
        """Read the newest joint state into ``self._state``; False if there is none (usable)."""
        msg = self._latest_state.take()
        return msg is not None and self._state.read(msg)

    def _on_goal(self, msg: JointTrajectory) -> None:
        """Queue a joint goal; :meth:`_answer_goals` answers it (module docstring)."""
        self.plan_id += 1
        self.goals_received += 1
        self._queue(_Pending(self.plan_id, msg.header.frame_id or f"goal-{self.goals_received}",
                             msg))

    def _on_goal_point(self, msg: PointStamped) -> None:
        """Queue a hand goal (id ``point-<k>``); :meth:`_answer_goals` answers it."""
        self.plan_id += 1
        self.point_goals += 1
        xyz = (msg.point.x, msg.point.y, msg.point.z)
        self._queue(_Pending(self.plan_id, f"point-{self.point_goals}", msg, {
            "hand_target": " ".join(f"{c:.6g}" for c in xyz)}))

    def _kernels_done(self, warm) -> None:
        """The warm-up thread finished (called in that thread: log only)."""
        if warm.error is None:
            self.get_logger().info(f"planning kernels ready after {warm.seconds:.2f} s")
        else:
            self.get_logger().error(f"planning kernels failed to compile after {warm.seconds:.2f}"
                                    f" s ({_one_line(warm.error)}): the numpy sweep stays in use")

    def _queue(self, pending: _Pending) -> None:
        """Add a goal to the pending ones; start the goal timer if it is the first."""
        if not self._pending:
            self._goal_timer.reset()
        self._pending.append(pending)

    def _answer_goals(self) -> None:
        """Goal timer: answer every pending goal, plan at most one (the newest acceptable)."""
        self._goal_timer.cancel()
        if not self._pending:
            return
        batch, self._pending = self._pending, []
        try:
            statuses, chosen = self._triage(batch)
        except Exception as exc:  # noqa: BLE001 - a goal must never kill the planner
            text = f"internal error: {_one_line(exc)}"
            statuses = [self._rejection(p, "internal_error", text) for p in batch]
            chosen = None
        if statuses:
            self.diag.publish_many(statuses)
        if chosen is not None:
            wait = self.delivery_timeout if len(batch) == 1 else min(self.delivery_timeout,
                                                                     FLOOD_DELIVERY_WAIT_S)
            self._plan_and_answer(*chosen, wait)

    def _triage(self, batch: list[_Pending]) -> tuple[list, tuple | None]:
        """Validate newest first: the first acceptable goal is chosen, older ones superseded.

        Returns the answers of the goals not chosen (arrival order: rejections with their
        reason, ``superseded``) and ``(pending, Goal, start_ns)`` of the chosen one (or None).
        """
        now_ns, went_back = self._check_clock()
        problem = ("clock_restarted", "the clock went back (simulation restarted?) while this "
                   "goal was pending: send it again") if went_back else self._state_problem(now_ns)
        statuses, chosen = [], None
        for i in range(len(batch) - 1, -1, -1):
            p = batch[i]
            try:
                if problem is not None:
                    raise GoalRejected(*problem)
                goal, start_ns = self._validate(p, now_ns)
            except GoalRejected as exc:
                statuses.append(self._rejection(p, exc.reason, str(exc)))
                continue
            except Exception as exc:  # noqa: BLE001 - one bad goal, not a dead node
                statuses.append(self._rejection(p, "internal_error",
                                                f"internal error: {_one_line(exc)}"))
                continue
            chosen = (p, goal, start_ns)
            statuses += [self._superseded(old, p) for old in reversed(batch[:i])]
            break
        statuses.reverse()
        return statuses, chosen

    def _state_problem(self, now_ns: int) -> tuple[str, str] | None:
        """``(reason, text)`` if the newest joint state cannot be planned from, else None."""
        if not self._read_state():
            return "no_state", "no joint state received yet: cannot plan"
        try:
            validate_state(self.model.joint_names, self._state.q, self._state.v)
            validate_clock(self._state.stamp_ns * 1e-9, now_ns * 1e-9,
                           sim_time=bool(self.get_parameter("use_sim_time").value))
        except GoalRejected as exc:
            return exc.reason, str(exc)
        return None

    def _validate(self, p: _Pending, now_ns: int) -> tuple[Goal, int]:
        """The goal of ``p`` validated (:func:`validate_goal`) and its start (ns of ROS time)."""
        msg = p.msg
        start_ns = stamp_to_ns(msg.header.stamp)
        if isinstance(msg, PointStamped):
            frame = msg.header.frame_id
            if frame not in ("", self.root_frame):
                raise GoalRejected("unknown_frame", f"hand goal in frame {frame!r}: give it in "
                                   f"the model's root frame {self.root_frame!r} (or leave "
                                   "frame_id empty)")
            xyz = [msg.point.x, msg.point.y, msg.point.z]
            target = hand_goal_posture(self.model, xyz, self._state.q)
            names, positions, times = (self.model.joint_names, [target.tolist()],
                                       [self.point_duration])
        else:
            names = msg.joint_names
            positions = [list(pt.positions) for pt in msg.points]
            times = [pt.time_from_start.sec + 1e-9 * pt.time_from_start.nanosec
                     for pt in msg.points]
        goal = validate_goal(
            names, positions, times, model_joint_names=self.model.joint_names,
            lower=self.model.position_lower, upper=self.model.position_upper,
            now=now_ns * 1e-9, start_time=start_ns * 1e-9 if start_ns else None,
            max_horizon=self.max_horizon, start_tolerance=self.start_tolerance,
            max_start_delay=self.max_start_delay, window=self.window, goal_id=p.goal_id,
            step=self.dt)
        return goal, start_ns or now_ns

    def _plan_and_answer(self, p: _Pending, goal: Goal, start_ns: int, wait: float) -> None:
        """Solve and publish the chosen goal, then acknowledge it (or reject it)."""
        try:
            t0 = time.perf_counter()
            solution, policy, msg = self._solve(goal, p.seq, start_ns)
            t1 = time.perf_counter()
            if t1 - t0 > SLOW_SOLVE_S:
                # a start ("now", or a given time) that passed during a slow solve (the numpy
                # sweep while the kernels compile) becomes the time the plan goes out: the
                # controller would otherwise enter it late, or find it over; the arm holds the
                # posture it was planned from meanwhile
                later_ns, _ = self._check_clock()
                if later_ns > start_ns:
                    start_ns = later_ns
                    policy.start_sec, policy.start_nanosec = divmod(start_ns, 1_000_000_000)
                    msg = self._policy_message(policy)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self.diag.publish_many([self._rejection(p, "solver", f"planning failed: {exc}")])
            return
        except Exception as exc:  # noqa: BLE001 - a goal must never kill the planner
            self.diag.publish_many([self._rejection(p, "internal_error",
                                                    f"internal error: {_one_line(exc)}")])
            return
        self._wait_delivered(self._policy_pub, wait)
        t2 = time.perf_counter()
        self._policy_pub.publish(msg)
        self._latched_plan = True
        t3 = time.perf_counter()
        self._lineage = _Lineage(p.seq, start_ns, policy.steps,
                                 np.frombuffer(msg.data, dtype=np.float64))
        self.last_solve_ms = (t1 - t0) * 1e3
        self.accepted += 1
        self.last_result = f"{goal.goal_id}: accepted"
        self.diag.publish_many([Diagnostics.status(topics.GOAL_ACK, OK, "accepted", {
            "goal_id": goal.goal_id, "result": "accepted", "plan_id": p.seq,
            "start_time": f"{start_ns // 1_000_000_000}.{start_ns % 1_000_000_000:09d}",
            "start_time_ns": str(start_ns), "steps": policy.steps,
            "solve_ms": self.last_solve_ms, "solver": self.last_solver,
            "delivery_wait_ms": (t2 - t1) * 1e3, "publish_ms": (t3 - t2) * 1e3,
            **(p.extra or {})})])
        self.get_logger().info(f"goal {goal.goal_id!r} accepted: plan {p.seq}, "
                               f"{policy.steps} steps, solved in {self.last_solve_ms:.1f} ms, "
                               f"published in {(t3 - t1) * 1e3:.1f} ms")
        try:  # answered already: a failure here must not answer the goal a second time
            x0 = np.concatenate([self._state.q, np.zeros(self.n), self._state.v])
            plan_msg = self._plan_message(solution, x0, goal.goal_id, start_ns)
            if self._lineage is not None and self._lineage.plan_id == p.seq:
                self._lineage.expected = self._expected[:, :self.n]
            self._wait_delivered(self._plan_pub, wait)
            self._plan_pub.publish(plan_msg)
        except Exception as exc:  # noqa: BLE001
            self.get_logger().error(f"goal {goal.goal_id!r}: expected trajectory not "
                                    f"published: {_one_line(exc)}")

    def _solve(self, goal: Goal, plan_id: int, start_ns: int):
        """``(solution, policy, policy message)`` of a validated goal from the current state."""
        from aac_ros.core.planning import plan_goal

        fast = self._kernels.ready
        self.last_solver = "numba" if fast else "numpy"
        plan = plan_goal(goal.targets, goal.times, goal.final_target, dt=self.dt,
                         window=self.window, weights=self.weights, noise_c=self.noise_c,
                         discount=self.discount, fast=fast, plan_id=plan_id, start_ns=start_ns)
        return plan.solution, plan.policy, self._policy_message(plan.policy)

    @staticmethod
    def _policy_message(policy) -> Float64MultiArray:
        """The ``/aac/policy`` message of ``policy`` (README "Policy message")."""
        layout = "per_joint" if policy.per_joint else "full"
        return Planner._array_message(policy.to_array(layout))

    @staticmethod
    def _array_message(data: np.ndarray) -> Float64MultiArray:
        """The ``/aac/policy`` message of a flat policy array (its header gives the layout)."""
        from aac_ros.core.policy import Policy, header_values

        n, steps, C = int(data[5]), int(data[6]), int(data[7])
        msg = Float64MultiArray()
        msg.layout.data_offset = header_values(data[0], n)
        msg.layout.dim = [MultiArrayDimension(label=lab, size=size, stride=stride)
                          for lab, size, stride in Policy.layout_dims(n, steps, C)]
        buf = array.array("d")
        buf.frombytes(memoryview(np.ascontiguousarray(data)).cast("B"))
        msg.data = buf
        return msg

    # ---- re-planning (module docstring "Re-planning") ---------------------------------------
    def _replan(self) -> None:
        """Re-plan timer: if a re-plan is due, publish the plan's tail from the newest state."""
        lin = self._lineage
        if lin is None:
            return
        t0 = time.perf_counter()
        if not self._read_state():
            return
        from aac_ros.core.policy import tail_array

        P = self._replan_steps
        m = int(round((self._state.stamp_ns - lin.start_ns) * 1e-9 / self.dt))
        if m < max(lin.next_step, 1):
            return                                   # not due (or the plan has not started)
        if m + P >= lin.steps:
            self._lineage = None                     # the plan ends within a period: done
            return
        q, v = self._state.q, self._state.v
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))) or not \
                self._policy_pub.wait_for_all_acked(RclpyDuration(nanoseconds=0)):
            self.replans_skipped += 1                # a bad state; or the previous policy is
            lin.next_step = m + 1                    # still being delivered: do not drop it
            return
        msg = self._array_message(tail_array(lin.data, m))
        t_pub = time.perf_counter()
        self._policy_pub.publish(msg)
        t1 = time.perf_counter()
        lin.next_step = (m // P + 1) * P
        self._replan_latency[self.replans % REPLAN_RING] = t1 - t0
        self._replan_publish[self.replans % REPLAN_RING] = t1 - t_pub
        self.replans += 1
        if lin.expected is not None:
            self.replan_deviation = float(np.abs(q - lin.expected[m]).max())
            self.replan_deviation_max = max(self.replan_deviation_max, self.replan_deviation)

    def replan_latency_ms(self, publish: bool = False) -> tuple[float, float]:
        """Median and p99 (ms) of state read → re-plan published over the last re-plans
        (``publish``: of the ``publish`` call alone: serialisation and the DDS write)."""
        k = min(self.replans, REPLAN_RING)
        if k == 0:
            return float("nan"), float("nan")
        lat = (self._replan_publish if publish else self._replan_latency)[:k] * 1e3
        return float(np.median(lat)), float(np.percentile(lat, 99))

    def _wait_delivered(self, publisher, timeout: float) -> None:
        """Wait (≤ ``timeout`` s) until every reader acknowledged the latched sample.

        The policy and plan writers keep one sample (KEEP_LAST 1, transient-local: a late
        controller gets only the active plan). Publishing the next sample drops the previous
        one even if a reader has not received all its fragments yet, so a busy reader (the
        recorder, with 1.7 MB policies) lost a plan now and then (2 of 311 in a 10-minute
        soak; 14 of 600 in a 60 s stress at 10 plans/s, 0 with this wait, longest wait 90 ms).
        Usually the previous sample was acknowledged long ago and this returns at once.
        ``timeout`` is ``delivery_timeout``, cut to ``FLOOD_DELIVERY_WAIT_S`` under a flood.
        """
        if timeout <= 0:
            return
        try:
            acked = publisher.wait_for_all_acked(RclpyDuration(nanoseconds=int(timeout * 1e9)))
        except Exception as exc:  # noqa: BLE001 - the goal is answered whatever happens here
            self.get_logger().error(f"{publisher.topic_name}: waiting for the readers failed "
                                    f"({_one_line(exc)}); replacing the message anyway")
            return
        if not acked:
            self.undelivered += 1
            self.get_logger().warning(
                f"{publisher.topic_name}: the previous message was not acknowledged by every "
                f"reader within {timeout:g} s; replacing it anyway")

    def _plan_message(self, solution, x0: np.ndarray, goal_id: str, start_ns: int
                      ) -> JointTrajectory:
        n = self.n
        X = self._expected = solution.expected_trajectory(x0)
        traj = JointTrajectory()
        set_stamp_ns(traj.header.stamp, start_ns)
        traj.header.frame_id = goal_id
        traj.joint_names = list(self.model.joint_names)
        for k in range(0, X.shape[0], self.decimation):
            pt = JointTrajectoryPoint()
            pt.positions = X[k, :n].tolist()
            pt.velocities = X[k, 2 * n:].tolist()
            sec, nsec = divmod(int(round(k * self.dt * 1e9)), 1_000_000_000)
            pt.time_from_start = Duration(sec=sec, nanosec=nsec)
            traj.points.append(pt)
        return traj

    def _rejection(self, p: _Pending, reason: str, text: str):
        """Count and log a rejection of ``p``; returns its acknowledgement status (ERROR)."""
        self.rejected += 1
        self.last_result = f"{p.goal_id}: rejected: {text}"
        self.get_logger().error(f"goal {p.goal_id!r} rejected: {text}")
        return Diagnostics.status(topics.GOAL_ACK, ERROR, text, {
            "goal_id": p.goal_id, "result": "rejected", "reason": reason, **(p.extra or {})})

    def _superseded(self, p: _Pending, newer: _Pending):
        """Count a goal superseded by ``newer``; returns its acknowledgement status (WARN)."""
        self.superseded += 1
        self.last_result = f"{p.goal_id}: superseded by {newer.goal_id}"
        return Diagnostics.status(topics.GOAL_ACK, WARN, f"superseded by goal {newer.goal_id!r}: a "
                                  "newer goal arrived before this one was planned", {
                                      "goal_id": p.goal_id, "result": "superseded",
                                      "reason": "superseded", "superseded_by": newer.goal_id,
                                      **(p.extra or {})})

    # ---- clock ----------------------------------------------------------------------------
    def _check_clock(self) -> tuple[int, bool]:
        """``(now_ns, went_back)``: read the ROS clock; if it went back, cancel the plan."""
        self._sim_time.update()
        now_ns = self.get_clock().now().nanoseconds
        before_ns, self._clock_ns = self._clock_ns, now_ns
        went_back = now_ns < before_ns
        if went_back:
            self._cancel_latched_plan(before_ns, now_ns)
        return now_ns, went_back

    def _cancel_latched_plan(self, before_ns: int, now_ns: int) -> None:
        """The clock went back: replace the latched policy/plan by a cancel and say so."""
        from aac_ros.core.policy import Policy

        self.clock_restarts += 1
        self._lineage = None
        text = (f"clock went back from {before_ns * 1e-9:.3f} s to {now_ns * 1e-9:.3f} s "
                "(simulation restarted?)")
        if self._latched_plan:
            self.plan_id += 1
            self._policy_pub.publish(self._policy_message(
                Policy.cancel(self.plan_id, self.n, now_ns)))
            empty = JointTrajectory()
            set_stamp_ns(empty.header.stamp, now_ns)
            empty.joint_names = list(self.model.joint_names)
            self._plan_pub.publish(empty)
            self._latched_plan = False
            text += f": latched plan cancelled (cancel message, plan {self.plan_id})"
        else:
            text += ": no latched plan to cancel"
        self.get_logger().warning(text)
        self.diag.publish(WARN, text, {"clock_restarts": self.clock_restarts,
                                       "plan_id": self.plan_id}, suffix="clock")

    def close(self) -> None:
        """Destroy the helper nodes of the on-demand readers (called by ``run_node``)."""
        self._latest_state.destroy()
        self._sim_time.destroy()

    def _publish_diagnostics(self) -> None:
        try:
            self._check_clock()
        except Exception as exc:  # noqa: BLE001 - the diagnostics must go on
            self.get_logger().error(f"clock check failed: {_one_line(exc)}")
        self._answer_goals()  # a safety net: the goal timer answers them long before
        self.diag.publish(OK, "ready" if self._read_state() else "waiting for joint states", {
            "accepted": self.accepted, "rejected": self.rejected,
            "superseded": self.superseded, "pending": len(self._pending),
            "plan_id": self.plan_id, "last_solve_ms": self.last_solve_ms,
            "last_result": self.last_result, "undelivered": self.undelivered,
            "clock_restarts": self.clock_restarts, "kernels_ready": self._kernels.ready,
            **self._replan_values()})

    def _replan_values(self) -> dict[str, Any]:
        """The re-planning values of the periodic status (only with ``replan_rate`` > 0)."""
        if not self.replan_rate and not self.replans:
            return {}
        med, p99 = self.replan_latency_ms()
        pub_med, pub_p99 = self.replan_latency_ms(publish=True)
        return {"replan_rate": self.replan_rate, "replans": self.replans,
                "replans_skipped": self.replans_skipped, "replan_latency_median_ms": med,
                "replan_latency_p99_ms": p99, "replan_publish_median_ms": pub_med,
                "replan_publish_p99_ms": pub_p99, "replan_deviation_rad": self.replan_deviation,
                "replan_deviation_max_rad": self.replan_deviation_max}


def _one_line(exc: BaseException) -> str:
    """An exception as one line of text: its type and message."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}"[:400] if text else type(exc).__name__

def _planner_alive(node: Node, wait_s: float = 2.5) -> bool:
    """Whether another planner publishes its status on ``/diagnostics`` within ``wait_s``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.wait_for_message import wait_for_message

    end = time.monotonic() + wait_s
    while (left := end - time.monotonic()) > 0:
        ok, msg = wait_for_message(DiagnosticArray, node, topics.DIAGNOSTICS, qos_profile=DIAG_QOS,
                                   time_to_wait=left)
        if ok and any(st.name.startswith(topics.DIAG_PLANNER) for st in msg.status):
            return True
    return False


def main(args: list[str] | None = None) -> int:
    """Run the ``planner`` node."""
    return run_node(Planner, args)


if __name__ == "__main__":
    raise SystemExit(main())
