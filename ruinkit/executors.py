"""Executors: where the work of ``ctx.map`` runs, one machine or many, behind one code path.

``ctx.map(func, tasks, keys=...)`` cuts the tasks into **units** (all the tasks of one block,
see :mod:`ruinkit.blocks`, or one task each when no keys are given) and hands the units to an
executor:

* :class:`LocalExecutor` (``--executor local``, the default): in this process, or a pool of
  ``--jobs N`` forked processes on this machine.
* :class:`DaskExecutor` (``--executor dask``): a ``dask.distributed`` cluster, either an existing
  one (``--scheduler tcp://HOST:PORT``) or a ``LocalCluster`` of N worker processes started for
  the run (``--local-cluster N``). We schedule nothing ourselves: Dask places the units, moves
  them off a worker that dies and retries them.

Both run :func:`run_unit` on each unit and give back the same results, so the layers are the
same bytes whichever runs them. Results come back to this process (the client), which writes
the layers; workers need the ruinkit plugins importable, nothing else (no shared folder).

Faults. A unit that raises is retried ``retries`` times (Dask's ``retries=``; the local pool
resubmits it); a worker process that dies mid-unit is replaced and its units run again (Dask
reschedules them; the local pool is rebuilt). A unit that still fails is **given up**: its
results are ``None``, the processor leaves what it stands for untouched, the rest of the run
completes, and the failure is reported (``Mapper.failures``, the run record, exit status 3).
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

from ruinkit.errors import RuinkitError

EXECUTORS = ("local", "dask")
DEFAULT_RETRIES = 2
#: How long to try to reach a --scheduler before giving up.
CONNECT_TIMEOUT_S = 20


def run_unit(func: Callable, tasks: Sequence) -> tuple[list, float, str]:
    """Run one unit of work (on whichever worker): ``func`` over its tasks, in order, with the
    seconds it took and the worker's name."""
    t0 = time.perf_counter()
    results = [func(t) for t in tasks]
    return results, time.perf_counter() - t0, worker_name()


def worker_name() -> str:
    """``NAME@ADDRESS`` on a Dask worker, ``HOST:PID`` elsewhere (without importing Dask
    where it is not loaded already: that import costs seconds)."""
    import sys

    if "distributed" in sys.modules:
        from distributed import get_worker

        try:
            w = get_worker()
            return f"{w.name}@{w.address}"
        except ValueError:  # not inside a Dask task
            pass
    return f"{socket.gethostname()}:{os.getpid()}"


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".strip()


@dataclass
class Outcome:
    """What became of one unit: its results, or the error it kept failing with."""

    results: list | None
    seconds: float = 0.0
    worker: str = ""
    attempts: int | None = 1  # None: not known (Dask retries out of our sight)
    error: str | None = None


class LocalExecutor:
    """Units in this process (``jobs == 1``) or in a local pool of forked processes."""

    kind = "local"

    def __init__(self, jobs: int = 1, retries: int = DEFAULT_RETRIES):
        self.jobs = jobs
        self.retries = retries
        self._pool = None

    def describe(self) -> dict:
        return {"kind": self.kind, "jobs": self.jobs, "retries": self.retries}

    def start(self) -> None:
        """Nothing to start: the pool is made on first use."""

    def workers(self) -> int:
        return self.jobs

    def run(self, func: Callable, units: list[list], label: str) -> Iterator[tuple[int, Outcome]]:
        if self.jobs <= 1 or len(units) <= 1:
            for i, unit in enumerate(units):
                yield i, self._in_process(func, unit)
            return
        yield from self._in_pool(func, units)

    def _in_process(self, func, unit) -> Outcome:
        for attempt in range(1, self.retries + 2):
            try:
                results, seconds, worker = run_unit(func, unit)
                return Outcome(results, seconds, worker, attempt)
            except Exception as exc:  # noqa: BLE001 - reported per unit, the rest goes on
                error = _error_text(exc)
        return Outcome(None, attempts=self.retries + 1, error=error)

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        return ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context(method))

    def _in_pool(self, func, units) -> Iterator[tuple[int, Outcome]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        if self._pool is None:
            self._pool = self._new_pool()
        attempts = [0] * len(units)
        pending = {}

        def submit(i):
            attempts[i] += 1
            pending[self._pool.submit(run_unit, func, units[i])] = i

        for i in range(len(units)):
            submit(i)
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            broken = []
            for fut in done:
                i = pending.pop(fut)
                try:
                    results, seconds, worker = fut.result()
                except BrokenProcessPool:
                    broken.append(i)
                    continue
                except Exception as exc:  # noqa: BLE001
                    if attempts[i] <= self.retries:
                        submit(i)
                    else:
                        yield i, Outcome(None, attempts=attempts[i], error=_error_text(exc))
                    continue
                yield i, Outcome(results, seconds, worker, attempts[i])
            if broken:  # a worker died: every unit still in the pool is lost with it; run them again
                lost = broken + list(pending.values())
                pending.clear()
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                for i in sorted(lost):
                    if attempts[i] <= self.retries:
                        submit(i)
                    else:
                        yield i, Outcome(None, attempts=attempts[i], error="a worker process died running it")

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


class DaskExecutor:
    """Units as Dask tasks on a ``distributed`` cluster (an existing one, or a LocalCluster)."""

    kind = "dask"

    def __init__(self, scheduler: str | None = None, local_cluster: int | None = None,
                 retries: int = DEFAULT_RETRIES):
        if (scheduler is None) == (local_cluster is None):
            raise RuinkitError("--executor dask needs --scheduler tcp://HOST:PORT or --local-cluster N")
        if local_cluster is not None and (not isinstance(local_cluster, int) or local_cluster < 1):
            raise RuinkitError(f"--local-cluster must be a positive number of workers, not {local_cluster!r}")
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise RuinkitError("--executor dask needs dask.distributed: pip install 'ruinkit[dask]'") from None
        self.scheduler = scheduler
        self.local_cluster = local_cluster
        self.retries = retries
        self._cluster = None
        self._client = None
        self._calls = 0

    @property
    def client(self):
        if self._client is None:
            import logging

            from distributed import Client, LocalCluster

            try:
                if self.local_cluster is not None:
                    self._cluster = LocalCluster(n_workers=self.local_cluster, threads_per_worker=1,
                                                 processes=True, dashboard_address=None,
                                                 silence_logs=logging.ERROR)
                    self._client = Client(self._cluster)
                else:
                    self._client = Client(self.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
            except (OSError, TimeoutError) as exc:
                self.close()
                raise RuinkitError(f"cannot reach the Dask scheduler {self.scheduler}: {exc}") from None
        return self._client

    def start(self) -> None:
        """Connect (or start the LocalCluster) now, so a bad address fails before any work."""
        self.client  # noqa: B018 - the property connects

    def describe(self) -> dict:
        out = {"kind": self.kind, "retries": self.retries, "workers": self.workers()}
        if self.local_cluster is not None:
            out["localCluster"] = self.local_cluster
        else:
            out["scheduler"] = self.scheduler
        return out

    def workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {})) if self._client is not None else 0

    def run(self, func: Callable, units: list[list], label: str) -> Iterator[tuple[int, Outcome]]:
        from distributed import as_completed

        client = self.client
        self._calls += 1
        tag = f"{label}-{self._calls}-{os.getpid()}-{id(self):x}"
        futures = {}
        for i, unit in enumerate(units):
            fut = client.submit(run_unit, func, unit, key=f"ruinkit-{tag}-{i:06d}", retries=self.retries,
                                pure=False)
            futures[fut.key] = (i, fut)
        for fut in as_completed([f for _, f in futures.values()]):
            i = futures[fut.key][0]
            try:
                results, seconds, worker = fut.result()
            except Exception as exc:  # noqa: BLE001 - given up after the retries (or KilledWorker)
                yield i, Outcome(None, attempts=self.retries + 1, error=_error_text(exc))
            else:  # Dask retries on its side and does not tell the client how often: None
                yield i, Outcome(results, seconds, worker, None)
            fut.release()

    def close(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except Exception:  # noqa: BLE001 - closing a dead connection
                pass
            self._client = None
        if self._cluster is not None:
            try:
                self._cluster.close()
            except Exception:  # noqa: BLE001
                pass
            self._cluster = None


def make_executor(kind: str = "local", *, jobs: int = 1, scheduler: str | None = None,
                  local_cluster: int | None = None, retries: int = DEFAULT_RETRIES):
    if kind not in EXECUTORS:
        raise RuinkitError(f"--executor must be one of {', '.join(EXECUTORS)}, not {kind!r}")
    if not isinstance(retries, int) or retries < 0:
        raise RuinkitError(f"--retries must be a whole number >= 0, not {retries!r}")
    if kind == "local":
        if scheduler is not None or local_cluster is not None:
            raise RuinkitError("--scheduler and --local-cluster go with --executor dask")
        return LocalExecutor(jobs, retries)
    return DaskExecutor(scheduler, local_cluster, retries)


@dataclass
class UnitRecord:
    """One unit of work, for the run record."""

    processor: str
    unit: str
    tasks: int
    seconds: float
    worker: str
    attempts: int | None
    error: str | None = None
    keys: list[str] = field(default_factory=list)  # the building paths the unit stands for

    def to_json(self) -> dict:
        out = {"processor": self.processor, "unit": self.unit, "tasks": self.tasks,
               "seconds": round(self.seconds, 4), "worker": self.worker}
        if self.attempts is not None:
            out["attempts"] = self.attempts
        if self.error is not None:
            out["error"] = self.error
            out["buildings"] = self.keys
        return out


class Mapper:
    """``ctx.map``'s backend: units by block, run by an executor, results in task order."""

    def __init__(self, executor, blocks=None):
        self.executor = executor
        self.blocks = blocks
        self.processor = ""
        self.records: list[UnitRecord] = []
        self.map_seconds = 0.0  # wall time inside map calls, all processors

    @property
    def failures(self) -> list[UnitRecord]:
        return [r for r in self.records if r.error is not None]

    def units(self, tasks: Sequence, keys: Sequence[str] | None) -> list[tuple[str, list[int], list[str]]]:
        """``(name, task indices, building paths)`` per unit, in the order of their first task."""
        if keys is None:
            return [(f"task_{i:06d}", [i], []) for i in range(len(tasks))]
        if len(keys) != len(tasks):
            raise RuinkitError(f"ctx.map: {len(keys)} keys for {len(tasks)} tasks")
        order: dict[str, tuple[list[int], set]] = {}
        for i, key in enumerate(keys):
            blk = self.blocks.of(key) if self.blocks is not None else None
            name, paths = (blk.name, blk.buildings) if blk is not None else (str(key), (str(key),))
            order.setdefault(name, ([], set(paths)))[0].append(i)
        return [(name, idx, sorted(paths)) for name, (idx, paths) in order.items()]

    def __call__(self, func: Callable, tasks: Sequence, keys: Sequence[str] | None = None,
                 progress=None) -> list:
        tasks = list(tasks)
        if not tasks:
            return []
        t0 = time.perf_counter()
        units = self.units(tasks, keys)
        results: list = [None] * len(tasks)
        bar = progress.task(f"{len(units)} work unit(s), {self.executor.kind}", total=len(units)) \
            if progress is not None else None
        try:
            for u, out in self.executor.run(func, [[tasks[i] for i in idx] for _, idx, _ in units],
                                            self.processor or "map"):
                name, idx, paths = units[u]
                self.records.append(UnitRecord(self.processor, name, len(idx), out.seconds, out.worker,
                                               out.attempts, out.error, paths if out.error else []))
                if out.results is not None:
                    for i, r in zip(idx, out.results):
                        results[i] = r
                if bar is not None:
                    bar.advance()
        finally:
            if bar is not None:
                bar.close()
            self.map_seconds += time.perf_counter() - t0
        return results

    def close(self) -> None:
        self.executor.close()

