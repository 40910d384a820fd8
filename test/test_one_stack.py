"""One stack per ROS domain: a second sim_arm or planner on the same topics is refused.

Real node processes over DDS. A node that finds another one publishing its topic (and
running: messages or status arrive) exits at start-up with a one-line error naming the
other node, the domain and what to do; remapped topics run side by side; a publisher left
behind by a killed process (its DDS lease outlives it) does not block a restart.
"""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

from ros_harness import NodeProcess, assert_one_line_error, stop_all

from aac_ros.topics import JOINT_STATES, POLICY


def _second(exe: str, tmp_path: Path, env: dict[str, str], label: str,
            **params: object) -> NodeProcess:
    return NodeProcess(exe, params, log_dir=tmp_path, env=env, label=label)


def _wait_exit(proc: NodeProcess, timeout: float = 120.0) -> int:
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{proc.label} did not exit:\n{proc.stderr()[-2000:]}") from None


def _wait_log(proc: NodeProcess, text: str, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while text not in proc.stderr():
        assert proc.alive(), proc.stderr()[-2000:]
        assert time.monotonic() < end, f"no {text!r} in {proc.label}:\n{proc.stderr()[-2000:]}"
        time.sleep(0.1)


def test_second_sim_is_refused_remapped_one_runs(tmp_path: Path, ros_env: dict[str, str]):
    first = _second("sim_arm", tmp_path, ros_env, "sim1")
    procs = [first]
    try:
        _wait_log(first, "lockstep simulation")
        second = _second("sim_arm", tmp_path, ros_env, "sim2", mode="realtime")
        procs.append(second)
        assert _wait_exit(second) != 0
        err = second.stderr()
        assert_one_line_error(err, "another sim_arm", "ROS_DOMAIN_ID=", "/sim_arm",
                              JOINT_STATES)
        assert first.alive()
        # the same node on its own topic runs beside it
        third = _second("sim_arm", tmp_path, ros_env, "sim3", mode="realtime",
                        joint_states_topic="/arm2/joint_states",
                        command_topic="/arm2/effort_controller/commands")
        procs.append(third)
        _wait_log(third, "realtime simulation")
        time.sleep(1.0)
        assert third.alive() and first.alive()
    finally:
        stop_all(procs)


def test_second_planner_is_refused(tmp_path: Path, ros_env: dict[str, str]):
    first = _second("planner", tmp_path, ros_env, "planner1", use_sim_time=False)
    procs = [first]
    try:
        _wait_log(first, "planning kernels")
        second = _second("planner", tmp_path, ros_env, "planner2", use_sim_time=False)
        procs.append(second)
        assert _wait_exit(second) != 0
        assert_one_line_error(second.stderr(), "another planner", POLICY)
        assert first.alive()
    finally:
        stop_all(procs)


def test_killed_sim_does_not_block_a_restart(tmp_path: Path, ros_env: dict[str, str]):
    first = _second("sim_arm", tmp_path, ros_env, "sim1")
    procs = [first]
    try:
        _wait_log(first, "lockstep simulation")
        time.sleep(0.5)
        first.kill9()               # its publisher stays on the graph for the DDS lease
        again = _second("sim_arm", tmp_path, ros_env, "sim_again")
        procs.append(again)
        _wait_log(again, "lockstep simulation")
        time.sleep(1.0)
        assert again.alive(), again.stderr()
    finally:
        stop_all(procs)
