"""Two stacks in one ROS domain, one under a namespace (``aac-ros up --namespace arm2``).

Real processes over DDS: both stacks run (neither is refused as a second stack), a goal sent
with ``send_goal --namespace arm2`` moves only arm2's arm, and arm2's bag holds arm2's topics
under their namespaced names (``/arm2/joint_states``, ``/arm2/clock``, ...) and nothing of the
other stack.
"""
from __future__ import annotations

import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from aac_ros.topics import namespace_remaps, normalize_namespace
from aac_ros.topics import CLOCK, DIAGNOSTICS, GOAL, JOINT_STATES
from ros_harness import run_cli
from test_recorder_replay import _rosbags

ELBOW = 3  # elbow_flexion in the human arm's joint order


def test_namespace_remaps_move_every_stack_topic():
    args = namespace_remaps("arm2/")
    pairs = dict(a.split(":=") for a in args[1::2])
    assert pairs["__ns"] == "/arm2"
    assert pairs[JOINT_STATES] == "/arm2/joint_states" and pairs[CLOCK] == "/arm2/clock"
    assert DIAGNOSTICS not in pairs          # shared by every stack
    assert namespace_remaps("") == [] and normalize_namespace("/a/b/") == "/a/b"
    with pytest.raises(ValueError):
        normalize_namespace("2arm")


class _Up:
    def __init__(self, python: str, env: dict[str, str], out: Path, *args: str) -> None:
        self.p = subprocess.Popen([python, "-m", "aac_ros.cli", "up", "--out", str(out), *args],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.p.stdout), daemon=True).start()

    def wait_ready(self, timeout: float = 180.0) -> None:
        end = time.monotonic() + timeout
        while not any("planner]: ready" in ln for ln in self.lines):
            assert self.p.poll() is None, "".join(self.lines)
            assert time.monotonic() < end, "".join(self.lines)
            time.sleep(0.1)

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(60)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        return self.p.returncode


def test_two_stacks_one_domain_one_namespaced(ros_env, python, tmp_path):
    root = _Up(python, ros_env, tmp_path / "root")
    arm2 = None
    try:
        root.wait_ready()
        arm2 = _Up(python, ros_env, tmp_path / "arm2", "--namespace", "arm2")
        arm2.wait_ready()
        r = run_cli("run", "send_goal", "--namespace", "arm2", "--joints", "elbow_flexion",
                    "--positions", "1.0", "--time", "0.8", env=ros_env, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        time.sleep(3.0)                       # the move (0.8 s + window) at about real time
        assert root.p.poll() is None and arm2.p.poll() is None
    finally:
        codes = [u.stop() for u in (root, arm2) if u is not None]
    assert codes == [0, 0], "".join(root.lines) + "".join(arm2.lines if arm2 else [])
    bag2 = _rosbags(tmp_path / "arm2" / "bag")
    assert {"/arm2/joint_states", "/arm2/clock", "/arm2/aac/goal", "/arm2/aac/policy",
            "/arm2/effort_controller/commands"} <= set(bag2), sorted(bag2)
    assert not {t for t in bag2 if t.startswith("/") and not t.startswith("/arm2/")
                and t not in (DIAGNOSTICS, "/rosout")}, sorted(bag2)
    q2 = np.array([m.position[ELBOW] for m in bag2["/arm2/joint_states"]])
    assert abs(q2[-1] - 1.0) < 2e-3, q2[-1]   # arm2 reached its goal
    root_bag = _rosbags(tmp_path / "root" / "bag")
    q1 = np.array([m.position[ELBOW] for m in root_bag[JOINT_STATES]])
    assert np.ptp(q1) < 1e-3, "the root stack's arm moved on arm2's goal"
    assert GOAL not in root_bag or not root_bag[GOAL]
