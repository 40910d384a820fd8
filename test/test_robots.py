"""Any robot: the stack on a Panda and a UR5 (example-robot-data), models from
``/robot_description``, and locked joints.

Real node processes over DDS. ``aac-ros demo --robot NAME`` runs sim_arm, controller, planner
and recorder on that arm; the bag (read with ``rosbags``) shows the goals reached and every
command finite and within the URDF effort limits.
"""
from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from ros_harness import NodeProcess, assert_one_line_error, stop_all
from test_recorder_replay import _rosbags

from aac_ros.topics import COMMANDS, JOINT_STATES, ROBOT_DESCRIPTION


def _robot_or_skip(name: str):
    from aac_ros.errors import UserError
    from aac_ros.robots import robot

    try:
        return robot(name)
    except UserError as exc:
        pytest.skip(str(exc))


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_demo_on_another_robot_reaches_its_goals_within_limits(name, ros_env, python, tmp_path):
    from aac_ros.nodes.common import load_model

    entry, path = _robot_or_skip(name)
    env = dict(ros_env)
    env.pop("ROS_DOMAIN_ID")  # the demo picks one
    out = tmp_path / "demo"
    r = subprocess.run([python, "-m", "aac_ros.cli", "demo", "--robot", name, "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {ln.split()[0]: ln.split() for ln in r.stdout.splitlines()
            if ln.startswith(("out ", "home "))}
    assert set(rows) == {"out", "home"}, r.stdout
    for cols in rows.values():
        assert float(cols[3]) < 1.0, r.stdout            # end error, mrad
        got, expected = (int(v) for v in cols[7].split("/"))
        assert got == expected, r.stdout
    model = load_model(str(path), entry.locked)
    bag = _rosbags(out / "bag")
    states = bag[JOINT_STATES]
    assert list(states[-1].name) == model.joint_names
    q_end = np.asarray(states[-1].position)
    assert np.abs(q_end - np.asarray(entry.home)).max() < 2e-3   # back home
    out_target = np.asarray(entry.home) + np.asarray(entry.offset)
    q = np.array([s.position for s in states])
    assert np.abs(q - out_target).min(axis=0).max() < 2e-3          # each joint got there
    tau = np.array([c.data for c in bag[COMMANDS]])
    assert len(tau) > 1000 and np.all(np.isfinite(tau))
    assert np.all(np.abs(tau) <= model.effort_limit * (1 + 1e-12)), "a command beyond the limits"
    # the sim published its URDF; it is in the bag
    assert "panda" in bag[ROBOT_DESCRIPTION][0].data or name != "panda"


def test_nodes_take_the_model_from_robot_description(ros_env, tmp_path):
    entry, path = _robot_or_skip("panda")
    locked = "[" + ",".join(f"'{j}'" for j in entry.locked) + "]"
    sim = NodeProcess("sim_arm", {"urdf_path": str(path), "locked_joints": locked,
                                  "initial_positions": list(entry.home)},
                      log_dir=tmp_path, env=ros_env, label="sim")
    procs = [sim]
    try:
        end = time.monotonic() + 120      # the sim publishes /robot_description once it is up
        while "lockstep simulation" not in sim.stderr():
            assert sim.alive() and time.monotonic() < end, sim.stderr()
            time.sleep(0.1)
        planner = NodeProcess("planner", {"use_sim_time": True, "locked_joints": locked},
                              log_dir=tmp_path, env=ros_env, label="planner")
        procs.append(planner)
        end = time.monotonic() + 120
        while "model:" not in planner.stderr():
            assert planner.alive(), planner.stderr()
            assert time.monotonic() < end, planner.stderr()
            time.sleep(0.1)
        line = next(ln for ln in planner.stderr().splitlines() if "model:" in ln)
        assert "/robot_description (7 joints)" in line, line
        assert sim.alive()
    finally:
        stop_all(procs)


def test_unknown_robot_is_one_line_error(ros_env, python):
    r = subprocess.run([python, "-m", "aac_ros.cli", "demo", "--robot", "nao"], env=ros_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert_one_line_error(r.stderr, "unknown robot", "panda")
