"""Every executor back end returns the same results, in item order."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.store.executors import (
    EXECUTORS,
    DaskExecutor,
    ProcessExecutor,
    SerialExecutor,
    make_executor,
)


def needs_dask() -> None:
    pytest.importorskip("distributed")


def work(item: tuple[int, np.ndarray]) -> tuple[int, np.ndarray, float]:
    """A pure function with floating-point work whose result depends only on the item."""
    i, a = item
    m = a.reshape(4, 4) + np.eye(4) * (i + 1)
    return i, np.linalg.solve(m, a[:4]) @ m, float(np.sin(a).sum())


def boom(x: int) -> int:
    if x == 3:
        raise ValueError(f"boom on {x}")
    return x


def _items(n: int = 20) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(7)
    return [(i, rng.standard_normal(16)) for i in range(n)]


@pytest.fixture(scope="module")
def dask_ex():
    needs_dask()
    ex = DaskExecutor(workers=2)  # one local cluster (2 workers) for the whole module
    yield ex
    ex.close()


@pytest.fixture(scope="module")
def proc_ex():
    ex = ProcessExecutor(2)
    yield ex
    ex.close()


@pytest.fixture(params=["serial", "processes", "dask"])
def executor(request):
    if request.param == "serial":
        return SerialExecutor()
    return request.getfixturevalue("proc_ex" if request.param == "processes" else "dask_ex")


def test_all_back_ends_identical_in_order(proc_ex, dask_ex):
    items = _items()
    ref = SerialExecutor().map(work, items)
    assert [r[0] for r in ref] == list(range(len(items)))
    for ex in (proc_ex, dask_ex):
        got = ex.map(work, items)
        assert len(got) == len(ref)
        for (i, a, s), (j, b, t) in zip(ref, got, strict=True):
            assert i == j
            assert np.array_equal(a, b)
            assert s == t


def test_on_done_counts(executor):
    calls: list[tuple[int, int]] = []
    executor.map(work, _items(7), on_done=lambda n, total: calls.append((n, total)))
    assert calls == [(n, 7) for n in range(1, 8)]


@pytest.mark.parametrize("kind", ["processes", "dask"])
def test_worker_exception_propagates(kind, request):
    ex = request.getfixturevalue("proc_ex" if kind == "processes" else "dask_ex")
    with pytest.raises(ValueError, match="boom on 3"):
        ex.map(boom, list(range(8)))
    assert ex.map(boom, [1, 2]) == [1, 2]  # still usable afterwards


def test_empty_items(executor):
    assert executor.map(work, []) == []


def test_empty_items_does_not_start_cluster():
    needs_dask()
    ex = DaskExecutor(workers=2)
    assert ex.map(work, []) == []
    assert ex._client is None and ex._cluster is None
    assert ex.workers == 2
    ex.close()
    ex.close()  # idempotent


def test_dask_workers(dask_ex):
    dask_ex.map(boom, [0])
    assert dask_ex.workers == 2


def test_make_executor():
    assert EXECUTORS == ("serial", "processes", "dask")
    assert make_executor("serial").name == "serial"
    assert make_executor("processes", 1).name == "serial"
    assert make_executor("processes", 3).workers == 3
    with pytest.raises(ValueError, match="serial, processes, dask"):
        make_executor("bogus")


def test_make_dask_executor_is_lazy():
    needs_dask()
    ex = make_executor("dask", 1)  # one worker is still a Dask run
    assert isinstance(ex, DaskExecutor) and ex.workers == 1
    assert ex._client is None
    ex.close()


def test_dask_missing_message(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "distributed" else real(name, *a))
    with pytest.raises(RuntimeError, match=r"pip install 'bb\[dask\]'"):
        DaskExecutor()


def test_dask_connects_to_existing_scheduler(dask_ex):
    dask_ex.map(boom, [0])  # make sure its local cluster is up
    remote = make_executor("dask", scheduler=dask_ex._cluster.scheduler_address)
    assert remote.workers == 2
    got, ref = remote.map(work, _items(5)), SerialExecutor().map(work, _items(5))
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(got, ref, strict=True))
    remote.close()
    remote.close()
    assert dask_ex.map(boom, [1, 2]) == [1, 2]  # closing a client leaves a cluster it doesn't own
