"""``sim_arm`` — the simulated arm: URDF rigid-body dynamics behind ros2_control-like topics.

Publishes ``/joint_states`` (position, velocity, effort = the torque applied during the step
that led to this state, ``header.stamp`` = simulation time) and subscribes to
``/effort_controller/commands`` (``std_msgs/Float64MultiArray``, one torque per joint in the
``joints`` order, N·m). The dynamics ``M(θ)θ̈ + C(θ,θ̇)θ̇ + g(θ) = τ (+ noise)`` are integrated
by :class:`aac_ros.core.simulate.Simulator` with a zero-order hold on τ over each step ``dt``.

Modes (parameter ``mode``):

``lockstep`` (default)
    Sim time is the simulator's own: at time t the node publishes ``/clock`` = t and the state
    at t, then waits for the command *for that state* (the controller copies
    :func:`~aac_ros.nodes.common.stamp_key` of the state's stamp into the command's
    ``layout.data_offset``; commands for another state are counted as ``stale_commands`` and
    ignored). On the matching command it steps once and publishes t + dt. Nothing depends on
    wall time, so a run is deterministic for a ``seed``. If no matching command arrives within
    ``lockstep_timeout`` (wall, steady clock) the same state is re-published (counted as
    ``republished``) — this is also how the loop starts once the controller has connected.
    **Back-pressure from the recorder:** while a recorder runs, the loop steps at most
    ``lockstep_recorder_window`` steps ahead of what it has written (its progress on
    :data:`~aac_ros.topics.RECORDER_PROGRESS`), so a slow recorder slows the loop
    and its bag misses nothing. A recorder that has not advanced for
    ``lockstep_recorder_timeout`` is left behind with a warning (its bag then counts the
    loss) and waited for again once it has caught up.
``realtime``
    A 1 kHz steady-clock loop in its own thread on absolute deadlines (:class:`_FixedRateLoop`;
    this node then uses neither sim time nor ``/clock``; stamps
    are the node's ROS clock). Each tick applies the latest command (zero-order hold), steps
    and publishes. A tick whose command is not the answer to the previous state is counted as
    late (an older answer arrived) or missing (none). Until the first command, and when no
    command at all (on time or late) has arrived for ``command_timeout``, the **safe action**
    is applied — gravity compensation plus joint
    damping, ``τ = g(θ) − d·M(θ)·θ̇`` (a damping *rate* d in 1/s, so that the decay is the same
    on heavy and light joints and the explicit integrator stays stable; clipped to the effort
    limits) — and reported on ``/diagnostics`` (level WARN, ``safe_action: true``) until
    commands come back.

Bad commands are never integrated:

* A command with a NaN or infinite torque is refused and counted (``nonfinite_commands``);
  /diagnostics reports level ERROR, ``reason: nonfinite_command``, until a finite command
  arrives (then the count stays in the values and the message, level WARN). In ``realtime``
  the safe action is applied from the next tick on (the last finite torque is not held: a
  controller that computed NaN is not trusted). In ``lockstep`` the sim does not step: sim
  time stands still at the state the command answered (nothing moves, which is the safe
  action in sim time) and the sim keeps waiting for a finite command *for that state*; the
  watchdog re-publishes the state every ``lockstep_timeout`` so a recovered controller can
  answer it.
* A finite torque beyond the URDF effort limit is clipped to the limit before integration,
  as a motor saturates (the published ``effort`` is the applied, clipped torque), and the
  command is counted (``clipped_commands``; level WARN).
* A command of the wrong length is counted (``bad_commands``; level ERROR) and ignored.
* If the integration diverges nevertheless (``FloatingPointError``) the sim stops stepping
  and reports ERROR ``stopped: ...`` (``reason: diverged``).

Parameters that can change at run time (``ros2 param set``; checked as at start-up, a bad
value is refused with a reason; they apply from the next tick): ``lockstep_max_rate``,
``command_timeout`` and ``safe_damping``. All others (``mode``, ``dt``, ``urdf_path``,
``integrator``, ``substeps``, ``noise_c``, ``friction``, ``seed``, the topics, ...) are
read-only: restart the node to change them (:func:`aac_ros.nodes.params.declare`).
"""
from __future__ import annotations

import struct
import threading
import time
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from aac_ros import topics
from aac_ros.cdr import ClockEncoder, Float64ArrayDecoder, JointStateEncoder
from aac_ros.errors import UserError
from aac_ros.nodes.common import (Diagnostics, ERROR, OK, PROGRESS_QOS, STATE_PUB_QOS, STATE_QOS,
                                  WARN, declare_model, refuse_second_stack, stamp_key_ns,
                                  steady_clock)
from aac_ros.nodes.params import (between, declare, declare_cpu_affinity, declare_realtime_priority,
                                  non_negative, one_of, positive, set_attribute, topic_name)
from aac_ros.nodes.runtime import quiet_on_shutdown, run_node


LATENCY_RING = 4096  # realtime: state → command latencies kept for the statistics


class SimArm(Node):
    """The simulated arm node (see the module docstring)."""

    NODE_NAME = "sim_arm"
    PREFER_EVENTS_EXECUTOR = True  # see aac_ros.nodes.runtime.make_executor

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.mode = declare(self, "mode", "lockstep", "lockstep: wait for the command of each "
                            "state (sim time, /clock); realtime: 1 kHz steady-clock loop",
                            check=one_of("lockstep", "realtime"), read_only=True)
        self.dt = declare(self, "dt", 1e-3, "integration step and publish period, s",
                          check=positive, read_only=True)
        integrator = declare(self, "integrator", "rk4", "rk4 or gl4 (implicit Gauss-Legendre)",
                             check=one_of("rk4", "gl4"))
        substeps = declare(self, "substeps", 1, "integrator substeps per dt", check=positive)
        noise_c = declare(self, "noise_c", 0.0, "additive acceleration noise c (rad/s^2 per "
                          "sqrt(Hz)): the velocity gets c*sqrt(dt)*N(0, I) per step",
                          check=non_negative)
        seed = declare(self, "seed", 0, "noise seed (deterministic runs)")
        q0 = declare(self, "initial_positions", [], "initial joint angles, rad, `joints` order "
                     "([] = all zero, clipped into the limits)", kind=list, item=float)
        friction = declare(self, "friction", 0.0, "viscous joint friction, N m s/rad",
                           check=non_negative)
        limit_stop = declare(self, "joint_limit_stop", True, "stiff spring-damper stop at the "
                             "URDF position limits")
        mismatch = self._declare_mismatch()
        self.lockstep_timeout = declare(self, "lockstep_timeout", 0.2, "lockstep: re-publish "
                                        "the state when its command has not arrived after this "
                                        "long (wall), s, in [0.001, 3600]",
                                        check=between(1e-3, 3600.0, "s"))
        max_rate = declare(self, "lockstep_max_rate", 0.0, "lockstep: at most this many ticks "
                           "per wall second (0 = as fast as the loop goes); pacing only, the "
                           "dynamics are unchanged; in [0, 1e6]",
                           check=between(0.0, 1e6, "Hz"),
                           on_change=self._set_max_rate)
        self._set_max_rate(max_rate)
        window = declare(self, "lockstep_recorder_window", 200, "lockstep: step at most this "
                         "many steps ahead of what a running recorder has written (back-"
                         "pressure: a slow recorder slows the loop and loses nothing); "
                         "0 = do not wait for a recorder", check=non_negative)
        self.recorder_timeout = declare(self, "lockstep_recorder_timeout", 5.0, "lockstep: "
                                        "stop waiting for a recorder whose progress has not "
                                        "advanced for this long (wall), s; waiting resumes "
                                        "when it has caught up; in [0.001, 3600]",
                                        check=between(1e-3, 3600.0, "s"))
        self.command_timeout = declare(self, "command_timeout", 0.05, "realtime: apply the safe "
                                       "action after this long without a fresh command, s, "
                                       "in [0.001, 60]", check=between(1e-3, 60.0, "s"),
                                       on_change=self._set_command_timeout)
        self.safe_damping = declare(self, "safe_damping", 10.0, "realtime safe action: "
                                    "damping rate d in tau = g(q) - d*M(q)*v, 1/s",
                                    check=non_negative,
                                    on_change=set_attribute(self, "safe_damping"))
        state_topic = declare(self, "joint_states_topic", topics.JOINT_STATES, "published state",
                              check=topic_name)
        cmd_topic = declare(self, "command_topic", topics.COMMANDS,
                            "subscribed torques (Float64MultiArray)", check=topic_name)
        diag_rate = declare(self, "diagnostics_rate", 1.0, "diagnostics rate, Hz, in "
                            "[0.01, 1000]", check=between(0.01, 1000.0, "Hz"))
        self.realtime_priority = declare_realtime_priority(self)
        self.cpu_affinity = declare_cpu_affinity(self)

        self.model, source = declare_model(self, read_description=False)
        self.get_logger().info(f"model: {source}")
        if declare(self, "publish_robot_description", True, "publish the URDF on "
                   "/robot_description (latched), as robot_state_publisher does"):
            self._publish_description()
        n = self.n = self.model.n
        if q0 and len(q0) != n:
            raise UserError(f"{self.NODE_NAME}: parameter 'initial_positions' has {len(q0)} "
                            f"values for {n} joints ({', '.join(self.model.joint_names)})")
        q_init = np.clip(np.asarray(q0 if q0 else np.zeros(n), float),
                         self.model.position_lower, self.model.position_upper)
        from aac_ros.core.simulate import Simulator

        try:
            self.sim = Simulator(self.model, dt=self.dt, integrator=integrator,
                                 substeps=substeps, noise_c=noise_c, seed=seed, q0=q_init,
                                 joint_limit_stop=limit_stop, friction=friction, **mismatch)
        except ValueError as exc:
            raise UserError(f"{self.NODE_NAME}: {exc}") from None
        if mismatch:
            self.get_logger().info("the simulated arm differs from the URDF the controller uses: "
                                   + ", ".join(f"{k}={v}" for k, v in mismatch.items()))
        self.effort_limit = np.asarray(self.model.effort_limit, float)

        # Preallocated buffers and the reused message (no per-tick allocation).
        self._tau = np.zeros(n)
        self._zeros = np.zeros(n)
        self._safe_acc = np.zeros(n)
        self._check = np.zeros(n, dtype=bool)  # command checks (finite, clipped)
        self._t_ns = 0
        self._dt_ns = int(round(self.dt * 1e9))
        # /joint_states and /clock are written into their CDR bytes and published raw
        js = JointState()
        js.name = list(self.model.joint_names)
        js.position = js.velocity = js.effort = [0.0] * n
        self._js = JointStateEncoder(js)
        self._clock_enc = ClockEncoder()  # (not _clock: rclpy.Node keeps its clock there)
        self._waiting_key = -1
        # lockstep back-pressure from the recorder (topics.RECORDER_PROGRESS)
        self._window_ns = int(window) * int(round(self.dt * 1e9))
        self._recorded_ns = -1          # the recorder's progress, -1 = none heard
        self._recorder_hold_since = 0.0  # wall time the loop began to wait, 0 = not waiting
        self._recorder_ignored = False   # timed out: not waited for until it catches up
        self.recorder_waits = 0
        self.recorder_wait_s = 0.0
        self.recorder_timeouts = 0

        # Counters for /diagnostics.
        self.ticks = 0
        self.republished = 0
        self.stale_commands = 0
        self.bad_commands = 0
        self.nonfinite_commands = 0
        self.nonfinite_active = False  # the last command was refused as non-finite
        self.clipped_commands = 0
        self.late_commands = 0
        self.missing_commands = 0
        self.overruns = 0
        self.safe_ticks = 0
        self.safe_active = False
        self.diverged = ""
        self._answered = False        # realtime: the last published state got its command
        self._published_ns = 0        # realtime: steady time the last state was published
        self._latency_ns = np.zeros(LATENCY_RING, dtype=np.int64)
        self._answers = 0             # realtime: states answered by their own command
        self.answered_within_dt = 0   # ... within dt of the state's publication
        self._last_command_tick = -1  # realtime: tick of the last valid command (on time or late)
        self._steps_seen = 0

        # one arm per state topic: another sim (or robot driver) publishing it is refused
        refuse_second_stack(self, state_topic, JointState, "sim_arm (or robot driver)")
        self._state_pub = self.create_publisher(JointState, state_topic, STATE_PUB_QOS)
        # commands are read from their CDR bytes (aac_ros.cdr; deserialiser as the fallback)
        self._cmd_decoder = Float64ArrayDecoder(n)
        # (SIGINT/SIGTERM can end the context mid-callback: quiet_on_shutdown)
        self._cmd_sub = self.create_subscription(Float64MultiArray, cmd_topic,
                                                 quiet_on_shutdown(self, self._on_command),
                                                 STATE_QOS, raw=True)
        self.diag = Diagnostics(self, topics.DIAG_SIM_ARM)
        self._steady = steady_clock()
        self._wall0 = time.perf_counter()
        self._ticks0 = 0
        if self.mode == "lockstep":
            if self.get_parameter("use_sim_time").value:
                raise UserError(f"{self.NODE_NAME}: use_sim_time must be false: in lockstep "
                                "this node is the /clock source")
            # deep writer history like /joint_states: a stalled recorder can still catch up
            self._clock_pub = self.create_publisher(Clock, topics.CLOCK, STATE_PUB_QOS)
            self._timer = self.create_timer(self.lockstep_timeout,
                                            quiet_on_shutdown(self, self._lockstep_watchdog),
                                            clock=self._steady)
            if self._window_ns:
                self.create_subscription(Clock, topics.RECORDER_PROGRESS,
                                         quiet_on_shutdown(self, self._on_recorder_progress),
                                         PROGRESS_QOS, raw=True)
                self._hold_timer = self.create_timer(
                    0.05, quiet_on_shutdown(self, self._check_recorder_hold), clock=self._steady)
            self._publish_state()
        else:
            if self.get_parameter("use_sim_time").value:
                raise UserError(f"{self.NODE_NAME}: use_sim_time must be false in realtime mode "
                                "(the loop runs on the steady clock)")
            self._clock_pub = None
            self._set_command_timeout(self.command_timeout)  # -> _timeout_ticks
            self._last_tick_wall = 0.0
            self._timer = _FixedRateLoop(self._realtime_tick, int(round(self.dt * 1e9)),
                                         self.context)
            self._timer.start()
        self._diag_timer = self.create_timer(1.0 / diag_rate,
                                             quiet_on_shutdown(self, self._publish_diagnostics),
                                             clock=self._steady)
        self.get_logger().info(
            f"{self.mode} simulation of {n} joints ({', '.join(self.model.joint_names)}), "
            f"dt={self.dt:g} s, noise c={noise_c:g}, seed={seed}")

    def _declare_mismatch(self) -> dict[str, Any]:
        """Model mismatch and disturbances of the simulated arm (the controller and planner
        keep the URDF): :class:`aac_ros.core.simulate.Simulator` options that differ from
        their defaults."""
        from aac_ros.core.simulate import Push

        floats = {"kind": list, "item": float}
        scale = declare(self, "mass_scale", [], "factor on each body's mass and inertia "
                        "([] = 1; one value = every body; else one per joint)", **floats)
        payload = declare(self, "payload_mass", 0.0, "point mass at the hand, kg",
                          check=non_negative)
        offset = declare(self, "payload_offset", [0.0, 0.0, 0.0], "payload position from the "
                         "hand frame, m, hand axes", **floats)
        coulomb = declare(self, "coulomb_friction", [], "Coulomb friction / stiction, N m "
                          "([] = none; one value = every joint; else one per joint)", **floats)
        frames = declare(self, "push_frames", [], "pushes: frame of each", kind=list, item=str)
        forces = declare(self, "push_forces", [], "pushes: force, 3 values each, N, world "
                         "axes", **floats)
        torques = declare(self, "push_torques", [], "pushes: torque, 3 values each, N m, world "
                          "axes ([] = none)", **floats)
        starts = declare(self, "push_starts", [], "pushes: start, sim time s", **floats)
        durations = declare(self, "push_durations", [], "pushes: duration, s", **floats)
        out: dict[str, Any] = {}
        if scale:
            out["mass_scale"] = scale[0] if len(scale) == 1 else np.asarray(scale)
        if payload:
            out["payload_mass"] = payload
            out["payload_offset"] = np.asarray(offset)
        if coulomb:
            out["coulomb_friction"] = coulomb[0] if len(coulomb) == 1 else np.asarray(coulomb)
        k = len(frames)
        if (len(forces), len(starts), len(durations)) != (3 * k, k, k) or (
                torques and len(torques) != 3 * k):
            raise UserError(f"{self.NODE_NAME}: pushes: push_frames ({k}) needs 3 push_forces, "
                            "one push_starts and one push_durations value each (and 3 "
                            "push_torques each, if any)")
        if k:
            out["pushes"] = [Push(frames[i], forces[3 * i:3 * i + 3], starts[i], durations[i],
                                  torques[3 * i:3 * i + 3] if torques else (0.0, 0.0, 0.0))
                             for i in range(k)]
        return out

    def _publish_description(self) -> None:
        """The URDF text on ``/robot_description`` (std_msgs/String, transient local)."""
        from pathlib import Path

        from std_msgs.msg import String

        from aac_ros.nodes.common import DESCRIPTION_QOS
        from aac_ros.paths import config_path

        path = self.get_parameter("urdf_path").value or str(config_path("human_arm.urdf"))
        self._description_pub = self.create_publisher(String, topics.ROBOT_DESCRIPTION,
                                                      DESCRIPTION_QOS)
        self._description_pub.publish(String(data=Path(path).read_text()))

    # ---- run-time parameter changes (declare(..., on_change=...)) ----------------------------
    def _set_max_rate(self, max_rate: float) -> None:
        """Pace lockstep at ``max_rate`` ticks per wall second (0 = unpaced) from now on."""
        self._pace_ns = int(round(1e9 / max_rate)) if max_rate > 0 else 0
        self._next_ns = 0  # restart the schedule

    def _set_command_timeout(self, timeout: float) -> None:
        """Apply the safe action after ``timeout`` s without a command (realtime) from now on."""
        self.command_timeout = timeout
        self._timeout_ticks = max(1, int(round(timeout / self.dt)))

    # ---- state publication ------------------------------------------------------------------
    def _publish_state(self) -> None:
        js = self._js
        lockstep = self.mode == "lockstep"
        t_ns = self._t_ns if lockstep else self.get_clock().now().nanoseconds
        js.set_stamp_ns(t_ns)
        js.position[:] = self.sim.q
        js.velocity[:] = self.sim.v
        js.effort[:] = self.sim.last_tau
        self._waiting_key = stamp_key_ns(t_ns)
        self._state_pub.publish(js.payload())
        self._published_ns = time.monotonic_ns()  # realtime: state → command latency
        if lockstep:  # after the state: the controller computes while /clock goes out
            self._clock_pub.publish(self._clock_enc.payload(t_ns))

    # ---- commands ---------------------------------------------------------------------------
    def _on_command(self, raw: bytes) -> None:
        dec = self._cmd_decoder
        if not dec.decode(raw) and not self._decode_slowly(raw):
            self.bad_commands += 1
            return
        if not np.isfinite(dec.data, out=self._check).all():
            self._refuse_nonfinite()
            return
        if dec.data_offset != self._waiting_key:
            if self.mode == "lockstep":  # an answer to another state: ignore
                self.stale_commands += 1
                return
            self.late_commands += 1  # realtime: an answer to an older state; still the latest
        else:
            if not self._answered and self.mode == "realtime":
                latency = time.monotonic_ns() - self._published_ns
                self._latency_ns[self._answers % LATENCY_RING] = latency
                self._answers += 1
                if latency <= self._dt_ns:
                    self.answered_within_dt += 1
            self._answered = True
        self._last_command_tick = self.ticks  # any valid command: the controller is alive
        self._apply_command(dec.data)
        if self.nonfinite_active:  # a finite command again: the fault is over
            self.nonfinite_active = False
            self._publish_diagnostics()
        if self.mode == "lockstep":
            self._waiting_key = -1
            if self._window_ns and self._t_ns - self._recorded_ns >= self._window_ns \
                    and self._recorded_ns >= 0 and not self._recorder_ignored:
                self._hold_for_recorder()  # the step is taken when the recorder catches up
                return
            self._lockstep_advance()

    def _lockstep_advance(self) -> None:
        """Lockstep: one step with the held command, then publish the next state."""
        if not self._step():
            return
        self._t_ns += self._dt_ns
        self.ticks += 1
        if self._pace_ns:
            self._pace()
        self._publish_state()

    # ---- lockstep back-pressure from the recorder -------------------------------------------
    def _on_recorder_progress(self, raw: bytes) -> None:
        """The recorder has written ``/clock`` and ``/joint_states`` up to this stamp."""
        if len(raw) < 12:
            return
        sec, nsec = struct.unpack_from("<iI" if raw[1] == 0x01 else ">iI", raw, 4)
        self._recorded_ns = sec * 1_000_000_000 + nsec
        if self._recorder_ignored and self._t_ns - self._recorded_ns < self._window_ns:
            self._recorder_ignored = False  # caught up: wait for it again
        if self._recorder_hold_since and self._t_ns - self._recorded_ns < self._window_ns:
            self._release_recorder_hold()

    def _hold_for_recorder(self) -> None:
        """The recorder is a window behind: wait (it is not waited for if it has gone)."""
        if self._progress_publishers() == 0:
            self._recorded_ns = -1  # no recorder any more
            self._lockstep_advance()
            return
        self.recorder_waits += 1
        self._recorder_hold_since = time.monotonic()

    def _release_recorder_hold(self) -> None:
        self.recorder_wait_s += time.monotonic() - self._recorder_hold_since
        self._recorder_hold_since = 0.0
        self._lockstep_advance()

    def _check_recorder_hold(self) -> None:
        """Timer: stop waiting for a recorder that has gone or stopped advancing."""
        if not self._recorder_hold_since:
            return
        waited = time.monotonic() - self._recorder_hold_since
        if self._progress_publishers() == 0:
            self._recorded_ns = -1
        elif waited < self.recorder_timeout:
            return
        else:
            self.recorder_timeouts += 1
            self._recorder_ignored = True
            self.get_logger().warning(
                f"lockstep: the recorder has not advanced for {waited:.1f} s "
                f"({(self._t_ns - self._recorded_ns) / self._dt_ns:.0f} steps behind): "
                "stepping on without it until it catches up (its bag may miss messages)")
        self._release_recorder_hold()

    def _progress_publishers(self) -> int:
        return self.count_publishers(topics.RECORDER_PROGRESS)

    def _apply_command(self, tau: np.ndarray) -> None:
        """Take a finite command: clipped to the effort limits into the held torque."""
        lim = self.effort_limit
        np.clip(tau, -lim, lim, out=self._tau)
        if np.not_equal(self._tau, tau, out=self._check).any():
            self.clipped_commands += 1  # a motor saturates; counted, reported as WARN

    def _refuse_nonfinite(self) -> None:
        """A command with NaN/inf: never integrated (see the module docstring).

        Realtime: ``nonfinite_active`` makes the next ticks apply the safe action. Lockstep:
        no step; the state stays the one waited on (``_waiting_key``), the watchdog
        re-publishes it. The first refusal is reported at once (ERROR).
        """
        self.nonfinite_commands += 1
        if not self.nonfinite_active:
            self.nonfinite_active = True
            self.get_logger().error(
                "refused a command with a non-finite torque (NaN/inf): "
                + ("holding the state until a finite command for it arrives"
                   if self.mode == "lockstep" else "safe action until a finite command arrives"))
            self._publish_diagnostics()

    def _decode_slowly(self, raw: bytes) -> bool:
        """The regular deserialiser, for what the CDR fast path refuses (e.g. big-endian)."""
        try:
            msg = deserialize_message(raw, Float64MultiArray)
        except Exception:  # noqa: BLE001 - rclpy raises assorted errors on bad bytes
            return False
        if len(msg.data) != self.n:
            return False
        self._cmd_decoder.data[:] = msg.data
        self._cmd_decoder.data_offset = int(msg.layout.data_offset)
        return True

    def _pace(self) -> None:
        """Hold the lockstep loop to ``lockstep_max_rate`` (sleeps; lockstep only)."""
        now = time.perf_counter_ns()
        if self._next_ns == 0 or now - self._next_ns > 100 * self._pace_ns:
            self._next_ns = now  # (re)start the schedule after a stall
        self._next_ns += self._pace_ns
        wait = self._next_ns - now
        if wait > 0:
            time.sleep(wait * 1e-9)

    def close(self) -> None:
        """Stop the real-time loop thread (called by ``run_node``)."""
        if self.mode == "realtime":
            self._timer.cancel()
            self._timer.join(1.0)

    def summary(self) -> str:
        """One line: how far the run got and what the loop had to do about it (``run_node``
        prints it on stderr at exit)."""
        t = self._t_ns * 1e-9 if self.mode == "lockstep" else self.sim.t
        line = (f"sim_arm: stopped at t = {t:.3f} s ({self.mode}, {self.ticks} steps): "
                f"{self.republished} states re-published, {self.nonfinite_commands} non-finite "
                f"commands refused, {self.clipped_commands} clipped, {self.bad_commands} of "
                f"wrong length")
        if self.mode == "lockstep":
            line += (f", {self.recorder_waits} waits for the recorder "
                     f"({self.recorder_wait_s:.1f} s), {self.recorder_timeouts} timeouts")
        else:
            line += (f", {self.missing_commands} states unanswered, "
                     f"{self.safe_ticks} ticks of safe action")
        return line + (f"; {self.diverged}" if self.diverged else "")

    def _lockstep_watchdog(self) -> None:
        if self._recorder_hold_since:  # waiting for the recorder, not for a command
            self._steps_seen = self.ticks
            return
        if self.ticks == self._steps_seen:  # no step since the last check: re-publish
            self.republished += 1
            self._publish_state()
        self._steps_seen = self.ticks

    # ---- real time --------------------------------------------------------------------------
    def _realtime_tick(self) -> None:
        if not self.context.ok():  # a last timer event during shutdown
            return
        now = time.perf_counter()
        if self._last_tick_wall and now - self._last_tick_wall > 1.5 * self.dt:
            self.overruns += 1
        self._last_tick_wall = now
        if self.ticks > 0 and not self._answered:
            self.missing_commands += 1
        self._answered = False
        if (self._last_command_tick < 0 or self.nonfinite_active
                or self.ticks - self._last_command_tick >= self._timeout_ticks):
            # Safe action: gravity compensation + joint damping (allocates; fault path only).
            np.multiply(self.sim.v, -self.safe_damping, out=self._safe_acc)
            np.clip(self.model.inverse_dynamics(self.sim.q, self._zeros, self._safe_acc),
                    -self.effort_limit, self.effort_limit, out=self._tau)
            self.safe_ticks += 1
            if not self.safe_active:
                self.safe_active = True
                self._publish_diagnostics()
        elif self.safe_active:
            self.safe_active = False
            self._publish_diagnostics()
        if not self._step():
            return
        self.ticks += 1
        self._publish_state()

    def _step(self) -> bool:
        """One simulator step; on divergence stop the loop and report it (False)."""
        if self.diverged:
            return False
        try:
            self.sim.step(self._tau)
        except FloatingPointError as exc:
            self.diverged = str(exc)
            self.get_logger().error(f"simulation stopped: {exc}")
            self._timer.cancel()
            self._publish_diagnostics()
            return False
        return True

    # ---- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        k = min(self._answers, LATENCY_RING)
        lat_med = lat_p99 = float("nan")
        if k:
            lat = self._latency_ns[:k] * 1e-3
            lat_med, lat_p99 = float(np.median(lat)), float(np.percentile(lat, 99))
        wall = time.perf_counter()
        rate = (self.ticks - self._ticks0) / max(wall - self._wall0, 1e-9)
        self._wall0, self._ticks0 = wall, self.ticks
        reason = ""  # what is wrong now, for programs (as the planner's rejections)
        if self.mode == "lockstep":
            level = OK
            message = "lockstep: running" if self.ticks else "lockstep: waiting for commands"
        elif self.safe_active:
            level, reason = WARN, "no_command"
            message = (f"realtime: safe action (gravity compensation + damping), no command "
                       f"for {self.command_timeout:g} s")
        else:
            level, message = OK, "realtime: running"
        if self.nonfinite_active:
            level, reason = ERROR, "nonfinite_command"
            message = (f"{self.mode}: refused a command with a non-finite torque (NaN/inf); "
                       + (f"holding the state at t = {self._t_ns * 1e-9:.3f} s until a finite "
                          "command for it arrives" if self.mode == "lockstep" else
                          "safe action (gravity compensation + damping) until a finite command "
                          "arrives"))
        elif self.nonfinite_commands:
            level = max(level, WARN)
            message = f"{message}; {self.nonfinite_commands} non-finite commands refused"
        if self.clipped_commands:
            level = max(level, WARN)
            message = f"{message}; {self.clipped_commands} commands clipped to the effort limits"
        if self.diverged:
            level, message, reason = ERROR, f"stopped: {self.diverged}", "diverged"
        elif self.bad_commands:
            level, message = ERROR, f"{message}; {self.bad_commands} commands of wrong length"
            reason = reason or "bad_command"
        values: dict[str, Any] = {
            "mode": self.mode, "sim_time": self._t_ns * 1e-9 if self.mode == "lockstep"
            else self.sim.t, "ticks": self.ticks, "rate_hz": rate,
            "republished": self.republished, "stale_commands": self.stale_commands,
            "recorder_waits": self.recorder_waits, "recorder_wait_s": self.recorder_wait_s,
            "recorder_timeouts": self.recorder_timeouts,
            "bad_commands": self.bad_commands, "nonfinite_commands": self.nonfinite_commands,
            "clipped_commands": self.clipped_commands, "reason": reason,
            "late_commands": self.late_commands,
            "missing_commands": self.missing_commands, "overruns": self.overruns,
            "safe_action": self.safe_active, "safe_action_ticks": self.safe_ticks,
            "answered_within_dt": self.answered_within_dt,
            "latency_median_us": lat_med, "latency_p99_us": lat_p99,
            "realtime_priority": self.realtime_priority,
            "cpu_affinity": ",".join(map(str, self.cpu_affinity)) or "all",
        }
        self.diag.publish(level, message, values)


class _FixedRateLoop(threading.Thread):
    """Calls ``tick`` every ``period_ns`` on absolute steady-clock deadlines (real-time mode).

    As ros2_control's control loop does (``next += period; sleep_until(next)``), and unlike
    a ROS timer, lateness does not accumulate into the rate: a 1 ms rclpy timer here ran at
    ~920 Hz because each period started when the previous callback had been *run*. A tick
    more than one period late is skipped (the next deadline in the future is used; the tick
    body counts the gap as an overrun). The thread inherits the process's scheduling (see
    ``realtime_priority``); it stops with :meth:`cancel` or when the context shuts down.
    """

    def __init__(self, tick, period_ns: int, context) -> None:
        super().__init__(name="sim_arm_realtime_loop", daemon=True)
        self._tick, self._period, self._context = tick, int(period_ns), context
        self._stop_event = threading.Event()

    def cancel(self) -> None:
        """Stop after the current tick (what ``Timer.cancel`` does for the lockstep timer)."""
        self._stop_event.set()

    def run(self) -> None:
        period = self._period
        deadline = time.monotonic_ns() + period
        while not self._stop_event.is_set() and self._context.ok():
            wait = deadline - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)
            if self._stop_event.is_set() or not self._context.ok():
                break
            try:
                self._tick()
            except Exception:  # noqa: BLE001
                if self._context.ok():
                    raise
                break  # SIGINT/SIGTERM shut the context down during this tick's publish
            deadline += period
            late = time.monotonic_ns() - deadline
            if late > period:  # more than a whole period behind: skip, do not burst
                deadline += (late // period) * period


def main(args: list[str] | None = None) -> int:
    """Run the ``sim_arm`` node (``ros2 run aac_ros sim_arm`` / ``aac-ros run sim_arm``)."""
    return run_node(SimArm, args)


if __name__ == "__main__":
    raise SystemExit(main())
