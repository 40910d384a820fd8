"""The ``aac-ros`` umbrella command.

``aac-ros run EXE [--ros-args ...]`` runs one node (same as ``ros2 run aac_ros EXE``); the other
subcommands are listed by ``aac-ros --help``. Each subcommand lives in its own module and is
imported only when used, so ``aac-ros --help`` is fast and a missing optional dependency only
affects the command that needs it.
"""
from __future__ import annotations

import importlib
import sys
from typing import Callable, Sequence

from aac_ros.errors import UserError
from aac_ros.paths import ensure_ament_prefix

NODES = ("planner", "controller", "sim_arm", "recorder", "replay", "send_goal", "viz")

# subcommand -> (module:function, one-line help). Nested groups use "group sub".
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("aac_ros.stack:up_main",
           "start sim, controller, planner and recorder; Ctrl-C stops all"),
    "demo": ("aac_ros.stack:demo_main", "up + a goal sequence + a bag + a summary, then exit"),
    "compose": ("aac_ros.compose:main", "run several nodes in one process (composition)"),
    "plan": ("aac_ros.tools:plan_main", "solve one goal YAML offline and write policy.npz"),
    "bench plan": ("aac_ros.bench.plan:main", "benchmark the AAC sweep (JSON)"),
    "bench loop": ("aac_ros.bench.loop:main",
                   "benchmark the node loop: lockstep, real time (JSON)"),
    "bench soak": ("aac_ros.bench.soak:main", "long lockstep run: RSS, message loss (JSON)"),
    "experiment flash-hogan": ("aac_ros.experiments.flash_hogan:main",
                               "the paper's study: Table I, figures, Pareto fronts"),
    "experiment robustness": ("aac_ros.experiments.robustness:main",
                              "each controller under model mismatch and a push (JSON, figures)"),
    "params": ("aac_ros.paramdoc:main", "every node's parameters from their declarations"),
    "bag info": ("aac_ros.bag.cli:info_main", "summarise a bag directory"),
    "bag repair": ("aac_ros.bag.cli:repair_main",
                   "recover a killed recording: rewrite the .mcap index and metadata.yaml"),
    "bag plot": ("aac_ros.bag.plot:main",
                 "PNG plots of a recorded run (joints vs plan, torques, hand path, per goal)"),
}


def _usage() -> str:
    lines = ["usage: aac-ros COMMAND [ARGS...]", "", "commands:",
             f"  {'run EXE':<24}run a node: {', '.join(NODES)}"]
    lines += [f"  {name:<24}{text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def _load(target: str) -> Callable[[Sequence[str] | None], int | None]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``aac-ros`` subcommands; returns the process exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if args else 2
    ensure_ament_prefix()
    if args[0] == "run":
        if len(args) < 2 or args[1] not in NODES:
            print(f"aac-ros run: expected one of {', '.join(NODES)}", file=sys.stderr)
            return 2
        target, rest = f"aac_ros.nodes.{args[1]}:main", args[2:]
        prog = args[1]
    else:
        key = " ".join(args[:2]) if " ".join(args[:2]) in COMMANDS else args[0]
        if key not in COMMANDS:
            print(f"aac-ros: unknown command {' '.join(args[:2])!r}\n\n{_usage()}", file=sys.stderr)
            return 2
        target, rest = COMMANDS[key][0], args[len(key.split()):]
        prog = f"aac-ros {key}"
    try:
        func = _load(target)
        # Node mains take ROS-style argv (program name first); tool mains take their own args.
        result = func([prog, *rest] if args[0] == "run" else rest)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
