"""A node's ``main``: init, spin, clean shutdown, one-line errors and an exit code.

* :func:`run_node` / :func:`run_nodes` — the ``main`` of every node: init, spin (see
  :func:`make_executor`), clean shutdown on Ctrl-C / SIGTERM, one-line errors and an exit code
  instead of tracebacks; :func:`spin_guarded` keeps a node alive through a failing callback.
* :func:`quiet_on_shutdown` — callbacks that stay quiet while the context shuts down.
"""
from __future__ import annotations

import os
import signal
import sys
from typing import Any, Callable, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from aac_ros.errors import UserError
from aac_ros.nodes.params import guard_parameters


def quiet_on_shutdown(node: Node, callback: Callable[..., Any]) -> Callable[..., Any]:
    """``callback`` for a subscription or timer, quiet when the node is being shut down.

    SIGINT/SIGTERM shut the context down at any moment, also in the middle of a callback:
    its next ``publish`` then raises ``RCLError`` ("publisher's context is invalid"), which
    the executor would log as ``[FATAL] Exception in 'subscriptions' callback``. The wrapper
    returns quietly when that happens after shutdown; an exception while the context is
    still valid is raised as before.
    """
    context = node.context

    def wrapper(*args: Any) -> Any:
        try:
            return callback(*args)
        except Exception:  # noqa: BLE001 - re-raised unless shutting down
            if context.ok():
                raise
            return None

    wrapper.__name__ = getattr(callback, "__name__", "callback")
    wrapper.__doc__ = callback.__doc__
    return wrapper



def make_executor(prefer_events: bool = False):
    """The executor a node spins in.

    ``rclpy.experimental.EventsExecutor`` (rclpy 7.1) is much lighter than the default
    executor (lockstep roughly 1.5-2x faster here, the real-time loop ~860 Hz instead of ~370 Hz
    on the loaded test machine), but in this environment its ``spin()`` stalls with timers (a
    1 ms timer fired once, then the process ignored SIGTERM); driven by ``spin_once`` (as
    :func:`run_node` does) it works. Nodes that set ``PREFER_EVENTS_EXECUTOR = True`` get it;
    ``AAC_ROS_EXECUTOR=single`` / ``=events`` overrides for every node.
    """
    choice = os.environ.get("AAC_ROS_EXECUTOR", "events" if prefer_events else "single")
    if choice == "events":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor()
        except Exception:  # noqa: BLE001 - older rclpy: fall back
            pass
    return SingleThreadedExecutor()


def run_node(node_cls: Callable[[], Node], args: Sequence[str] | None = None,
             prog: str | None = None) -> int:
    """Run one node until Ctrl-C / SIGTERM / ``rclpy.shutdown``; the ``main`` of every node.

    Returns the exit code: 0 on a clean stop, 2 for a :class:`UserError` (bad parameter,
    bad file; printed as one line), 1 for a ROS initialisation failure.
    """
    return run_nodes([node_cls], args, prog)


def run_nodes(node_classes: Sequence[Callable[[], Node]], args: Sequence[str] | None = None,
              prog: str | None = None) -> int:
    """Run several nodes in this process, one executor, until Ctrl-C / SIGTERM / shutdown.

    :func:`run_node` for one node; ``aac-ros compose`` for several (composition). The nodes
    are created in order; if one fails, those already created are closed and destroyed. At
    the end each node's ``close()`` is called, and its ``summary()`` line, if it has one, is
    printed on stderr. The executor is the ``EventsExecutor`` if every node prefers it (see
    :func:`make_executor`). Exit codes as :func:`run_node`.
    """
    prog = prog or (getattr(node_classes[0], "NODE_NAME", None) if len(node_classes) == 1
                    else None) or "aac_ros"
    from aac_ros.paths import ensure_ament_prefix

    ensure_ament_prefix()
    quiet_python_signal_handlers()
    try:
        rclpy.init(args=list(args) if args is not None else None)
    except Exception as exc:  # noqa: BLE001 - e.g. a params file rcl cannot parse
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    nodes: list[Node] = []
    code = 0
    executor = None
    try:
        for node_cls in node_classes:
            nodes.append(node_cls())
            guard_parameters(nodes[-1])  # also for nodes that declare nothing via declare()
        freeze_startup_objects()
        executor = make_executor(all(getattr(n, "PREFER_EVENTS_EXECUTOR", False)
                                     for n in nodes))
        for node in nodes:
            executor.add_node(node)
        spin_guarded(executor, prog)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except ParameterException as exc:  # e.g. use_sim_time of a wrong type, read by rclpy itself
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:  # noqa: BLE001
        if rclpy.ok():
            raise
        # Shutting down (SIGINT/SIGTERM): rclpy 7.1 can fail to take a message that arrived
        # while the context was torn down ("Unable to convert call argument"); not an error.
        code = 0
        del exc
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if callable(close):
                try:
                    close()
                except Exception:  # noqa: BLE001 - shutting down anyway
                    pass
            summary = getattr(node, "summary", None)  # one line on stderr (no logger now)
            if callable(summary):
                try:
                    print(summary(), file=sys.stderr, flush=True)
                except Exception:  # noqa: BLE001
                    pass
        if executor is not None:
            try:
                executor.shutdown()
            except Exception:  # noqa: BLE001
                pass
        for node in nodes:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        rclpy.try_shutdown()
    return code


def spin_guarded(executor, prog: str) -> None:
    """Spin until shutdown; an exception escaping a callback is logged, never ends the node.

    The nodes handle their own inputs (the controller's safe state, the planner's
    rejections); this is the net under them: a callback that raises anyway is reported at
    ERROR (its first occurrence with the exception text, then every 100th, with the count)
    and the executor goes on with the next event. Returns when the context shuts down.
    """
    from rclpy.logging import get_logger

    failures: dict[str, int] = {}
    while rclpy.ok():
        try:
            executor.spin_once(timeout_sec=0.1)
        except (KeyboardInterrupt, ExternalShutdownException):
            return
        except Exception as exc:  # noqa: BLE001 - the net under every callback
            if not rclpy.ok():
                return  # shutting down: see run_nodes
            text = f"{type(exc).__name__}: {_one_line(exc)}"
            count = failures[text] = failures.get(text, 0) + 1
            if count == 1 or count % 100 == 0:
                get_logger(prog).error(f"a callback failed ({count}x, the node goes on): {text}")


def freeze_startup_objects() -> None:
    """Move every object alive after start-up out of the garbage collector's reach.

    A node's start-up leaves a few hundred thousand long-lived objects (numpy, scipy,
    pinocchio, numba, rclpy); each full collection would scan them all, a pause of several
    milliseconds at some random 1 kHz tick. ``gc.freeze()`` puts them in the permanent
    generation (they are never freed anyway); the collector keeps working on what the
    running node allocates.
    """
    import gc

    gc.collect()
    gc.freeze()


def quiet_python_signal_handlers() -> None:
    """Make SIGINT/SIGTERM stop a node through rclpy only; call before ``rclpy.init``.

    rclpy's signal handler shuts the context down (the executor then returns) and afterwards
    calls the previous *Python* handler. Python's default SIGINT handler raises
    ``KeyboardInterrupt`` at whatever bytecode is running: inside a callback, half-way through
    writing a record (the recorder once left a torn MCAP Message record in its last chunk
    that way), or in a ``__del__``. A no-op Python handler lets the running callback finish.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _ignore_signal)


def _ignore_signal(signum, frame) -> None:  # noqa: ARG001 - rclpy has already shut down
    """Signal handler chained after rclpy's: nothing left to do."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:400] or type(exc).__name__
