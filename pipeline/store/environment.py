"""Faults of the machine rather than of the input: what an ``OSError`` means to the user, and
a probe that a directory can be written before any long work starts.

Every ``OSError`` the file system raises (directly, or inside an h5py message) is turned into
one :class:`~pipeline.model.errors.EnvironmentFault` whose text says what failed and what to
do, chosen by errno; an HDF5 read error without an errno means a damaged or foreign file and
becomes an :class:`~pipeline.model.errors.ArtifactError`.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from pathlib import Path

from pipeline.model.errors import ArtifactError, BBError, EnvironmentFault

_WRITE_ELSEWHERE = "choose a directory you can write (--run-dir, --out) or fix its permissions"
ADVICE = {
    errno.EACCES: f"permission denied: {_WRITE_ELSEWHERE}",
    errno.EPERM: f"operation not permitted: {_WRITE_ELSEWHERE}",
    errno.EROFS: "read-only file system: choose a directory on a writable one (--run-dir, --out)",
    errno.ENOSPC: "no space left on the device: free some space or choose another directory "
                  "(--run-dir, --out), then rerun (finished stages are kept)",
    errno.EDQUOT: "disk quota exceeded: free some space or choose another directory "
                  "(--run-dir, --out), then rerun (finished stages are kept)",
    errno.EFBIG: "file too large for this system's file size limit (ulimit -f): raise the "
                 "limit, then rerun (finished stages are kept)",
    errno.ENOENT: "no such file or directory: check the path, or create the directory first",
    errno.ENOTDIR: "a part of this path is a file where a directory belongs: check the path",
    errno.EEXIST: "exists and is not a directory: give a directory path, or move that file "
                  "away",
    errno.EISDIR: "is a directory where a file belongs: move it away or give another path",
    errno.ENAMETOOLONG: "file name too long: give a shorter path",
    errno.ELOOP: "too many symbolic links: check the path",
    errno.EMFILE: "too many open files: raise the limit (ulimit -n) and rerun",
    errno.ENFILE: "too many open files on the system: retry when fewer are open",
    errno.EIO: "input/output error: the disk or file system reports a fault; check it "
               "(dmesg), then rerun",
    errno.ENXIO: "no such device: check the path",
    errno.ETXTBSY: "file busy: retry when the program using it has finished",
}

# h5py puts the C library's errno and file name into its message, not into the exception
_H5_ERRNO = re.compile(r"errno = (\d+)")
_H5_WORDS = re.compile(r"unable to|hdf5|h5py|signature|filter|checksum|truncat|object header",
                       re.IGNORECASE)
_H5_NAME = re.compile(r"(?:file)?name = '([^']*)'")


def errno_of(exc: OSError) -> int | None:
    """The errno of ``exc``, also when h5py only names it in the message."""
    if exc.errno:
        return exc.errno
    m = _H5_ERRNO.search(str(exc))
    return int(m.group(1)) if m and int(m.group(1)) else None


def fault(exc: OSError, path: str | Path | None = None) -> BBError:
    """The one-line error for ``exc`` (about ``path`` when given, else the file it names)."""
    code = errno_of(exc)
    name = path if path is not None else exc.filename
    if name is None:
        m = _H5_NAME.search(str(exc))
        name = m.group(1) if m else None
    if code is None and name is None and not _H5_WORDS.search(str(exc)):
        # no errno, no file, not h5py's words: a network or other fault, not a damaged file
        return EnvironmentFault(type(exc).__name__, f"{_first_words(exc)}; check the machine "
                                "and the network, then rerun (finished stages are kept)")
    if code is None:
        where = f"{name}" if name is not None else "an HDF5 file"
        return ArtifactError(f"{where}: unreadable (damaged or not a bb artifact: "
                             f"{_first_words(exc)}); recompute it with --force or `bb run`")
    what = shown_path(name) if name is not None else "the file system"
    advice = ADVICE.get(code, f"{os.strerror(code).lower()} ({errno.errorcode.get(code, code)}): "
                        "check the path and the disk, then rerun")
    return EnvironmentFault(what, advice)


_TEMPORARY = re.compile(r"^\.(.+?)(\.[0-9a-f]{32})?\.tmp$")


def shown_path(name: str | Path) -> str:
    """``name`` as the user knows it: a temporary ``.X.<hex>.tmp`` beside a file X (how
    artifacts and exports are written) is shown as X."""
    p = Path(name)
    m = _TEMPORARY.match(p.name)
    return str(p.with_name(m.group(1))) if m else str(p)


def _first_words(exc: OSError, limit: int = 80) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit - 1] + "…"


PROBE_BYTES = 4096  # one block: enough to meet a full disk or a file size limit early


def require_writable(directory: str | Path, shown: str | Path | None = None) -> None:
    """Create, write, sync and remove a small temporary file in ``directory``; raise the
    environment's error (about ``shown``, default ``directory``) if any of that fails.

    Called before long work so a read-only directory or a full disk is reported at once,
    not after the work is done."""
    d = Path(directory)
    shown = d if shown is None else shown
    try:
        fd, name = tempfile.mkstemp(prefix=".bb-probe-", suffix=".tmp", dir=d)
    except OSError as exc:
        if errno_of(exc) == errno.ENOENT and d.is_dir():  # e.g. /proc/1: there, yet no files
            raise EnvironmentFault(str(shown), "files cannot be created in this directory "
                                   "(the file system says: no such file or directory): "
                                   "choose another directory (--run-dir, --out)") from None
        raise fault(exc, shown) from None
    try:
        view = memoryview(b"\0" * PROBE_BYTES)
        while view:  # a write cut short by a limit fails on the next one
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except OSError as exc:
        raise fault(exc, shown) from None
    finally:
        os.close(fd)
        Path(name).unlink(missing_ok=True)


def require_creatable(directory: str | Path) -> None:
    """:func:`require_writable` for a directory that may not exist yet: a missing one is
    probed where it would be created (its nearest existing ancestor), so nothing is made
    by a check that fails; the error names ``directory``, the one the user gave."""
    d = Path(directory)
    while not d.exists() and d.parent != d:
        d = d.parent
    require_writable(d, directory)
