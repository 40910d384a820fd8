"""The bench's rclpy relay (``aac_ros.bench.relay``) drives the lockstep sim on its own.

Real processes over real DDS, started as ``aac-ros bench loop`` starts them
(:class:`~aac_ros.procs.NodeProcess` with ``module=``): sim_arm in lockstep only steps when
the command for its current state arrives (matched by the stamp key in ``layout.data_offset``),
so sim ticks advancing (stale commands only for re-published states) and zero commands of one
value per joint show the relay answers every state with the right key and nothing else.
"""
from __future__ import annotations

import signal
import time

import numpy as np

from aac_ros.bench.probe import Probe
from aac_ros.procs import NodeProcess, stop_all


def test_relay_answers_each_state_with_its_key(tmp_path) -> None:
    probe = Probe("test_relay_probe", joint_states=True, commands=True, policies=False)
    procs = []
    try:
        procs.append(NodeProcess("sim_arm", {"mode": "lockstep", "lockstep_max_rate": 500.0},
                                 log_dir=tmp_path, label="sim_arm"))
        procs.append(NodeProcess("relay", {"use_sim_time": True}, log_dir=tmp_path,
                                 label="relay", module="aac_ros.bench.relay"))
        first = probe.wait_status(lambda st: "sim_arm" in st.name and int(
            float(st.values.get("ticks", "0"))) > 0, 120.0, since=time.perf_counter())
        assert first is not None, procs[0].stderr() + procs[1].stderr()
        t0 = probe.stamp_ns()
        # bounded wait on the sim's own clock: 300 lockstep steps, each one waited for the
        # relay's answer to the state before it
        assert probe.wait_for(lambda: probe.stamp_ns() >= t0 + 300_000_000, 120.0), \
            procs[1].stderr()
        last = probe.wait_status(lambda st: "sim_arm" in st.name, 30.0,
                                 since=time.perf_counter())
        assert last is not None
        assert int(float(last.values["ticks"])) > int(float(first.values["ticks"]))
        # a stale command only answers a state the sim re-published while waiting
        assert int(float(last.values.get("stale_commands", "0"))) <= int(float(
            last.values.get("republished", "0")))
        with probe.lock:
            peak = probe.cmd_abs_max
        assert peak is not None and peak.shape == (7,) and np.all(peak == 0.0)
        assert procs[1].alive()
    finally:
        codes = [p.stop(signal.SIGINT) if p.alive() else p.proc.returncode for p in procs]
        stop_all(procs)
        probe.close()
    assert codes[-1] == 0, procs[-1].stderr()
