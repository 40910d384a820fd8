"""Two hosts on a lossy LAN: the planner on host A, sim_arm + controller + recorder on host B.

Each host is a Linux network namespace with its own address (10.231.N.1 and .2/24); the two
are joined by one link that delays every packet by 5 ms or 50 ms each way and drops 1 %: a
veth pair with ``tc qdisc ... netem delay D loss 1%`` on both ends where the kernel has netem,
else a TUN pair whose packets a relay thread in this process delays and drops (the same
impairment in user space; the kernels of some CI VMs are built without ``sch_netem``). DDS
finds the other host by multicast (``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``); host A uses
UDP only, so no data can take a shared-memory shortcut between the "hosts".

Lockstep at ``lockstep_max_rate`` ticks per wall second, planner and controller on sim time.
A goal sent on A with ``aac-ros run send_goal`` (start "now") is planned on A; its policy
reaches B a network delay (and any retransmissions) later, when the sim is already some
steps past the plan's start. The test shows, from the bag recorded on B (read with
``rosbags``):

1. the arm reached the goal on B (end of the task window within 1 mrad, as test_stack);
2. the late policy was entered at the right step: from the first state it was applied to
   (step k_e > 0), every recorded step's acceleration ``(θ̇_{t+dt} − θ̇_t)/dt`` is the policy
   law ``w1_k + w2_k x`` at ``k = (t − start)/dt`` (and not at ``k − k_e``, as a plan entered
   at step 0 on arrival would give); the arm, held until then, meets ``/aac/plan`` (on the
   policy's time base) in the task window (its second half within 1 mrad); the controller's
   log names the plan's start and its diagnostics report the step of their stamp;
3. nothing was lost: ``metadata.yaml`` custom_data reports 0 lost, every lockstep state stamp
   from 0 to the end is in the bag (no gap; a repeated stamp is only the sim re-publishing
   the identical state while waiting for its command), and the goal and the policy are in
   the bag.

Skipped where namespaces cannot be made (not root, no ``ip``, no permission) or the link
cannot be impaired (no netem and no ``/dev/net/tun``).
"""
from __future__ import annotations

import collections
import fcntl
import json
import os
import random
import select
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from aac_ros.bag.writer import LOST_KEY, LOST_TOTAL_KEY
from aac_ros.core.policy import Policy
from aac_ros.paths import config_path
from aac_ros.topics import (CLOCK, DIAGNOSTICS, DIAG_CONTROLLER, DIAG_PLANNER, DIAG_RECORDER_BAG,
                            DIAG_SIM_ARM, GOAL, GOAL_ACK, JOINT_STATES, PLAN, POLICY)
from ros_harness import BROKEN_LOG_MARKS, NodeProcess, stop_all
from test_recorder_replay import _rosbags

JOINTS = ["shoulder_flexion", "shoulder_abduction", "shoulder_rotation", "elbow_flexion",
          "elbow_pronation", "wrist_flexion", "wrist_deviation"]
MOVED = {"shoulder_flexion": 0.7, "elbow_flexion": 0.9, "wrist_flexion": 0.2}
FLIGHT = 1.5           # s, the goal's time
WINDOW = 0.3           # s, config/planner.yaml task_window
RATE = 500.0           # lockstep ticks per wall second
DT_NS = 1_000_000
LOSS = 0.01
MRAD = 1e-3
GOAL_ID = "two-hosts"
#: |observed − law| acceleration bound, rad/s² (the ZOH mid-step torque gives the mean
#: acceleration u to O(dt²); measured 5e-6)
ACC_TOL = 1e-3
TIMEOUT = 120.0        # s, any single wait (a loaded machine; never a wall-clock budget)

PROBE = textwrap.dedent('''
    """Prints every /diagnostics status as one JSON line (a probe on host B)."""
    import json
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from aac_ros.nodes.common import DIAG_QOS

    def on_diag(msg):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        for st in msg.status:
            print(json.dumps({"stamp_ns": stamp, "name": st.name, "message": st.message,
                              "level": int.from_bytes(st.level, "little")
                              if isinstance(st.level, bytes) else int(st.level),
                              "values": {kv.key: kv.value for kv in st.values}}), flush=True)

    rclpy.init()
    node = rclpy.create_node("two_hosts_probe")
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAG_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):  # SIGINT ends it
        pass
    rclpy.try_shutdown()
''')


# ----------------------------------------------------------------------------------------------
# the two hosts and their link
# ----------------------------------------------------------------------------------------------

def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


class _TunWire(threading.Thread):
    """User-space netem: packets read from one TUN device are written to the other after
    ``delay`` s, each dropped with probability ``loss`` (per direction, seeded)."""

    TUNSETIFF = 0x400454CA
    IFF_TUN, IFF_NO_PI = 0x0001, 0x1000

    def __init__(self, names: tuple[str, str], delay: float, loss: float) -> None:
        super().__init__(daemon=True, name="tun-wire")
        self.fds = [self._open(n) for n in names]
        self.delay, self.loss = delay, loss
        self.rng = random.Random(20240531)
        self.stopped = threading.Event()
        self.dropped = [0, 0]

    @classmethod
    def _open(cls, name: str) -> int:
        fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
        try:
            fcntl.ioctl(fd, cls.TUNSETIFF, struct.pack("16sH", name.encode(),
                                                       cls.IFF_TUN | cls.IFF_NO_PI))
        except OSError:
            os.close(fd)
            raise
        return fd

    def run(self) -> None:
        a, b = self.fds
        queue = {a: collections.deque(), b: collections.deque()}
        other = {a: b, b: a}
        index = {a: 0, b: 1}
        while not self.stopped.is_set():
            now = time.monotonic()
            timeout = 0.05
            for fd, q in queue.items():
                while q and q[0][0] <= now:
                    try:
                        os.write(other[fd], q.popleft()[1])
                    except OSError:
                        pass  # the device is gone (namespace deleted) or its queue is full
                if q:
                    timeout = min(timeout, q[0][0] - now)
            try:
                ready, _, _ = select.select([a, b], [], [], max(timeout, 0.0))
            except (OSError, ValueError):
                return
            for fd in ready:
                while True:
                    try:
                        pkt = os.read(fd, 65536)
                    except (BlockingIOError, OSError):
                        break
                    if self.rng.random() < self.loss:
                        self.dropped[index[fd]] += 1
                        continue
                    queue[fd].append((time.monotonic() + self.delay, pkt))

    def close(self) -> None:
        self.stopped.set()
        self.join(5)
        for fd in self.fds:
            os.close(fd)


class TwoHosts:
    """Namespaces ``<tag>a`` (host A) and ``<tag>b`` (host B) and their impaired link."""

    def __init__(self, tag: str, subnet: int, delay: float, loss: float) -> None:
        self.ns = {"A": f"{tag}a", "B": f"{tag}b"}
        self.dev = {"A": f"{tag}a0", "B": f"{tag}b0"}
        self.addr = {"A": f"10.231.{subnet}.1", "B": f"10.231.{subnet}.2"}
        self.delay, self.loss = delay, loss
        self.wire: _TunWire | None = None
        self.kind = ""
        self.netem_error = ""
        self.created: list[str] = []

    def up(self) -> None:
        for host in ("A", "B"):
            _ip("netns", "add", self.ns[host])
            self.created.append(self.ns[host])
        if not self._veth_netem():
            self._tun_wire()
        for host in ("A", "B"):
            ns, dev = self.ns[host], self.dev[host]
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr[host]}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "multicast", "on", "up")
            _ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev)  # DDS discovery

    def _veth_netem(self) -> bool:
        """veth pair + netem on both ends; False (nothing left behind) without netem."""
        _ip("link", "add", self.dev["A"], "type", "veth", "peer", "name", self.dev["B"])
        for host in ("A", "B"):
            _ip("link", "set", self.dev[host], "netns", self.ns[host])
        for host in ("A", "B"):
            netem = ["netem", "delay", f"{self.delay * 1e3:g}ms", "loss", f"{self.loss * 100:g}%"]
            r = subprocess.run(["ip", "netns", "exec", self.ns[host], "tc", "qdisc", "add", "dev",
                                self.dev[host], "root", *netem],
                               capture_output=True, text=True, timeout=30)
            if r.returncode != 0:
                _ip("-n", self.ns["A"], "link", "del", self.dev["A"], check=False)
                self.netem_error = (r.stderr or r.stdout).strip()
                return False
        self.kind = f"veth + tc netem delay {self.delay * 1e3:g}ms loss {self.loss * 100:g}%"
        return True

    def _tun_wire(self) -> None:
        if not os.path.exists("/dev/net/tun"):
            pytest.skip(f"no tc netem ({self.netem_error}) and no /dev/net/tun for a "
                        "user-space link")
        self.wire = _TunWire((self.dev["A"], self.dev["B"]), self.delay, self.loss)
        for host in ("A", "B"):
            _ip("link", "set", self.dev[host], "netns", self.ns[host])
        self.wire.start()
        self.kind = (f"TUN pair, user-space delay {self.delay * 1e3:g} ms and loss "
                     f"{self.loss * 100:g} % each way (tc netem: {self.netem_error})")

    def python(self, host: str, directory: Path) -> str:
        """An executable that runs this interpreter inside ``host``'s namespace (same pid:
        ``ip netns exec`` execs in place, so signals reach the node)."""
        path = directory / f"python-{host}"
        path.write_text(f"#!/bin/sh\nexec ip netns exec {self.ns[host]} {sys.executable} \"$@\"\n")
        path.chmod(0o755)
        return str(path)

    def tx_bytes(self, host: str) -> int:
        """Bytes the kernel of ``host`` sent into the link."""
        r = _ip("-n", self.ns[host], "-j", "-s", "link", "show", "dev", self.dev[host])
        return int(json.loads(r.stdout)[0]["stats64"]["tx"]["bytes"])

    def close(self) -> None:
        """End whatever still runs in the namespaces (by pid), delete them (and the link)."""
        for ns in self.created:
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for ns in self.created:
            _ip("netns", "del", ns, check=False)
        _ip("link", "del", self.dev["A"], check=False)  # a veth end never moved (failed up)
        if self.wire is not None:
            self.wire.close()


def _can_make_namespaces() -> str:
    """Why network namespaces cannot be made here ('' = they can)."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are Linux only"
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) on PATH"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    return ""


@pytest.fixture
def hosts(request, tmp_path):
    reason = _can_make_namespaces()
    if reason:
        pytest.skip(reason)
    delay = request.param
    tag = f"aac{os.getpid() % 100000}x{int(delay * 1000)}"  # unique per run and case
    net = TwoHosts(tag, 1 + (os.getpid() + int(delay * 1000)) % 250, delay, LOSS)
    request.addfinalizer(net.close)  # also after a failure half-way through up()
    try:
        net.up()
    except RuntimeError as exc:
        if "Operation not permitted" in str(exc) or "Permission denied" in str(exc):
            pytest.skip(f"cannot create network namespaces here: {exc}")
        raise
    return net


# ----------------------------------------------------------------------------------------------
# reading the probe on host B
# ----------------------------------------------------------------------------------------------

class DiagTail:
    """The statuses the probe process printed so far (its stdout file)."""

    def __init__(self, proc: NodeProcess) -> None:
        self.proc = proc
        self.statuses: list[dict] = []
        self._offset = 0

    def poll(self) -> None:
        text = self.proc.stdout()
        end = text.rfind("\n") + 1
        for line in text[self._offset:end].splitlines():
            if line.startswith("{"):
                self.statuses.append(json.loads(line))
        self._offset = end

    def latest(self, name: str) -> dict | None:
        self.poll()
        return next((s for s in reversed(self.statuses) if s["name"] == name), None)

    def wait(self, predicate, timeout: float, what: str, procs) -> dict:
        """The newest status satisfying ``predicate`` (waits at most ``timeout`` s)."""
        end = time.monotonic() + timeout
        while True:
            self.poll()
            hit = next((s for s in reversed(self.statuses) if predicate(s)), None)
            if hit is not None:
                return hit
            dead = [p.label for p in procs if not p.alive()]
            if dead or time.monotonic() > end:
                raise AssertionError(f"{what}: not seen within {timeout:g} s (exited: {dead})\n"
                                     + _logs(procs))
            time.sleep(0.1)


def _logs(procs, tail: int = 2000) -> str:
    return "\n".join(f"--- {p.label} (alive={p.alive()}):\n{p.stderr()[-tail:]}" for p in procs)


def _int(status: dict | None, key: str, default: int = -1) -> int:
    try:
        return int(status["values"][key])
    except (TypeError, KeyError, ValueError):
        return default


# ----------------------------------------------------------------------------------------------
# the test
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("hosts", [pytest.param(0.005, id="5ms"), pytest.param(0.050, id="50ms")],
                         indirect=True)
def test_planner_on_host_a_arm_on_host_b(hosts: TwoHosts, tmp_path: Path, ros_env) -> None:
    t_case = time.monotonic()
    logs = tmp_path / "logs"
    bag = tmp_path / "bag"
    probe_dir = tmp_path / "probe"
    probe_dir.mkdir()
    (probe_dir / "two_hosts_probe.py").write_text(PROBE)
    env = dict(ros_env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"   # the other host is on the subnet
    env.pop("ROS_STATIC_PEERS", None)
    env_b = dict(env, PYTHONPATH=os.pathsep.join(
        [str(probe_dir)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]))
    env_a = dict(env, FASTDDS_BUILTIN_TRANSPORTS="UDPv4")  # no shared-memory shortcut to B
    py_a, py_b = hosts.python("A", tmp_path), hosts.python("B", tmp_path)

    def node(host: str, exe: str, params=None, **kw) -> NodeProcess:
        # as aac_ros.stack.node_command: config/<exe>.yaml first, then the test's parameters
        if params is not None and config_path(f"{exe}.yaml").is_file():
            kw["ros_args"] = ["--params-file", str(config_path(f"{exe}.yaml"))]
        return NodeProcess(exe, params, log_dir=logs, env=env_a if host == "A" else env_b,
                           python=py_a if host == "A" else py_b, **kw)

    procs: list[NodeProcess] = []
    recorder = None
    try:
        recorder = node("B", "recorder", {"use_sim_time": True, "bag_path": str(bag),
                                          "exclude": [CLOCK], "diagnostics_period": 0.5})
        probe = node("B", "probe", module="two_hosts_probe")
        planner = node("A", "planner", {"use_sim_time": True})
        procs += [probe, planner]
        sim = node("B", "sim_arm", {"mode": "lockstep", "lockstep_max_rate": RATE})
        procs.insert(0, sim)
        diag = DiagTail(probe)
        everyone = [recorder, *procs]
        # the sim re-publishes its state 0 until a controller answers it: once the recorder
        # has it, the controller may start, and the bag holds every state from t = 0
        diag.wait(lambda s: s["name"] == DIAG_RECORDER_BAG and _int(s, "count /joint_states") >= 1,
                  TIMEOUT, "state 0 in the recorder", everyone)
        controller = node("B", "controller", {"use_sim_time": True})
        procs.insert(1, controller)
        everyone.append(controller)
        diag.wait(lambda s: s["name"] == DIAG_SIM_ARM and _int(s, "ticks") > 200,
                  TIMEOUT, "the lockstep loop running", everyone)
        # host A's planner, seen from host B: it has B's joint states and fast kernels
        diag.wait(lambda s: s["name"] == DIAG_PLANNER and s["message"] == "ready"
                  and s["values"].get("kernels_ready") == "True", TIMEOUT,
                  "the planner on host A ready", everyone)
        tx_a0 = hosts.tx_bytes("A")

        # 1. the goal, sent on host A with the package's tool (start = now)
        positions = ",".join(str(v) for v in MOVED.values())
        send = node("A", "send_goal", label="send_goal", args=[
            "--joints", ",".join(MOVED), "--positions", positions, "--time", str(FLIGHT),
            "--id", GOAL_ID, "--timeout", "60"])
        procs.append(send)
        rc = send.wait(TIMEOUT)
        assert rc == 0, f"send_goal exit {rc}:\n{send.stdout()}\n{send.stderr()}"
        assert f"goal {GOAL_ID}: accepted" in send.stdout(), send.stdout()
        ack = diag.wait(lambda s: s["name"] == GOAL_ACK
                        and s["values"].get("goal_id") == GOAL_ID, TIMEOUT,
                        "the acknowledgement on host B", everyone)
        start_ns = int(ack["values"]["start_time_ns"])
        end_ns = start_ns + int(round((FLIGHT + WINDOW) * 1e9))
        # robot time on B past the plan's end, and the recorder has written all of it
        diag.wait(lambda s: s["name"] == DIAG_SIM_ARM
                  and _int(s, "ticks") * DT_NS > end_ns + 200_000_000, TIMEOUT,
                  "sim time past the plan", everyone)
        last_sim = diag.latest(DIAG_SIM_ARM)
        diag.wait(lambda s: s["name"] == DIAG_RECORDER_BAG
                  and _int(s, "count /joint_states") > _int(last_sim, "ticks"), TIMEOUT,
                  "the recorder caught up", everyone)
        sim_status = diag.latest(DIAG_SIM_ARM)
        ctl = diag.wait(lambda s: s["name"] == DIAG_CONTROLLER
                        and _int(s, "plan_id") == int(ack["values"]["plan_id"])
                        and s["values"].get("state") == "holding", TIMEOUT,
                        "the controller holding the plan's target", everyone)
        tx_a = hosts.tx_bytes("A") - tx_a0
        # the planner's latched messages reached the recorder (a lost fragment of the expected
        # trajectory waits for the writer's next heartbeat: seconds, on Fast DDS)
        diag.wait(lambda s: s["name"] == DIAG_RECORDER_BAG
                  and all(_int(s, f"count {t}") >= 1 for t in (GOAL, POLICY, PLAN)),
                  TIMEOUT, "the goal, policy and trajectory in the recorder", everyone)
    finally:
        stop_all(procs)           # sim first; the recorder last gets the others' final messages
        time.sleep(0.5)
        rec_rc = recorder.stop() if recorder is not None else None
    all_procs = procs + ([recorder] if recorder else [])
    broken = {p.label: p.stderr()[-3000:] for p in all_procs
              if any(mark in p.stderr() for mark in BROKEN_LOG_MARKS)}
    assert not broken, f"traceback / FATAL in node logs: {broken}"
    assert rec_rc == 0, f"recorder exit {rec_rc}\n{recorder.stderr()[-3000:]}"
    assert int(ctl["values"]["saturation_count"]) == 0, ctl  # (the law check needs it)
    assert int(ctl["values"]["faults"]) == 0, ctl

    # ---- the bag recorded on host B, read with rosbags ---------------------------------------
    msgs = _rosbags(bag)
    policies = msgs.get(POLICY, [])
    goals = msgs.get(GOAL, [])
    assert [g.header.frame_id for g in goals] == [GOAL_ID], "the goal is not in the bag once"
    assert len(policies) == 1, f"{len(policies)} policies in the bag"
    policy = Policy.from_array(np.asarray(policies[0].data, dtype=np.float64))
    assert policy.start_ns == start_ns and policy.plan_id == int(ack["values"]["plan_id"])
    # the policy crossed the link (A's kernel sent at least its bytes into it)
    assert tx_a > 8 * len(policies[0].data), (tx_a, len(policies[0].data))
    plans = [p for p in msgs.get(PLAN, []) if p.header.frame_id == GOAL_ID]
    assert len(plans) == 1, "the expected trajectory is not in the bag once"
    target = policy.final_target
    expected = np.array([MOVED.get(j, np.nan) for j in JOINTS])
    moved = ~np.isnan(expected)
    assert np.allclose(target[moved], expected[moved])

    js = msgs[JOINT_STATES]
    idx = [list(js[0].name).index(j) for j in JOINTS]
    stamps = np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in js])
    q_all = np.array([np.asarray(m.position)[idx] for m in js])
    v_all = np.array([np.asarray(m.velocity)[idx] for m in js])
    tau_all = np.array([np.asarray(m.effort)[idx] for m in js])

    # 3. nothing lost: the recorder's own account, and every lockstep stamp from 0 on
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    lost = json.loads(info["custom_data"][LOST_KEY])
    assert lost.get(JOINT_STATES) == 0 and all(n == 0 for n in lost.values()), lost
    assert info["custom_data"][LOST_TOTAL_KEY] == "0", info["custom_data"]
    ticks, first, counts = np.unique(stamps, return_index=True, return_counts=True)
    assert ticks[0] == 0, f"the bag starts at {ticks[0]} ns, not at the sim's t = 0"
    missing = np.setdiff1d(np.arange(ticks[-1] // DT_NS + 1) * DT_NS, ticks)
    assert len(missing) == 0, f"{len(missing)} states missing from the bag, e.g. {missing[:10]}"
    assert ticks[-1] >= end_ns, "the bag ends before the plan"
    assert np.all(np.diff(stamps) >= 0), "states recorded out of order"
    for k in np.flatnonzero(counts > 1):  # a re-published state: the same state again
        same = stamps == ticks[k]
        for arr in (q_all, v_all, tau_all):
            assert np.all(arr[same] == arr[first[k]]), f"two different states at {ticks[k]} ns"
    repeated = int((counts - 1).sum())
    # ... and only as often as the sim says it re-published (states before its last status)
    before = ticks < _int(sim_status, "ticks") * DT_NS
    assert int((counts[before] - 1).sum()) <= _int(sim_status, "republished"), \
        (int((counts[before] - 1).sum()), sim_status["values"])
    repeated_at = sorted({int(t) // DT_NS for t in ticks[counts > 1]})
    q, v = q_all[first], v_all[first]   # one state per tick, tick i at stamp i·dt

    # 1. reached on B: the end of the task window within 1 mrad, as test_stack
    k0 = start_ns // DT_NS
    k_end = end_ns // DT_NS
    window = np.abs(q[k_end - int(WINDOW * 1000):k_end + 1] - target).max(axis=1)
    assert window[-1] < MRAD, f"{window[-1] * 1e3:.3f} mrad from the target at the plan's end"
    assert (window < MRAD).mean() > 0.5, "less than half of the task window within 1 mrad"
    assert abs(q[k0][3] - 1.3) < 1e-3, "not at the initial posture (config/sim_arm.yaml)"

    # 2. the late policy entered at the right step. Observed mean acceleration of each step
    # (lockstep: the command for state i is applied from i to i+1) against the policy law
    # u = w1_k + w2_k x, x = [θ, θ̄, θ̇], θ̄ advanced as the controller does (0 on entry)
    dt = policy.dt
    acc = (v[1:] - v[:-1]) / dt

    def law(k_of_tick, i_from: int, i_to: int) -> np.ndarray:
        """|observed − law| per tick i in [i_from, i_to) with step k_of_tick(i)."""
        n = len(JOINTS)
        bar = np.zeros(n)
        err = np.full(i_to - i_from, np.inf)
        for j, i in enumerate(range(i_from, i_to)):
            k = k_of_tick(i)
            if not 0 <= k < policy.steps:
                continue
            x = np.concatenate([q[i], bar, v[i]])
            u = policy.w1[k] + policy.w2[k] @ x
            err[j] = np.abs(acc[i] - u).max()
            bar += policy.gate[k] * (dt * (q[i] - policy.xi[k]) + dt**2 / 2 * v[i]
                                     + dt**3 / 6 * u)
        return err

    k_plan_end = k0 + policy.steps
    # before the entry the controller holds (u ≈ 0 at rest) while the plan's first steps
    # accelerate at about 1 rad/s²: the entry is the first tick whose acceleration is the plan's
    from_start = law(lambda i: i - k0, k0, k_plan_end)
    assert (from_start < ACC_TOL).any(), "the policy was never applied"
    entry = k0 + int(np.argmax(from_start < ACC_TOL))
    k_entry = entry - k0
    assert k_entry > 0, "the policy was not late: no network delay seen"
    assert np.all(from_start[:k_entry] > 100 * ACC_TOL), "the plan was applied, then not"
    right = law(lambda i: i - k0, entry, k_plan_end)
    shifted = law(lambda i: i - entry, entry, k_plan_end)    # as if started on arrival
    assert right.max() < ACC_TOL, \
        f"a step off the law at step {int(np.argmax(right)) + k_entry}: {right.max():.3g} rad/s²"
    assert shifted[np.isfinite(shifted)].max() > 10 * ACC_TOL, "the check cannot tell steps apart"
    # /aac/plan, the planner's expected trajectory from the start state (a point every 10 ms),
    # is on the policy's time base; the arm, held until the entry, lags it in flight and meets
    # it in the task window
    plan = plans[0]
    assert plan.header.stamp.sec * 1_000_000_000 + plan.header.stamp.nanosec == start_ns
    t_pts = np.array([p.time_from_start.sec * 1_000_000_000 + p.time_from_start.nanosec
                      for p in plan.points]) // DT_NS
    X = np.array([np.asarray(p.positions) for p in plan.points])
    X = X[:, [list(plan.joint_names).index(j) for j in JOINTS]]
    dev = np.abs(q[k0 + t_pts] - X).max(axis=1)
    in_window = t_pts >= int(round(FLIGHT / dt))
    late_window = t_pts >= int(round((FLIGHT + WINDOW / 2) / dt))
    assert dev[late_window].max() < MRAD, \
        f"{dev[late_window].max() * 1e3:.3f} mrad off /aac/plan in the task window's 2nd half"
    # the controller's log line and diagnostics: the plan's start; the step at their stamp
    line = f"plan {policy.plan_id}: {policy.steps} steps from t = {start_ns * 1e-9:.3f} s"
    assert line in controller.stderr(), controller.stderr()[-2000:]
    steps_seen = [(a.header.stamp.sec * 1_000_000_000 + a.header.stamp.nanosec,
                int({kv.key: kv.value for kv in s.values}["step"]))
               for a in msgs[DIAGNOSTICS] for s in a.status
               if s.name == DIAG_CONTROLLER
               and {kv.key: kv.value for kv in s.values}.get("state") == "tracking"]
    assert steps_seen, "no controller diagnostics while tracking"
    for stamp, step in steps_seen:
        assert abs(step - (stamp - start_ns) / DT_NS) <= 3, (stamp, step, start_ns)

    with Reader(bag) as reader:  # arrival on host B (the recorder's log time, sim time)
        conns = [c for c in reader.connections if c.topic in (GOAL, POLICY)]
        arrival = {c.topic: t for c, t, _ in reader.messages(connections=conns)}
    print(f"\ntwo hosts [{hosts.kind}]: goal on B at {(arrival['/aac/goal'] - start_ns) / 1e6:+.0f}"
          f" ms, policy at {(arrival['/aac/policy'] - start_ns) / 1e6:+.0f} ms of sim time after "
          f"the plan's start (solve {float(ack['values']['solve_ms']):.0f} ms); "
          f"policy entered at step {k_entry} "
          f"({k_entry / RATE * 1e3:.0f} ms wall late at {RATE:g} ticks/s); law error "
          f"{right.max():.2e} rad/s² (shifted {shifted[np.isfinite(shifted)].max():.2f}); "
          f"off /aac/plan {dev.max() * 1e3:.1f} mrad in flight, "
          f"{dev[in_window].max() * 1e3:.3f} mrad in the window; "
          f"end error {window[-1] * 1e3:.3f} mrad; {len(ticks)} states, {repeated} "
          f"re-published (at ticks {repeated_at[:5]}); "
          f"{len(policies[0].data) * 8 / 1e6:.2f} MB policy, A sent "
          f"{tx_a / 1e6:.2f} MB; wire drops {hosts.wire.dropped if hosts.wire else 'netem'}; "
          f"case {time.monotonic() - t_case:.1f} s")
