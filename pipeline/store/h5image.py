"""HDF5 files built in memory and written to disk in one plain write.

HDF5 never meets a disk error this way.  When its own writes fail (a full disk, a file size
limit) the library's error path leaves h5py objects half-closed, and the interpreter then
crashes while freeing them (measured: SIGSEGV after a string of "Can't decrement id ref count"
tracebacks, with the temporary file left behind).  Built in memory with the core driver and
written by ``os.write``, the same fault is one ``OSError`` (ENOSPC, EFBIG, …) that the caller
handles: it removes its temporary file and the CLI reports one line.  The cost is the file's
size in memory twice for a moment (the largest artifacts are tens of megabytes).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py


@contextmanager
def new_file(path: Path, **options: Any) -> Iterator[h5py.File]:
    """A new HDF5 file for writing, stored at ``path`` (which must not exist) when the
    ``with`` block ends without an exception; nothing is written if it raises.  ``options``
    go to ``h5py.File`` (e.g. ``libver``)."""
    f = h5py.File(str(path), "w", driver="core", backing_store=False, **options)
    try:
        yield f
        f.flush()
        image = f.id.get_file_image()
    finally:
        f.close()
    write_new(Path(path), image)


def write_new(path: Path, data: bytes) -> None:
    """Create ``path`` (mode 0666 less the umask, like any new file) and write ``data``;
    an error (ENOSPC, EFBIG, …) is raised as the OSError it is."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except OSError as exc:  # os.write names no file: say which one
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    finally:
        os.close(fd)
