"""The ``ruinkit`` command: a thin shell over the library.

Each command is a module of this package with ``add_parser(subparsers)`` (which sets
``func=run`` on its parser) and ``run(args, term) -> int``. Heavy imports stay inside ``run``
so ``--help`` is fast. Errors end in one line on stderr and a non-zero exit code; set
``RUINKIT_DEBUG=1`` for tracebacks.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ruinkit.cli._term import Terminal

#: Command modules, in the order ``--help`` lists them.
COMMANDS = ("apply", "processors", "inspect", "validate", "render", "export", "package", "report")

EXIT_USER_ERROR = 1
EXIT_INTERNAL_ERROR = 70
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    from ruinkit import __version__

    parser = argparse.ArgumentParser(
        prog="ruinkit",
        description="Turn an intact USD scene into a ruin that ages over time, as time-sampled USD layers.",
    )
    parser.add_argument("--version", action="version", version=f"ruinkit {__version__}")
    parser.add_argument("-q", "--quiet", action="count", default=0, help="print less (errors only with -q)")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="print more")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"ruinkit.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"ruinkit.cli.{name}":
                continue  # command not part of this installation
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from ruinkit.errors import RuinkitError

    parser = build_parser()
    args = parser.parse_args(argv)
    term = Terminal(verbosity=args.verbose - args.quiet)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        return int(args.func(args, term) or 0)
    except RuinkitError as exc:
        if os.environ.get("RUINKIT_DEBUG"):
            raise
        term.error(str(exc))
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        term.error("interrupted; earlier outputs were left as they were")
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug: say so in one line, traceback on request
        if os.environ.get("RUINKIT_DEBUG"):
            raise
        term.error(f"internal error: {type(exc).__name__}: {exc} (set RUINKIT_DEBUG=1 for the traceback)")
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
