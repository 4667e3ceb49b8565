"""One map-like interface over serial, process-pool and (optional) Dask execution.

``executor.map(fn, items)`` returns results in the order of ``items`` whichever back end runs
them, and work items carry everything they need (no shared state), so results never depend on
the executor.  Only the parent process writes artifacts; workers return arrays.

The ``dask`` back end (``pip install 'bb[dask]'``) runs the same work on a ``distributed``
cluster: given a scheduler address (``tcp://HOST:PORT``) it connects to that cluster, otherwise
it starts a private ``LocalCluster`` of single-threaded worker processes bound to 127.0.0.1
(no dashboard) on the first ``map``.  Functions and items must be picklable and importable on
the workers (module-level functions of ``pipeline``), exactly as for the process pool.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol

from threadpoolctl import threadpool_limits


class Executor(Protocol):
    name: str
    workers: int

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, int], None] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """Results of fn over items, in item order.  As each item finishes (in any order),
        ``on_result(index, result)`` then ``on_done(finished, total)`` are called in this
        process — e.g. to checkpoint finished work."""
        ...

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
            on_done: Callable[[int, int], None] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        out = []
        for i, item in enumerate(items):
            out.append(fn(item))
            if on_result:
                on_result(i, out[-1])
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
            on_done: Callable[[int, int], None] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        items = list(items)
        if len(items) <= 1 or self.workers == 1:
            return SerialExecutor().map(fn, items, on_done, on_result)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             initializer=single_threaded_blas)
        futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
        out: list[Any] = [None] * len(items)
        for n, fut in enumerate(as_completed(futures), start=1):
            out[futures[fut]] = fut.result()
            if on_result:
                on_result(futures[fut], out[futures[fut]])
            if on_done:
                on_done(n, len(items))
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


_DASK_MISSING = "the dask executor needs dask[distributed]: pip install 'bb[dask]'"


class DaskExecutor:
    """A Dask ``distributed`` cluster: an existing one (``scheduler``) or a private local one.

    Nothing is started until the first ``map`` (or a look at ``workers`` when connecting to a
    remote scheduler), so constructing one is cheap.  The local cluster listens on loopback only.
    """

    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int | None = None) -> None:
        if importlib.util.find_spec("distributed") is None:
            raise RuntimeError(_DASK_MISSING)
        self.scheduler = scheduler
        self._n_workers = workers or os.cpu_count() or 1
        self._client: Any = None
        self._cluster: Any = None  # only set when we own (started) the cluster

    @property
    def workers(self) -> int:
        """Workers in the cluster (the requested count until a local cluster is started)."""
        if self._client is None and self.scheduler is None:
            return self._n_workers
        return len(self._connect().nthreads())

    def _connect(self) -> Any:
        if self._client is not None:
            return self._client
        try:
            from distributed import Client, LocalCluster
        except ImportError as e:
            raise RuntimeError(_DASK_MISSING) from e
        if self.scheduler is not None:
            client = Client(self.scheduler)
        else:
            cluster = LocalCluster(host="127.0.0.1", processes=True, n_workers=self._n_workers,
                                   threads_per_worker=1, dashboard_address=None,
                                   silence_logs=logging.ERROR)
            try:
                client = Client(cluster)
            except BaseException:
                cluster.close()
                raise
            self._cluster = cluster
        self._client = client
        client.run(single_threaded_blas)
        return client

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, int], None] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        items = list(items)
        if not items:
            return []
        from distributed import as_completed as dask_as_completed

        client = self._connect()
        futures = client.map(fn, items, pure=False)
        index = {fut.key: i for i, fut in enumerate(futures)}
        out: list[Any] = [None] * len(items)
        try:
            for n, fut in enumerate(dask_as_completed(futures), start=1):
                out[index[fut.key]] = fut.result()  # re-raises the worker's exception
                if on_result:
                    on_result(index[fut.key], out[index[fut.key]])
                if on_done:
                    on_done(n, len(items))
        except BaseException:
            client.cancel(futures)
            raise
        return out

    def close(self) -> None:
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


EXECUTORS = ("serial", "processes", "dask")


def make_executor(kind: str = "processes", jobs: int | None = None, *,
                  scheduler: str | None = None) -> Executor:
    """Executor by name (one of ``EXECUTORS``).

    ``serial``; ``processes`` (``jobs`` workers, default all cores; ``jobs == 1`` is serial);
    ``dask`` (a cluster at ``scheduler``, or a local one of ``jobs`` workers, default all cores;
    one worker is still a Dask run).
    """
    if kind not in EXECUTORS:
        raise ValueError(f"unknown executor {kind!r}: use one of {', '.join(EXECUTORS)}")
    if kind == "dask":
        return DaskExecutor(scheduler, jobs)
    if kind == "serial" or jobs == 1:
        return SerialExecutor()
    return ProcessExecutor(jobs)
