"""One map-like interface over serial, process-pool and (optional) Dask execution.

``executor.map(fn, items)`` returns results in the order of ``items`` whichever back end runs
them, and work items carry everything they need (no shared state), so results never depend on
the executor.  Only the parent process writes artifacts; workers return arrays.

The ``dask`` back end (``pip install 'bb[dask]'``) runs the same work on a ``distributed``
cluster: given a scheduler address (``tcp://HOST:PORT``) it connects to that cluster, otherwise
it starts a private ``LocalCluster`` of single-threaded worker processes bound to 127.0.0.1
(no dashboard) on the first ``map``.  Functions and items must be picklable and importable on
the workers (module-level functions of ``pipeline``), exactly as for the process pool.

Workers never outlive the process that started them: when it dies, even by ``kill -9``, the
pool's workers and a local cluster's end within a second (:func:`die_with_parent`).
"""

from __future__ import annotations

import ctypes
import importlib.util
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol

from threadpoolctl import threadpool_limits

from pipeline.model.errors import EnvironmentFault, InputError

CONNECT_TIMEOUT_S = 10.0  # waiting for a given Dask scheduler to answer

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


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


def die_with_parent(parent_pid: int | None, poll_s: float = 0.5,
                    pdeathsig: bool = True) -> None:
    """End this worker process when its parent ``parent_pid`` (None: the process that
    started it, e.g. a forkserver) dies, ``kill -9`` included.

    A pool's workers otherwise outlive a killed parent: idle ones block on their task queue
    for ever, busy ones finish work nobody collects.  On Linux (with ``pdeathsig``) the
    kernel sends SIGKILL when the parent exits (``prctl(PR_SET_PDEATHSIG)``; strictly, when
    the parent's thread that started this process exits: the pool's are started by the
    thread that calls ``map``, which outlives the pool).  Everywhere a daemon thread also
    polls ``os.getppid()`` and exits once the parent has changed (the orphan was
    re-parented)."""
    if pdeathsig and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the thread below still watches
            pass
    if parent_pid is None:
        parent_pid = os.getppid()
    elif os.getppid() != parent_pid:  # the parent died before the watch was set
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="bb-parent-watch", daemon=True).start()


def _pool_parent() -> int | None:
    """The pid a pool worker's parent has: this process, unless a forkserver starts them."""
    return None if multiprocessing.get_start_method() == "forkserver" else os.getpid()


def _pool_worker_init(parent_pid: int | None) -> None:
    """Initializer of every pool worker: die with the parent, single-threaded BLAS."""
    die_with_parent(parent_pid)
    single_threaded_blas()


def _dask_worker_init() -> None:
    """Run on every worker of our local cluster (its nannies live in this process, so it is
    the workers' parent).  No PR_SET_PDEATHSIG here: the workers are started by a
    ``distributed`` thread whose lifetime is not ours to rely on; distributed's own
    parent-alive pipe and the ``getppid`` watch end them when this process dies."""
    die_with_parent(None, pdeathsig=False)
    single_threaded_blas()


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
                                             initializer=_pool_worker_init,
                                             initargs=(_pool_parent(),))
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


DASK_SCHEMES = ("tcp", "ws", "wss")  # those bb connects with (tls needs an ssl_context,
# ucx its own package: both ended in Dask tracebacks)


def check_scheduler_address(address: str) -> str:
    """A Dask scheduler address as ``SCHEME://HOST:PORT`` (``tcp://`` when no scheme is
    given), or an :class:`InputError` naming ``--scheduler``: checked before any work, so a
    typo does not wait for the first stage that needs the cluster."""
    fix = "give tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786"
    scheme, sep, rest = address.strip().partition("://")
    if not sep:
        scheme, rest = "tcp", address.strip()
    if scheme not in DASK_SCHEMES:
        raise InputError("--scheduler", f"{address!r}: transport {scheme!r} is not one bb "
                         f"connects with ({', '.join(DASK_SCHEMES)}); {fix}")
    host, colon, port = rest.rpartition(":")
    if not colon or not host.strip("[]") or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError("--scheduler", f"{address!r} has no HOST:PORT (port 1–65535); {fix}")
    return f"{scheme}://{rest}"


DASK_FIRST_WORD_MAX = 1 << 24  # a Dask handshake starts with a small frame-header size


def probe_scheduler(address: str, timeout: float | None = None) -> None:
    """Refuse a ``tcp://`` address where something listens that is not a Dask scheduler.

    A scheduler speaks first: on accepting a connection it sends its handshake, whose
    first 8 bytes are a small little-endian size.  Dask's own client waits for it without
    a limit, so a dashboard port, a web server or a silent listener hung ``bb`` (and an
    HTTP reply read as a frame length ended in a MemoryError).  Other transports, and
    addresses where nothing listens, are left to the client (its connect timeout)."""
    import socket
    import struct

    timeout = CONNECT_TIMEOUT_S if timeout is None else timeout
    scheme, _, rest = check_scheduler_address(address).partition("://")
    if scheme != "tcp":
        return
    host, _, port = rest.rpartition(":")
    try:
        conn = socket.create_connection((host.strip("[]"), int(port)), timeout=timeout)
    except OSError:
        return  # nothing there: the client's connect timeout says so
    fix = ("check the address (a scheduler listens on 8786 by default; 8787 is its "
           "dashboard), or leave --scheduler out for a local cluster")
    with conn:
        conn.settimeout(timeout)
        head = b""
        try:
            while len(head) < 8:
                chunk = conn.recv(8 - len(head))
                if not chunk:
                    break
                head += chunk
        except OSError:
            pass
    if len(head) < 8:
        raise EnvironmentFault(f"--scheduler {address}", "something listens there but sent "
                               f"no Dask handshake within {timeout:g} s: it is not a Dask "
                               f"scheduler; {fix}")
    if not 0 < struct.unpack("<Q", head)[0] < DASK_FIRST_WORD_MAX:
        raise EnvironmentFault(f"--scheduler {address}", f"it answered {head!r}, not a Dask "
                               f"handshake: it is not a Dask scheduler; {fix}")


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
            probe_scheduler(self.scheduler)
            try:
                client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
            except ValueError as exc:
                raise InputError("--scheduler", f"{self.scheduler!r} is not a Dask address "
                                 f"({exc}): give tcp://HOST:PORT") from None
            except (OSError, TimeoutError) as exc:  # nothing listens there, or it is silent
                raise EnvironmentFault(
                    f"--scheduler {self.scheduler}",
                    f"no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                    f"({type(exc).__name__}): start one there (`dask scheduler`), check the "
                    "address, or leave --scheduler out for a local cluster") from None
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
        if self._cluster is None and not client.nthreads():
            try:
                client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
            except TimeoutError:
                client.close()
                raise EnvironmentFault(
                    f"--scheduler {self.scheduler}", f"the scheduler has no workers (none "
                    f"joined within {CONNECT_TIMEOUT_S:g} s): start some there (`dask worker "
                    f"{self.scheduler}`), or leave --scheduler out for a local cluster"
                ) from None
        self._client = client
        if self._cluster is not None:  # our own workers: children of this process
            client.run(_dask_worker_init)
        else:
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
        with warnings.catch_warnings():  # the work items are the graph; said once, not 6×
            warnings.filterwarnings("ignore", message="Sending large graph")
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
