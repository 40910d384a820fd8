"""``aac-ros bench loop``: speed and timing of the node loop (separate processes, real DDS).

Phases (progress on stderr, JSON on stdout and in ``--json FILE``):

1. **lockstep** — sim_arm (lockstep, 7-DOF arm) + controller + recorder (+ planner for phase 2),
   all on sim time; with ``--realtime-priority`` > 0 run twice: normal scheduling first
   (``lockstep_baseline_normal_scheduling``, and phase 2 in that stack), then sim_arm and
   controller at that SCHED_FIFO priority pinned to one CPU each and the recorder 10 below
   (the top-level ``lockstep_*`` keys; ``lockstep_scheduling`` says what was applied).
   ``lockstep_recorder_missing_states`` = ticks missing from the run's bag (``rosbags``).
   ``lockstep_steps_per_s`` = sim steps per wall-clock second, from the ``ticks`` counter the
   sim reports on ``/diagnostics`` (difference of two reports ``--lockstep-seconds`` apart;
   ``lockstep_realtime_factor`` = sim s per wall s).
2. **planner** — ``--goals`` valid goals, one at a time, into the running lockstep stack;
   ``plan_latency_*`` = wall time from the probe publishing the goal to the probe receiving
   its ``/aac/policy`` message (includes DDS transport of the goal and of the policy array);
   the planner's own solve time is added when its acknowledgement reports one.
3. **real time** — sim_arm (realtime, 1 kHz steady clock) + controller for
   ``--realtime-seconds``. ``realtime_on_time_fraction`` = the fraction of ticks whose command
   arrived within 1 ms (dt) of the state it answers, timed by the sim itself (state publish →
   matching command received, steady clock; ``answered_within_dt`` / ``ticks`` of its
   diagnostics; ``realtime_sim_latency_*`` = median/p99 of those latencies over the sim's last
   4096 answers). ``realtime_answered_before_next_tick_fraction`` = 1 − missing/ticks, the
   stricter count of the sim's loop (after a late tick the next one comes less than 1 ms
   later). ``realtime_latency_*`` = the sim's state → command latencies (the same as
   ``realtime_sim_latency_*``: what hardware would see). No third process subscribes to the
   1 kHz topics in this phase: a probe doing so (2000 Python callbacks a second) took CPU
   from the loop it measured on this 2-CPU machine; the probe reads ``/diagnostics`` only.

4. **re-planning** — sim_arm (realtime, 1 kHz) + controller + planner with ``replan_rate``
   ``--replan-rate`` (100 Hz) for ``--replan-goals`` 7-DOF reaches (``--flight``; 0 = skip).
   ``replan_latency_median_s`` / ``_p99_s`` = the planner's own state read → re-plan published
   (its diagnostics, over every re-plan of the phase); ``replan_in_effect_within_10ms_fraction``
   = the re-plans the controller swapped in at most 10 ms (ROS = wall time here) after the
   state they were anchored at, over the re-plans the planner published (the controller's
   ``replans_within_10ms`` / the planner's ``replans``); ``replan_realtime_on_time_fraction`` =
   the sim's on-time fraction during the phase (what the re-plan traffic costs the loop).

**The rclpy floor** — the lockstep and real-time runs are repeated with the same stack and
scheduling but :mod:`aac_ros.bench.relay` in the controller's place: a minimal rclpy node
that answers each ``/joint_states`` with a zero command carrying the state's stamp key, and
nothing else. ``relay_lockstep_steps_per_s``, ``relay_realtime_on_time_fraction``,
``relay_realtime_latency_median_s`` / ``_p99_s`` are its figures and ``*_vs_relay`` the
controller's over the relay's (``lockstep_steps_per_s_vs_relay`` 1.0 = the controller costs
the loop nothing beyond rclpy; ``realtime_latency_*_vs_relay`` > 1 = slower than the floor).
The controller and the relay run ``--pairs`` times each, interleaved (controller, relay,
relay, controller, ...), so that a machine whose speed drifts between runs (other load, a
virtual machine's stolen time) weighs on both alike; each real-time run lasts
``--realtime-seconds`` / ``--pairs``. The top-level figures pool the runs (counts summed;
latency median/p99 and lockstep steps/s = the median over the runs); ``lockstep_pairs`` and
``realtime_pairs`` list each pair; ``realtime_on_time_points_below_relay`` = the relay's
on-time fraction minus the controller's, in percentage points.

``machine_scheduling_stalls``: before the real-time runs, a 3 s busy loop counts the gaps
> 1 ms in which this process did not run at all (other work, or the hypervisor taking the
vCPU away): a bound on how punctual any 1 kHz loop can be on this machine. With pinning,
``machine_scheduling_stalls_per_cpu`` repeats it on each of the two CPUs, and
``realtime_on_time_ceiling_estimate`` = 1 − the sum of their stalled fractions: a tick whose
sim or controller CPU is taken away for > 1 ms cannot be answered within 1 ms, so the tuned
run's ``realtime_on_time_fraction`` cannot be much above it (an estimate: the stalls vary
between the 3 s samples and the run).

Real time runs twice when ``--realtime-priority`` > 0: first with normal scheduling
(``realtime_baseline_normal_scheduling``), then with sim_arm and controller at that SCHED_FIFO
priority and pinned to one CPU each (``--cpu-affinity``, default 0 and 1) — the deployment
ros2_control recommends — in the top-level ``realtime_*`` keys (``realtime_priority`` and
``realtime_cpu_affinity`` = what the nodes applied).

``controller_tick_*``: the controller's compute time per tick — state message in hand to the
command ready: read the state, the policy law, the torque map — from its diagnostics when it
reports one (``controller_tick_source = "controller diagnostics"``; ``controller_callback_*``
is the same tick including the DDS publish of the command), otherwise the core
``PolicyTracker.acceleration`` + ``TorqueMap`` timed in this process over a tracked plan
(``controller_tick_source = "in-process core timing (fallback)"``).

The node processes are :mod:`aac_ros.procs`'s (the package's one supervisor); the probe that
watches the stack is :class:`aac_ros.bench.probe.Probe`.

Nothing here is on the product's 1 kHz path.
"""
from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from aac_ros import topics
from aac_ros.bench.probe import Probe, Status, isolate_domain, random_goal
from aac_ros.procs import NodeGroup, NodeProcess


def percentile(values: Sequence[float], q: float) -> float:
    """``np.percentile`` that returns NaN for an empty sequence."""
    return float(np.percentile(values, q)) if len(values) else float("nan")


# =============================================================================================
# ``aac-ros bench loop``
# =============================================================================================

BENCH_DOC = __doc__


def _status_number(st: Status | None, *keys: str) -> float | None:
    if st is None:
        return None
    for key in keys:
        if key in st.values:
            try:
                value = float(st.values[key])
            except ValueError:
                continue
            if math.isfinite(value):   # "nan" = nothing measured yet
                return value
    return None


def _find_value(st: Status | None, must: Sequence[str]) -> tuple[str, float] | None:
    """First value whose key contains every word in ``must`` (and parses as a number)."""
    if st is None:
        return None
    for k, v in st.values.items():
        if all(w in k for w in must):
            try:
                return k, float(v)
            except ValueError:
                continue
    return None


def _seconds(key: str, value: float) -> float:
    """A diagnostics value in seconds, from the unit suffix of its key (_us, _ms, _s)."""
    return value * (1e-6 if key.endswith("_us") else 1e-3 if key.endswith("_ms") else 1.0)


def _wait_diag(probe: Probe, name_part: str, timeout: float, since: float = 0.0,
               pred: Callable[[Status], bool] | None = None) -> Status | None:
    return probe.wait_status(lambda st: name_part in st.name and (pred is None or pred(st)),
                             timeout, since)


def _sim_ticks(st: Status | None) -> int:
    v = _status_number(st, "ticks")
    return int(v) if v is not None else -1


def _measure_sim_rate(probe: Probe, seconds: float, timeout: float) -> dict[str, float]:
    """Two sim diagnostics reports ``seconds`` apart: steps per wall second, sim/wall."""
    first = _wait_diag(probe, "sim_arm", timeout, since=time.perf_counter(),
                       pred=lambda st: _sim_ticks(st) > 0)
    if first is None:
        raise RuntimeError("sim_arm reports no progress on /diagnostics")
    last = _wait_diag(probe, "sim_arm", seconds + timeout, since=first.wall + seconds)
    if last is None:
        raise RuntimeError("sim_arm stopped reporting on /diagnostics")
    wall = last.wall - first.wall
    d_ticks = _sim_ticks(last) - _sim_ticks(first)
    d_sim = (_status_number(last, "sim_time") or 0.0) - (_status_number(first, "sim_time") or 0.0)
    return {"steps_per_s": d_ticks / wall, "realtime_factor": d_sim / wall, "wall_s": wall,
            "ticks": d_ticks, "first": first, "last": last}


def core_tick_timing(n_ticks: int = 2000, seed: int = 0) -> dict[str, float]:
    """Time ``PolicyTracker.acceleration`` + ``TorqueMap`` per tick on the 7-DOF arm (s)."""
    from aac_ros.core import riccati as R
    from aac_ros.core.aac_problem import reach_problem
    from aac_ros.core.hold import hold_gains
    from aac_ros.core.model import ArmModel, TorqueMap
    from aac_ros.core.policy import Policy, PolicyTracker

    model = ArmModel.default()
    rng = np.random.default_rng(seed)
    target = np.asarray(random_goal(model, rng, 1.0))
    problem = reach_problem(target[None], [1.0], dt=1e-3, window=0.3)
    sol = R.solve(problem)
    T = sol.steps
    xi = np.repeat(target[None], T, axis=0)
    pol = Policy.from_solution(sol, xi, target, plan_id=1, start_ns=0)
    tracker = PolicyTracker(model.n, hold_gains(1e-3), dt=1e-3)
    tracker.set_policy(pol)
    tmap = TorqueMap(model)
    q = np.clip(np.zeros(model.n), model.position_lower, model.position_upper)
    v = np.zeros(model.n)
    out = np.empty(n_ticks)
    for k in range(n_ticks):
        t_ns = (k % T) * 1_000_000
        t0 = time.perf_counter()
        u = tracker.acceleration(t_ns, q, v)
        tmap(q, v, u)
        out[k] = time.perf_counter() - t0
    return {"median_s": float(np.median(out)), "p99_s": float(np.percentile(out, 99)),
            "ticks": n_ticks}


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    from aac_ros.bench.common import machine, progress, versions, write_json
    from aac_ros.core.model import ArmModel

    ap = argparse.ArgumentParser(prog="aac-ros bench loop", description=BENCH_DOC.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    ap.add_argument("--lockstep-seconds", type=float, default=10.0,
                    help="wall seconds of lockstep measurement")
    ap.add_argument("--realtime-seconds", type=float, default=30.0,
                    help="wall seconds of the 1 kHz real-time run (0 = skip)")
    ap.add_argument("--realtime-priority", type=int, default=50,
                    help="SCHED_FIFO priority of sim_arm and controller in the real-time run "
                         "(their realtime_priority parameter, as ros2_control's "
                         "thread_priority); the same run with normal scheduling is measured "
                         "first as the baseline; 0 = only normal scheduling")
    ap.add_argument("--cpu-affinity", default="auto", metavar="SIM,CONTROLLER",
                    help="with --realtime-priority: the CPU of sim_arm and of the controller "
                         "(their cpu_affinity parameter, as ros2_control's); 'none' = no "
                         "pinning; 'auto' (default) = the first two CPUs if there are two")
    ap.add_argument("--pairs", type=int, default=3,
                    help="controller/relay comparisons, interleaved (controller, relay, relay, "
                         "controller, ...) so that both see the same machine; each real-time "
                         "run lasts --realtime-seconds / PAIRS")
    ap.add_argument("--goals", type=int, default=20, help="goals for the planner latency")
    ap.add_argument("--flight", type=float, default=1.0, help="goal time of each goal, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-compile-time", action="store_true",
                    help="do not wait for a cold planner's kernels to finish compiling "
                         "(planner_kernels_compile_cold_s; 30-100 s on a fresh install)")
    ap.add_argument("--replan-goals", type=int, default=3,
                    help="7-DOF reaches of the re-planning phase (0 = skip it)")
    ap.add_argument("--replan-rate", type=float, default=100.0,
                    help="the planner's replan_rate in the re-planning phase, Hz")
    ap.add_argument("--log-dir", default=None, help="node logs and the bag (default: a temp dir)")
    ap.add_argument("--startup-timeout", type=float, default=180.0,
                    help="s to wait for the nodes (the planner compiles numba kernels once)")
    args = ap.parse_args(list(argv) if argv is not None else None)
    if (args.lockstep_seconds <= 0 or args.realtime_seconds < 0 or args.goals < 1
            or not 0 <= args.realtime_priority <= 99 or args.replan_goals < 0
            or not 0 < args.replan_rate <= 1000 or args.pairs < 1):
        from aac_ros.errors import UserError

        raise UserError("--lockstep-seconds must be > 0, --realtime-seconds >= 0, --goals >= 1, "
                        "--realtime-priority 0-99, --replan-goals >= 0, --replan-rate in "
                        "(0, 1000] Hz, --pairs >= 1")
    pin = _parse_affinity(args.cpu_affinity)
    domain = isolate_domain()
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="aac_ros_bench_loop_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    model = ArmModel.default()
    rng = np.random.default_rng(args.seed)
    env = dict(os.environ)
    sim_env = env
    result: dict[str, Any] = {"benchmark": "loop", "settings": {
        "lockstep_seconds": args.lockstep_seconds, "realtime_seconds": args.realtime_seconds,
        "goals": args.goals, "flight_s": args.flight, "seed": args.seed, "dof": model.n,
        "realtime_priority": args.realtime_priority,
        "realtime_cpu_affinity": {"sim_arm": pin[0], "controller": pin[1]} if pin else None,
        "dt_s": 1e-3, "executor": os.environ.get("AAC_ROS_EXECUTOR", "node default"),
        "ros_domain_id": domain}}
    result["sources"] = {
        "lockstep_steps_per_s": "sim_arm /diagnostics 'ticks' over wall time",
        "realtime_on_time_fraction": "sim_arm /diagnostics: answered_within_dt / ticks",
        "realtime_latency": "sim_arm /diagnostics: state publish -> matching command received",
        "plan_latency": "probe: goal publish -> /aac/policy receipt",
        "planner_ready_{cold,warm}_s": "planner process start -> first /aac/policy (a goal "
                                       "sent every 0.25 s; cold = empty NUMBA_CACHE_DIR)",
        "replan_latency": "planner /diagnostics: state read -> re-plan published "
                          "(replan_latency_median_ms, replan_latency_p99_ms)",
        "replan_in_effect_within_10ms_fraction": "controller replans_within_10ms / planner "
                                                 "replans (real-time stack)",
        "relay_*": "the same runs with aac_ros.bench.relay (zero command per state, stamp key "
                   "copied, nothing else) in the controller's place; *_vs_relay = controller / "
                   "relay"}

    # ---- phase 0: how soon a freshly started planner plans (cold and warm numba cache) -----
    for cache in ("cold", "warm"):
        result.update(_planner_ready_phase(args, log_dir, env, model, cold=cache == "cold"))

    # ---- phase 1 + 2: lockstep -----------------------------------------------------------
    progress("bench loop: lockstep stack (sim_arm + controller + recorder + planner), "
             f"logs {log_dir}")
    probe = Probe("aac_bench_probe", joint_states=False, commands=False, policies=True)
    procs = NodeGroup(log_dir=log_dir, env=env)
    try:
        procs.start("recorder", {"use_sim_time": True, "bag_path": str(log_dir / "bag_lockstep")},
                    label="recorder.lockstep")
        procs.start("sim_arm", {"mode": "lockstep"}, env=sim_env, label="sim_arm.lockstep")
        procs.start("controller", {"use_sim_time": True}, label="controller.lockstep")
        procs.start("planner", {"use_sim_time": True}, label="planner.lockstep")
        progress("bench loop: waiting for the lockstep loop to run")
        m = _measure_sim_rate(probe, 2.0, args.startup_timeout)  # warm-up
        progress(f"bench loop: warm-up {m['steps_per_s']:.0f} steps/s; measuring "
                 f"{args.lockstep_seconds:g} s")
        m = _measure_sim_rate(probe, args.lockstep_seconds, 30.0)
        result["lockstep_steps_per_s"] = m["steps_per_s"]
        result["lockstep_realtime_factor"] = m["realtime_factor"]
        result["lockstep_measured_wall_s"] = m["wall_s"]
        result["lockstep_sim_republished"] = _status_number(m["last"], "republished")
        ctrl = probe.latest_status("controller")
        progress(f"bench loop: lockstep {m['steps_per_s']:.0f} steps/s "
                 f"(x{m['realtime_factor']:.2f} real time)")

        # planner latency
        if not probe.wait_planner_ready(args.startup_timeout):
            raise RuntimeError("the planner is not ready (no 'ready' status, no /aac/goal "
                               "subscription)")
        lat, solve = [], []
        for i in range(args.goals):
            target = random_goal(model, rng, args.flight)
            with probe.lock:
                count = len(probe.policies)
            gid = f"bench-{i}"
            t0 = probe.send_goal(model.joint_names, [target], [args.flight], goal_id=gid)
            got = probe.wait_for(lambda: len(probe.policies) > count, 30.0, poll=0.001)
            if not got:
                progress(f"bench loop: goal {gid}: no policy within 30 s")
                continue
            with probe.lock:
                pol = probe.policies[count]
            lat.append(pol.wall - t0)
            ack = probe.wait_status(lambda st: "planner" in st.name
                                    and st.values.get("goal_id") == gid, 2.0, since=t0)
            s = _find_value(ack, ("solve",))
            if s is not None:
                solve.append(_seconds(*s))
            progress(f"bench loop: goal {i + 1}/{args.goals}: policy after {lat[-1] * 1e3:.1f} ms")
        result["plan_latency_median_s"] = float(np.median(lat)) if lat else None
        result["plan_latency_p99_s"] = percentile(lat, 99) if lat else None
        result["plan_latency_max_s"] = float(np.max(lat)) if lat else None
        result["plan_goals_answered"] = len(lat)
        result["planner_reported_solve_median_s"] = float(np.median(solve)) if solve else None
        ctrl = probe.latest_status("controller") or ctrl
        result["controller_diagnostics_lockstep"] = ctrl.values if ctrl else None
    finally:
        procs.stop()
        probe.close()
    result["lockstep_exit_codes"] = {p.label: p.returncode for p in procs.values()}
    result["lockstep_recorder_missing_states"] = _bag_missing_ticks(log_dir / "bag_lockstep")

    # ---- phase 1b/1c: lockstep tuned (SCHED_FIFO, pinned), against the rclpy floor --------
    # the relay in the controller's place, same stack and scheduling; interleaved pairs
    if args.realtime_priority > 0:
        base = {k: result[k] for k in ("lockstep_steps_per_s", "lockstep_realtime_factor",
                                       "lockstep_recorder_missing_states")}
        base["scheduling"] = "normal"
        result["lockstep_baseline_normal_scheduling"] = base
    lock_pin = pin if args.realtime_priority else None
    runs = _interleaved(args.pairs, lambda loop: _lockstep_tuned_phase(
        args, log_dir, env, lock_pin, loop=loop, prio=args.realtime_priority))
    ctrl_runs, relay_runs = runs["controller"], runs["relay"]
    if args.realtime_priority > 0:
        result.update(ctrl_runs[-1])
        result["lockstep_steps_per_s"] = float(np.median(
            [r["lockstep_steps_per_s"] for r in ctrl_runs]))
        result["lockstep_realtime_factor"] = float(np.median(
            [r["lockstep_realtime_factor"] for r in ctrl_runs]))
        result["lockstep_recorder_missing_states"] = _sum_missing(ctrl_runs)
    result["relay_lockstep_steps_per_s"] = float(np.median(
        [r["lockstep_steps_per_s"] for r in relay_runs]))
    result["relay_lockstep_recorder_missing_states"] = _sum_missing(relay_runs)
    result["lockstep_steps_per_s_vs_relay"] = _ratio(
        float(np.median([r["lockstep_steps_per_s"] for r in ctrl_runs])),
        result["relay_lockstep_steps_per_s"])
    result["lockstep_pairs"] = [
        {"controller_steps_per_s": c["lockstep_steps_per_s"],
         "relay_steps_per_s": r["lockstep_steps_per_s"],
         "ratio": _ratio(c["lockstep_steps_per_s"], r["lockstep_steps_per_s"])}
        for c, r in zip(ctrl_runs, relay_runs)]

    # ---- phase 3: real time --------------------------------------------------------------
    if args.realtime_seconds > 0:
        from aac_ros.bench.common import scheduling_stalls

        progress("bench loop: machine scheduling stalls (3 s busy loop, no nodes running)")
        stalls = result["machine_scheduling_stalls"] = scheduling_stalls(3.0)
        progress(f"bench loop: {stalls['stalls_per_s']:.1f} stalls > 1 ms per second, longest "
                 f"{stalls['max_stall_s'] * 1e3:.1f} ms")
        if pin and args.realtime_priority > 0:
            # the two CPUs of the tuned run, each alone: a tick whose sim or controller CPU is
            # away for > 1 ms cannot be answered on time
            per_cpu = {str(c): scheduling_stalls(3.0, cpu=c) for c in pin}
            away = sum(st["stalled_fraction"] for st in per_cpu.values())
            result["machine_scheduling_stalls_per_cpu"] = per_cpu
            result["realtime_on_time_ceiling_estimate"] = max(0.0, 1.0 - away)
            progress("bench loop: per CPU " + ", ".join(
                f"CPU {c}: {st['stalls_per_s']:.1f} stalls/s, {st['stalled_fraction'] * 100:.2f} % "
                f"of the time away" for c, st in per_cpu.items())
                + f"; on-time ceiling ~{result['realtime_on_time_ceiling_estimate']:.4f}")
        top = args.realtime_priority if args.realtime_priority > 0 else 0
        seconds = args.realtime_seconds / args.pairs
        if top:
            rt = _realtime_phase(args, log_dir, env, 0, None, seconds=args.realtime_seconds)
            result["realtime_baseline_normal_scheduling"] = {
                k: v for k, v in rt.items() if not k.startswith("controller_diag")}
        # the controller against the rclpy floor, same scheduling, interleaved pairs
        runs = _interleaved(args.pairs, lambda loop: _realtime_phase(
            args, log_dir, env, top, pin if top else None, loop=loop, seconds=seconds))
        ctrl, relay = _pool_realtime(runs["controller"]), _pool_realtime(runs["relay"])
        result.update(ctrl)
        for key in ("realtime_on_time_fraction", "realtime_latency_median_s",
                    "realtime_latency_p99_s"):
            result[f"relay_{key}"] = relay[key]
            result[f"{key}_vs_relay"] = _ratio(result[key], relay[key])
        result["realtime_on_time_points_below_relay"] = 100.0 * (
            relay["realtime_on_time_fraction"] - ctrl["realtime_on_time_fraction"])
        result["relay_realtime_tick_rate_hz"] = relay["realtime_tick_rate_hz"]
        result["realtime_pairs"] = [
            {side: {k: r[k] for k in ("realtime_on_time_fraction", "realtime_latency_median_s",
                                      "realtime_latency_p99_s")}
             for side, r in (("controller", c), ("relay", rl))}
            for c, rl in zip(runs["controller"], runs["relay"])]

    # ---- phase 4: re-planning ------------------------------------------------------------
    if args.replan_goals > 0:
        result.update(_replan_phase(args, log_dir, env, model, rng))

    # ---- controller compute per tick -----------------------------------------------------
    diag = result.get("controller_diagnostics_realtime") or result.get(
        "controller_diagnostics_lockstep") or {}
    st = Status(0.0, 0, "controller", 0, "", dict(diag))
    med = _find_value(st, ("compute", "median")) or _find_value(st, ("tick", "median"))
    p99 = _find_value(st, ("compute", "p99")) or _find_value(st, ("tick", "p99"))
    if med and p99:
        result["controller_tick_median_s"] = _seconds(*med)
        result["controller_tick_p99_s"] = _seconds(*p99)
        result["controller_tick_source"] = f"controller diagnostics ({med[0]}, {p99[0]})"
        cb_med = _find_value(st, ("callback", "median"))
        cb_p99 = _find_value(st, ("callback", "p99"))
        if cb_med and cb_p99:  # the same tick including the DDS publish of the command
            result["controller_callback_median_s"] = _seconds(*cb_med)
            result["controller_callback_p99_s"] = _seconds(*cb_p99)
    else:
        progress("bench loop: controller reports no compute time; timing the core in-process")
        ct = core_tick_timing(seed=args.seed)
        result["controller_tick_median_s"] = ct["median_s"]
        result["controller_tick_p99_s"] = ct["p99_s"]
        result["controller_tick_source"] = ("in-process core timing (fallback): "
                                            "PolicyTracker.acceleration + TorqueMap")
    result["machine"] = machine()
    result["versions"] = versions(("rosbags",))
    write_json(result, args.json)
    return 0


def _planner_ready_phase(args: Any, log_dir: Path, env: Mapping[str, str], model: Any, *,
                         cold: bool) -> dict[str, Any]:
    """Start a planner (beside a lockstep sim that holds still) and send it a goal every
    0.25 s from its start: the time to the first policy, ``planner_ready_{cold,warm}_s``.

    ``cold``: an empty ``NUMBA_CACHE_DIR``, as on a fresh install (the planner then plans
    with the numpy sweep while its kernels compile in the background).
    """
    import re

    from aac_ros.bench.common import progress

    tag = "cold" if cold else "warm"
    penv = dict(env)
    if cold:
        penv["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="aac_ros_numba_cold_")
    progress(f"bench loop: planner start-up, {tag} numba cache")
    probe = Probe("aac_bench_ready_probe", joint_states=False, commands=False, policies=True)
    procs = NodeGroup(log_dir=log_dir, env=env)
    out: dict[str, Any] = {}
    try:
        procs.start("sim_arm", {"mode": "lockstep"}, label=f"sim_arm.ready_{tag}")
        if not _wait_diag(probe, "sim_arm", args.startup_timeout):
            raise RuntimeError("sim_arm did not start")
        target = random_goal(model, np.random.default_rng(args.seed), args.flight)
        t0 = time.perf_counter()
        planner = procs.start("planner", {"use_sim_time": True}, env=penv,
                              label=f"planner.ready_{tag}")
        i, got = 0, None
        end = t0 + args.startup_timeout
        while got is None and time.perf_counter() < end and planner.alive():
            if probe.goal_pub.get_subscription_count() > 0:
                probe.send_goal(model.joint_names, [target], [args.flight],
                                goal_id=f"ready-{tag}-{i}")
                i += 1
            got = probe.wait_for(lambda: probe.policies[0] if probe.policies else None, 0.25,
                                 poll=0.002)
        if got is None:
            raise RuntimeError(f"the planner ({tag} cache) planned no goal within "
                               f"{args.startup_timeout:g} s")
        out[f"planner_ready_{tag}_s"] = got.wall - t0
        ack = probe.wait_status(lambda st: st.values.get("goal_id", "").startswith(
            f"ready-{tag}") and st.values.get("result") == "accepted", 5.0)
        out[f"planner_ready_{tag}_solver"] = ack.values.get("solver") if ack else None
        if cold and not args.no_compile_time:  # the kernels compile on in the background
            seen = probe.wait_for(lambda: re.search(r"planning kernels ready after ([0-9.]+) s",
                                                    planner.stderr()), args.startup_timeout)
            out["planner_kernels_compile_cold_s"] = float(seen.group(1)) if seen else None
        progress(f"bench loop: planner ({tag} cache) planned its first goal "
                 f"{out[f'planner_ready_{tag}_s']:.2f} s after its start "
                 f"(solver {out[f'planner_ready_{tag}_solver']})")
    finally:
        procs.stop()
        probe.close()
        if cold:
            import shutil

            shutil.rmtree(penv["NUMBA_CACHE_DIR"], ignore_errors=True)
    return out


def _replan_phase(args: Any, log_dir: Path, env: Mapping[str, str], model: Any,
                  rng: np.random.Generator) -> dict[str, Any]:
    """sim_arm (realtime) + controller + planner with ``replan_rate``: ``--replan-goals``
    reaches one after another; the re-planning keys (module docstring, phase 4)."""
    from aac_ros.bench.common import progress

    rate = float(args.replan_rate)
    progress(f"bench loop: re-planning at {rate:g} Hz, {args.replan_goals} reaches of "
             f"{args.flight:g} s (real time: sim_arm + controller + planner)")
    probe = Probe("aac_bench_probe_replan", joint_states=False, commands=False, policies=False)
    procs = NodeGroup(log_dir=log_dir, env=env)
    try:
        procs.start("sim_arm", {"mode": "realtime"}, label="sim_arm.replan")
        procs.start("controller", {"use_sim_time": False}, label="controller.replan")
        procs.start("planner", {"use_sim_time": False, "replan_rate": rate},
                    label="planner.replan")
        if not probe.wait_planner_ready(args.startup_timeout):
            raise RuntimeError("the re-planning phase's planner is not ready")
        first = _wait_diag(probe, "sim_arm", 10.0, since=time.perf_counter())
        accepted = 0
        for i in range(args.replan_goals):
            gid = f"replan-{i}"
            t0 = probe.send_goal(model.joint_names, [random_goal(model, rng, args.flight)],
                                 [args.flight], goal_id=gid)
            ack = probe.wait_status(lambda st: st.values.get("goal_id") == gid, 30.0, since=t0)
            accepted += bool(ack and ack.values.get("result") == "accepted")
            time.sleep(args.flight + 0.3 + 0.2)   # the move, its task window, a little hold
        t_end = time.perf_counter()
        plan = _wait_diag(probe, topics.DIAG_PLANNER, 10.0, since=t_end,
                          pred=lambda st: st.name == topics.DIAG_PLANNER)
        ctrl = _wait_diag(probe, topics.DIAG_CONTROLLER, 10.0, since=t_end,
                          pred=lambda st: st.name == topics.DIAG_CONTROLLER)
        last = _wait_diag(probe, "sim_arm", 10.0, since=t_end)
    finally:
        procs.stop()
        probe.close()
    if plan is None or ctrl is None:
        raise RuntimeError("the re-planning phase got no planner or controller diagnostics")
    num = _status_number
    published = num(plan, "replans") or 0.0
    within = num(ctrl, "replans_within_10ms") or 0.0
    med, p99 = num(plan, "replan_latency_median_ms"), num(plan, "replan_latency_p99_ms")
    pub_med, pub_p99 = num(plan, "replan_publish_median_ms"), num(plan, "replan_publish_p99_ms")
    d_med, d_p99 = num(ctrl, "replan_delay_median_ms"), num(ctrl, "replan_delay_p99_ms")
    ticks = (num(last, "ticks") or 0.0) - (num(first, "ticks") or 0.0)
    on_time = (num(last, "answered_within_dt") or 0.0) - (num(first, "answered_within_dt") or 0.0)
    out = {
        "replan_settings": {"replan_rate_hz": rate, "goals": args.replan_goals,
                            "accepted": accepted, "flight_s": args.flight, "mode": "realtime"},
        "replan_latency_median_s": med * 1e-3 if med is not None else None,
        "replan_latency_p99_s": p99 * 1e-3 if p99 is not None else None,
        "replan_in_effect_within_10ms_fraction": within / published if published else None,
        "replan_publish_median_s": pub_med * 1e-3 if pub_med is not None else None,
        "replan_publish_p99_s": pub_p99 * 1e-3 if pub_p99 is not None else None,
        "replan_published": int(published),
        "replan_skipped": int(num(plan, "replans_skipped") or 0),
        "replan_taken": int(num(ctrl, "replans_taken") or 0),
        "replan_ignored": int(num(ctrl, "replans_ignored") or 0),
        "replan_delay_median_s": d_med * 1e-3 if d_med is not None else None,
        "replan_delay_p99_s": d_p99 * 1e-3 if d_p99 is not None else None,
        "replan_torque_jump_max_nm": num(ctrl, "replan_torque_jump_max_nm"),
        "replan_controller_faults": int(num(ctrl, "faults") or 0),
        "replan_realtime_on_time_fraction": on_time / ticks if ticks > 0 else None,
    }
    progress(f"bench loop: re-planning: {out['replan_published']} re-plans, latency median "
             f"{(med or float('nan')):.3f} ms, p99 {(p99 or float('nan')):.3f} ms; "
             f"in effect within 10 ms: {out['replan_in_effect_within_10ms_fraction']}")
    return out


def _ratio(value: float | None, floor: float | None) -> float | None:
    """``value / floor`` (the controller's figure over the relay's); None if either is
    missing or not finite, or the floor is 0."""
    if value is None or not floor or not math.isfinite(value) or not math.isfinite(floor):
        return None
    return float(value) / float(floor)


def _parse_affinity(text: str) -> tuple[int, int] | None:
    """``"0,1"`` → (0, 1); ``"auto"`` → the first two CPUs (None with one); ``"none"`` →
    None; UserError otherwise or for a CPU this process may not use."""
    from aac_ros.errors import UserError

    available = os.sched_getaffinity(0)
    if text.strip().lower() == "auto":
        cpus = sorted(available)
        return (cpus[0], cpus[1]) if len(cpus) >= 2 else None
    if text.strip().lower() == "none":
        return None
    try:
        sim, ctrl = (int(x) for x in text.split(","))
    except ValueError:
        raise UserError(f"--cpu-affinity: expected SIM,CONTROLLER CPU ids, auto or none, "
                        f"got {text!r}")
    if sim not in available or ctrl not in available:
        raise UserError(f"--cpu-affinity {text}: this machine has CPUs {sorted(available)}")
    return sim, ctrl


def _loop_node(procs: NodeGroup, loop: str, params: Mapping[str, Any],
               label: str) -> NodeProcess:
    """Start the node answering sim_arm (in the controller's place of ``procs``): the
    controller, or the bench's rclpy relay (:mod:`aac_ros.bench.relay`) with the same
    parameters."""
    if loop == "relay":
        return procs.start("controller", params, exe="relay",
                           label=label.replace("controller", "relay", 1),
                           module="aac_ros.bench.relay")
    return procs.start("controller", params, label=label)


#: Runs so far per lockstep configuration (each run records its own bag).
_RUNS: dict[str, int] = {}


def _interleaved(pairs: int, run: Callable[[str], dict[str, Any]]) -> dict[str, list]:
    """``run("controller")`` and ``run("relay")`` ``pairs`` times each, in the order
    controller, relay, relay, controller, controller, relay, ... (ABBA), so that a machine whose
    speed drifts (other load, a virtual machine's stolen time) weighs on both alike."""
    out: dict[str, list] = {"controller": [], "relay": []}
    for i in range(pairs):
        for loop in (("controller", "relay") if i % 2 == 0 else ("relay", "controller")):
            out[loop].append(run(loop))
    return out


def _sum_missing(runs: Sequence[Mapping[str, Any]]) -> int | None:
    """Total states missing from the bags of ``runs`` (None if a bag could not be read)."""
    counts = [r["lockstep_recorder_missing_states"] for r in runs]
    return None if any(c is None for c in counts) else int(sum(counts))


def _pool_realtime(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Real-time runs of one loop as one: counts summed (on-time = all answered within dt /
    all ticks), latency median and p99 = the median of the runs' values."""
    counts = {k: sum(r["realtime_counts"][k] for r in runs) for k in runs[0]["realtime_counts"]}
    ticks = max(counts["ticks"], 1.0)

    def med(key: str) -> float | None:
        vals = [r[key] for r in runs if r[key] is not None]
        return float(np.median(vals)) if vals else None

    out = dict(runs[-1])
    out.update({
        "realtime_on_time_fraction": counts["answered_within_dt"] / ticks,
        "realtime_answered_before_next_tick_fraction": 1.0 - counts["missing_commands"] / ticks,
        "realtime_tick_rate_hz": counts["ticks"] / max(counts["wall_s"], 1e-9),
        "realtime_counts": counts,
        "realtime_runs": len(runs),
    })
    for key in ("realtime_sim_latency_median_s", "realtime_sim_latency_p99_s",
                "realtime_latency_median_s", "realtime_latency_p99_s"):
        out[key] = med(key)
    return out


def _realtime_phase(args: Any, log_dir: Path, env: Mapping[str, str],
                    priority: int, pin: tuple[int, int] | None = None,
                    loop: str = "controller", seconds: float | None = None) -> dict[str, Any]:
    """sim_arm (realtime, 1 kHz) + controller for ``seconds`` (default ``--realtime-seconds``);
    the real-time keys.

    ``priority`` > 0 runs both nodes with ``realtime_priority`` (SCHED_FIFO for all their
    threads); 0 = normal scheduling. ``pin`` = (sim CPU, controller CPU) for ``cpu_affinity``.
    ``loop="relay"``: the rclpy relay in the controller's place (same scheduling).
    """
    from aac_ros.bench.common import progress

    what = f"SCHED_FIFO {priority}" if priority else "normal scheduling"
    if pin:
        what += f", sim_arm on CPU {pin[0]}, controller on CPU {pin[1]}"
    sim_extra = {"cpu_affinity": [pin[0]]} if pin else {}
    ctrl_extra = {"cpu_affinity": [pin[1]]} if pin else {}
    seconds = args.realtime_seconds if seconds is None else seconds
    progress(f"bench loop: real time 1 kHz for {seconds:g} s (sim_arm + {loop}, {what})")
    probe = Probe("aac_bench_probe_rt", joint_states=False, commands=False, policies=False)
    procs = NodeGroup(log_dir=log_dir, env=env)
    tag = f"realtime.prio{priority}"
    try:
        procs.start("sim_arm", {"mode": "realtime", "realtime_priority": priority, **sim_extra},
                    label=f"sim_arm.{tag}")
        _loop_node(procs, loop, {"use_sim_time": False, "realtime_priority": priority,
                                 **ctrl_extra}, f"controller.{tag}")
        # the loop is closed once the sim has timed an answer (a latency it can report)
        first = _wait_diag(probe, "sim_arm", args.startup_timeout, since=time.perf_counter(),
                           pred=lambda st: _sim_ticks(st) > 0
                           and _status_number(st, "latency_median_us") is not None)
        if first is None:  # no answer timed yet: measure from the first tick (latency None)
            first = _wait_diag(probe, "sim_arm", args.startup_timeout, since=0.0,
                               pred=lambda st: _sim_ticks(st) > 0)
        if first is None:
            raise RuntimeError("real-time sim_arm reports no ticks")
        # warm-up: skip the first second of commands
        first = _wait_diag(probe, "sim_arm", 10.0, since=first.wall + 1.0)
        last = _wait_diag(probe, "sim_arm", seconds + 10.0, since=first.wall + seconds)
        ctrl = probe.latest_status("controller")
    finally:
        procs.stop()
        probe.close()
    d = {k: (_status_number(last, k) or 0.0) - (_status_number(first, k) or 0.0)
         for k in ("ticks", "missing_commands", "late_commands", "overruns",
                   "safe_action_ticks", "answered_within_dt")}
    wall = last.wall - first.wall
    ticks = max(d["ticks"], 1.0)
    applied = _status_number(last, "realtime_priority")
    sim_med, sim_p99 = (_status_number(last, k) for k in ("latency_median_us", "latency_p99_us"))
    out: dict[str, Any] = {
        "realtime_priority": int(applied) if applied is not None else 0,
        "realtime_cpu_affinity": {
            "sim_arm": last.values.get("cpu_affinity", "all"),
            "controller": (ctrl.values.get("cpu_affinity", "all") if ctrl else None)},
        "realtime_on_time_fraction": d["answered_within_dt"] / ticks,
        "realtime_answered_before_next_tick_fraction": 1.0 - d["missing_commands"] / ticks,
        "realtime_sim_latency_median_s": sim_med * 1e-6 if sim_med is not None else None,
        "realtime_sim_latency_p99_s": sim_p99 * 1e-6 if sim_p99 is not None else None,
        "realtime_tick_rate_hz": d["ticks"] / wall,
        "realtime_counts": {**d, "wall_s": wall},
        "realtime_latency_median_s": sim_med * 1e-6 if sim_med is not None else None,
        "realtime_latency_p99_s": sim_p99 * 1e-6 if sim_p99 is not None else None,
        "realtime_latency_source": "sim_arm /diagnostics: state publish -> matching command "
                                   "received (latency_median_us, latency_p99_us)",
        "controller_diagnostics_realtime": ctrl.values if ctrl else None,
    }
    progress(f"bench loop: real time ({loop}, {what}) on-time "
             f"{out['realtime_on_time_fraction']:.4f}, {out['realtime_tick_rate_hz']:.0f} "
             "ticks/s, latency median "
             + (f"{out['realtime_latency_median_s'] * 1e3:.3f} ms"
                if out["realtime_latency_median_s"] is not None else "not measured"))
    return out


def _bag_missing_ticks(bag: Path, dt_ns: int = 1_000_000) -> int | None:
    """Ticks missing between the first and last ``/joint_states`` of a lockstep bag.

    Read with ``rosbags`` (the independent reader); None if the bag cannot be read.
    """
    from rosbags.highlevel import AnyReader

    ticks: set[int] = set()
    try:
        with AnyReader([bag]) as reader:
            conns = [c for c in reader.connections if c.topic == topics.JOINT_STATES]
            for conn, _t, raw in reader.messages(connections=conns):
                m = reader.deserialize(raw, conn.msgtype)
                ticks.add(round((m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
                                / dt_ns))
    except Exception:  # noqa: BLE001 - a damaged bag is reported as None, not a crash
        return None
    return (max(ticks) - min(ticks) + 1 - len(ticks)) if ticks else None


def _lockstep_tuned_phase(args: Any, log_dir: Path, env: Mapping[str, str],
                          pin: tuple[int, int] | None, loop: str = "controller",
                          prio: int | None = None) -> dict[str, Any]:
    """The lockstep stack with sim_arm and controller at ``--realtime-priority`` (SCHED_FIFO),
    pinned to one CPU each, and the recorder at that priority − 10 (so that it keeps up with
    the faster loop); the planner at normal scheduling. Steps/s and what the recorder missed.

    ``loop="relay"``: the rclpy relay in the controller's place; ``prio=0``: the same stack
    with normal scheduling (no pinning unless ``pin``).
    """
    from aac_ros.bench.common import progress

    prio = args.realtime_priority if prio is None else prio
    rec_prio = max(1, prio - 10) if prio else 0
    where = f", sim_arm on CPU {pin[0]}, {loop} on CPU {pin[1]}" if pin else ""
    progress(f"bench loop: lockstep with {loop}, "
             + (f"SCHED_FIFO {prio}{where}, recorder FIFO {rec_prio}" if prio
                else f"normal scheduling{where}"))
    tag = f"lockstep_{'tuned' if prio else 'normal'}{'_relay' if loop == 'relay' else ''}"
    _RUNS[tag] = _RUNS.get(tag, 0) + 1
    bag = log_dir / f"bag_{tag}_{_RUNS[tag]}"
    probe = Probe(f"aac_bench_probe_{tag}", joint_states=False, commands=False, policies=False)
    procs = NodeGroup(log_dir=log_dir, env=env)
    try:
        procs.start("recorder", {"use_sim_time": True, "bag_path": str(bag),
                                 "realtime_priority": rec_prio}, label=f"recorder.{tag}")
        procs.start("sim_arm", {"mode": "lockstep", "realtime_priority": prio,
                                **({"cpu_affinity": [pin[0]]} if pin else {})},
                    label=f"sim_arm.{tag}")
        _loop_node(procs, loop, {"use_sim_time": True, "realtime_priority": prio,
                                 **({"cpu_affinity": [pin[1]]} if pin else {})},
                   f"controller.{tag}")
        procs.start("planner", {"use_sim_time": True}, label=f"planner.{tag}")
        _measure_sim_rate(probe, 2.0, args.startup_timeout)  # warm-up
        m = _measure_sim_rate(probe, args.lockstep_seconds, 30.0)
        applied = _status_number(m["last"], "realtime_priority")
    finally:
        procs.stop()
        probe.close()
    missing = _bag_missing_ticks(bag)
    progress(f"bench loop: lockstep ({tag}) {m['steps_per_s']:.0f} steps/s, recorder missed "
             f"{missing} states")
    return {"lockstep_steps_per_s": m["steps_per_s"],
            "lockstep_realtime_factor": m["realtime_factor"],
            "lockstep_measured_wall_s": m["wall_s"],
            "lockstep_recorder_missing_states": missing,
            "lockstep_scheduling": {"sim_arm_and_controller_priority": int(applied or 0),
                                    "recorder_priority": rec_prio,
                                    "cpu_affinity": {"sim_arm": pin[0], "controller": pin[1]}
                                    if pin else None}}
