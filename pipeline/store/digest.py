"""The content digest of an artifact: a hash of everything a reader decodes from the file.

What it covers, in one canonical order (objects by path, attributes by name, each item
length-prefixed so no two contents hash alike by concatenation):

* every group and dataset, by its path;
* every dataset's dtype, shape and values (strings element by element);
* every attribute of every object, root included, by name, type and value: the provenance
  (``input_hash`` and its parts, ``code_hash``, ``params`` YAML, ``schema_version``,
  ``created``, ``elapsed_s``), the ``summary`` JSON and ``complete`` as much as the units.

Only the :data:`DIGEST_ATTR` attribute itself and the seal written after it
(:mod:`pipeline.store.seal`) are left out.  The provenance and summary are
covered because readers act on them without reading the data: ``bb status`` and ``bb run``
decide freshness from the hashes, ``bb compare`` and ``bb inspect`` print the summary.

Why the decoded content and not the file's bytes: the digest lives inside the file, and HDF5
rewrites metadata when an attribute is added, so no byte range is stable; and the decoded
content is exactly what a reader consumes.  What HDF5 keeps beside it (free space, B-tree and
heap layout, chunk sizes, filter settings, fill values) is not covered: a change there that
still decodes to the same content is harmless, and one that does not decode is an HDF5 read
error (fletcher32 on the datasets, checksums on the metadata), which readers treat as
corruption as well.
"""

from __future__ import annotations

import hashlib
from typing import Any

import h5py
import numpy as np

from pipeline.store import seal

DIGEST_ATTR = "digest"
# added after the digest (the seal hashes bytes the digest's attribute is among)
NOT_DIGESTED = frozenset({DIGEST_ATTR}) | seal.ATTRS
ALGORITHM = "sha256"
# A dataset cannot decode to much more than the file holds (gzip expands at most ~1000x):
# a larger declared size is a damaged dataspace, refused before anything is allocated.
MAX_EXPANSION = 1100


class DigestError(ValueError):
    """The file's content cannot be decoded (a damaged structure)."""


def content_digest(f: h5py.File, values: dict[str, np.ndarray] | None = None) -> str:
    """``sha256:<hex>`` of the decoded content of the open file ``f`` (see the module).

    ``values``: decoded datasets by path (``/a/b``), shared with the codec so each dataset is
    decoded once.  One found there with the dataset's dtype and shape is hashed instead of
    reading it (the writer passes the arrays it has just written); each one read is added
    (the reader then parses exactly the values that were verified)."""
    h = hashlib.new(ALGORITHM)
    limit = MAX_EXPANSION * f.id.get_filesize() + (1 << 20)
    objects: list[tuple[str, Any]] = []
    f.visititems(lambda name, obj: objects.append((name, obj)))  # None: visit every object
    _feed(h, b"root")
    _attributes(h, f.attrs, skip=NOT_DIGESTED)
    for name, obj in sorted(objects, key=lambda item: item[0]):
        if isinstance(obj, h5py.Dataset):
            nbytes = int(np.prod(obj.shape, dtype=np.float64)) * obj.dtype.itemsize
            if nbytes > limit:
                raise DigestError(f"{name}: declares {nbytes} bytes, more than the file holds")
            _feed(h, b"dataset", name.encode())
            key = "/" + name
            known = None if values is None else values.get(key)
            if known is None or known.dtype != obj.dtype or known.shape != obj.shape:
                known = obj[()]
                if values is not None:
                    values[key] = known
            _value(h, known)
        elif isinstance(obj, h5py.Group):
            _feed(h, b"group", name.encode())
        else:
            raise DigestError(f"{name}: neither a group nor a dataset")
        _attributes(h, obj.attrs)
    return f"{ALGORITHM}:{h.hexdigest()}"


def _feed(h: Any, *parts: bytes) -> None:
    for p in parts:
        h.update(len(p).to_bytes(8, "little"))
        h.update(p)


def _attributes(h: Any, attrs: h5py.AttributeManager, skip: frozenset[str] = frozenset()
                ) -> None:
    for key in sorted(attrs.keys()):
        if key not in skip:
            _feed(h, b"attr", key.encode("utf-8", "surrogateescape"))
            _value(h, attrs[key])


def _value(h: Any, v: Any) -> None:
    if isinstance(v, str):
        _feed(h, b"str", v.encode("utf-8", "surrogateescape"))
        return
    if isinstance(v, bytes):
        _feed(h, b"bytes", v)
        return
    a = np.asarray(v)
    dtype = a.dtype.str + (repr(a.dtype.descr) if a.dtype.fields else "")
    _feed(h, b"array", dtype.encode(), repr(a.shape).encode())
    if a.dtype.kind != "O":
        data = np.ascontiguousarray(a)
        h.update(data.nbytes.to_bytes(8, "little"))
        h.update(data)  # the buffer itself: no copy
        return
    for x in a.ravel():  # variable-length strings
        if isinstance(x, str):
            _feed(h, b"s", x.encode("utf-8", "surrogateescape"))
        elif isinstance(x, bytes):
            _feed(h, b"b", x)
        else:
            raise DigestError(f"cannot digest a {type(x).__name__} element")
