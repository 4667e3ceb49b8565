"""The seal of an artifact: a hash of the bytes HDF5 parses without checking them itself.

In the file format bb writes (HDF5 1.10 on) the superblock, object headers, B-trees and
fractal heaps carry checksums that HDF5 verifies before decoding them, and every numeric
dataset's chunks carry fletcher32.  Two kinds of bytes have no checksum: the global heap
collections (``GCOL``: variable-length strings, i.e. most attributes and the label datasets)
and the storage of datasets HDF5 cannot filter (the label datasets' heap references).  A
damaged global heap does not always fail cleanly: measured with HDF5 2.0, one flipped size
byte in a collection makes reading any string attribute spin forever.  So before a reader
lets HDF5 decode any of those bytes, it checks them against this seal.

The seal is two root attributes of fixed size (stored in the checksummed root object header,
so reading them touches no unchecked byte): :data:`REGIONS`, the (offset, length) of every such
byte range, and :data:`HASH`, the sha256 of their offsets, lengths and bytes.  Collections
are found by their signature in the file's bytes; a false match only seals a few more bytes.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np

REGIONS, HASH = "seal_regions", "seal_sha256"
ATTRS = frozenset({REGIONS, HASH})
_GCOL, _MIN_HEADER = b"GCOL", 16


def regions(f: h5py.File, data: bytes) -> list[tuple[int, int]]:
    """The (offset, length) of every byte range of ``data`` (the bytes of the open file
    ``f``) that HDF5 reads unchecked: global heap collections, unfiltered dataset storage."""
    out = []
    at = data.find(_GCOL)
    while at >= 0:
        size = int.from_bytes(data[at + 8:at + 16], "little") if at + 16 <= len(data) else 0
        out.append((at, size if _MIN_HEADER <= size <= len(data) - at
                    else min(_MIN_HEADER, len(data) - at)))
        at = data.find(_GCOL, at + 1)
    datasets: list[h5py.Dataset] = []
    f.visititems(lambda _n, o: datasets.append(o) if isinstance(o, h5py.Dataset) else None)
    for ds in datasets:
        if ds.fletcher32 or ds.id.get_storage_size() == 0:
            continue
        if ds.chunks is None:
            out.append((int(ds.id.get_offset()), int(ds.id.get_storage_size())))
        else:
            for i in range(ds.id.get_num_chunks()):
                c = ds.id.get_chunk_info(i)
                out.append((int(c.byte_offset), int(c.size)))
    return sorted(set(out))


def _hash(read: Callable[[int, int], bytes | memoryview], spans: list[tuple[int, int]]) -> str:
    h = hashlib.sha256()
    for offset, length in spans:
        h.update(np.array([offset, length], dtype="<i8").tobytes())
        h.update(read(offset, length))
    return h.hexdigest()


def seal(f: h5py.File, image: bytes) -> None:
    """Record the seal of the open file ``f`` whose bytes, as they will be stored, are
    ``image`` (its last change: the attributes it adds are of fixed size and move none of
    the sealed bytes)."""
    spans = regions(f, image)
    view = memoryview(image)
    f.attrs[REGIONS] = np.array(spans, dtype=np.int64).reshape(len(spans), 2)
    f.attrs[HASH] = np.bytes_(_hash(lambda o, n: view[o:o + n], spans).encode())


def check(f: h5py.File, path: Path) -> str | None:
    """None when the file ``f`` at ``path`` has no seal (an older or foreign file) or its
    sealed bytes are intact, else what is wrong.  Reads only the two seal attributes through
    HDF5, and the sealed bytes from the file itself."""
    if REGIONS not in f.attrs and HASH not in f.attrs:
        return None
    spans, expected = f.attrs.get(REGIONS), f.attrs.get(HASH)
    size = path.stat().st_size
    if (not isinstance(spans, np.ndarray) or spans.dtype.kind != "i" or spans.ndim != 2
            or spans.shape[1] != 2 or not isinstance(expected, bytes)
            or np.any(spans < 0) or np.any(spans.sum(axis=1) > size)):
        return "its seal is malformed"
    with open(path, "rb") as raw:
        def read(offset: int, length: int) -> bytes:
            raw.seek(offset)
            return raw.read(length)

        actual = _hash(read, [(int(o), int(n)) for o, n in spans])
    return None if actual.encode() == expected else "its string heaps do not match their seal"


def is_sealed(f: h5py.File) -> bool:
    return REGIONS in f.attrs or HASH in f.attrs
