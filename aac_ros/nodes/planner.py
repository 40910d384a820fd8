"""``planner`` — turns goals into AAC policies.

Subscribes ``/aac/goal`` (``trajectory_msgs/JointTrajectory``: each point = target angles ξ_i
and ``time_from_start`` t_i; ``header.stamp`` = start time, zero = now; ``header.frame_id`` =
goal id, echoed in the acknowledgement) and ``/joint_states`` (only the newest state is kept
and read when a goal arrives: :class:`~aac_ros.nodes.common.LatestMessage`, no callback per
state).

For each goal:

1. validate it (:func:`aac_ros.core.goal.validate_goal`: joint names, lengths, NaN/inf, joint
   limits, increasing positive times, horizon ≤ ``max_horizon``, start not further in the past
   than ``start_tolerance``); times are rounded to the step ``dt``;
2. solve the paper's reach problem backwards in time
   (:func:`aac_ros.core.riccati.reach_problem` + :func:`~aac_ros.core.riccati.solve`): minimise
   ``E Σ_k γ^k h [(x_k − y_k)' p_k (x_k − y_k) + u_k' q u_k]`` with
   ``x = [θ, θ̄, θ̇]``, ``p = diag(p_angle, p_integral, p_velocity)`` inside the task windows
   ``[t_i, t_i + task_window]`` and 0 in flight, ``q`` on accelerations, ``γ = exp(−h/λ)``;
3. publish the policy ``u_k = w1_k + w2_k x`` on ``/aac/policy`` (Float64MultiArray,
   :meth:`aac_ros.core.policy.Policy.to_array`, transient-local) starting at the goal's start
   time — a new goal pre-empts the running plan, planned from the current state
   ``x_0 = [θ, 0, θ̇]`` (latest joint state) — and the expected (mean) trajectory from ``x_0``
   on ``/aac/plan`` (JointTrajectory, every ``plan_decimation`` steps);
4. acknowledge on ``/diagnostics``: status ``aac_ros/planner/goal`` with keys ``goal_id``,
   ``result`` (accepted | rejected) and, if rejected, ``reason`` (code) — level OK and message
   ``accepted``, or level ERROR and message = the reason text (also logged).

Hand goals: ``/aac/goal_point`` (``geometry_msgs/PointStamped``: the hand target in the
model's root frame, m; ``header.frame_id`` = that frame's name or empty; ``header.stamp`` =
start time, zero = now), reached ``point_goal_duration`` after the start. Inverse kinematics
from the current posture (:func:`aac_ros.core.goal.hand_goal_posture`) gives the joint target,
then the goal is validated and planned as a one-point joint goal. Acknowledged like the others
with ``goal_id`` = ``point-<k>`` (k = 1, 2, … per planner) and the target in ``hand_target``;
extra rejection codes ``unknown_frame`` and ``unreachable``.

Parameters that can change at run time (``ros2 param set``; checked as at start-up, a bad
value is refused with a reason; they apply from the next goal on): ``p_angle``,
``p_integral``, ``p_velocity``, ``q`` (validated together as
:meth:`~aac_ros.core.riccati.ReachWeights.validate`), ``task_window``, ``noise_c``,
``discount``, ``max_horizon``, ``start_tolerance``, ``plan_decimation``,
``point_goal_duration``, ``delivery_timeout``. All others (``urdf_path``, ``dt``, the topics,
``diagnostics_rate``, and rclpy's ``use_sim_time``) are read-only: restart the node to change
them (:func:`aac_ros.nodes.common.declare`).
"""
from __future__ import annotations

import array
import time

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration as RclpyDuration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from aac_ros.core.goal import GoalRejected, hand_goal_posture, validate_goal
from aac_ros.errors import UserError
from aac_ros.nodes.common import (ERROR, GOAL_QOS, LATCHED_QOS, OK, STATE_QOS, Diagnostics,
                                  JointStateView, LatestMessage, OnDemandSimTime, declare,
                                  load_model, non_negative, positive, run_node, set_attribute,
                                  set_stamp_ns, stamp_to_ns, steady_clock, topic_name)

ACK_NAME = "aac_ros/planner/goal"


class Planner(Node):
    """The AAC planner node (see the module docstring)."""

    NODE_NAME = "planner"
    PREFER_EVENTS_EXECUTOR = True  # see aac_ros.nodes.common.make_executor

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        urdf = declare(self, "urdf_path", "", "URDF of the arm ('' = config/human_arm.urdf)")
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
                                   "(last time + task window), s", check=positive,
                                   on_change=set_attribute(self, "max_horizon"))
        self.start_tolerance = declare(self, "start_tolerance", 0.1, "accepted start in the "
                                       "past, s", check=non_negative,
                                       on_change=set_attribute(self, "start_tolerance"))
        self.decimation = declare(self, "plan_decimation", 10, "publish every k-th step of the "
                                  "expected trajectory on the plan topic", check=positive,
                                  on_change=set_attribute(self, "decimation"))
        goal_topic = declare(self, "goal_topic", "/aac/goal", "subscribed goals",
                             check=topic_name)
        point_topic = declare(self, "goal_point_topic", "/aac/goal_point", "subscribed hand "
                              "goals (PointStamped, the model's root frame)", check=topic_name)
        self.point_duration = declare(self, "point_goal_duration", 1.0, "a hand goal is "
                                      "reached this long after its start, s", check=positive,
                                      on_change=set_attribute(self, "point_duration"))
        state_topic = declare(self, "joint_states_topic", "/joint_states", "subscribed state",
                              check=topic_name)
        policy_topic = declare(self, "policy_topic", "/aac/policy", "published policy",
                               check=topic_name)
        plan_topic = declare(self, "plan_topic", "/aac/plan", "published expected trajectory",
                             check=topic_name)
        diag_rate = declare(self, "diagnostics_rate", 1.0, "diagnostics rate, Hz", check=positive)
        self.delivery_timeout = declare(
            self, "delivery_timeout", 1.0, "before a new policy/plan replaces the latched one, "
            "wait up to this long (s, wall) until every reader has acknowledged the previous "
            "one; 0 = do not wait", check=non_negative,
            on_change=set_attribute(self, "delivery_timeout"))

        from aac_ros.core.riccati import ReachWeights, warm_up

        self.weights = ReachWeights(p_angle=p_angle, p_integral=p_integral,
                                    p_velocity=p_velocity, q=q)
        try:
            self.weights.validate()
        except ValueError as exc:
            raise UserError(f"{self.NODE_NAME}: {exc}") from None
        self._set_discount(discount)
        self.model = load_model(urdf)
        n = self.n = self.model.n
        self._state = JointStateView(self.model.joint_names)
        self.plan_id = 0
        self.accepted = 0
        self.rejected = 0
        self.last_solve_ms = float("nan")
        self.last_result = ""
        self.undelivered = 0  # previous policy/plan not acknowledged within delivery_timeout

        warm = warm_up()
        self.get_logger().info(f"numba warm-up {warm:.2f} s")
        self.diag = Diagnostics(self, "aac_ros/planner")
        self._policy_pub = self.create_publisher(Float64MultiArray, policy_topic, LATCHED_QOS)
        self._plan_pub = self.create_publisher(JointTrajectory, plan_topic, LATCHED_QOS)
        # the state when a goal arrives, not a callback per 1 kHz state (see LatestMessage);
        # likewise /clock in sim time
        self._latest_state = LatestMessage(self, JointState, state_topic, STATE_QOS)
        self._sim_time = OnDemandSimTime(self)
        self.create_subscription(JointTrajectory, goal_topic, self._on_goal, GOAL_QOS)
        self.point_goals = 0                     # hand goals received (their ids: point-<k>)
        self.root_frame = self.model.root_frame  # the frame hand goals are given in
        self.create_subscription(PointStamped, point_topic, self._on_goal_point, GOAL_QOS)
        self.create_timer(1.0 / diag_rate, self._publish_diagnostics, clock=steady_clock())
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

    # ---- callbacks --------------------------------------------------------------------------
    def _read_state(self) -> bool:
        """Read the newest joint state into ``self._state``; False if there is none (usable)."""
        msg = self._latest_state.take()
        return msg is not None and self._state.read(msg)

    def _on_goal(self, msg: JointTrajectory) -> None:
        self.plan_id += 1
        goal_id = msg.header.frame_id or f"goal-{self.plan_id}"
        self._accept(goal_id, msg.header.stamp, lambda: (
            msg.joint_names, [list(p.positions) for p in msg.points],
            [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points]))

    def _on_goal_point(self, msg: PointStamped) -> None:
        self.plan_id += 1
        self.point_goals += 1
        xyz = [msg.point.x, msg.point.y, msg.point.z]

        def joint_goal():
            frame = msg.header.frame_id
            if frame not in ("", self.root_frame):
                raise GoalRejected("unknown_frame", f"hand goal in frame {frame!r}: give it in "
                                   f"the model's root frame {self.root_frame!r} (or leave "
                                   "frame_id empty)")
            target = hand_goal_posture(self.model, xyz, self._state.q)
            return self.model.joint_names, [target.tolist()], [self.point_duration]

        self._accept(f"point-{self.point_goals}", msg.header.stamp, joint_goal,
                     {"hand_target": " ".join(f"{c:.6g}" for c in xyz)})

    def _accept(self, goal_id: str, stamp, joint_goal, extra: dict | None = None) -> None:
        """Validate (``joint_goal()`` → names, positions, times) and plan, or reject."""
        self._sim_time.update()
        now_ns = self.get_clock().now().nanoseconds
        try:
            if not self._read_state():
                raise GoalRejected("no_state", "no joint state received yet: cannot plan")
            start_ns = stamp_to_ns(stamp)
            names, positions, times = joint_goal()
            goal = validate_goal(
                names, positions, times,
                model_joint_names=self.model.joint_names, lower=self.model.position_lower,
                upper=self.model.position_upper, now=now_ns * 1e-9,
                start_time=start_ns * 1e-9 if start_ns else None,
                max_horizon=self.max_horizon, start_tolerance=self.start_tolerance,
                window=self.window, goal_id=goal_id, step=self.dt)
            start_ns = start_ns or now_ns
        except GoalRejected as exc:
            self._reject(goal_id, exc.reason, str(exc), extra)
            return
        try:
            self._plan(goal, start_ns, extra)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self._reject(goal_id, "solver", f"planning failed: {exc}", extra)

    def _plan(self, goal, start_ns: int, extra: dict | None = None) -> None:
        from aac_ros.core.policy import Policy
        from aac_ros.core.riccati import reach_problem, solve

        t0 = time.perf_counter()
        x0 = np.concatenate([self._state.q, np.zeros(self.n), self._state.v])
        problem = reach_problem(goal.targets, goal.times, dt=self.dt, window=self.window,
                                weights=self.weights, noise_c=self.noise_c,
                                discount=self.discount)
        solution = solve(problem)
        policy = Policy.from_solution(solution, problem.y[:, :, 0], goal.final_target,
                                      self.plan_id, start_ns)
        layout = "per_joint" if policy.per_joint else "full"  # README "Policy message"
        data = policy.to_array(layout)
        msg = Float64MultiArray()
        msg.layout.data_offset = policy.header_size
        msg.layout.dim = [MultiArrayDimension(label=lab, size=size, stride=stride)
                          for lab, size, stride in Policy.layout_dims(
                              policy.n, policy.steps, policy.coefficients(layout))]
        buf = array.array("d")
        buf.frombytes(data.tobytes())
        msg.data = buf
        t1 = time.perf_counter()
        self._wait_delivered(self._policy_pub)
        t2 = time.perf_counter()
        self._policy_pub.publish(msg)
        t3 = time.perf_counter()
        self.last_solve_ms = (t1 - t0) * 1e3
        self.accepted += 1
        self.last_result = f"{goal.goal_id}: accepted"
        self.diag.publish_many([Diagnostics.status(ACK_NAME, OK, "accepted", {
            "goal_id": goal.goal_id, "result": "accepted", "plan_id": self.plan_id,
            "start_time": f"{start_ns // 1_000_000_000}.{start_ns % 1_000_000_000:09d}",
            "start_time_ns": str(start_ns), "steps": policy.steps,
            "solve_ms": self.last_solve_ms, "delivery_wait_ms": (t2 - t1) * 1e3,
            "publish_ms": (t3 - t2) * 1e3, **(extra or {})})])
        self.get_logger().info(f"goal {goal.goal_id!r} accepted: plan {self.plan_id}, "
                               f"{policy.steps} steps, solved in {self.last_solve_ms:.1f} ms, "
                               f"published in {(t3 - t1) * 1e3:.1f} ms")
        plan_msg = self._plan_message(solution, x0, goal.goal_id, start_ns)
        self._wait_delivered(self._plan_pub)
        self._plan_pub.publish(plan_msg)

    def _wait_delivered(self, publisher) -> None:
        """Wait (≤ ``delivery_timeout``) until every reader acknowledged the latched sample.

        The policy and plan writers keep one sample (KEEP_LAST 1, transient-local: a late
        controller gets only the active plan). Publishing the next sample drops the previous
        one even if a reader has not received all its fragments yet, so a busy reader (the
        recorder, with 1.7 MB policies) lost a plan now and then (2 of 311 in a 10-minute
        soak; 14 of 600 in a 60 s stress at 10 plans/s, 0 with this wait, longest wait 90 ms).
        Usually the previous sample was acknowledged long ago and this returns at once.
        """
        if self.delivery_timeout <= 0:
            return
        if not publisher.wait_for_all_acked(
                RclpyDuration(nanoseconds=int(self.delivery_timeout * 1e9))):
            self.undelivered += 1
            self.get_logger().warning(
                f"{publisher.topic_name}: the previous message was not acknowledged by every "
                f"reader within {self.delivery_timeout:g} s; replacing it anyway")

    def _plan_message(self, solution, x0: np.ndarray, goal_id: str, start_ns: int
                      ) -> JointTrajectory:
        n = self.n
        X = solution.expected_trajectory(x0)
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

    def _reject(self, goal_id: str, reason: str, text: str, extra: dict | None = None) -> None:
        self.rejected += 1
        self.last_result = f"{goal_id}: rejected: {text}"
        self.get_logger().error(f"goal {goal_id!r} rejected: {text}")
        self.diag.publish_many([Diagnostics.status(ACK_NAME, ERROR, text, {
            "goal_id": goal_id, "result": "rejected", "reason": reason, **(extra or {})})])

    def close(self) -> None:
        """Destroy the helper nodes of the on-demand readers (called by ``run_node``)."""
        self._latest_state.destroy()
        self._sim_time.destroy()

    def _publish_diagnostics(self) -> None:
        self._sim_time.update()
        self.diag.publish(OK, "ready" if self._read_state() else "waiting for joint states", {
            "accepted": self.accepted, "rejected": self.rejected, "plan_id": self.plan_id,
            "last_solve_ms": self.last_solve_ms, "last_result": self.last_result,
            "undelivered": self.undelivered})


def main(args: list[str] | None = None) -> int:
    """Run the ``planner`` node."""
    return run_node(Planner, args)


if __name__ == "__main__":
    raise SystemExit(main())
