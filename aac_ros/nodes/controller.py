"""``controller`` — evaluates the active AAC policy on every joint state and sends torques.

Per joint state (``/joint_states``, stamped t):

1. ``u = w1_k + w2_k x`` with ``k = round((t − start)/dt)`` and ``x = [θ, θ̄, θ̇]``
   (:class:`aac_ros.core.policy.PolicyTracker`; θ̄ is advanced exactly as the planner's ZOH
   model). A plan whose start has passed is entered at step k. Before a plan starts, after it
   ends, and with no plan at all the tracker *holds*: ``u_j = −K·[θ_j − ξ_j, θ̄_j, θ̇_j]`` with
   the steady-state regulator (:func:`aac_ros.core.riccati.hold_gains`); ξ is the plan's final
   target, or with no plan ever the first posture received.
2. ``τ = clip(rnea(θ, θ̇, u), ±τ_max)`` — feedback linearisation, the paper's ``τ = M u − N``
   (with ``torque_at_midstep``, default on, evaluated at the mid-step state of the ZOH model
   ``(θ + h/2 θ̇ + h²/8 u, θ̇ + h/2 u)``), saturated at the URDF effort limits (:class:`aac_ros.core.model.TorqueMap`; saturated
   (tick, joint) pairs are counted and reported on ``/diagnostics``).
3. Publish ``/effort_controller/commands`` (Float64MultiArray, joint order = ``joints``; its
   CDR bytes written in place and published raw, :class:`aac_ros.cdr.Float64ArrayEncoder`) with
   ``layout.data_offset`` = :func:`~aac_ros.nodes.common.stamp_key` of the state's stamp (the
   lockstep handshake of ``sim_arm``; ros2_control ignores it).

A re-published state (same stamp as the last one) gets the same command again without
re-evaluating the policy. Watchdog (steady clock): no joint state for ``state_timeout`` →
``/diagnostics`` ``fault: no joint states`` and no commands; when states come back the
controller resumes (holding, or tracking a plan still in progress). Per tick the compute time
(callback entry to the command ready) and the callback time (to after the publish) are kept
in ring buffers; medians and p99 go to ``/diagnostics`` (``compute_*_us``, ``callback_*_us``).
"""
from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from aac_ros.cdr import Float64ArrayEncoder, JointStateDecoder
from aac_ros.errors import UserError
from aac_ros.nodes.common import (ERROR, LATCHED_QOS, OK, STATE_PUB_QOS, STATE_QOS, WARN,
                                  Diagnostics, JointStateView, OnDemandSimTime, declare,
                                  declare_cpu_affinity, declare_realtime_priority, load_model,
                                  non_negative, positive, run_node, stamp_key_ns, stamp_to_ns,
                                  steady_clock, topic_name)

RING = 4096  # compute-time samples kept for the statistics


class Controller(Node):
    """The AAC controller node (see the module docstring)."""

    NODE_NAME = "controller"
    PREFER_EVENTS_EXECUTOR = True  # see aac_ros.nodes.common.make_executor

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        urdf = declare(self, "urdf_path", "", "URDF of the arm ('' = config/human_arm.urdf)")
        joints = declare(self, "joints", [], "joint order of the commands ([] = URDF order)",
                         kind=list, item=str)
        dt = declare(self, "dt", 1e-3, "nominal tick, s (integral-state updates)", check=positive)
        self.state_timeout = declare(self, "state_timeout", 0.5, "watchdog: fault when no joint "
                                     "state arrived for this long (wall), s", check=positive)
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
        effort_scale = declare(self, "effort_scale", 1.0, "fraction of the URDF effort limits "
                               "used for saturation", check=positive)
        state_topic = declare(self, "joint_states_topic", "/joint_states", "subscribed state",
                              check=topic_name)
        cmd_topic = declare(self, "command_topic", "/effort_controller/commands",
                            "published torques", check=topic_name)
        policy_topic = declare(self, "policy_topic", "/aac/policy", "subscribed AAC policy "
                               "(transient local)", check=topic_name)
        diag_rate = declare(self, "diagnostics_rate", 1.0, "diagnostics rate, Hz", check=positive)
        self.realtime_priority = declare_realtime_priority(self)
        self.cpu_affinity = declare_cpu_affinity(self)

        from aac_ros.core import tick
        from aac_ros.core.model import TorqueMap
        from aac_ros.core.policy import PolicyTracker
        from aac_ros.core.riccati import ReachWeights, hold_gains

        t_warm = time.perf_counter()
        tick.warm_up()  # compile / load the per-tick kernels now, not on the first state
        t_warm = time.perf_counter() - t_warm

        self.model = load_model(urdf)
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
        self.tracker = PolicyTracker(n, K, dt=dt, hold_integral_limit=hlim)
        self.torque = TorqueMap(self.model, np.asarray(self.model.effort_limit) * effort_scale,
                                midstep_dt=dt if midstep else 0.0)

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
        self._cmd_bytes = self._cmd.payload()
        self._last_stamp_ns = -1
        self._compute_ns = np.zeros(RING, dtype=np.int64)   # state in -> command ready
        self._callback_ns = np.zeros(RING, dtype=np.int64)  # ... -> published
        self.ticks = 0
        self.republished_states = 0
        self.policies = 0
        self.bad_policies = 0
        self.last_policy_error = ""
        self.plan_id = -1
        self.fault = False
        self._ticks_at_check = 0
        self._silent_checks = 0

        self._cmd_pub = self.create_publisher(Float64MultiArray, cmd_topic, STATE_PUB_QOS)
        self.create_subscription(Float64MultiArray, policy_topic, self._on_policy, LATCHED_QOS)
        self.create_subscription(JointState, state_topic, self._on_state, STATE_QOS, raw=True)
        self.diag = Diagnostics(self, "aac_ros/controller")
        # the clock only stamps diagnostics: no callback per /clock message (sim time)
        self._sim_time = OnDemandSimTime(self)
        steady = steady_clock()
        self._check_period = self.state_timeout / 4.0
        self.create_timer(self._check_period, self._watchdog, clock=steady)
        self.create_timer(1.0 / diag_rate, self._publish_diagnostics, clock=steady)
        self.get_logger().info(f"controlling {n} joints ({', '.join(joints)}); hold gains "
                               f"K = [{K[0]:.4g}, {K[1]:.4g}, {K[2]:.4g}]; kernels ready in "
                               f"{t_warm:.2f} s")

    # ---- callbacks --------------------------------------------------------------------------
    def _on_policy(self, msg: Float64MultiArray) -> None:
        from aac_ros.core.policy import Policy

        try:
            policy = Policy.from_array(np.asarray(msg.data))
            self.tracker.set_policy(policy)
        except ValueError as exc:
            self.bad_policies += 1
            self.last_policy_error = str(exc)
            self.get_logger().error(f"rejected policy message: {exc}")
            self._sim_time.update()
            self.diag.publish(ERROR, f"bad policy: {exc}", {"bad_policies": self.bad_policies})
            return
        self.policies += 1
        self.plan_id = policy.plan_id
        self.get_logger().info(f"plan {policy.plan_id}: {policy.steps} steps from "
                               f"t = {policy.start_time:.3f} s")

    def _on_state(self, data: bytes) -> None:
        t0 = time.perf_counter_ns()
        dec = self._decoder
        if not dec.decode(data) and not self._decode_slowly(data):
            return
        t_ns = dec.stamp_ns
        if t_ns == self._last_stamp_ns:  # re-published state: same answer again
            self.republished_states += 1
            self._cmd_pub.publish(self._cmd_bytes)
            return
        u = self.tracker.acceleration(t_ns, self._q, self._v)
        tau = self.torque(self._q, self._v, u)
        cmd = self._cmd
        np.take(tau, self._cmd_order, out=cmd.values)
        cmd.set_data_offset(stamp_key_ns(t_ns))
        self._cmd_bytes = cmd.payload()
        t1 = time.perf_counter_ns()
        self._cmd_pub.publish(self._cmd_bytes)
        self._last_stamp_ns = t_ns
        slot = self.ticks % RING
        self._compute_ns[slot] = t1 - t0
        self._callback_ns[slot] = time.perf_counter_ns() - t0
        self.ticks += 1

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
        if self.ticks != self._ticks_at_check:
            self._ticks_at_check = self.ticks
            self._silent_checks = 0
            if self.fault:
                self.fault = False
                self.get_logger().info("joint states are back: resuming")
                self._publish_diagnostics()
            return
        self._silent_checks += 1
        if (not self.fault and self._silent_checks * self._check_period >= self.state_timeout
                and self.ticks > 0):
            self.fault = True
            self.get_logger().warn(f"no joint states for {self.state_timeout:g} s")
            self._publish_diagnostics()

    # ---- diagnostics ------------------------------------------------------------------------
    def compute_stats_us(self, publish: bool = False) -> tuple[float, float]:
        """Median and 99th percentile (µs, wall) per tick over the last ``RING`` ticks.

        Compute: callback entry (state message in hand) to the command ready — reading the
        state, the policy law, the torque map. With ``publish=True``: to after the DDS publish
        (serialisation and hand-over to the transport) instead.
        """
        k = min(self.ticks, RING)
        if k == 0:
            return float("nan"), float("nan")
        samples = (self._callback_ns if publish else self._compute_ns)[:k] * 1e-3
        return float(np.median(samples)), float(np.percentile(samples, 99))

    def close(self) -> None:
        """Destroy the on-demand ``/clock`` reader (called by ``run_node``)."""
        self._sim_time.destroy()

    def _publish_diagnostics(self) -> None:
        self._sim_time.update()
        med, p99 = self.compute_stats_us()
        cb_med, cb_p99 = self.compute_stats_us(publish=True)
        if self.fault:
            level, message = ERROR, "fault: no joint states"
        elif self.ticks == 0:
            level, message = WARN, "idle: waiting for joint states"
        else:
            mode = self.tracker.mode
            level, message = OK, mode
            if self.torque.saturated_last:
                level, message = WARN, f"{mode}; saturating {self.torque.saturated_last} joints"
        self.diag.publish(level, message, {
            "state": "fault" if self.fault else self.tracker.mode, "plan_id": self.plan_id,
            "step": self.tracker.step, "ticks": self.ticks,
            "saturation_count": self.torque.saturation_count,
            "saturated_last": self.torque.saturated_last,
            "compute_median_us": med, "compute_p99_us": p99,
            "callback_median_us": cb_med, "callback_p99_us": cb_p99,
            "realtime_priority": self.realtime_priority,
            "cpu_affinity": ",".join(map(str, self.cpu_affinity)) or "all",
            "policies": self.policies, "bad_policies": self.bad_policies,
            "republished_states": self.republished_states, "bad_states": self._state.bad,
        })


def main(args: list[str] | None = None) -> int:
    """Run the ``controller`` node."""
    return run_node(Controller, args)


if __name__ == "__main__":
    raise SystemExit(main())
