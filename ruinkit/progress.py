"""Progress reporting without a progress library: the library calls a callback.

A processor does::

    task = ctx.progress.task("fracturing", total=len(parts))
    for part in parts:
        ...
        task.advance()
    task.close()

The CLI passes a terminal renderer; the Python API defaults to silence.
"""

from __future__ import annotations

from typing import Callable

# callback(label, done, total, finished)
ProgressCallback = Callable[[str, int, int, bool], None]


class Task:
    def __init__(self, callback: ProgressCallback | None, label: str, total: int):
        self._callback = callback
        self.label = label
        self.total = max(int(total), 0)
        self.done = 0
        self._emit(False)

    def _emit(self, finished: bool) -> None:
        if self._callback is not None:
            self._callback(self.label, self.done, self.total, finished)

    def advance(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total) if self.total else self.done + n
        self._emit(False)

    def close(self) -> None:
        self._emit(True)

    def __enter__(self) -> "Task":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Progress:
    """Hands out :class:`Task` objects that report to one callback (or nowhere)."""

    def __init__(self, callback: ProgressCallback | None = None, prefix: str = ""):
        self.callback = callback
        self.prefix = prefix

    def task(self, label: str, total: int = 0) -> Task:
        return Task(self.callback, f"{self.prefix}{label}", total)

    def child(self, prefix: str) -> "Progress":
        return Progress(self.callback, f"{self.prefix}{prefix}")
