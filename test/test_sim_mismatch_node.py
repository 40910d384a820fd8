"""sim_arm's model-mismatch and disturbance parameters reach the simulator.

A lockstep ``sim_arm`` process answered with zero torque (the probe stands in for the
controller) is compared with the in-process :class:`aac_ros.core.simulate.Simulator` built
with the same options: the states are bit-identical, and differ from the nominal arm's.
"""
from __future__ import annotations

import numpy as np

from ros_harness import Stack, assert_one_line_error, NodeProcess


STEPS = 300
Q0 = [0.3, 0.4, 0.0, 1.3, 0.0, 0.0, 0.0]


def _in_process(**options) -> np.ndarray:
    from aac_ros.core.model import ArmModel
    from aac_ros.core.simulate import Simulator

    arm = ArmModel.default()
    q0 = np.array(Q0)
    sim = Simulator(arm, dt=1e-3, q0=q0, **options)
    out = [sim.q.copy()]
    for _ in range(STEPS):
        sim.step(np.zeros(arm.n))
        out.append(sim.q.copy())
    return np.array(out)


def _through_node(tmp_path, ros_env, **params) -> np.ndarray:
    stack = Stack(tmp_path, nodes=("sim_arm",), env=ros_env,
                  params={"sim_arm": {"initial_positions": Q0, **params}},
                  probe_kw={"answer": True, "commands": False, "policies": False})
    try:
        stack.probe.js_log = []
        assert stack.probe.wait_for(lambda: stack.probe.stamp_ns() >= STEPS * 1_000_000, 120), \
            stack.logs()
        with stack.probe.lock:
            log = list(stack.probe.js_log)
    finally:
        stack.close()
    by_step = {}
    for stamp, q in log:
        by_step.setdefault(int(round(stamp / 1e6)), q)
    return np.array([by_step[k] for k in range(STEPS + 1)])


def test_payload_and_push_parameters_match_the_simulator(tmp_path, ros_env):
    from aac_ros.core.simulate import Push

    params = {"payload_mass": 1.5, "mass_scale": [1.2], "coulomb_friction": [0.05],
              "push_frames": ["hand"], "push_forces": [0.0, 20.0, 0.0],
              "push_starts": [0.1], "push_durations": [0.05]}
    got = _through_node(tmp_path, ros_env, **params)
    want = _in_process(payload_mass=1.5, mass_scale=1.2, coulomb_friction=0.05,
                       pushes=[Push("hand", (0.0, 20.0, 0.0), 0.1, 0.05)])
    assert np.array_equal(got, want)
    assert np.abs(got[-1] - _in_process()[-1]).max() > 1e-3   # the options changed the motion


def test_inconsistent_pushes_are_one_line_error(tmp_path, ros_env):
    p = NodeProcess("sim_arm", {"push_frames": ["hand"], "push_forces": [1.0, 2.0]},
                    log_dir=tmp_path, env=ros_env)
    assert p.wait(120) != 0
    assert_one_line_error(p.stderr(), "push_frames", "push_forces")
