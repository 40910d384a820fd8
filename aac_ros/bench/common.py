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
