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
    _add_verbosity(parser, "")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"ruinkit.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"ruinkit.cli.{name}":
                continue  # command not part of this installation
            raise
        _add_verbosity(module.add_parser(sub), "sub_")
    return parser


def _add_verbosity(parser: argparse.ArgumentParser, prefix: str) -> None:
    """-q/-v before or after the command (``ruinkit -q apply`` = ``ruinkit apply -q``); the
    subcommand's counts go to their own names, since argparse would overwrite the main ones."""
    default = 0 if not prefix else argparse.SUPPRESS
    parser.add_argument("-q", "--quiet", action="count", default=default, dest=prefix + "quiet",
                        help="print less (errors only with -q)")
    parser.add_argument("-v", "--verbose", action="count", default=default, dest=prefix + "verbose",
                        help="print more")


def _os_error_message(exc: OSError) -> str | None:
    """One line for the OS errors a user can act on (disk full, file-size limit, long names)."""
    import errno

    where = f" writing {exc.filename}" if getattr(exc, "filename", None) else ""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on device{where}; free some space or write elsewhere"
    if exc.errno == errno.EFBIG:
        return f"file too large{where} (file-size limit, ulimit -f); raise the limit or write elsewhere"
    if exc.errno == errno.ENAMETOOLONG:
        return f"a file name is too long for this file system{where}; shorten the names or the output path"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"permission denied{where}; write somewhere you may"
    return None


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    try:
        return _main(argv)
    finally:
        if argv is None:  # the real command: the work is done, a late Ctrl-C or SIGTERM changes nothing
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _main(argv: list[str] | None) -> int:
    import signal

    from ruinkit.errors import RuinkitError

    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = args.verbose + getattr(args, "sub_verbose", 0)
    quiet = args.quiet + getattr(args, "sub_quiet", 0)
    term = Terminal(verbosity=verbose - quiet)
    if hasattr(signal, "SIGXFSZ"):  # past `ulimit -f` a write should fail (EFBIG), not kill us
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    if argv is None:  # the real command: SIGTERM cleans up like Ctrl-C
        signal.signal(signal.SIGTERM, _on_sigterm)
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
    except OSError as exc:
        message = _os_error_message(exc)
        if os.environ.get("RUINKIT_DEBUG"):
            raise
        if message is None:
            term.error(f"internal error: {type(exc).__name__}: {exc} (set RUINKIT_DEBUG=1 for the traceback)")
            return EXIT_INTERNAL_ERROR
        term.error(message)
        return EXIT_USER_ERROR
    except MemoryError:
        term.error("out of memory; use a smaller scene, --include fewer buildings, or a bigger machine")
        return EXIT_USER_ERROR
    except RecursionError:
        term.error("the input is nested too deeply to process; flatten it")
        return EXIT_USER_ERROR
    except Exception as exc:  # a bug: say so in one line, traceback on request
        if type(exc).__name__ == "ErrorException" and not os.environ.get("RUINKIT_DEBUG"):  # pxr.Tf
            from ruinkit.pipeline import tf_message

            term.error(f"USD reported: {tf_message(exc)}; the input may be malformed")
            return EXIT_USER_ERROR
        if os.environ.get("RUINKIT_DEBUG"):
            raise
        term.error(f"internal error: {type(exc).__name__}: {exc} (set RUINKIT_DEBUG=1 for the traceback)")
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
