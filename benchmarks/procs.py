"""Child processes of the benchmarks, ended with every worker they started.

``bb`` runs its stages on a pool of worker processes; killing only the ``bb`` process on a
time-out would leave its workers computing (orphans that skew every later timing).  Each child
here runs in its own session, and a time-out kills its whole process group.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path


def run_session(cmd: list[str], cwd: Path, timeout_s: float | None = None
                ) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True)`` in a new session; past
    ``timeout_s`` its process group is killed and :class:`subprocess.TimeoutExpired` raised."""
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # it ended in between
            pass
        proc.communicate()
        raise
    except BaseException:  # Ctrl-C: do not leave the child's workers behind either
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
