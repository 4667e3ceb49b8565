"""A benchmark's time-out ends the child and every process it started (bb's pool workers)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.procs import run_session


def _alive(pid: int) -> bool:
    """Running or sleeping (a killed process may linger as a zombie until it is reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_a_time_out_kills_the_grandchildren_too(tmp_path):
    pid_file = tmp_path / "worker.pid"
    child = ("import subprocess, sys, time\n"
             "w = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])\n"
             f"open({str(pid_file)!r}, 'w').write(str(w.pid))\n"
             "time.sleep(120)\n")
    t0 = time.perf_counter()
    with pytest.raises(subprocess.TimeoutExpired):
        run_session([sys.executable, "-c", child], tmp_path, timeout_s=3.0)
    assert time.perf_counter() - t0 < 60
    worker = int(pid_file.read_text())
    for _ in range(50):
        if not _alive(worker):
            break
        time.sleep(0.1)
    assert not _alive(worker), "the child's worker outlived the time-out"


def test_a_finished_child_gives_its_output(tmp_path):
    out = run_session([sys.executable, "-c", "print('hi'); import sys; sys.exit(3)"], tmp_path)
    assert out.returncode == 3 and out.stdout.strip() == "hi"
