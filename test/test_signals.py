"""SIGINT / SIGTERM at any moment end ``aac-ros up`` and ``aac-ros demo`` cleanly.

Each case starts the real command (four node processes over DDS), sends the signal in one
phase — during start-up, while idle, while a move runs — and checks: exit 0 (``up``) or 130
(``demo``, the shell's convention for an interrupted run), no traceback in the output or in
any node log, and no process of the run left behind (found by a marker in the environment).
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest

from ros_harness import BROKEN_LOG_MARKS


DEMO_GOALS = ("goals:\n"
              "  - id: first\n    start_delay: 0.3\n    settle: 0.1\n"
              "    points: [{time: 0.6, target: T3}]\n"
              "  - id: second\n    start_delay: 0.3\n    settle: 0.1\n"
              "    points: [{time: 3.0, target: T1}]\n")


def _marked(marker: str) -> list[int]:
    """Processes whose environment carries ``marker``."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if marker.encode() in (d / "environ").read_bytes():
                pids.append(int(d.name))
        except OSError:
            continue
    return pids


def _marked_env(ros_env: dict[str, str]) -> tuple[str, dict[str, str]]:
    """A unique marker and ``ros_env`` carrying it (children inherit it)."""
    key, value = "AAC_SIGNAL_TEST", uuid.uuid4().hex
    return f"{key}={value}", {**ros_env, key: value}


def _assert_none_left(marker: str, timeout: float) -> None:
    """Every process of the run has ended within ``timeout`` (the rest are killed)."""
    end = time.monotonic() + timeout
    while _marked(marker) and time.monotonic() < end:
        time.sleep(0.2)
    left = _marked(marker)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


@pytest.mark.parametrize("command,phase,sig", [
    ("up", "startup", signal.SIGINT),
    ("up", "idle", signal.SIGTERM),
    ("demo", "startup", signal.SIGTERM),
    ("demo", "moving", signal.SIGINT),
])
def test_signal_in_every_phase_ends_cleanly(command, phase, sig, ros_env, python, tmp_path):
    marker, env = _marked_env(ros_env)
    out = tmp_path / "run"
    cmd = [python, "-m", "aac_ros.cli", command, "--out", str(out)]
    if command == "demo":
        goals = tmp_path / "goals.yaml"
        goals.write_text(DEMO_GOALS)
        cmd += ["--goals", str(goals)]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True)
    reader.start()
    wanted = {"startup": None, "idle": "[planner]: ready", "moving": "first done"}[phase]
    try:
        if wanted is None:
            time.sleep(1.0)             # the nodes are still importing / starting
        else:
            end = time.monotonic() + 180.0
            while not any(wanted in ln for ln in lines):
                assert p.poll() is None, "".join(lines)
                assert time.monotonic() < end, f"no {wanted!r}:\n{''.join(lines)}"
                time.sleep(0.05)
        p.send_signal(sig)
        p.wait(timeout=60)
        reader.join(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    text = "".join(lines)
    assert p.returncode == (0 if command == "up" else 130), text
    assert "Traceback" not in text, text
    logs = {f.name: f.read_text(errors="replace") for f in (out / "logs").glob("*")
            if f.is_file()} if (out / "logs").is_dir() else {}
    broken = {n: t for n, t in logs.items() if any(m in t for m in BROKEN_LOG_MARKS)}
    assert not broken, broken
    _assert_none_left(marker, 20.0)


def test_killed_up_leaves_no_node_behind(ros_env, python, tmp_path):
    """``kill -9`` of ``aac-ros up``: its children get SIGTERM (parent-death signal), end, and
    the recorder's bag is closed (readable metadata)."""
    marker, env = _marked_env(ros_env)
    out = tmp_path / "run"
    p = subprocess.Popen([python, "-m", "aac_ros.cli", "up", "--out", str(out)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(p.stdout), daemon=True).start()
    try:
        end = time.monotonic() + 180.0
        while not any("planner]: ready" in ln for ln in lines):
            assert p.poll() is None and time.monotonic() < end, "".join(lines)
            time.sleep(0.05)
        assert len(_marked(marker)) >= 5        # up and its four nodes
        p.kill()
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    _assert_none_left(marker, 30.0)
    assert (out / "bag" / "metadata.yaml").is_file()
