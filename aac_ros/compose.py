"""``aac-ros compose``: several aac_ros nodes in one process (composition).

::

    aac-ros compose sim_arm controller planner [recorder] [--sim-time]
        [--set NODE.PARAM=VALUE ...] [--ros-args ...]

The nodes share one rclpy context and one executor (the ``EventsExecutor``), as a ROS 2
component container would hold them; they still talk over DDS (rclpy has no intra-process
transport), but without a process per node. Each node gets its ``config/<node>.yaml`` as a
params file (they are keyed by node name), then ``--set`` values, then the ``--ros-args``
given (``-p NAME:=VALUE`` there applies to *every* node of the process, as in any ROS 2
process; use ``--set NODE.NAME=VALUE`` or a node-keyed ``--params-file`` for one node).
``--sim-time`` sets ``use_sim_time`` on every node but ``sim_arm`` (the lockstep clock source).

Ctrl-C / SIGTERM stops all nodes (the recorder closes its bag). Exit codes as ``aac-ros run``.
"""
from __future__ import annotations

import argparse
import atexit
import importlib
import os
import tempfile
from typing import Any, Sequence

import yaml

from aac_ros.errors import UserError
from aac_ros.paths import config_path

#: node name -> (module, class)
COMPOSABLE: dict[str, tuple[str, str]] = {
    "sim_arm": ("aac_ros.nodes.sim_arm", "SimArm"),
    "controller": ("aac_ros.nodes.controller", "Controller"),
    "planner": ("aac_ros.nodes.planner", "Planner"),
    "recorder": ("aac_ros.nodes.recorder", "Recorder"),
}


def parse_set(items: Sequence[str], nodes: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``NODE.NAME=VALUE`` strings → ``{node: {name: value}}`` (values parsed as YAML).

    Raises
    ------
    UserError
        For a malformed item or a node that is not being composed.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot or not node or not name:
            raise UserError(f"--set {item!r}: expected NODE.PARAM=VALUE")
        if node not in nodes:
            raise UserError(f"--set {item!r}: {node!r} is not one of the composed nodes "
                            f"({', '.join(nodes)})")
        try:
            value = yaml.safe_load(text) if text else ""
        except yaml.YAMLError as exc:
            raise UserError(f"--set {item!r}: bad value ({' '.join(str(exc).split())})")
        out.setdefault(node, {})[name] = value
    return out


def compose_args(nodes: Sequence[str], *, sim_time: bool = False,
                 settings: dict[str, dict[str, Any]] | None = None,
                 ros_args: Sequence[str] = ()) -> list[str]:
    """The ROS argument list of a composed process (params files, then ``ros_args``).

    Writes the node-specific settings to a temporary params file, removed at exit.
    """
    args = ["aac-ros compose", "--ros-args"]
    for name in nodes:
        params = config_path(f"{name}.yaml")
        if params.is_file():
            args += ["--params-file", str(params)]
    overrides: dict[str, dict[str, Any]] = {}
    if sim_time:
        for name in nodes:
            if name != "sim_arm":
                overrides.setdefault(name, {})["use_sim_time"] = True
    for name, values in (settings or {}).items():
        overrides.setdefault(name, {}).update(values)
    if overrides:
        fd, path = tempfile.mkstemp(prefix="aac_ros_compose_", suffix=".yaml")
        with os.fdopen(fd, "w") as f:
            yaml.safe_dump({n: {"ros__parameters": v} for n, v in overrides.items()}, f)
        atexit.register(lambda: os.path.exists(path) and os.unlink(path))
        args += ["--params-file", path]
    rest = list(ros_args)
    if rest[:1] == ["--ros-args"]:
        rest = rest[1:]
    return args + rest


def main(argv: Sequence[str] | None = None) -> int:
    """Run the named nodes in this process until Ctrl-C / SIGTERM."""
    argv = list(argv or [])
    ros_args: list[str] = []
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], argv[i:]
    p = argparse.ArgumentParser(prog="aac-ros compose", description=__doc__.splitlines()[0])
    p.add_argument("nodes", nargs="+", metavar="NODE", help=f"{', '.join(COMPOSABLE)}")
    p.add_argument("--sim-time", action="store_true",
                   help="use_sim_time on every node but sim_arm (lockstep)")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="a parameter of one node (YAML value); repeatable")
    ns = p.parse_args(argv)
    unknown = [n for n in ns.nodes if n not in COMPOSABLE]
    if unknown:
        raise UserError(f"cannot compose {', '.join(map(repr, unknown))}: expected some of "
                        f"{', '.join(COMPOSABLE)}")
    if len(set(ns.nodes)) != len(ns.nodes):
        raise UserError(f"each node once, got {' '.join(ns.nodes)}")
    settings = parse_set(ns.set, ns.nodes)
    args = compose_args(ns.nodes, sim_time=ns.sim_time, settings=settings, ros_args=ros_args)
    classes = [getattr(importlib.import_module(m), c)
               for m, c in (COMPOSABLE[n] for n in ns.nodes)]
    if "recorder" in ns.nodes:
        from aac_ros.nodes.recorder import bound_heap_growth

        bound_heap_growth()
    from aac_ros.nodes.runtime import run_nodes

    return run_nodes(classes, args, prog="aac-ros compose")
