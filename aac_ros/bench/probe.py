"""The benchmarks' and tests' window on a running stack: :class:`Probe`, an rclpy node that
records what the stack publishes and sends goals.

:class:`Probe` spins in a background thread (own context) and records ``/diagnostics``,
``/joint_states``, commands, policies and plans as they arrive, and can publish goals. It
measures wall time with ``time.perf_counter``: it is a benchmark/test instrument, not a node
of the product. :func:`isolate_domain` gives a benchmark a private ROS domain;
:func:`random_goal` a reachable random posture.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from aac_ros import topics


@dataclass
class Status:
    """One received ``DiagnosticStatus``."""

    wall: float
    stamp_ns: int
    name: str
    level: int
    message: str
    values: dict[str, str]


@dataclass
class PolicyInfo:
    """Header of one received ``/aac/policy`` message."""

    wall: float
    plan_id: int
    start_ns: int
    dt: float
    n: int
    steps: int
    final_target: np.ndarray
    data: np.ndarray | None = None


class Probe:
    """A recording rclpy node in a background thread (its own context).

    Parameters
    ----------
    name
        Node name.
    joint_states, commands, policies, plans
        Subscribe to ``/joint_states``, ``/effort_controller/commands``, ``/aac/policy``,
        ``/aac/plan`` (diagnostics are always recorded).
    keep_policy_data
        Keep the full policy array of each received plan.
    answer
        Stand-in controller (for tests of the sim and the recorder only): answer every joint
        state with a zero-torque command carrying the state's stamp key, so a lockstep sim
        advances.
    clock
        Subscribe to ``/clock`` (best effort, latest only) so :meth:`stamp_ns` follows sim time
        without the cost of deserialising every joint state.
    """

    def __init__(self, name: str = "aac_probe", *, joint_states: bool = True,
                 commands: bool = True, policies: bool = True, plans: bool = False,
                 keep_policy_data: bool = False,
                 answer: bool = False, clock: bool = False,
                 state_topic: str = topics.JOINT_STATES,
                 command_topic: str = topics.COMMANDS) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from aac_ros.nodes.common import DIAG_QOS, GOAL_QOS, LATCHED_QOS, STATE_QOS
        from aac_ros.paths import ensure_ament_prefix

        # deep reader queues: a probe in a busy Python process must not drop samples itself
        deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)

        ensure_ament_prefix()
        self._rclpy = rclpy
        self.lock = threading.Lock()
        self.statuses: list[Status] = []
        self.status_counts: dict[str, int] = defaultdict(int)
        self.js_count = 0
        self.js_stamp_ns = -1
        self.js_position: np.ndarray | None = None
        self.js_velocity: np.ndarray | None = None
        self.js_names: list[str] = []
        self.js_log: list[tuple[int, np.ndarray]] | None = None
        self.cmd_count = 0
        self.cmd_last: np.ndarray | None = None
        self.cmd_abs_max: np.ndarray | None = None
        self.cmd_wall = 0.0
        self.policies: list[PolicyInfo] = []
        self.plan_count = 0
        self.plans: list[tuple[float, str, list[str], np.ndarray, np.ndarray]] = []
        self.diag_count = 0
        self.keep_policy_data = keep_policy_data
        self._key = None
        self.answer = answer

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f"{name}_{os.getpid()}_{id(self) % 10000}",
                                      context=self.context)
        n = self.node
        n.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diag, DIAG_QOS)
        from aac_ros.nodes.common import stamp_key
        self._key = stamp_key
        if joint_states or answer:
            n.create_subscription(JointState, state_topic, self._on_js, deep)
        if clock:
            from rosgraph_msgs.msg import Clock as ClockMsg
            n.create_subscription(ClockMsg, topics.CLOCK, self._on_clock, QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=1,
                reliability=ReliabilityPolicy.BEST_EFFORT))
        if answer:
            self._answer_pub = n.create_publisher(Float64MultiArray, command_topic, STATE_QOS)
            self._answer_msg = Float64MultiArray()
        if commands:
            n.create_subscription(Float64MultiArray, command_topic, self._on_cmd, deep)
        if policies:
            n.create_subscription(Float64MultiArray, topics.POLICY, self._on_policy, LATCHED_QOS)
        if plans:
            n.create_subscription(JointTrajectory, topics.PLAN, self._on_plan, LATCHED_QOS)
        self.goal_pub = n.create_publisher(JointTrajectory, topics.GOAL, GOAL_QOS)
        self._JointTrajectory = JointTrajectory
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    # -- spinning --------------------------------------------------------------------------
    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:  # noqa: BLE001 - shutdown races
            pass

    def close(self) -> None:
        """Stop the thread and shut the context down."""
        try:
            self._rclpy.shutdown(context=self.context)
        except Exception:  # noqa: BLE001
            pass
        self._thread.join(timeout=5)
        try:
            self.executor.shutdown()
            self.node.destroy_node()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- callbacks -------------------------------------------------------------------------
    def _on_diag(self, msg) -> None:
        wall = time.perf_counter()
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        with self.lock:
            self.diag_count += 1
            for st in msg.status:
                level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                self.statuses.append(Status(wall, stamp, st.name, int(level), st.message,
                                            {kv.key: kv.value for kv in st.values}))
                self.status_counts[st.name] += 1

    def _on_js(self, msg) -> None:
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        pos = np.array(msg.position, dtype=float)
        if self.answer:
            m = self._answer_msg
            if len(m.data) != len(pos):
                m.data = [0.0] * len(pos)
            m.layout.data_offset = self._key(msg.header.stamp)
            self._answer_pub.publish(m)
        with self.lock:
            self.js_count += 1
            self.js_stamp_ns = stamp
            self.js_position = pos
            self.js_velocity = np.array(msg.velocity, dtype=float)
            if not self.js_names:
                self.js_names = list(msg.name)
            if self.js_log is not None:
                self.js_log.append((stamp, pos))

    def _on_clock(self, msg) -> None:
        t = int(msg.clock.sec) * 1_000_000_000 + int(msg.clock.nanosec)
        if t > self.js_stamp_ns:
            self.js_stamp_ns = t

    def _on_cmd(self, msg) -> None:
        wall = time.perf_counter()
        data = np.array(msg.data, dtype=float)
        with self.lock:
            self.cmd_count += 1
            self.cmd_last = data
            self.cmd_wall = wall
            if data.size:
                a = np.abs(data)
                if self.cmd_abs_max is None or self.cmd_abs_max.shape != a.shape:
                    self.cmd_abs_max = a
                else:
                    np.maximum(self.cmd_abs_max, a, out=self.cmd_abs_max)

    def _on_policy(self, msg) -> None:
        wall = time.perf_counter()
        data = np.asarray(msg.data, dtype=float)
        try:
            n = int(data[5])
            info = PolicyInfo(wall, int(data[1]), int(data[2]) * 1_000_000_000 + int(data[3]),
                              float(data[4]), n, int(data[6]), data[8:8 + n].copy(),
                              data.copy() if self.keep_policy_data else None)
        except (IndexError, ValueError):
            return
        with self.lock:
            self.policies.append(info)

    def _on_plan(self, msg) -> None:
        wall = time.perf_counter()
        first = np.array(msg.points[0].positions, float) if msg.points else np.zeros(0)
        last = np.array(msg.points[-1].positions, float) if msg.points else np.zeros(0)
        with self.lock:
            self.plan_count += 1
            self.plans.append((wall, msg.header.frame_id, list(msg.joint_names), first, last))

    # -- queries ---------------------------------------------------------------------------
    def wait_for(self, pred: Callable[[], Any], timeout: float, poll: float = 0.02) -> Any:
        """Poll ``pred`` (called under no lock) until truthy; returns its value or ``None``."""
        end = time.monotonic() + timeout
        while True:
            v = pred()
            if v:
                return v
            if time.monotonic() > end:
                return None
            time.sleep(poll)

    def find_status(self, pred: Callable[[Status], bool], since: float = 0.0) -> Status | None:
        """The first recorded status (received at or after ``since``, wall) matching ``pred``."""
        with self.lock:
            items = list(self.statuses)
        for st in items:
            if st.wall >= since and pred(st):
                return st
        return None

    def wait_status(self, pred: Callable[[Status], bool], timeout: float,
                    since: float = 0.0) -> Status | None:
        """Wait for a status matching ``pred``."""
        return self.wait_for(lambda: self.find_status(pred, since), timeout)

    def latest_status(self, name_part: str) -> Status | None:
        """The last status whose name contains ``name_part``."""
        with self.lock:
            for st in reversed(self.statuses):
                if name_part in st.name:
                    return st
        return None

    def position(self) -> np.ndarray | None:
        with self.lock:
            return None if self.js_position is None else self.js_position.copy()

    def stamp_ns(self) -> int:
        with self.lock:
            return self.js_stamp_ns

    def wait_states(self, count: int = 1, timeout: float = 30.0) -> bool:
        """Wait until ``count`` more joint states have arrived."""
        with self.lock:
            target = self.js_count + count
        return bool(self.wait_for(lambda: self.js_count >= target, timeout))

    def wait_sim_time(self, dt_s: float, timeout: float) -> bool:
        """Wait until the joint-state stamps have advanced by ``dt_s`` seconds."""
        t0 = self.stamp_ns()
        return bool(self.wait_for(lambda: self.stamp_ns() >= t0 + dt_s * 1e9 and t0 >= 0,
                                  timeout))

    def send_goal(self, joint_names: Sequence[str], positions: Sequence[Sequence[float]],
                  times: Sequence[float], goal_id: str = "", start_ns: int = 0) -> float:
        """Publish a goal on ``/aac/goal``; returns the wall time of publication."""
        from builtin_interfaces.msg import Duration
        from trajectory_msgs.msg import JointTrajectoryPoint

        msg = self._JointTrajectory()
        msg.header.frame_id = goal_id
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(start_ns), 1_000_000_000)
        msg.joint_names = list(joint_names)
        for row, t in zip(positions, times):
            p = JointTrajectoryPoint()
            p.positions = [float(v) for v in row]
            if math.isfinite(t):
                sec = math.floor(t)
                nsec = int(round((t - sec) * 1e9))
                if nsec >= 1_000_000_000:
                    sec, nsec = sec + 1, nsec - 1_000_000_000
                if -2**31 <= sec < 2**31:
                    p.time_from_start = Duration(sec=int(sec), nanosec=int(nsec))
            points = list(msg.points)
            points.append(p)
            msg.points = points
        wall = time.perf_counter()
        self.goal_pub.publish(msg)
        return wall

    def wait_planner_ready(self, timeout: float = 120.0) -> bool:
        """Wait for the planner's periodic status ``ready`` with ``kernels_ready`` (it has joint
        states and its numba kernels are loaded — compiling them can take a minute after a
        core change; it plans with numpy meanwhile) and for its goal subscription."""
        st = self.wait_status(lambda s: s.name == topics.DIAG_PLANNER
                              and s.message.startswith("ready")
                              and s.values.get("kernels_ready", "True") == "True", timeout)
        return st is not None and self.wait_subscribers(timeout)

    def wait_subscribers(self, timeout: float = 10.0) -> bool:
        """Wait until something subscribes to ``/aac/goal`` (the planner).

        Then a little longer: the subscription is seen before the reliable match is complete
        on both sides, and a goal published in between can be lost.
        """
        ok = bool(self.wait_for(lambda: self.goal_pub.get_subscription_count() > 0, timeout))
        if ok:
            time.sleep(0.5)
        return ok


def isolate_domain() -> str:
    """Run on a private ROS domain (unless ``ROS_DOMAIN_ID`` is set) and localhost discovery,
    so a benchmark neither disturbs nor is disturbed by other ROS processes."""
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 200))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return os.environ["ROS_DOMAIN_ID"]


def random_goal(model, rng: np.random.Generator, flight: float) -> list[float]:
    """A posture within 40 % of each joint's half range around its mid-range."""
    lo, hi = model.position_lower, model.position_upper
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return list(mid + 0.4 * half * rng.uniform(-1, 1, model.n))
