"""``aac-ros bag info DIR`` and ``aac-ros bag repair DIR``.

Each function takes its arguments without the program name and returns the exit code. A bad
bag (missing, not MCAP, truncated, corrupt) gives one line on stderr naming the file and the
problem, and exit code 2; never a traceback.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from aac_ros.errors import UserError


def _run(prog: str, body: Callable[[argparse.Namespace], int],
         parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return body(args)
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. permission denied while writing metadata.yaml
        print(f"{prog}: error: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return 2


def info_main(argv: Sequence[str] | None = None) -> int:
    """Print a summary of a bag directory (topics, types, counts, duration)."""
    prog = "aac-ros bag info"
    parser = argparse.ArgumentParser(prog=prog, description=info_main.__doc__)
    parser.add_argument("bag", help="bag directory (holds metadata.yaml and the .mcap file)")

    def body(args: argparse.Namespace) -> int:
        from aac_ros.bag.reader import format_info, open_bag

        print(format_info(open_bag(args.bag)))
        return 0

    return _run(prog, body, parser, argv)


def repair_main(argv: Sequence[str] | None = None) -> int:
    """Recover a killed recording: rewrite the MCAP file's index and metadata.yaml."""
    prog = "aac-ros bag repair"
    parser = argparse.ArgumentParser(prog=prog, description=repair_main.__doc__)
    parser.add_argument("bag", help="bag directory (holds metadata.yaml and the .mcap file)")
    parser.add_argument("--metadata-only", action="store_true",
                        help="only rewrite metadata.yaml, leave the .mcap file as it is")

    def body(args: argparse.Namespace) -> int:
        from aac_ros.bag.repair import repair

        print(repair(args.bag, rewrite=not args.metadata_only).summary())
        return 0

    return _run(prog, body, parser, argv)


def main(argv: Sequence[str] | None = None) -> int:
    """``bag info|repair ...`` (the contract's single entry point)."""
    args = list(sys.argv[1:] if argv is None else argv)
    from aac_ros.bag.plot import main as plot_main

    table = {"info": info_main, "repair": repair_main, "plot": plot_main}
    if not args or args[0] not in table:
        print("usage: aac-ros bag info|repair|plot DIR", file=sys.stderr)
        return 2
    return table[args[0]](args[1:])


if __name__ == "__main__":
    sys.exit(main())
