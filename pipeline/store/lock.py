"""One writer per run directory: an ``fcntl.flock`` on ``RUN_DIR/.lock``.

Every command that computes and writes artifacts (the five steps, ``bb run``, certify,
multistart, dp) holds the lock for as long as it runs, so a second command on the same
directory waits and then finds the first one's artifacts fresh instead of computing them
again.  The file holds the holder's pid and command line, for the waiting message and for the
error when waiting is declined (``BB_NO_WAIT=1``).  ``flock`` belongs to the open file, so the
kernel frees the lock of a holder that dies, even by ``kill -9``: there is never a stale lock
to remove by hand.

The holder removes the file before it unlocks; a waiter that then gets the lock on the
removed file notices (the path no longer names the file it locked) and locks the new one.
Commands that only read (status, inspect, compare, export, plot) take no lock: artifacts are
replaced atomically, so a reader sees the old file or the new one, never half of one.

The lock is re-entrant within a process (``bb run`` holds it and each stage takes it again).
A run directory this process cannot write is not locked: nothing can be written there
anyway, and the stage's writability probe refuses any computation before it starts.
"""

from __future__ import annotations

import errno
import fcntl
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.model.errors import RunDirLocked
from pipeline.store.environment import fault

LOCK_NAME = ".lock"
NO_WAIT_ENV = "BB_NO_WAIT"
_HELD: dict[Path, int] = {}  # lock file -> depth of re-entry in this process
_READ_ONLY = (errno.EACCES, errno.EPERM, errno.EROFS)


def lock_path(run_dir: Path) -> Path:
    return Path(run_dir) / LOCK_NAME


def command_line() -> str:
    """This process's command as a user typed it (``bb run tasks/x.yaml``), shortened."""
    argv = list(sys.argv)
    head = Path(argv[0]).name if argv else "python"
    if head in ("bb", "__main__.py"):
        head = "bb"
    text = " ".join([head, *argv[1:]])
    return text if len(text) <= 120 else text[:119] + "…"


def no_wait_requested() -> bool:
    """True when ``BB_NO_WAIT`` is set to anything but empty, 0, false or no."""
    return os.environ.get(NO_WAIT_ENV, "").strip().lower() not in ("", "0", "false", "no")


def holder_of(path: Path) -> str:
    """``pid N (command)`` of the lock's holder, from the lock file (best effort)."""
    for _ in range(20):  # the holder writes its line right after locking
        try:
            text = path.read_text().strip()
        except OSError:
            text = ""
        if text:
            pid, _, cmd = text.partition(" ")
            return f"pid {pid}" + (f" ({cmd})" if cmd else "")
        time.sleep(0.05)
    return "another process"


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@contextmanager
def run_lock(run_dir: Path, *, wait: bool | None = None,
             notify: Callable[[str], None] | None = None) -> Iterator[Path | None]:
    """Hold ``RUN_DIR/.lock`` for the ``with`` block; yields its path (None when the
    directory cannot be written, see the module docstring).

    A lock held by another process is waited for, after one ``notify`` line (default: on
    stderr) naming the holder; with ``wait`` false (default: unless ``BB_NO_WAIT`` is set)
    :class:`RunDirLocked` is raised instead."""
    path = lock_path(run_dir)  # as given, for the messages
    key = path.absolute()
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield path
        finally:
            _HELD[key] -= 1
        return
    wait = not no_wait_requested() if wait is None else wait
    fd = _acquire(key, wait, notify or _stderr, shown=path)
    if fd is None:
        yield None
        return
    _HELD[key] = 1
    try:
        yield path
    finally:
        del _HELD[key]
        _release(key, fd)


def _acquire(path: Path, wait: bool, notify: Callable[[str], None],
             shown: Path) -> int | None:
    """The descriptor of the locked lock file ``path`` (absolute; ``shown`` in messages),
    with this process's line in it."""
    told = False
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if exc.errno in _READ_ONLY:
                return None
            raise fault(exc) from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = holder_of(path)
                if not wait:
                    raise RunDirLocked(
                        f"{shown.parent}: {holder} is working in this run directory (it holds "
                        f"{shown}): wait for it to finish, or unset {NO_WAIT_ENV} to wait for "
                        "it") from None
                if not told:
                    notify(f"waiting for {holder} holding {shown}")
                    told = True
                fcntl.flock(fd, fcntl.LOCK_EX)
            if _same_file(fd, path):
                _write_holder(fd)
                return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # the holder removed the file we locked: lock the new one


def _write_holder(fd: int) -> None:
    """Put ``PID COMMAND`` in the lock file: only for messages, so a full disk is no reason
    to fail here (the stage's writability probe reports it)."""
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {command_line()}\n".encode())
    except OSError:
        pass


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def _release(path: Path, fd: int) -> None:
    try:
        path.unlink(missing_ok=True)  # before unlocking, so no one locks a removed file
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
