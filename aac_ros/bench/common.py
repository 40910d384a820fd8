"""Shared helpers of the benchmarks: timing, machine and version info, JSON output, progress."""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

PACKAGES = ("numpy", "scipy", "numba", "pin", "ros-jazzy-rclpy", "mcap", "aac_ros")


def versions(extra: Iterable[str] = ()) -> dict[str, str]:
    """Installed versions of the packages a figure depends on."""
    out = {"python": platform.python_version()}
    for name in (*PACKAGES, *extra):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine() -> dict[str, object]:
    """What the figures were measured on."""
    info: dict[str, object] = {"platform": platform.platform(), "processor": platform.machine(),
                               "cpus": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        info["load_avg_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    return info


def time_runs(func: Callable[[], object], runs: int, min_time: float = 0.0) -> np.ndarray:
    """Wall-clock seconds of ``runs`` calls (more if ``min_time`` s have not passed)."""
    out = []
    start = time.perf_counter()
    while len(out) < runs or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        func()
        out.append(time.perf_counter() - t0)
        if len(out) >= 100 * runs:
            break
    return np.asarray(out)


def progress(msg: str) -> None:
    """One progress line on stderr (stdout carries the JSON)."""
    print(msg, file=sys.stderr, flush=True)


def write_json(result: dict, path: str | None) -> None:
    """Print ``result`` as JSON and, when ``path`` is given, write it there too."""
    text = json.dumps(result, indent=2, sort_keys=False)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
    print(text)


def scheduling_stalls(seconds: float = 2.0, threshold_s: float = 1e-3,
                      cpu: int | None = None) -> dict[str, float]:
    """How often this machine takes the CPU away from a running thread for > ``threshold_s``.

    A busy loop reads the monotonic clock back to back for ``seconds`` and records every gap
    longer than the threshold: time in which the thread did not run (preemption by other
    work, or the hypervisor descheduling the vCPU). No 1 kHz loop can be more punctual than
    this, so the real-time figures are reported next to it. ``cpu``: run the loop pinned to
    that CPU (the calling thread only; its affinity is restored afterwards).
    """
    before = os.sched_getaffinity(0) if cpu is not None else None
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    threshold_ns = int(threshold_s * 1e9)
    end = time.monotonic_ns() + int(seconds * 1e9)
    prev = time.monotonic_ns()
    gaps: list[int] = []
    try:
        while prev < end:
            now = time.monotonic_ns()
            if now - prev > threshold_ns:
                gaps.append(now - prev)
            prev = now
    finally:
        if before is not None:
            os.sched_setaffinity(0, before)
    return {"seconds": seconds, "threshold_s": threshold_s,
            "stalls_per_s": len(gaps) / seconds,
            "stalled_fraction": sum(gaps) * 1e-9 / seconds,
            "max_stall_s": max(gaps) * 1e-9 if gaps else 0.0}
