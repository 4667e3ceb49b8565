"""The run directory's lock (pipeline/store/lock.py): one writer at a time, a waiting
message naming the holder, no stale lock after a holder dies, no duplicated work."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.model.errors import RunDirLocked
from pipeline.store import lock, runner, stages

ROOT = Path(__file__).resolve().parents[2]
TASK = ROOT / "tasks" / "task3.yaml"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
ENV.pop(lock.NO_WAIT_ENV, None)

HOLDER = """
import sys, time
from pathlib import Path
from pipeline.store.lock import run_lock
with run_lock(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
print("released", flush=True)
"""


def hold(run_dir: Path, seconds: float) -> subprocess.Popen:
    """Another process holding the lock of ``run_dir`` for ``seconds`` (once it printed)."""
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir), str(seconds)],
                         stdout=subprocess.PIPE, text=True, env=ENV)
    assert p.stdout.readline().strip() == "held"
    return p


def test_lock_file_holds_pid_and_command_and_goes_away(tmp_path):
    with lock.run_lock(tmp_path) as path:
        assert path == tmp_path / ".lock"
        pid, _, cmd = path.read_text().strip().partition(" ")
        assert int(pid) == os.getpid() and cmd
    assert list(tmp_path.iterdir()) == []


def test_lock_is_reentrant_in_one_process(tmp_path):
    with lock.run_lock(tmp_path, wait=False) as outer:
        with lock.run_lock(tmp_path, wait=False) as inner:  # would block if it re-locked
            assert inner == outer
        assert outer.exists()  # still held by the outer block
    assert not outer.exists()


def test_an_unwritable_run_dir_is_not_locked(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(lock.os, "open", refuse)
    with lock.run_lock(tmp_path) as path:
        assert path is None


def test_held_by_another_process_without_waiting_names_it(tmp_path):
    p = hold(tmp_path, 30)
    try:
        with pytest.raises(RunDirLocked) as exc, lock.run_lock(tmp_path, wait=False):
            pass
        assert exc.value.exit_code == 4
        text = str(exc.value)
        assert f"pid {p.pid}" in text and str(tmp_path / ".lock") in text and "\n" not in text
    finally:
        p.kill()
        p.wait()


def test_no_wait_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(lock.NO_WAIT_ENV, "1")
    assert lock.no_wait_requested()
    p = hold(tmp_path, 30)
    try:
        with pytest.raises(RunDirLocked), lock.run_lock(tmp_path):
            pass
    finally:
        p.kill()
        p.wait()
    for off in ("", "0", "false", "no"):
        monkeypatch.setenv(lock.NO_WAIT_ENV, off)
        assert not lock.no_wait_requested()


def test_waits_for_the_holder_saying_so_once(tmp_path):
    p = hold(tmp_path, 1.5)
    said: list[str] = []
    start = time.monotonic()
    with lock.run_lock(tmp_path, wait=True, notify=said.append) as path:
        waited = time.monotonic() - start
        assert p.stdout.readline().strip() == "released"  # the holder let go first
        # the holder removed its file before unlocking: we hold the one the path names
        assert path.read_text().split()[0] == str(os.getpid())
    p.wait()
    assert waited > 0.5
    assert len(said) == 1, said
    assert said[0].startswith(f"waiting for pid {p.pid} (") and \
        said[0].endswith(f"holding {tmp_path / '.lock'}")


def test_a_dead_holder_leaves_no_lock(tmp_path):
    p = hold(tmp_path, 60)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert (tmp_path / ".lock").exists()  # kill -9 left the file, not the lock
    with lock.run_lock(tmp_path, wait=False) as path:
        assert path.read_text().split()[0] == str(os.getpid())


def test_processes_get_it_one_at_a_time(tmp_path):
    """Four processes at once: never two inside the lock together."""
    inside = tmp_path / "inside"
    code = f"""
import os, sys, time
from pathlib import Path
from pipeline.store.lock import run_lock
with run_lock(Path({str(tmp_path)!r}), notify=lambda m: None):
    fd = os.open({str(inside)!r}, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # fails if shared
    time.sleep(0.2)
    os.close(fd)
    os.unlink({str(inside)!r})
"""
    procs = [subprocess.Popen([sys.executable, "-c", code], env=ENV, stderr=subprocess.PIPE,
                              text=True) for _ in range(4)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_a_second_bb_waits_then_reuses_the_first_ones_artifact(tmp_path):
    """This test holds the lock and computes the roadmap meanwhile; `bb roadmap` started on
    the same directory says once that it waits for this pid, then reuses the roadmap."""
    task, rd = stages.resolve_target(TASK, tmp_path / "run")
    with lock.run_lock(rd):
        p = subprocess.Popen([sys.executable, "-m", "bbcli", "roadmap", str(rd), "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=ENV)
        first: list[str] = []
        reader = threading.Thread(target=lambda: first.append(p.stderr.readline()))
        reader.start()
        reader.join(timeout=120)
        assert first and first[0].startswith(f"waiting for pid {os.getpid()} ("), first
        assert first[0].rstrip().endswith(f"holding {rd / '.lock'}")
        res = runner.run_stage("roadmap", task, rd)  # re-entrant: we hold the lock
        assert not res.cached
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert json.loads(out)["cached"] is True  # no duplicated work
    assert "waiting" not in err  # said once
    assert sorted(x.name for x in rd.iterdir()) == ["roadmap.h5", "task.yaml"]


def test_a_second_bb_told_not_to_wait_names_the_holder(tmp_path):
    task, rd = stages.resolve_target(TASK, tmp_path / "run")
    with lock.run_lock(rd):
        r = subprocess.run([sys.executable, "-m", "bbcli", "roadmap", str(rd)],
                           capture_output=True, text=True, timeout=120,
                           env={**ENV, lock.NO_WAIT_ENV: "1"})
    assert r.returncode == 4, r.stderr
    err = r.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    assert f"pid {os.getpid()}" in err and "BB_NO_WAIT" in err
    assert sorted(x.name for x in rd.iterdir()) == ["task.yaml"]
