"""One map-like interface over serial, process-pool and (optional) Dask execution.

``executor.map(fn, items)`` returns results in the order of ``items`` whichever back end runs
them, and work items carry everything they need (no shared state), so results never depend on
the executor.  Only the parent process writes artifacts; workers return arrays.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol

from threadpoolctl import threadpool_limits


class Executor(Protocol):
    name: str
    workers: int

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, int], None] | None = None) -> list[Any]: ...

    def close(self) -> None: ...


def single_threaded_blas() -> None:
    """Limit BLAS/LAPACK to one thread in this process.

    The work is many small matrices; several processes each running a multi-threaded BLAS
    oversubscribe the cores (measured: two processes were slower than one without this).
    """
    threadpool_limits(1)


class SerialExecutor:
    """Runs everything in this process."""

    name = "serial"
    workers = 1

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, int], None] | None = None) -> list[Any]:
        out = []
        for item in items:
            out.append(fn(item))
            if on_done:
                on_done(len(out), len(items))
        return out

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A local process pool (default: all cores)."""

    name = "processes"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, int], None] | None = None) -> list[Any]:
        items = list(items)
        if len(items) <= 1 or self.workers == 1:
            return SerialExecutor().map(fn, items, on_done)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             initializer=single_threaded_blas)
        futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
        out: list[Any] = [None] * len(items)
        for n, fut in enumerate(as_completed(futures), start=1):
            out[futures[fut]] = fut.result()
            if on_done:
                on_done(n, len(items))
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def make_executor(kind: str = "processes", jobs: int | None = None, *,
                  scheduler: str | None = None) -> Executor:
    """Executor by name: ``serial``, ``processes`` (``jobs`` workers, default all cores)."""
    if kind == "serial" or jobs == 1:
        return SerialExecutor()
    if kind == "processes":
        return ProcessExecutor(jobs)
    raise ValueError(f"unknown executor {kind!r}: use serial or processes")


def chunks(items: Iterable[Any], n: int) -> list[list[Any]]:
    """Split items into at most n contiguous chunks of nearly equal size (order kept)."""
    items = list(items)
    n = max(1, min(n, len(items)))
    size, extra = divmod(len(items), n)
    out, start = [], 0
    for i in range(n):
        end = start + size + (1 if i < extra else 0)
        out.append(items[start:end])
        start = end
    return [c for c in out if c]
