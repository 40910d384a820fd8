"""Node processes: the one supervisor of ``aac-ros up`` / ``demo``, the benchmarks, the
``--through-ros`` experiment and the stack-level tests.

* :func:`node_command` — the command line of one node: ``python -m aac_ros.cli run EXE``
  (or ``python -m MODULE`` for the bench's own nodes) ``--ros-args [--params-file
  config/EXE.yaml] [ros args] [-p name:=value ...]``.
* :class:`NodeProcess` — one node in its own process: its own session
  (``start_new_session``, so a Ctrl-C in the terminal reaches the supervisor only), stdin
  from ``/dev/null``, output in ``<label>.out`` / ``<label>.err`` or one ``<label>.log``
  (``output="split"`` / ``"combined"``) or inherited (``"inherit"``); the Linux parent-death
  signal set to SIGTERM (``PR_SET_PDEATHSIG``: a supervisor killed with ``kill -9`` leaves no
  node behind); :meth:`~NodeProcess.stop` = ``sig`` (SIGINT), then SIGTERM, then SIGKILL;
  :meth:`~NodeProcess.kill9`, :meth:`~NodeProcess.stderr`, :meth:`~NodeProcess.rss_kib`.
* :class:`NodeGroup` — named node processes (``sim_arm``, ``controller``, ``planner``,
  ``recorder``, ...): :meth:`~NodeGroup.start_all` in :data:`START_ORDER` (the recorder
  first, so that it sees the first messages), :meth:`~NodeGroup.dead` with exit codes,
  :meth:`~NodeGroup.describe_dead` (with each dead node's last stderr line), and
  :meth:`~NodeGroup.stop` in :data:`STOP_ORDER`: the source first, the recorder last after a
  short pause (so that it receives and writes the tail of every topic).
* :func:`stop_all` — stop processes in the given order, ignoring errors (cleanup).

The parent-death signal is sent when the *thread* that started the child ends: start node
processes from a thread that outlives them (the main thread, as every caller here does).
"""
from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

from aac_ros.paths import config_path

#: Start order of a group (:meth:`NodeGroup.start_all`); other names after these.
START_ORDER = ("recorder", "planner", "controller", "sim_arm")
#: Stop order of a group (:meth:`NodeGroup.stop`): other names before the recorder.
STOP_ORDER = ("sim_arm", "controller", "planner")
#: s between the last publisher's stop and the recorder's (in-flight messages arrive).
RECORDER_GRACE = 0.5

_PR_SET_PDEATHSIG = 1


def _load_prctl() -> Any:
    """libc's ``prctl``, loaded here in the parent (the child only calls it)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):  # not glibc: best effort
        return None


_PRCTL = _load_prctl()


def _pdeathsig(parent: int) -> None:  # pragma: no cover - runs in the child
    """In the child before exec: SIGTERM when the parent dies (no orphaned nodes); if the
    parent already died between fork and here, SIGTERM now."""
    if _PRCTL is None:
        return
    _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def param_text(value: Any) -> str:
    """``value`` as the right side of ``-p name:=value`` (strings as they are)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(param_text(v) if not isinstance(v, str) else f"'{v}'"
                               for v in value) + "]"
    return str(value)


def node_command(exe: str, ros_args: Sequence[str] = (), python: str | None = None, *,
                 params: Mapping[str, Any] | None = None, params_file: bool = True,
                 module: str | None = None, args: Sequence[str] = ()) -> list[str]:
    """Command line of one node process.

    ``python -m aac_ros.cli run EXE ARGS`` (``python -m MODULE ARGS`` with ``module``), then
    ``--ros-args``, ``--params-file config/EXE.yaml`` (with ``params_file``, when it exists),
    ``ros_args`` and ``-p name:=value`` per ``params``.
    """
    py = python or sys.executable
    cmd = [py, "-m", module, *args] if module else [py, "-m", "aac_ros.cli", "run", exe, *args]
    ros: list[str] = []
    if params_file and not module:
        path = config_path(f"{exe}.yaml")
        if path.is_file():
            ros += ["--params-file", str(path)]
    ros += list(ros_args)
    for k, v in (params or {}).items():
        ros += ["-p", f"{k}:={param_text(v)}"]
    return cmd + ["--ros-args", *ros] if ros or not module else cmd


def rss_kib(pid: int) -> int | None:
    """``VmRSS`` of process ``pid`` in KiB (``None`` if the process is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


class NodeProcess:
    """One aac_ros node in its own process.

    Parameters
    ----------
    exe
        Executable name (``sim_arm``, ``controller``, ...).
    params
        ``-p name:=value`` parameters (:func:`param_text`).
    log_dir
        Directory of the log files (default: a new temporary directory).
    env
        Environment (default: this process's); ``PYTHONUNBUFFERED=1`` unless set.
    ros_args
        Extra arguments after ``--ros-args`` (e.g. ``["-r", "a:=b"]``), before ``params``.
    label
        Name of the log files (default ``exe``).
    module
        Run ``python -m MODULE`` instead of ``python -m aac_ros.cli run EXE`` (the bench's
        own nodes, e.g. ``aac_ros.bench.relay``).
    params_file
        Pass ``--params-file config/EXE.yaml`` (as ``aac-ros up`` does); off by default: the
        node's declared defaults.
    output
        ``"split"``: ``<label>.out`` and ``<label>.err``; ``"combined"``: both in
        ``<label>.log``; ``"inherit"``: this process's stdout/stderr (no files).
    """

    def __init__(self, exe: str, params: Mapping[str, Any] | None = None, *,
                 log_dir: str | os.PathLike | None = None, env: Mapping[str, str] | None = None,
                 ros_args: Sequence[str] = (), label: str | None = None,
                 python: str = sys.executable, args: Sequence[str] = (),
                 module: str | None = None, params_file: bool = False,
                 output: str = "split") -> None:
        if output not in ("split", "combined", "inherit"):
            raise ValueError(f"output: expected split, combined or inherit, got {output!r}")
        self.exe = exe
        self.label = label or exe
        self.output = output
        self.cmd = node_command(exe, ros_args, python, params=params, params_file=params_file,
                                module=module, args=args)
        e = dict(os.environ if env is None else env)
        e.setdefault("PYTHONUNBUFFERED", "1")
        self._files: list[Any] = []
        kw: dict[str, Any] = {}
        self.log_dir: Path | None = None
        self.out_path = self.err_path = None
        if output != "inherit":
            self.log_dir = Path(log_dir or tempfile.mkdtemp(prefix="aac_ros_procs_"))
            self.log_dir.mkdir(parents=True, exist_ok=True)
            if output == "split":
                self.out_path = self.log_dir / f"{self.label}.out"
                self.err_path = self.log_dir / f"{self.label}.err"
                self._files = [open(self.out_path, "wb"), open(self.err_path, "wb")]
                kw = {"stdout": self._files[0], "stderr": self._files[1]}
            else:
                self.out_path = self.err_path = self.log_dir / f"{self.label}.log"
                self._files = [open(self.out_path, "wb")]
                kw = {"stdout": self._files[0], "stderr": subprocess.STDOUT}
        try:
            self.proc = subprocess.Popen(self.cmd, env=e, stdin=subprocess.DEVNULL,
                                         start_new_session=True,
                                         preexec_fn=functools.partial(_pdeathsig, os.getpid()),
                                         **kw)
        except BaseException:
            self._close_logs()
            raise
        self.pid = self.proc.pid

    @property
    def returncode(self) -> int | None:
        """The exit code, ``None`` while running."""
        return self.proc.poll()

    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.proc.poll() is None

    def send(self, sig: int) -> None:
        """Send a signal to the node process (only if it is still running)."""
        if self.alive():
            os.kill(self.pid, sig)

    def kill9(self) -> None:
        """``kill -9`` and reap."""
        self.send(signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._close_logs()

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Stop with ``sig`` (up to ``timeout`` s), then SIGTERM (3 s), then SIGKILL; returns
        the exit code."""
        for s, t in ((sig, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if not self.alive():
                break
            try:
                os.kill(self.pid, s)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=t)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait(timeout=5)
        self._close_logs()
        return rc

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; returns its exit code
        (``subprocess.TimeoutExpired`` if it does not)."""
        rc = self.proc.wait(timeout=timeout)
        self._close_logs()
        return rc

    def _close_logs(self) -> None:
        for f in self._files:
            try:
                f.close()
            except OSError:
                pass

    @staticmethod
    def _read(path: Path | None) -> str:
        try:
            return path.read_text(errors="replace") if path else ""
        except OSError:
            return ""

    def stderr(self) -> str:
        """What the process wrote on stderr so far (with ``output="combined"``: stdout too;
        ``"inherit"``: nothing known)."""
        return self._read(self.err_path)

    def stdout(self) -> str:
        return self._read(self.out_path)

    def last_line(self) -> str:
        """The last non-empty line of :meth:`stderr` (``""`` if none)."""
        lines = self.stderr().strip().splitlines()
        return lines[-1].strip() if lines else ""

    def rss_kib(self) -> int | None:
        return rss_kib(self.pid)


def _stop_quietly(p: NodeProcess, sig: int = signal.SIGINT, timeout: float = 10.0) -> int | None:
    """:meth:`NodeProcess.stop`; on any error SIGKILL. The exit code (None if unknown)."""
    try:
        return p.stop(sig, timeout)
    except Exception:  # noqa: BLE001 - cleanup must go on
        try:
            p.proc.kill()
            return p.proc.wait(5)
        except Exception:  # noqa: BLE001
            return p.proc.returncode


def stop_all(procs: Iterable[NodeProcess | None]) -> None:
    """Stop every process that is still running (SIGINT first), in the given order,
    ignoring errors."""
    for p in procs:
        if p is not None:
            _stop_quietly(p)


def _ordered(names: Iterable[str], first: Sequence[str], last: Sequence[str] = ()) -> list[str]:
    names = list(names)
    head = [n for n in first if n in names]
    tail = [n for n in last if n in names]
    return head + [n for n in names if n not in head and n not in tail] + tail


class NodeGroup:
    """Named node processes (``name`` = the node's role; its executable by default).

    ``defaults`` are keyword arguments of every :class:`NodeProcess` the group starts
    (``log_dir``, ``env``, ``params_file``, ``output``, ...).
    """

    def __init__(self, **defaults: Any) -> None:
        self.defaults = defaults
        self.procs: dict[str, NodeProcess] = {}
        self._replaced: list[NodeProcess] = []

    def start(self, name: str, params: Mapping[str, Any] | None = None, *,
              exe: str | None = None, **kw: Any) -> NodeProcess:
        """Start node ``name`` (``exe`` defaults to ``name``); replaces (but still stops at
        the end) an earlier process of that name."""
        proc = NodeProcess(exe or name, params, **{**self.defaults, **kw})
        old = self.procs.get(name)
        if old is not None:
            self._replaced.append(old)
        self.procs[name] = proc
        return proc

    def start_all(self, specs: Mapping[str, Mapping[str, Any]]) -> None:
        """Start ``{name: start() keyword arguments}`` in :data:`START_ORDER`."""
        for name in _ordered(specs, START_ORDER):
            self.start(name, **specs[name])

    def __getitem__(self, name: str) -> NodeProcess:
        return self.procs[name]

    def __contains__(self, name: object) -> bool:
        return name in self.procs

    def __iter__(self) -> Iterator[str]:
        return iter(self.procs)

    def __len__(self) -> int:
        return len(self.procs)

    def items(self):
        return self.procs.items()

    def values(self):
        return self.procs.values()

    def dead(self) -> dict[str, int]:
        """Nodes that have exited, with their exit codes."""
        return {n: p.returncode for n, p in self.procs.items() if not p.alive()}

    def describe_dead(self) -> str:
        """``"NAME exited CODE: last stderr line; ..."`` of the nodes that have exited."""
        parts = []
        for name, code in self.dead().items():
            last = self.procs[name].last_line()
            parts.append(f"{name} exited {code}" + (f": {last}" if last else ""))
        return "; ".join(parts)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> dict[str, int | None]:
        """Stop every node, one after the other: sim_arm, controller, planner, the others,
        then (after :data:`RECORDER_GRACE`) the recorder, so that it receives and writes the
        tail of every topic. Each gets ``sig`` and ``timeout`` s, then SIGTERM, then SIGKILL
        (:meth:`NodeProcess.stop`); errors are ignored. Returns the exit codes."""
        codes: dict[str, int | None] = {}
        order = _ordered(self.procs, STOP_ORDER, ("recorder",))
        for name in order:
            p = self.procs[name]
            if name == "recorder" and len(order) > 1 and p.alive():
                time.sleep(RECORDER_GRACE)  # in-flight messages of the stopped publishers
            codes[name] = _stop_quietly(p, sig, timeout)
        stop_all(self._replaced)
        return codes
