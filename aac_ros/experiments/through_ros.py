"""``--through-ros``: the study's evaluation trials through the node stack in lockstep.

Every evaluation trial (the ones Table I and the figures are made of) runs on real node
processes over real DDS, in lockstep (``sim_arm`` steps only when the command for its
current state has arrived, so a run is deterministic for a seed):

* ``sim_arm`` is started per trial (``python -m aac_ros.cli run sim_arm``), with the trial's
  start posture (``initial_positions``), noise ``noise_c`` and ``seed``, so that every trial
  starts at rest at t = 0 with the same noise sequence as the in-process trial of that seed.
* **AAC**: the ``planner`` process gets the move as a goal (one target pair: end angles at the
  flight time, start "now" = sim time 0, while the sim waits at t = 0 for its first command).
  Once it has acknowledged the goal, the ``controller`` process is started with
  ``wait_for_plan``; it receives the (transient-local) policy and answers the sim's states from
  then on (the sim re-publishes its t = 0 state until the first command). The AAC weights and
  ``dt`` come from the experiment config (``-p`` overrides of ``config/planner.yaml``), and so
  does the controller's ``torque_at_midstep``.
* **CTC, CTC/MJ**: there is no CTC node in the package. An rclpy node inside this process
  answers each joint state with the CTC torque (:class:`aac_ros.core.baselines.CTC`) on
  ``/effort_controller/commands``, using the same lockstep handshake as the controller node.

A trial's node processes are an :class:`aac_ros.procs.NodeGroup` (the package's process
supervisor, as for ``aac-ros up``): each with ``--params-file config/EXE.yaml`` and the trial's
``-p`` overrides, its log in a temporary directory (a dead node is reported with its last
stderr line), stopped at the end of the trial (SIGINT, then SIGTERM, then SIGKILL).

The trial's angles are the received ``/joint_states`` positions at stamps ``k·dt``, and its
torques are their ``effort`` (the torque applied over the step that led to the state). The
measures are then computed exactly as in-process. The gain search and the AAC q-scale front
(training seeds) still run in-process: they are tuning, not the product.

Cost: a few seconds of process start-up per trial, so ``--through-ros`` takes several times
longer than the in-process run (the full default has 360 evaluation trials).
"""
from __future__ import annotations

import math
import os
import random
import shutil
import tempfile
import time
from typing import Any, Sequence

import numpy as np

from aac_ros import topics
from aac_ros.procs import NodeGroup


#: Wall-clock limits (s) for one trial's steps.
START_TIMEOUT = 60.0
RUN_TIMEOUT = 300.0
#: Attempts per AAC trial (a trial is redone if the controller answered t = 0 with anything but
#: the plan; with ``wait_for_plan`` it does not answer before it has taken the policy).
MAX_ATTEMPTS = 4


def make_runner(model: Any, settings: Any, local: Any) -> Any:
    """A trial runner that drives the node stack; ``local`` (a
    :class:`~aac_ros.experiments.flash_hogan.TrialRunner`) runs the other trials in-process."""
    return RosTrialRunner(model, settings, local)


def _fmt_list(values: Sequence[float]) -> str:
    return "[" + ",".join(repr(float(v)) for v in values) + "]"


def sim_params(options: dict | None) -> dict[str, str]:
    """``sim_arm`` parameters for :class:`~aac_ros.core.simulate.Simulator` mismatch options
    (``mass_scale``, ``payload_mass``/``payload_offset``, ``friction``, ``coulomb_friction``,
    ``pushes``)."""
    o = dict(options or {})
    out: dict[str, str] = {}
    for key in ("mass_scale", "coulomb_friction"):
        if key in o:
            out[key] = _fmt_list(np.atleast_1d(np.asarray(o.pop(key), float)))
    for key in ("payload_mass", "friction"):
        if key in o:
            out[key] = repr(float(o.pop(key)))
    if "payload_offset" in o:
        out["payload_offset"] = _fmt_list(o.pop("payload_offset"))
    pushes = list(o.pop("pushes", ()))
    if pushes:
        out["push_frames"] = "[" + ",".join(f"'{p.frame}'" for p in pushes) + "]"
        out["push_forces"] = _fmt_list([f for p in pushes for f in p.force])
        out["push_torques"] = _fmt_list([f for p in pushes for f in p.torque])
        out["push_starts"] = _fmt_list([p.start for p in pushes])
        out["push_durations"] = _fmt_list([p.duration for p in pushes])
    if o:
        raise ValueError(f"--through-ros: no sim_arm parameter for {sorted(o)}")
    return out


class RosTrialRunner:
    """:class:`~aac_ros.experiments.flash_hogan.TrialRunner` whose evaluation trials
    (``keep=True``) run through the node stack; other trials run in-process."""

    def __init__(self, model: Any, settings: Any, local: Any) -> None:
        import rclpy
        from std_msgs.msg import Float64MultiArray

        from aac_ros.nodes.common import STATE_QOS
        from aac_ros.nodes.send_goal import GoalClient
        from aac_ros.paths import ensure_ament_prefix

        ensure_ament_prefix()
        # an isolated ROS graph unless the caller chose one
        os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 200)))
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.env = dict(os.environ)
        # node logs of the current trial (overwritten by the next; removed by close())
        self.log_dir = tempfile.mkdtemp(prefix="aac_ros_through_ros_")
        self.local = local
        self.model = model
        self.s = settings
        self.trials_through_ros = 0
        self.retries = 0
        if not rclpy.ok():
            rclpy.init(args=[])
        self._rclpy = rclpy
        self.node = rclpy.create_node("aac_flash_hogan")
        self.client = GoalClient(self.node, on_state=self._on_state)
        self._cmd_pub = self.node.create_publisher(Float64MultiArray,
                                                   topics.COMMANDS, STATE_QOS)
        self._cmd = Float64MultiArray()
        self._cmd.data = [0.0] * model.n
        self._dt_ns = int(round(settings.dt * 1e9))
        self._reset(None, 0)

    # ---------------------------------------------------------------- recording + CTC answer
    def _reset(self, ctc: Any, steps: int) -> None:
        self._ctc = ctc
        self._steps = steps
        n = self.model.n
        self._Q = np.full((steps + 1, n), np.nan)
        self._TAU = np.full((steps + 1, n), np.nan)   # effort of state k = torque over step k-1
        self._last_key = -1
        self._max_k = -1

    def _on_state(self, msg: Any) -> None:
        from aac_ros.nodes.common import stamp_key, stamp_to_ns

        k = int(round(stamp_to_ns(msg.header.stamp) / self._dt_ns))
        if 0 <= k <= self._steps:
            self._Q[k] = msg.position
            self._TAU[k] = msg.effort
            self._max_k = max(self._max_k, k)
        if self._ctc is None:
            return
        key = stamp_key(msg.header.stamp)
        if key != self._last_key:            # a re-published state gets the same command
            self._cmd.data = [float(x) for x in self._ctc.step(k, np.asarray(msg.position),
                                                               np.asarray(msg.velocity))]
            self._last_key = key
        self._cmd.layout.data_offset = key
        self._cmd_pub.publish(self._cmd)

    # ---------------------------------------------------------------- one trial
    def run(self, controller: str, move: Any, noise: float, seed: int, *,
            gains: Sequence[float] | None = None, q_scale: float = 1.0, keep: bool = False,
            nograv: bool = True, sim_options: dict | None = None) -> Any:
        """One trial; through the node stack when ``keep`` (evaluation), else in-process.
        ``sim_options``: model mismatch of the simulated arm (:func:`sim_params`)."""
        if not keep:
            return self.local.run(controller, move, noise, seed, gains=gains, q_scale=q_scale,
                                  keep=keep, nograv=nograv, sim_options=sim_options)
        for _attempt in range(MAX_ATTEMPTS):
            self._run_once(controller, move, noise, seed, gains, q_scale,
                           sim_params(sim_options))
            if controller != "aac" or self._plan_entered_at_step0(move, q_scale):
                break
            self.retries += 1      # the controller held at t = 0 (policy not there yet): redo
        else:
            raise RuntimeError(f"--through-ros: the controller did not start the plan at t = 0 "
                               f"in {MAX_ATTEMPTS} attempts ({move.name}, seed {seed})")
        self.trials_through_ros += 1
        Q = self._Q
        TAU = self._TAU[1:]
        if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(TAU))):
            missing = int(np.sum(~np.isfinite(Q[:, 0])))
            raise RuntimeError(f"--through-ros: {missing} joint states of trial {controller} "
                               f"{move.name} seed {seed} were not received")
        limit = self.model.effort_limit
        saturated = int(np.sum(np.abs(TAU) >= limit * (1 - 1e-12)))
        return self.local.finish(controller, move, noise, seed, Q.copy(), TAU.copy(), saturated,
                                 keep=True, nograv=nograv)

    def _run_once(self, controller: str, move: Any, noise: float, seed: int,
                  gains: Sequence[float] | None, q_scale: float,
                  mismatch: dict[str, str] | None = None) -> None:
        s = self.s
        steps = move.steps
        ctc = None if controller == "aac" else self.local.ctc_controller(controller, move, gains)
        self._reset(ctc, steps)
        procs = NodeGroup(log_dir=self.log_dir, env=self.env, params_file=True)
        try:
            procs.start("sim_arm", {"mode": "lockstep", "noise_c": repr(float(noise)),
                                    "seed": str(int(seed)), "dt": repr(s.dt),
                                    "integrator": s.integrator, "lockstep_timeout": "0.5",
                                    "initial_positions": _fmt_list(move.q_start),
                                    **(mismatch or {})})
            if controller == "aac":
                self._start_aac(procs, move, q_scale)
            ok = self.client.wait_until(lambda: self._max_k >= steps or procs.dead(), RUN_TIMEOUT)
            if procs.dead() or not ok:
                raise RuntimeError(f"--through-ros: trial {controller} {move.name} seed {seed} "
                                   f"did not finish ({procs.describe_dead() or 'timeout'})")
        finally:
            procs.stop()
            self._ctc = None

    def _plan_entered_at_step0(self, move: Any, q_scale: float) -> bool:
        """Whether the torque applied over step 0 is the plan's (not the holding regulator's):
        ``rnea(θ0, θ̇0, w1_0 + w2_0 x0)``, at the measured or the mid-step state."""
        from aac_ros.core.model import TorqueMap

        policy, _ = self.local.aac_policy(move, q_scale)
        q0 = self._Q[0]
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(self._TAU[1]))):
            return False
        n = self.model.n
        x0 = np.concatenate([q0, np.zeros(n), np.zeros(n)])
        u0 = policy.w1[0] + policy.w2[0] @ x0
        applied = self._TAU[1]
        for h in (0.0, self.s.dt):
            tau = TorqueMap(self.model, midstep_dt=h)(q0, np.zeros(n), u0)
            if np.allclose(applied, tau, rtol=1e-9, atol=1e-9):
                return True
        return False

    def _start_aac(self, procs: NodeGroup, move: Any, q_scale: float) -> None:
        s = self.s
        a = s.aac
        sim_time = {"use_sim_time": "true"}
        procs.start("planner", {**sim_time, "dt": repr(s.dt), "task_window": repr(s.window),
                                "p_angle": repr(a["p_angle"]), "p_integral": repr(a["p_integral"]),
                                "p_velocity": repr(a["p_velocity"]),
                                "q": repr(a["q"] * q_scale)})
        end = time.monotonic() + START_TIMEOUT
        attempt = 0
        while True:
            if procs.dead():
                raise RuntimeError(f"--through-ros: {procs.describe_dead()}")
            if time.monotonic() > end:
                raise RuntimeError("--through-ros: the planner did not accept the goal within "
                                   f"{START_TIMEOUT:g} s")
            if not self.client.wait_for_planner(1.0):
                continue
            attempt += 1
            gid = f"{move.name}-{self.trials_through_ros}-{attempt}"
            ack = self.client.send(gid, self.model.joint_names, [move.q_end], [move.flight],
                                   0, timeout=5.0)
            if ack is not None and ack.accepted:
                start = float(ack.values.get("start_time", "nan"))
                if not (math.isfinite(start) and abs(start) < 0.5 * s.dt):
                    raise RuntimeError(f"--through-ros: the plan starts at {start} s, "
                                       "expected sim time 0")
                break
            self.client.spin_for(0.3)       # e.g. "no joint state received yet": retry
        # wait_for_plan: the sim's t = 0 state is answered only once the policy is taken
        procs.start("controller", {**sim_time, "dt": repr(s.dt), "wait_for_plan": "true",
                                   "torque_at_midstep":
                                   "true" if s.aac["torque_at_midstep"] else "false"})

    def close(self) -> None:
        try:
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown()
            shutil.rmtree(self.log_dir, ignore_errors=True)

    # in-process parts used by the study directly
    def aac_policy(self, move: Any, q_scale: float = 1.0) -> Any:
        return self.local.aac_policy(move, q_scale)
