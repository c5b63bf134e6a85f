"""One terminal object for all output: messages, errors and progress.

On a TTY progress redraws one line; elsewhere (CI, pipes) it prints a plain line when a task
starts and when it ends, so logs stay readable.
"""

from __future__ import annotations

import sys
import time


class Terminal:
    def __init__(self, verbosity: int = 0, out=None, err=None):
        self.verbosity = verbosity
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self._tty = hasattr(self.err, "isatty") and self.err.isatty()
        self._last_draw = 0.0
        self._open_line = False
        self._started: dict[str, float] = {}

    def print(self, text: str = "", level: int = 0) -> None:
        """The command's own output (stdout): always shown, unless ``level`` asks for -v."""
        if level <= 0 or self.verbosity >= level:
            self._clear()
            print(text, file=self.out, flush=True)

    def info(self, text: str) -> None:
        if self.verbosity >= 0:
            self._clear()
            print(text, file=self.err, flush=True)

    def error(self, text: str) -> None:
        self._clear()
        print(f"ruinkit: error: {text}", file=self.err, flush=True)

    def warn(self, text: str) -> None:
        if self.verbosity >= -1:
            self._clear()
            print(f"ruinkit: warning: {text}", file=self.err, flush=True)

    def _clear(self) -> None:
        if self._open_line:
            self.err.write("\r\033[K")
            self._open_line = False

    def progress(self, label: str, done: int, total: int, finished: bool) -> None:
        """A ``ruinkit.progress`` callback."""
        if self.verbosity < 0:
            return
        now = time.perf_counter()
        if label not in self._started:
            self._started[label] = now
            if not self._tty:
                print(f"{label} ...", file=self.err, flush=True)
        if finished:
            seconds = now - self._started.pop(label, now)
            self._clear()
            count = f" {done}/{total}" if total else ""
            print(f"{label}{count} done in {seconds:.1f} s", file=self.err, flush=True)
            return
        if not self._tty or now - self._last_draw < 0.1:
            return
        self._last_draw = now
        if total:
            width = 28
            filled = int(width * done / total)
            bar = "#" * filled + "-" * (width - filled)
            text = f"{label} [{bar}] {done}/{total}"
        else:
            text = f"{label} {done}"
        self.err.write("\r\033[K" + text[:120])
        self.err.flush()
        self._open_line = True
