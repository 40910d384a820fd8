"""``aac-ros up`` and ``aac-ros demo``: the whole stack as separate processes.

``aac-ros up [--out DIR] [--mode lockstep|realtime]`` starts ``sim_arm``, ``controller``,
``planner`` and ``recorder`` (bag in ``DIR/bag``), each as ``python -m aac_ros.cli run EXE
--ros-args --params-file config/EXE.yaml ...``, and stops them all on Ctrl-C / SIGTERM: sim_arm
first, the recorder last (SIGINT, then SIGTERM, then SIGKILL whatever is left); a killed ``up``
leaves no node behind (parent-death signal). The processes are an
:class:`aac_ros.procs.NodeGroup` (the supervisor shared with the benchmarks and the tests). In
lockstep mode the controller, planner and recorder use sim time (``/clock`` from ``sim_arm``);
in real-time mode nobody does.

``aac-ros demo [--out DIR]`` = ``up`` (lockstep) + the goal sequence of
``config/demo_goals.yaml`` + a summary table per move (task-window error, torque energy),
computed from the joint states read back from the bag after the stack has stopped; exit 0 when
every goal was accepted and the bag was written. It uses a fresh random ``ROS_DOMAIN_ID``
unless one is set.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from aac_ros import topics
from aac_ros.errors import UserError
from aac_ros.paths import config_path
from aac_ros.procs import NodeGroup, node_command  # noqa: F401 - node_command: re-exported

NODES = ("sim_arm", "controller", "planner", "recorder")


@dataclass
class Stack:
    """The node processes of one run (an :class:`~aac_ros.procs.NodeGroup`).

    Parameters
    ----------
    out
        Run directory: ``bag/`` (recorder) and ``logs/<node>.log`` when ``log_to_files``.
    mode
        ``lockstep`` or ``realtime``.
    extra
        Extra ``--ros-args`` per node name (e.g. ``{"sim_arm": ["-p", "noise_c:=1.0"]}``).
    """

    out: Path
    mode: str = "lockstep"
    record: bool = True
    log_to_files: bool = False
    extra: dict[str, list[str]] = field(default_factory=dict)
    env: dict[str, str] | None = None
    procs: NodeGroup = field(default_factory=NodeGroup)

    def ros_args(self) -> dict[str, list[str]]:
        """The ``--ros-args`` of each node (after its ``--params-file config/EXE.yaml``)."""
        sim_time = "true" if self.mode == "lockstep" else "false"
        args = {
            "sim_arm": ["-p", f"mode:={self.mode}"],
            "controller": ["-p", f"use_sim_time:={sim_time}"],
            "planner": ["-p", f"use_sim_time:={sim_time}"],
        }
        if self.record:
            args["recorder"] = ["-p", f"bag_path:={self.out / 'bag'}",
                                "-p", f"use_sim_time:={sim_time}"]
        for name, extra in self.extra.items():
            args[name] = args[name] + list(extra)
        return args

    def start(self) -> None:
        """Start every node (recorder first, so that it sees the first messages)."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.procs.start_all({
            name: {"ros_args": args, "params_file": True, "env": self.env,
                   "log_dir": self.out / "logs",
                   "output": "combined" if self.log_to_files else "inherit"}
            for name, args in self.ros_args().items()})

    def dead(self) -> dict[str, int]:
        """Nodes that have exited, with their exit codes."""
        return self.procs.dead()

    def stop(self, timeout: float = 10.0) -> dict[str, int | None]:
        """Stop the children source first: sim_arm, then controller and planner, the recorder
        last (so it receives and writes the tail of every topic); returns exit codes
        (:meth:`~aac_ros.procs.NodeGroup.stop`)."""
        return self.procs.stop(timeout=timeout)


def report_losses(prog: str, bag: Path) -> None:
    """Print what the recorder knows it missed (``metadata.yaml`` custom_data), if a bag."""
    from aac_ros.bag.reader import format_losses, parse_metadata, recorded_losses

    try:
        info, _ = parse_metadata(bag)
    except UserError:
        return
    lost = recorded_losses(info)
    if lost is None:
        return
    text = format_losses(lost)
    print(f"{prog}: recorder: messages known lost: {text}", flush=True,
          file=sys.stderr if text != "none" else sys.stdout)


class _Stop:
    """SIGINT/SIGTERM → flag (the stack then stops its children itself)."""

    def __init__(self) -> None:
        self.requested = False
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum, frame) -> None:  # noqa: ARG002
        self.requested = True

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _default_out(prefix: str) -> Path:
    return Path.cwd() / time.strftime(f"{prefix}_%Y_%m_%d-%H_%M_%S")


def _up_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog)
    p.add_argument("--out", type=Path, help="run directory (bag in OUT/bag)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--noise", type=float, help="sim_arm noise_c (default: config/sim_arm.yaml)")
    p.add_argument("--seed", type=int, help="sim_arm seed")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="run this stack under a namespace (node names and every stack topic, "
                        "/clock too: /NS/joint_states, ...), beside another stack in the "
                        "same ROS domain")
    p.add_argument("--rate", type=float, default=1000.0,
                   help="lockstep: ticks per wall second at most (1000 = about real time, "
                        "0 = as fast as possible)")
    return p


def _extra(ns: argparse.Namespace) -> dict[str, list[str]]:
    """Extra node arguments from --noise / --seed."""
    sim: list[str] = []
    if ns.noise is not None:
        if ns.noise < 0:
            raise UserError(f"--noise must be >= 0, got {ns.noise}")
        sim += ["-p", f"noise_c:={float(ns.noise)}"]
    if ns.seed is not None:
        sim += ["-p", f"seed:={ns.seed}"]
    return {"sim_arm": sim} if sim else {}


def _namespaced(extra: dict[str, list[str]], namespace: str, record: bool) -> str:
    """Add the remaps of ``namespace`` to every node's arguments (in place); the normalised
    namespace. The recorder then records only this stack's topics (and the shared ones)."""
    from aac_ros.topics import namespace_remaps, normalize_namespace

    try:
        nsp = normalize_namespace(namespace)
    except ValueError as exc:
        raise UserError(f"--namespace: {exc}") from None
    remaps = namespace_remaps(nsp)
    if remaps:
        for name in ("sim_arm", "controller", "planner") + (("recorder",) if record else ()):
            extra[name] = remaps + extra.get(name, [])
        if record:
            extra["recorder"] += ["-p", f"topics:=['{nsp}/.*', '/diagnostics', '/rosout']"]
    return nsp


def up_main(argv: Sequence[str] | None = None) -> int:
    """``aac-ros up``: run the stack until Ctrl-C / SIGTERM."""
    ns = _up_parser("aac-ros up").parse_args(argv)
    out = ns.out or _default_out("aac_ros_run")
    extra = _extra(ns)
    nsp = _namespaced(extra, ns.namespace, not ns.no_record)
    if ns.mode == "lockstep" and ns.rate > 0:
        extra.setdefault("sim_arm", []).extend(["-p", f"lockstep_max_rate:={float(ns.rate)}"])
    stack = Stack(out, ns.mode, record=not ns.no_record, extra=extra)
    stop = _Stop()
    print(f"aac-ros up: {ns.mode} stack, ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}"
          f"{f', namespace {nsp}' if nsp else ''}, run directory {out}", flush=True)
    code = 0
    try:
        stack.start()
        print("aac-ros up: send goals with e.g. `aac-ros run send_goal --target T2 --time 0.7`;"
              " Ctrl-C stops all", flush=True)
        while not stop.requested:
            dead = stack.dead()
            if dead:
                print(f"aac-ros up: node(s) exited: "
                      f"{', '.join(f'{n} (code {c})' for n, c in dead.items())}; stopping",
                      file=sys.stderr, flush=True)
                code = 1
                break
            time.sleep(0.1)
    finally:
        codes = stack.stop()
        stop.restore()
    print(f"aac-ros up: stopped ({', '.join(f'{n}={c}' for n, c in codes.items())})", flush=True)
    if not ns.no_record:
        report_losses("aac-ros up", out / "bag")
    return code


# --------------------------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------------------------

@dataclass
class MoveResult:
    """Summary of one demo move (from the joint states the demo received)."""

    goal_id: str
    flight: float            # s, last target time
    max_error_mrad: float    # max |θ − ξ| over joints and the task window, mrad
    final_error_mrad: float  # max |θ − ξ| at the end of the window, mrad
    task_error: float        # ∫_window |θ − ξ|² dt, rad²·s
    energy: float            # ∫ τ'τ dt over flight + window, N²·m²·s
    energy_no_gravity: float  # ∫ |τ − g(θ)|² dt, N²·m²·s
    samples: int             # joint states found over flight + window
    expected: int            # ticks in flight + window


class _Recorder:
    """Keeps (stamp, θ, τ) of every joint state the demo receives (model joint order)."""

    def __init__(self, joint_names: Sequence[str]) -> None:
        self.names = list(joint_names)
        self.t: list[int] = []
        self.q: list[tuple[float, ...]] = []
        self.tau: list[tuple[float, ...]] = []
        self._idx: list[int] | None = None
        self._msg_names: list[str] | None = None
        self.error = ""  # set when a bag could only be read in part
        self.foreign = 0  # joint states without this arm's joints (skipped)

    def __call__(self, msg) -> None:
        from aac_ros.nodes.common import stamp_to_ns

        if msg.name != self._msg_names:
            self._msg_names = list(msg.name)
            where = {j: i for i, j in enumerate(self._msg_names)}
            self._idx = [where[j] for j in self.names] if all(j in where for j in self.names) \
                else None
        idx = self._idx
        if idx is None or len(msg.position) != len(self._msg_names):
            self.foreign += 1  # not this arm's joint state (another publisher on the domain)
            return
        self.t.append(stamp_to_ns(msg.header.stamp))
        self.q.append(tuple(msg.position[i] for i in idx))
        self.tau.append(tuple(msg.effort[i] for i in idx) if len(msg.effort) else
                        (float("nan"),) * len(idx))

    @classmethod
    def from_bag(cls, bag_dir: Path, joint_names: Sequence[str],
                 topic: str = topics.JOINT_STATES) -> "_Recorder":
        """Every joint state recorded in the bag (deserialised with rclpy)."""
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState

        from aac_ros.bag.reader import read_messages

        rec = cls(joint_names)
        try:
            for m in read_messages(bag_dir, [topic]):
                rec(deserialize_message(m.data, JointState))
        except UserError as exc:  # keep what was read; the caller reports the damage
            rec.error = str(exc)
        return rec

    def window(self, t0_ns: int, t1_ns: int):
        """Samples with ``t0 <= stamp <= t1`` as arrays (t s, q, tau), duplicates removed."""
        import numpy as np

        t = np.asarray(self.t, dtype=np.int64)
        keep = (t >= t0_ns) & (t <= t1_ns)
        t, first = np.unique(t[keep], return_index=True)
        q = np.asarray(self.q)[keep][first]
        tau = np.asarray(self.tau)[keep][first]
        return t * 1e-9, q, tau


def summarise_move(model, rec: _Recorder, goal_id: str, start_ns: int, times: Sequence[float],
                   final_target, window: float, dt: float) -> MoveResult:
    """Error in the last task window and torque energy over the move (flight + window).

    Energy ``∫τ'τ dt = Σ_k |τ_k|² dt`` (``effort`` of state k is the torque applied over the
    step that led to it); task error ``∫_window |θ − ξ|² dt`` (left rectangle rule).
    """
    import numpy as np

    from aac_ros.core import metrics

    t_end = times[-1]
    t_w0 = start_ns + int(round(t_end * 1e9))
    t_w1 = t_w0 + int(round(window * 1e9))
    _, qw, _ = rec.window(t_w0, t_w1)
    _, qm, taum = rec.window(start_ns + int(round(dt * 1e9)), t_w1)
    expected = int(round((t_end + window) / dt))
    if len(qw) == 0 or len(qm) == 0:
        nan = float("nan")
        return MoveResult(goal_id, t_end, nan, nan, nan, nan, nan, 0, expected)
    err = np.abs(qw - np.asarray(final_target)[None, :])
    grav = np.array([model.gravity_torque(q) for q in qm])
    return MoveResult(
        goal_id, t_end, float(err.max() * 1e3), float(err[-1].max() * 1e3),
        metrics.task_error(qw, final_target, np.ones(len(qw)), dt),
        metrics.energy(taum, dt), metrics.energy_without_gravity(taum, grav, dt), len(qm),
        expected)


def format_table(results: Sequence[MoveResult]) -> str:
    """Plain-text summary table."""
    head = (f"{'move':<14}{'flight s':>9}{'max err mrad':>14}{'end err mrad':>14}"
            f"{'task err rad2s':>16}{'energy N2m2s':>14}{'w/o gravity':>13}{'samples':>12}")
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(f"{r.goal_id:<14}{r.flight:>9.2f}{r.max_error_mrad:>14.3f}"
                     f"{r.final_error_mrad:>14.3f}{r.task_error:>16.3e}{r.energy:>14.2f}"
                     f"{r.energy_no_gravity:>13.2f}{f'{r.samples}/{r.expected}':>12}")
    return "\n".join(lines)


def demo_main(argv: Sequence[str] | None = None) -> int:
    """``aac-ros demo``: stack + goal sequence + bag + summary; exit 0 if all goals accepted."""
    p = argparse.ArgumentParser(prog="aac-ros demo")
    p.add_argument("--out", type=Path, help="run directory (bag in OUT/bag, node logs in OUT/logs)")
    p.add_argument("--goals", type=Path, help="goal file (default config/demo_goals.yaml; "
                                                  "with --robot: a move out and back)")
    p.add_argument("--robot", default="human", metavar="NAME",
                   help="the arm: human (the package's, default), panda or ur5 (URDFs from "
                        "example-robot-data)")
    p.add_argument("--noise", type=float, help="sim_arm noise_c (default 0)")
    p.add_argument("--seed", type=int, help="sim_arm seed")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="s to wait for the stack (numba compiles on a cold cache) / a move")
    p.add_argument("--rate", type=float, default=500.0,
                   help="lockstep ticks per wall second at most, so that the recorder keeps up "
                        "(0 = unpaced; default 500)")
    ns = p.parse_args(argv)
    from aac_ros.core.goal import parse_goal_file

    ns.urdf, ns.locked = "", []
    if ns.robot != "human":
        from aac_ros.core.goal import parse_goals
        from aac_ros.robots import demo_goals, robot

        entry, path = robot(ns.robot)
        ns.urdf, ns.locked = str(path), list(entry.locked)
    if ns.goals or ns.robot == "human":
        goals_file = ns.goals or config_path("demo_goals.yaml")
        specs = parse_goal_file(goals_file)
    else:
        goals_file = f"{ns.robot}: out and back (aac_ros.robots)"
        specs = parse_goals(demo_goals(entry), ns.robot)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 200)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    out = ns.out or _default_out("aac_ros_demo")
    extra = _extra(ns)
    if ns.urdf:
        model_args = ["-p", f"urdf_path:={ns.urdf}"]
        if ns.locked:
            model_args += ["-p", "locked_joints:=[" + ",".join(f"'{j}'" for j in ns.locked)
                           + "]"]
        for name in ("sim_arm", "controller", "planner"):
            extra[name] = extra.get(name, []) + model_args
        extra["sim_arm"] += ["-p", "initial_positions:=[" + ",".join(
            repr(float(v)) for v in entry.home) + "]"]
    # The summary comes from the bag: the recorder keeps up (lockstep back-pressure, sim_arm's
    # lockstep_recorder_window), and the loop is paced (--rate) to about half real time.
    if ns.rate > 0:
        extra.setdefault("sim_arm", []).extend(["-p", f"lockstep_max_rate:={float(ns.rate)}"])
    stack = Stack(out, "lockstep", record=True, log_to_files=True, extra=extra,
                  env=dict(os.environ))
    print(f"aac-ros demo: ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}, run directory {out}, "
          f"goals {goals_file}", flush=True)
    stop = _Stop()
    moves: list[tuple] = []
    try:
        stack.start()
        code = _run_demo(stack, specs, ns, stop, moves)
    finally:
        codes = stack.stop()
        stop.restore()
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        print(f"aac-ros demo: nodes exited with {bad}; logs in {out / 'logs'}", file=sys.stderr)
    bag = out / "bag"
    if not (bag / "metadata.yaml").is_file():
        print(f"aac-ros demo: no bag in {bag} (see {out / 'logs' / 'recorder.log'})",
              file=sys.stderr)
        return code or 1
    if moves:
        # The summary is computed from the bag: every joint state the recorder wrote.
        from aac_ros.nodes.common import load_model

        model = load_model(ns.urdf, ns.locked)
        rec = _Recorder.from_bag(bag, model.joint_names)
        results = [summarise_move(model, rec, *m) for m in moves]
        print(format_table(results))
        lost = sum(r.expected - r.samples for r in results)
        if lost > 0:
            print(f"aac-ros demo: warning: the bag lacks {lost} joint states of these moves "
                  "(the recorder did not keep up): their energies are underestimated; try a "
                  "lower --rate", file=sys.stderr)
        if rec.error:
            print(f"aac-ros demo: the bag could only be read in part ({len(rec.t)} joint "
                  f"states): {rec.error}", file=sys.stderr)
            code = code or 1
    report_losses("aac-ros demo", bag)
    try:  # pictures of the run next to the bag (aac-ros bag plot); never fails the demo
        from aac_ros.bag.plot import plot_bag

        print(f"aac-ros demo: plots "
              f"{plot_bag(bag, out / 'plots', urdf=ns.urdf or None).out / 'index.html'}")
    except Exception as exc:  # noqa: BLE001
        print(f"aac-ros demo: warning: no plots: {' '.join(str(exc).split())[:300]}",
              file=sys.stderr)
    print(f"aac-ros demo: bag {bag}; node logs in {out / 'logs'}")
    return code


def _run_demo(stack: Stack, specs, ns, stop: _Stop, moves: list[tuple]) -> int:
    """Send the goals one after the other; append ``(goal_id, start_ns, times, target,
    window, dt)`` per accepted move to ``moves``. Returns the exit code."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from aac_ros.nodes.send_goal import GoalClient, target_resolver
    from aac_ros.nodes.common import load_model
    from aac_ros.paths import ensure_ament_prefix

    ensure_ament_prefix()
    model = load_model(ns.urdf, ns.locked)
    resolve = target_resolver(model) if not ns.urdf else None
    planner_params = _read_params("planner")
    window = float(planner_params.get("task_window", 0.3))
    dt = float(planner_params.get("dt", 1e-3))
    # No rclpy signal handlers: SIGINT/SIGTERM only set ``stop`` (_Stop), so the context is
    # not shut down under a running spin (ExternalShutdownException) and the demo ends itself.
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    # Sim time: goal start times come from /clock.
    node = rclpy.create_node("aac_demo", parameter_overrides=[
        Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    code = 0
    try:
        client = GoalClient(node, state_depth=1)
        ready = client.wait_until(lambda: stop.requested or bool(stack.dead()) or (
            client.planner_ready() and client.state_ns >= 0
            and node.get_clock().now().nanoseconds > 0), ns.timeout)
        if stop.requested:
            return 130
        if not ready or stack.dead():
            print(f"aac-ros demo: stack not ready after {ns.timeout:g} s "
                  f"(exited: {stack.dead()}); see {stack.out / 'logs'}", file=sys.stderr)
            return 1
        client.spin_for(0.5)
        for spec in specs:
            names, rows, times = spec.complete(model.joint_names, client.posture, resolve)
            delay = spec.start_delay
            for attempt in range(4):
                # A loaded machine can delay the goal by more than the start tolerance: retry
                # with a doubled delay (the planner says "start_in_past").
                start_ns = node.get_clock().now().nanoseconds + int(round(delay * 1e9)) \
                    if delay > 0 else 0
                gid = spec.goal_id if attempt == 0 else f"{spec.goal_id}~{attempt}"
                ack = client.send(gid, names, rows, times, start_ns, ns.timeout)
                if ack is None or ack.accepted or ack.values.get("reason") != "start_in_past":
                    break
                delay = max(2 * delay, 0.2)
            if stop.requested:
                return 130
            if ack is None:
                print(f"aac-ros demo: no acknowledgement for {spec.goal_id}", file=sys.stderr)
                return 1
            if not ack.accepted:
                print(f"aac-ros demo: goal {spec.goal_id} rejected: {ack.message}",
                      file=sys.stderr)
                code = 1
                continue
            start = ack.start_ns
            end_ns = start + int(round((times[-1] + window + spec.settle) * 1e9))
            done = client.wait_until(lambda: stop.requested or client.state_ns >= end_ns,
                                     ns.timeout)
            if stop.requested:
                return 130
            if not done:
                print(f"aac-ros demo: move {spec.goal_id} did not finish in {ns.timeout:g} s",
                      file=sys.stderr)
                return 1
            moves.append((spec.goal_id, start, times, rows[-1], window, dt))
            print(f"aac-ros demo: {spec.goal_id} done (plan {ack.values.get('plan_id')}, "
                  f"solved in {ack.values.get('solve_ms')} ms)", flush=True)
        # Let the recorder catch up: its diagnostics count the joint states written so far.
        last_tick = int(client.state_ns // int(round(dt * 1e9)))
        caught_up = client.wait_until(lambda: stop.requested or int(
            client.latest_status.get(topics.DIAG_RECORDER_BAG, {}).get("count /joint_states", -1))
            >= last_tick, 20.0)
        if not caught_up:
            print("aac-ros demo: the recorder did not catch up in 20 s; the summary may lack "
                  "joint states (see the samples column)", file=sys.stderr)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130  # stopped from outside (signal, or another owner of the context)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return code


def _read_params(exe: str) -> dict:
    import yaml

    try:
        data = yaml.safe_load(config_path(f"{exe}.yaml").read_text()) or {}
        node = data.get(f"/**/{exe}") or data.get(exe) or {}
        return dict(node.get("ros__parameters", {}))
    except (OSError, yaml.YAMLError, AttributeError):
        return {}
