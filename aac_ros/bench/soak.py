"""``aac-ros bench soak``: the full stack in lockstep for a while; memory and message loss.

sim_arm (lockstep) + controller + planner + recorder in separate processes, a probe node in
this process sending a valid goal every ``--goal-period`` seconds of **sim** time. After a
warm-up (``--warmup`` wall seconds and at least two planned goals) the resident set size of every
node process is read from ``/proc/<pid>/status`` (``VmRSS``) every ``--rss-period`` seconds;
start and end RSS are the medians of the samples in the first and last ``--rss-window``
seconds, growth = end / start − 1 (also reported: the least-squares slope in KiB/min and the
whole series; ``--plot`` draws it).

Message accounting over the measured window (from the first sim tick after warm-up, ``k0``, to
the last tick the sim published, ``k1``; the controller is stopped first so the loop halts):

``/joint_states``, ``/clock``
    published = every tick ``k0 … k1`` (lockstep: one state and one clock per tick, stamp
    ``k·dt``); recorded = distinct ticks of that range in the bag.
``/effort_controller/commands``
    published = one answering command per step ``k0 … k1−1`` (the sim steps only on the
    command for its current state); recorded = distinct stamp keys (``layout.data_offset``)
    of that range in the bag.
``/aac/goal``
    published = the goals the probe sent after warm-up (goal id = ``header.frame_id``);
    recorded = those ids in the bag.
``/aac/policy``
    published = the plans the probe received after warm-up (plan id); recorded = those ids.

The bag is read back with the independent ``rosbags`` library. ``zero_loss`` is true when every
published message of the window was recorded; ``rss_ok`` when no process grew by more than 5 %.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aac_ros import topics
from aac_ros.bench.common import machine, progress, versions, write_json
from aac_ros.bench.probe import Probe, isolate_domain, random_goal
from aac_ros.errors import UserError
from aac_ros.procs import NodeGroup

NODES = ("recorder", "sim_arm", "controller", "planner")


def _read_bag(bag: Path, k0: int, k1: int, dt_ns: int) -> dict[str, Any]:
    """Recorded ticks, command keys, goal ids and plan ids in the window, via ``rosbags``."""
    from rosbags.highlevel import AnyReader

    from aac_ros.nodes.common import stamp_key

    js_ticks: set[int] = set()
    clock_ticks: set[int] = set()
    cmd_keys: set[int] = set()
    goal_ids: list[str] = []
    plan_ids: list[int] = []
    totals: dict[str, int] = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages():
            totals[conn.topic] = totals.get(conn.topic, 0) + 1
            if conn.topic == topics.JOINT_STATES:
                m = reader.deserialize(raw, conn.msgtype)
                k = round((m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec) / dt_ns)
                if k0 <= k <= k1:
                    js_ticks.add(k)
            elif conn.topic == topics.CLOCK:
                m = reader.deserialize(raw, conn.msgtype)
                k = round((m.clock.sec * 1_000_000_000 + m.clock.nanosec) / dt_ns)
                if k0 <= k <= k1:
                    clock_ticks.add(k)
            elif conn.topic == topics.COMMANDS:
                m = reader.deserialize(raw, conn.msgtype)
                cmd_keys.add(int(m.layout.data_offset))
            elif conn.topic == topics.GOAL:
                goal_ids.append(reader.deserialize(raw, conn.msgtype).header.frame_id)
            elif conn.topic == topics.POLICY:
                m = reader.deserialize(raw, conn.msgtype)
                plan_ids.append(int(m.data[1]))

    class _S:  # stamp_key wants .sec/.nanosec
        __slots__ = ("sec", "nanosec")

    s = _S()
    wanted_keys = set()
    for k in range(k0, k1):
        s.sec, s.nanosec = divmod(k * dt_ns, 1_000_000_000)
        wanted_keys.add(stamp_key(s))
    return {"js_ticks": js_ticks, "clock_ticks": clock_ticks,
            "cmd_keys": cmd_keys & wanted_keys, "cmd_wanted": len(wanted_keys),
            "goal_ids": goal_ids, "plan_ids": plan_ids, "totals": totals}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="aac-ros bench soak", description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0,
                    help="wall minutes of the measured run (after warm-up)")
    ap.add_argument("--json", metavar="FILE", help="also write the JSON here")
    ap.add_argument("--goal-period", type=float, default=1.0, help="sim seconds between goals")
    ap.add_argument("--flight", type=float, default=0.6, help="goal time of each goal, s")
    ap.add_argument("--warmup", type=float, default=5.0, help="wall seconds of warm-up")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=500.0,
                    help="lockstep ticks per wall second at most (sim_arm lockstep_max_rate; "
                         "0 = unpaced). Nothing in lockstep waits for the recorder, so an "
                         "unpaced loop can outrun it on a loaded machine (default 500)")
    ap.add_argument("--rss-period", type=float, default=5.0,
                    help="wall seconds between RSS samples of the node processes")
    ap.add_argument("--rss-window", type=float, default=30.0,
                    help="start/end RSS = median of the samples in the first/last this many "
                         "seconds (at most a quarter of the run)")
    ap.add_argument("--plot", metavar="PNG", help="also plot RSS over time to this file")
    ap.add_argument("--log-dir", default=None, help="node logs and the bag (default: temp dir)")
    ap.add_argument("--startup-timeout", type=float, default=180.0,
                    help="s to wait for the nodes (the planner compiles numba kernels once)")
    args = ap.parse_args(list(argv) if argv is not None else None)
    if not args.minutes > 0 or not args.goal_period > 0 or not args.flight > 0:
        raise UserError("--minutes, --goal-period and --flight must be > 0")
    if not args.rss_period > 0 or not args.rss_window > 0:
        raise UserError("--rss-period and --rss-window must be > 0")
    from aac_ros.core.model import ArmModel

    model = ArmModel.default()
    rng = np.random.default_rng(args.seed)
    dt_ns = 1_000_000
    domain = isolate_domain()
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="aac_ros_bench_soak_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    bag = log_dir / "bag"
    env = dict(os.environ)
    sim_env = env
    result: dict[str, Any] = {"benchmark": "soak", "settings": {
        "minutes": args.minutes, "goal_period_sim_s": args.goal_period, "flight_s": args.flight,
        "warmup_s": args.warmup, "seed": args.seed, "lockstep_max_rate": args.rate,
        "dof": model.n, "bag": str(bag),
        "log_dir": str(log_dir), "executor": os.environ.get("AAC_ROS_EXECUTOR", "node default"),
        "ros_domain_id": domain}}
    progress(f"bench soak: lockstep stack {', '.join(NODES)}; logs and bag in {log_dir}")
    # sim time from /clock (cheap): the probe must not compete with the recorder for CPU
    probe = Probe("aac_soak_probe", joint_states=False, clock=True, commands=False,
                  policies=True)
    procs = NodeGroup(log_dir=log_dir, env=env)
    sent: list[tuple[str, float]] = []
    counter = [0]

    def send_goal() -> None:
        gid = f"soak-{counter[0]}"
        counter[0] += 1
        t = probe.send_goal(model.joint_names, [random_goal(model, rng, args.flight)],
                            [args.flight], goal_id=gid)
        sent.append((gid, t))

    try:
        procs.start("recorder", {"use_sim_time": True, "bag_path": str(bag)})
        procs.start("sim_arm", {"mode": "lockstep", "lockstep_max_rate": float(args.rate)},
                    env=sim_env)
        procs.start("planner", {"use_sim_time": True})
        procs.start("controller", {"use_sim_time": True})
        if not probe.wait_for(lambda: probe.stamp_ns() > 100_000_000, args.startup_timeout):
            raise RuntimeError(f"the lockstep loop does not run; see the logs in {log_dir}")
        if not probe.wait_planner_ready(args.startup_timeout):
            raise RuntimeError("the planner is not ready (no 'ready' status, no /aac/goal "
                               "subscription)")
        period_ns = int(args.goal_period * 1e9)

        def run_until(wall_end: float, min_goals: int = 0) -> None:
            next_ns = probe.stamp_ns()
            start_count = len(sent)
            while time.perf_counter() < wall_end or len(sent) - start_count < min_goals:
                if probe.stamp_ns() >= next_ns:
                    send_goal()
                    next_ns += period_ns
                time.sleep(0.005)
                if time.perf_counter() > wall_end + 120:
                    raise RuntimeError("goals are not being sent (sim time stalled?)")

        progress(f"bench soak: warm-up {args.warmup:g} s")
        run_until(time.perf_counter() + args.warmup, min_goals=2)
        # every warm-up goal planned before the window starts (policies carry no goal id)
        probe.wait_for(lambda: len(probe.policies) >= len(sent), 30.0)
        warm_wall = time.perf_counter()
        k0 = probe.stamp_ns() // dt_ns + 1
        n_sent_warm = len(sent)
        series: dict[str, list[tuple[float, int]]] = {n: [] for n in procs}

        def sample_rss() -> None:
            t = time.perf_counter() - warm_wall
            for n, p in procs.items():
                kib = p.rss_kib()
                if kib is not None:
                    series[n].append((round(t, 2), kib))

        sample_rss()
        progress(f"bench soak: RSS at start (KiB) {({n: v[-1][1] for n, v in series.items() if v})}"
                 f"; running {args.minutes:g} min")
        end = time.perf_counter() + 60.0 * args.minutes
        last_report = last_sample = time.perf_counter()
        while time.perf_counter() < end:
            run_until(min(end, time.perf_counter() + min(10.0, args.rss_period)))
            if time.perf_counter() - last_sample >= args.rss_period:
                last_sample = time.perf_counter()
                sample_rss()
            if time.perf_counter() - last_report >= 10.0:
                last_report = time.perf_counter()
                progress(f"bench soak: sim t={probe.stamp_ns() / 1e9:.1f} s, goals {len(sent)}, "
                         f"plans {len(probe.policies)}, "
                         f"{(end - time.perf_counter()) / 60:.1f} min left")
        sample_rss()
        # let the last goals' policies arrive, then halt the loop: stop the controller
        probe.wait_for(lambda: len(probe.policies) >= len(sent), 10.0)
        time.sleep(0.5)
        alive = {n: p.alive() for n, p in procs.items()}
        procs["controller"].stop()
        probe.wait_for(lambda: False, 0.6)
        k1 = probe.stamp_ns() // dt_ns
        with probe.lock:
            plans_after = [p.plan_id for p in probe.policies if p.wall >= warm_wall]
        rec_rc = procs.stop()["recorder"]  # sim_arm, planner, then (after 0.5 s) the recorder
    finally:
        procs.stop()
        probe.close()
    progress("bench soak: reading the bag back with rosbags")
    got = _read_bag(bag, k0, k1, dt_ns)
    goals_after = [g for g, _ in sent[n_sent_warm:]]
    goal_set = set(got["goal_ids"])
    plan_set = set(got["plan_ids"])
    per_topic = {
        topics.JOINT_STATES: {"published": k1 - k0 + 1, "recorded": len(got["js_ticks"])},
        topics.CLOCK: {"published": k1 - k0 + 1, "recorded": len(got["clock_ticks"])},
        topics.COMMANDS: {"published": got["cmd_wanted"],
                                        "recorded": len(got["cmd_keys"])},
        topics.GOAL: {"published": len(goals_after),
                      "recorded": sum(g in goal_set for g in goals_after)},
        topics.POLICY: {"published": len(plans_after),
                        "recorded": sum(p in plan_set for p in plans_after)},
    }
    window_s = min(args.rss_window, 15.0 * args.minutes)  # at most a quarter of the run
    rss_start, rss_end, slope = _rss_summary(series, window_s)
    growth = {n: (rss_end[n] / rss_start[n] - 1.0) if rss_start.get(n) and rss_end.get(n)
              else None for n in procs}
    result.update({
        "window_ticks": [int(k0), int(k1)],
        "sim_seconds": (k1 - k0) * dt_ns / 1e9,
        "goals_sent": len(goals_after),
        "goals_planned": len(plans_after),
        "topics": per_topic,
        "bag_totals": got["totals"],
        "rss_kib_start": rss_start, "rss_kib_end": rss_end,
        "rss_growth_fraction": growth,
        "rss_slope_kib_per_min": slope,
        "rss_window_s": window_s,
        "rss_kib_series": {n: [list(x) for x in v] for n, v in series.items()},
        "missing_plan_ids": sorted(set(plans_after) - plan_set),
        "processes_alive_at_end": alive,
        "recorder_exit_code": rec_rc,
        "zero_loss": all(t["published"] == t["recorded"] for t in per_topic.values()),
        "rss_ok": all(g is not None and g <= 0.05 for g in growth.values()),
        "machine": machine(), "versions": versions(("rosbags",)),
    })
    progress(f"bench soak: zero_loss={result['zero_loss']} rss_ok={result['rss_ok']} "
             f"goals planned {len(plans_after)}/{len(goals_after)}")
    write_json(result, args.json)
    if args.plot:
        _plot_rss(series, args.plot, growth)
        progress(f"bench soak: RSS plot {args.plot}")
    return 0


def _rss_summary(series: dict[str, list[tuple[float, int]]], window_s: float
                 ) -> tuple[dict[str, int | None], dict[str, int | None], dict[str, float | None]]:
    """Start/end RSS (KiB) = median of the samples in the first/last ``window_s`` seconds.

    One reading is noisy: a process that handles 1.7 MB messages is ±2 % off its trend
    depending on whether such a buffer happens to be live, so the growth compares medians.
    Also the least-squares slope (KiB per minute) over the whole measured window.
    """
    start: dict[str, int | None] = {}
    end: dict[str, int | None] = {}
    slope: dict[str, float | None] = {}
    for name, pts in series.items():
        if not pts:
            start[name] = end[name] = slope[name] = None
            continue
        t = np.array([p[0] for p in pts], float)
        kib = np.array([p[1] for p in pts], float)
        first = kib[t <= t[0] + window_s]
        last = kib[t >= t[-1] - window_s]
        start[name], end[name] = int(np.median(first)), int(np.median(last))
        slope[name] = (float(np.polyfit(t / 60.0, kib, 1)[0]) if len(pts) >= 3
                       and t[-1] > t[0] else None)
    return start, end, slope


def _plot_rss(series: dict[str, list[tuple[float, int]]], path: str,
              growth: dict[str, float | None]) -> None:
    """RSS of every node process over the measured window, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, pts in series.items():
        if pts:
            g = growth.get(name)
            label = (f"{name} ({pts[0][1] / 1024:.0f} MiB at start, {100 * g:+.1f} %)"
                     if g is not None else name)
            ax.plot([p[0] / 60 for p in pts], [100.0 * (p[1] / pts[0][1] - 1.0) for p in pts],
                    label=label)
    ax.axhline(5.0, color="k", ls="--", lw=0.8, label="target: +5 %")
    ax.set_xlabel("time after warm-up (min)")
    ax.set_ylabel("RSS change from the first sample (%)")
    ax.set_title("aac-ros bench soak: resident memory per node process")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
