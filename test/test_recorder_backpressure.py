"""Lockstep back-pressure: a recorder that stalls slows the loop and loses nothing.

Real processes over real DDS (``sim_arm`` unpaced in lockstep, ``controller``, ``recorder``);
the recorder is frozen with SIGSTOP, as a process starved of CPU or a disk that stalls would
be. The bag is read back with ``rosbags``.

* Frozen for less than ``lockstep_recorder_timeout``: the sim waits (it steps at most
  ``lockstep_recorder_window`` steps ahead of what the recorder has written); afterwards every
  state stamp from the first to the last is in the bag, each once but for the states the sim's
  watchdog re-published (its summary at exit counts them), every state's command is there,
  and the recorder reports no loss.
* Frozen for longer: the sim steps on without it (a warning says so) and the recorder counts
  exactly the states that are missing from its bag (none if the writer's and reader's DDS
  histories, 1000 deep, covered what it missed).
"""
from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path

import numpy as np
import yaml

from aac_ros.bag.writer import LOST_KEY, LOST_TOTAL_KEY
from aac_ros.topics import COMMANDS, JOINT_STATES
from ros_harness import Stack
from test_recorder_replay import _rosbags


DT_NS = 1_000_000
WINDOW = 200


def _stack(tmp_path: Path, ros_env: dict[str, str], **sim: object) -> Stack:
    stack = Stack(tmp_path, nodes=("sim_arm", "controller", "recorder"), env=ros_env,
                  params={"sim_arm": {"lockstep_recorder_window": WINDOW, **sim},
                          "recorder": {"diagnostics_period": 0.3}},
                  probe_kw={"joint_states": False, "commands": False, "policies": False,
                            "clock": True})
    return stack


def _freeze(stack: Stack, seconds: float) -> tuple[int, int]:
    """SIGSTOP the recorder for ``seconds``; the sim time before and after (ns)."""
    rec = stack["recorder"]
    assert stack.probe.wait_for(lambda: stack.probe.stamp_ns() >= 0, 120), stack.logs()
    stack.wait_sim(0.5, timeout=120)         # the recorder is writing, the loop runs
    before = stack.probe.stamp_ns()
    rec.send(signal.SIGSTOP)
    try:
        time.sleep(seconds)
        after = stack.probe.stamp_ns()
    finally:
        rec.send(signal.SIGCONT)
    return before, after


def _finish(stack: Stack) -> None:
    """Run on a little, then stop sim and controller first and the recorder last."""
    stack.wait_sim(0.5, timeout=120)
    for name in ("sim_arm", "controller"):
        assert stack.stop(name) == 0, stack.logs()
    time.sleep(1.0)                           # the recorder takes what is still in flight
    assert stack.stop("recorder") == 0, stack.logs()


def _republished(sim_stderr: str) -> int:
    """The sim's count of watchdog re-publications, from its summary line at exit."""
    found = re.findall(r"sim_arm: stopped at .*?: (\d+) states re-published", sim_stderr)
    assert found, sim_stderr[-2000:]
    return int(found[-1])


def _bag_states(bag: Path) -> tuple[np.ndarray, list[int], dict]:
    msgs = _rosbags(bag)
    stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                       for m in msgs[JOINT_STATES]], dtype=np.int64)
    keys = [int(m.layout.data_offset) for m in msgs[COMMANDS]]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return stamps, keys, meta


def test_frozen_recorder_slows_the_loop_and_loses_nothing(tmp_path: Path,
                                                         ros_env: dict[str, str]) -> None:
    from aac_ros.nodes.common import stamp_key_ns

    stack = _stack(tmp_path, ros_env, lockstep_recorder_timeout=30.0)
    try:
        stack.wait_running(states=0)
        before, after = _freeze(stack, 3.0)
        # unpaced, the loop makes ~1-3 s of sim time per wall second; waiting for the frozen
        # recorder it stops within a window (+ what the recorder had taken when it froze)
        assert after - before < 3 * WINDOW * DT_NS, (before, after)
        waited = stack.probe.wait_status(
            lambda st: "sim_arm" in st.name and int(st.values.get("recorder_waits", 0)) > 0,
            timeout=30)
        assert waited is not None, stack.logs()
        _finish(stack)
        republished = _republished(stack["sim_arm"].stderr())
    finally:
        stack.close()
    stamps, keys, meta = _bag_states(stack.bag_path)
    unique = np.unique(stamps)
    assert unique[-1] - unique[0] > 1_000_000_000      # more than a second of sim time
    # every state from the first to the last, none missing
    assert np.array_equal(np.diff(unique), np.full(len(unique) - 1, DT_NS)), "gaps in states"
    # each once, but for the states the sim's watchdog re-published (no command within
    # lockstep_timeout: the first state until the controller connected, or a controller
    # starved of CPU): waiting for the recorder repeats none
    values, counts = np.unique(stamps, return_counts=True)
    assert int((counts - 1).sum()) <= republished, (values[counts > 1], republished)
    # every state's command (but perhaps the last, unanswered when the sim stopped)
    missing = {stamp_key_ns(int(t)) for t in unique[:-1]} - set(keys)
    assert not missing, f"{len(missing)} commands missing"
    custom = meta["custom_data"]
    assert int(custom[LOST_TOTAL_KEY]) == 0, custom
    assert json.loads(custom[LOST_KEY]).get(JOINT_STATES) == 0


def test_recorder_frozen_too_long_is_left_behind_and_counts_the_loss(
        tmp_path: Path, ros_env: dict[str, str]) -> None:
    stack = _stack(tmp_path, ros_env, lockstep_recorder_timeout=1.0)
    try:
        stack.wait_running(states=0)
        before, after = _freeze(stack, 5.0)
        # the sim waited for 1 s, then stepped on without the recorder: well past the window
        # it would have stopped in (which is at most a window + what the recorder had taken)
        assert after - before > 2 * WINDOW * DT_NS, (before, after)
        _finish(stack)
        warned = "stepping on without it" in stack["sim_arm"].stderr()
    finally:
        stack.close()
    assert warned, stack.logs()
    stamps, _, meta = _bag_states(stack.bag_path)
    unique = np.unique(stamps)
    gaps = np.diff(unique) // DT_NS - 1
    missing = int(gaps.sum())  # > 0 when the sim ran further than the DDS histories reach
    lost = json.loads(meta["custom_data"][LOST_KEY])
    assert lost[JOINT_STATES] == missing, (lost, missing)
