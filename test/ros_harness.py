"""Helpers for the stack-level tests: real node processes over real DDS, an in-test probe.

* :class:`Stack` starts the nodes (``python -m aac_ros.cli run EXE --ros-args ...``) in lockstep
  (sim time from the sim's ``/clock``) or real time as an :class:`aac_ros.procs.NodeGroup` (the
  package's one process supervisor; :class:`NodeProcess` and :func:`stop_all` are re-exported
  from there), owns a :class:`~aac_ros.bench.probe.Probe` (rclpy node in a background thread
  recording ``/diagnostics``, joint states, commands and policies, and publishing goals), and
  stops everything in :meth:`Stack.close` (the recorder last; SIGINT, then SIGTERM, then
  SIGKILL).
* :func:`run_cli` runs one ``aac-ros`` command to completion (for the bad-file tests).
* Goal acknowledgements: the planner answers every goal on ``/diagnostics`` with a status whose
  values carry ``goal_id`` (= the goal's ``header.frame_id``); :func:`goal_ack` finds it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from aac_ros.bench.probe import Probe, Status
from aac_ros.procs import NodeGroup, NodeProcess, rss_kib, stop_all  # noqa: F401 - re-exported

PY = sys.executable

#: A node log with any of these failed (Stack.close): a Python traceback, an exception an
#: executor caught in a callback, a FATAL log line.
BROKEN_LOG_MARKS = ("Traceback", "Exception in '", "[FATAL]")


def run_cli(*args: str, env: Mapping[str, str] | None = None, timeout: float = 60.0,
            cwd: str | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m aac_ros.cli ARGS`` and capture its output."""
    e = dict(os.environ if env is None else env)
    e.setdefault("PYTHONUNBUFFERED", "1")
    return subprocess.run([PY, "-m", "aac_ros.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=e, cwd=cwd, stdin=subprocess.DEVNULL)


def assert_one_line_error(stderr: str, *needles: str) -> None:
    """A user error: no traceback, one ``error:`` line that contains every needle."""
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if "error" in ln.lower()]
    assert len(lines) == 1, f"expected one error line, got:\n{stderr}"
    for needle in needles:
        assert needle.lower() in lines[0].lower(), f"{needle!r} not in {lines[0]!r}"


def model():
    """The default arm model (for joint names and limits)."""
    from aac_ros.core.model import ArmModel

    return ArmModel.default()


class Stack:
    """Nodes of the aac_ros stack in separate processes plus a probe.

    Parameters
    ----------
    log_dir
        Where node logs go.
    mode
        ``lockstep`` (sim time) or ``realtime``.
    nodes
        Which nodes to start, in order: any of ``sim_arm``, ``controller``, ``planner``,
        ``recorder``.
    params
        Per-node extra parameters, ``{"sim_arm": {...}}``.
    probe_kw
        Keyword arguments of the :class:`Probe`.
    """

    def __init__(self, log_dir: str | os.PathLike, *, mode: str = "lockstep",
                 nodes: Sequence[str] = ("sim_arm", "controller", "planner"),
                 params: Mapping[str, Mapping[str, Any]] | None = None,
                 env: Mapping[str, str] | None = None, probe_kw: Mapping[str, Any] | None = None,
                 bag_path: str | os.PathLike | None = None) -> None:
        self.log_dir = Path(log_dir)
        self.mode = mode
        self.env = dict(os.environ if env is None else env)
        self.params = {k: dict(v) for k, v in (params or {}).items()}
        self.bag_path = Path(bag_path) if bag_path else self.log_dir / "bag"
        self.procs = NodeGroup(log_dir=self.log_dir, env=self.env)
        self.generation: dict[str, int] = {}
        self.probe = Probe("aac_test_probe", **dict(probe_kw or {}))
        try:
            for name in nodes:
                self.start(name)
        except BaseException:
            self.close()
            raise

    def node_params(self, name: str) -> dict[str, Any]:
        sim_time = self.mode == "lockstep"
        p: dict[str, Any] = {}
        if name == "sim_arm":
            p["mode"] = self.mode
        else:
            p["use_sim_time"] = sim_time
        if name == "recorder":
            p["bag_path"] = str(self.bag_path)
        p.update(self.params.get(name, {}))
        return p

    def start(self, name: str, **extra: Any) -> NodeProcess:
        """Start (or restart) one node."""
        gen = self.generation.get(name, 0) + 1
        self.generation[name] = gen
        params = self.node_params(name)
        params.update(extra)
        return self.procs.start(name, params, label=f"{name}.{gen}")

    def __getitem__(self, name: str) -> NodeProcess:
        return self.procs[name]

    def stop(self, name: str, sig: int = signal.SIGINT) -> int:
        return self.procs[name].stop(sig)

    def close(self) -> None:
        self.procs.stop()  # the recorder last, so it sees the others' final messages
        self.probe.close()
        # "never a traceback": not at start, not while running, not while being stopped; nor
        # an exception an executor caught in a callback ("Exception in 'subscriptions'
        # callback", logged at FATAL)
        broken = {p.label: p.stderr() for p in self.procs.values()
                  if any(mark in p.stderr() for mark in BROKEN_LOG_MARKS)}
        assert not broken, "traceback / callback exception / FATAL in node log(s):\n" + "\n".join(
            f"--- {label}:\n{text[-3000:]}" for label, text in broken.items())

    # -- waiting ---------------------------------------------------------------------------
    def wait_running(self, timeout: float = 60.0, states: int = 50) -> None:
        """Wait until joint states flow (``states`` more of them)."""
        if not self.probe.wait_states(states, timeout):
            raise AssertionError(f"no joint states within {timeout} s\n{self.logs()}")

    def wait_sim(self, seconds: float, timeout: float = 60.0) -> None:
        """Wait until sim time (joint-state stamps) advanced by ``seconds``."""
        if not self.probe.wait_sim_time(seconds, timeout):
            raise AssertionError(f"sim time did not advance {seconds} s within {timeout} s\n"
                                 f"{self.logs()}")

    def logs(self, tail: int = 1500) -> str:
        out = []
        for name, p in self.procs.items():
            out.append(f"--- {p.label} (alive={p.alive()}) stderr:\n{p.stderr()[-tail:]}")
        return "\n".join(out)

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].alive()


# ---------------------------------------------------------------------------------------------
# goals and acknowledgements
# ---------------------------------------------------------------------------------------------

def is_planner_status(st: Status) -> bool:
    return "planner" in st.name


def goal_ack(probe: Probe, goal_id: str, timeout: float = 20.0,
             since: float = 0.0) -> Status | None:
    """The planner's acknowledgement of goal ``goal_id`` (accepted or rejected)."""
    return probe.wait_status(
        lambda st: is_planner_status(st) and st.values.get("goal_id") == goal_id, timeout, since)


def is_rejection(st: Status) -> bool:
    """A rejection: level WARN/ERROR with a ``reason`` value."""
    return st.level >= 1 and bool(st.values.get("reason"))


def reason_of(st: Status) -> str:
    return st.values.get("reason", "")


def policies_since(probe: Probe, since: float) -> list:
    with probe.lock:
        return [p for p in probe.policies if p.wall >= since]


def current_position(probe: Probe) -> np.ndarray:
    pos = probe.position()
    assert pos is not None, "no joint state received"
    return pos


def wait_until_still(probe: Probe, tol: float = 1e-4, window_s: float = 0.3,
                     timeout: float = 30.0) -> np.ndarray:
    """Wait until the arm moved less than ``tol`` rad over ``window_s`` s of sim time."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        a = current_position(probe)
        probe.wait_sim_time(window_s, timeout=max(0.1, end - time.monotonic()))
        b = current_position(probe)
        if np.abs(b - a).max() < tol:
            return b
    raise AssertionError("the arm did not settle")
