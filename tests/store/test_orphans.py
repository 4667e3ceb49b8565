"""No orphans: when the parent dies, ``kill -9`` included, its worker processes exit within
seconds (pipeline/store/executors.py, die_with_parent) — for the process pool, for the
portable fallback alone, and for the local Dask cluster.

Workers are found as the descendants of the killed process (Linux /proc); a zombie (dead,
waiting to be reaped by whoever inherited it) counts as gone.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from pipeline.store import runner, stages

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(),
                                reason="finds worker processes through Linux /proc")

ROOT = Path(__file__).resolve().parents[2]
TASK = ROOT / "tasks" / "task3.yaml"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
GRACE_S = 5.0  # a worker still alive this long after the kill is an orphan


def _stat(pid: int) -> list[str] | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text[text.rindex(")") + 2:].split()  # state, ppid, …


def children(pid: int) -> list[int]:
    """Child pids of ``pid``: from /proc/PID/task/*/children where the kernel has it (cheap
    enough to poll), else by a scan of every process's parent."""
    tasks = Path(f"/proc/{pid}/task")
    try:
        files = [t / "children" for t in tasks.iterdir()]
        if files and files[0].exists():
            return [int(c) for f in files for c in _read(f).split()]
    except OSError:
        return []
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            st = _stat(int(p.name))
            if st and int(st[1]) == pid:
                out.append(int(p.name))
    return out


def _read(f: Path) -> str:
    try:
        return f.read_text()
    except OSError:  # the thread ended meanwhile
        return ""


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def alive(pid: int) -> bool:
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")


def kill_and_count_survivors(p: subprocess.Popen, workers: list[int]) -> list[int]:
    """kill -9 ``p``; the workers still alive GRACE_S later (then killed, to clean up)."""
    p.kill()
    p.wait()
    deadline = time.monotonic() + GRACE_S
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [w for w in workers if alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    return left


def wait_for_workers(p: subprocess.Popen, n: int, timeout: float = 120) -> list[int]:
    """The first ``n`` descendants of ``p`` once they exist (empty if ``p`` ended first)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and p.poll() is None:
        found = descendants(p.pid)
        if len(found) >= n:
            return found
        time.sleep(0.05)
    return []


POOL_PARENT = """
import sys, time
from pipeline.store.executors import ProcessExecutor
ex = ProcessExecutor(2)
print("mapping", flush=True)
ex.map(time.sleep, [60.0] * 4)
"""


def test_pool_workers_die_with_a_killed_parent():
    p = subprocess.Popen([sys.executable, "-c", POOL_PARENT], env=ENV, stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "mapping"
    workers = wait_for_workers(p, 2)
    assert len(workers) == 2
    time.sleep(0.5)  # initializers done: busy in time.sleep
    assert kill_and_count_survivors(p, workers) == []


FALLBACK_PARENT = """
import os, time
from pipeline.store.executors import die_with_parent
parent = os.getpid()
pid = os.fork()
if pid == 0:
    die_with_parent(parent, poll_s=0.1, pdeathsig=False)  # the getppid watch alone
    print("child ready", flush=True)
    time.sleep(60)
    os._exit(0)
time.sleep(60)
"""


def test_the_portable_watch_alone_ends_an_orphan():
    p = subprocess.Popen([sys.executable, "-c", FALLBACK_PARENT], env=ENV,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "child ready"
    workers = children(p.pid)
    assert len(workers) == 1
    assert kill_and_count_survivors(p, workers) == []


@pytest.fixture(scope="module")
def planned_run(tmp_path_factory) -> Path:
    """A task3 run directory with a fresh roadmap.h5, so `bb plan` starts its pool soon."""
    task, rd = stages.resolve_target(TASK, tmp_path_factory.mktemp("orphans") / "task3")
    runner.run_stage("roadmap", task, rd)
    return rd


def _trial(rd: Path, delay: float, executor: str, n_workers: int) -> tuple[int, list[int]]:
    """One kill -9 of `bb plan --jobs 2` ``delay`` s after its workers exist: (workers
    found, survivors)."""
    p = subprocess.Popen([sys.executable, "-m", "bbcli", "plan", str(rd), "--force",
                          "--jobs", "2", "--executor", executor],
                         env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers = wait_for_workers(p, n_workers)
        time.sleep(delay)
        workers = sorted(set(workers) | set(descendants(p.pid)))
    except BaseException:
        p.kill()
        raise
    return len(workers), kill_and_count_survivors(p, workers)


@pytest.mark.slow
def test_no_pool_worker_survives_twenty_kill_9_of_bb_plan(planned_run):
    """20 kill -9 trials of `bb plan --jobs 2`, at delays from 0 to 0.4 s after both workers
    exist (busy planning by then), two at a time (on main 3 of 3 such kills left both
    workers alive).  About 2 s of CPU per trial, most of it bb's start-up."""
    delays = [0.1 * (i % 5) for i in range(20)]
    second = planned_run.parent / "trial-b"  # one directory per concurrent trial: no lock
    if not second.exists():
        shutil.copytree(planned_run, second)
    rds = (planned_run, second)
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda i: _trial(rds[i % 2], delays[i], "processes", 2),
                                range(20)))
    assert all(found >= 2 for found, _ in results), results
    survivors = [left for _, left in results if left]
    assert survivors == [], f"{len(survivors)} of 20 kills left workers alive: {survivors}"


@pytest.mark.slow
def test_no_dask_worker_survives_kill_9_of_bb_plan(planned_run):
    pytest.importorskip("distributed")
    results = [_trial(planned_run, delay, "dask", 2) for delay in (0.5, 3.0)]
    assert all(found >= 2 for found, _ in results), results
    assert [left for _, left in results if left] == []
