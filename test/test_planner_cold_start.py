"""The planner from a fresh install: no numba cache (``NUMBA_CACHE_DIR`` = an empty directory).

The planner starts at once and compiles its kernels in a background thread; until they are
ready it plans with the numpy sweep. Its first goal is accepted (before the log says the
kernels are ready, or else by the kernels) and its policy equals, to 1e-9, the policy of the
same goal from the same state once the kernels are ready. No wall-clock budget is asserted
(the start-up → first acknowledgement times are measured in the README / ``aac-ros bench``).

The planner runs alone (wall time), fed ``/joint_states`` by this test.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from aac_ros.core.policy import HEADER_FIXED
from aac_ros.topics import DIAG_PLANNER, JOINT_STATES
from ros_harness import Stack, goal_ack, model


M = model()
NAMES = list(M.joint_names)
LO, HI = np.asarray(M.position_lower), np.asarray(M.position_upper)
START = LO + 0.5 * (HI - LO)
GOAL_POSITIONS = [list(LO + 0.3 * (HI - LO)), list(LO + 0.6 * (HI - LO))]
TIMES = [0.6, 1.2]
READY_LOG = "planning kernels ready after"
#: How long the background compile may take on a loaded machine (not a requirement: the test
#: waits for it to compare the numpy policy with the kernels' one).
COMPILE_TIMEOUT_S = 600.0


class StatePublisher:
    """``/joint_states`` at 50 Hz from this process (stamp = wall time, a fixed posture)."""

    def __init__(self, node) -> None:
        from sensor_msgs.msg import JointState

        from aac_ros.nodes.common import STATE_QOS

        self._JointState = JointState
        self._node = node
        self._pub = node.create_publisher(JointState, JOINT_STATES, STATE_QOS)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            js = self._JointState()
            js.header.stamp = self._node.get_clock().now().to_msg()
            js.name = NAMES
            js.position = START.tolist()
            js.velocity = [0.0] * len(NAMES)
            js.effort = [0.0] * len(NAMES)
            try:
                self._pub.publish(js)
            except Exception:  # noqa: BLE001 - the probe's context shut down
                return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def policy_of(probe, plan_id: int, timeout: float = 20.0) -> np.ndarray:
    """The full ``/aac/policy`` array of plan ``plan_id``."""
    def find():
        with probe.lock:
            for p in probe.policies:
                if p.plan_id == plan_id and p.data is not None:
                    return (p.data,)
        return None
    found = probe.wait_for(find, timeout)
    assert found is not None, f"no /aac/policy for plan {plan_id}"
    return found[0]


@pytest.fixture
def cold_planner(tmp_path):
    cache = tmp_path / "numba_cache"
    cache.mkdir()
    env = dict(__import__("os").environ, NUMBA_CACHE_DIR=str(cache))
    s = Stack(tmp_path / "logs", mode="realtime", nodes=(), env=env,
              probe_kw={"joint_states": False, "commands": False, "keep_policy_data": True})
    robot = StatePublisher(s.probe.node)
    try:
        s.start("planner")
        s.cache = cache
        yield s
    finally:
        robot.close()
        s.close()


def test_first_goal_is_planned_while_the_kernels_compile(cold_planner):
    s = cold_planner
    probe = s.probe
    assert probe.wait_planner_ready(120), s.logs()
    log = s["planner"].stderr()
    assert "planning kernels compiling in the background (numpy sweep until ready)" in log

    since = probe.send_goal(NAMES, GOAL_POSITIONS, TIMES, goal_id="cold")
    ack = goal_ack(probe, "cold", timeout=60, since=since)
    log_at_ack = s["planner"].stderr()
    assert ack is not None, s.logs()
    assert ack.values.get("result") == "accepted", ack
    if READY_LOG not in log_at_ack:   # planned before the kernels were ready: by numpy
        assert ack.values.get("solver") == "numpy", ack
    cold = policy_of(probe, int(ack.values["plan_id"]))

    # the kernels finish in the background; then the same goal from the same state
    assert probe.wait_for(lambda: READY_LOG in s["planner"].stderr(), COMPILE_TIMEOUT_S), s.logs()
    assert probe.wait_status(lambda st: st.name == DIAG_PLANNER
                             and st.values.get("kernels_ready") == "True", 10,
                             since=time.perf_counter()), s.logs()
    assert any(s.cache.rglob("*.nbi")), "the kernels were not cached in NUMBA_CACHE_DIR"
    since = probe.send_goal(NAMES, GOAL_POSITIONS, TIMES, goal_id="warm")
    ack2 = goal_ack(probe, "warm", timeout=60, since=since)
    assert ack2 is not None and ack2.values.get("result") == "accepted", s.logs()
    assert ack2.values.get("solver") == "numba", ack2
    warm = policy_of(probe, int(ack2.values["plan_id"]))

    n = len(NAMES)
    head = HEADER_FIXED + n
    assert cold.shape == warm.shape
    np.testing.assert_array_equal(cold[HEADER_FIXED:head], warm[HEADER_FIXED:head])  # target
    np.testing.assert_array_equal(cold[4:8], warm[4:8])                              # dt n T C
    scale = np.abs(warm[head:]).max()
    np.testing.assert_allclose(cold[head:], warm[head:], rtol=0, atol=1e-9 * scale)
