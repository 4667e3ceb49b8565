"""One codec between typed records (dataclasses) and HDF5 groups, and back.

A record's fields declare its layout; the codec maps them, whatever the stage:

======================  ==================================================================
field type              in HDF5
======================  ==================================================================
``np.ndarray``          a dataset (``column(kind, ndim)`` declares dtype kind and rank)
:class:`Ragged`         a group with ``values`` (rows concatenated) and ``offsets`` (n + 1)
``list[str]``           a string dataset (labels; may be empty)
``list[SomeEnum]``      a string dataset whose values are checked against the enum
``str int float bool``  an attribute
``SomeEnum``            a string attribute, checked against the enum
a record                a sub-group (attribute ``record`` names its class)
``X | None``            absent when None (any of the above)
======================  ==================================================================

A :class:`Table` is a record whose array, ragged and label fields are columns of one row
each; its rows must agree in number.  :func:`read` checks every group against its record
class — names, kinds, dtypes, ranks, row counts, offsets, enum values — and raises
:class:`CodecError` naming the member at fault, so a malformed or foreign file is refused
with a reason instead of failing somewhere downstream.  Every non-empty numeric dataset carries
HDF5's fletcher32 checksum (string datasets cannot be filtered; the artifact's content digest
covers them).  Files stay plain HDF5 (``h5ls -r``).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import types
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import h5py
import numpy as np

RECORD_ATTR = "record"
UNITS_ATTR = "units"
_STR = h5py.string_dtype()
_KIND_NAMES = {"f": "float", "i": "integer", "b": "boolean"}


class CodecError(ValueError):
    """A stored group does not match its record's layout."""


def column(kind: str = "f", ndim: int = 1, units: str = "") -> dict[str, Any]:
    """Field metadata of an array or ragged field: dtype kind (f, i, b), rank (of the stored
    array; for a ragged field, of its concatenated values) and units."""
    return {"kind": kind, "ndim": ndim, "units": units}


def col(kind: str = "f", ndim: int = 1, units: str = "") -> Any:
    """``dataclasses.field`` with :func:`column` metadata."""
    return dataclasses.field(metadata=column(kind, ndim, units))


@dataclass(frozen=True)
class Ragged:
    """Variable-length rows stored flat: row i is ``values[offsets[i]:offsets[i + 1]]``."""

    values: np.ndarray
    offsets: np.ndarray

    @classmethod
    def of(cls, rows: Sequence[np.ndarray | None]) -> Ragged:
        """Rows (None: an empty row) -> one flat array and offsets."""
        arrays = [np.asarray(r) for r in rows if r is not None and len(r)]
        lengths = [0 if r is None else len(r) for r in rows]
        offsets = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int64)
        values = np.concatenate(arrays) if arrays else np.zeros(0)
        return cls(values, offsets)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> np.ndarray:
        return self.values[self.offsets[i]:self.offsets[i + 1]]

    def __iter__(self) -> Iterator[np.ndarray]:
        return (self[i] for i in range(len(self)))


class Table:
    """Mixin of a record whose array, ragged and label fields are columns (one row each)."""

    UNITS: ClassVar[str] = ""

    @classmethod
    def of(cls, rows: Sequence[Mapping[str, Any]], **other: Any) -> Any:
        """A table from row dicts (keys: the column names; ``other``: the non-column
        fields).  An empty ``rows`` gives an empty table of the declared layout."""
        values = dict(other)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            spec = _spec(cls, f.name)
            if spec.column:
                values[f.name] = spec.stack([r[f.name] for r in rows])
        return cls(**values)

    def __len__(self) -> int:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            if _spec(type(self), f.name).column:
                return len(getattr(self, f.name))
        return 0

    def row(self, i: int) -> dict[str, Any]:
        """Row i as a dict of its columns (ragged cells as arrays, labels as values)."""
        return {f.name: getattr(self, f.name)[i] for f in dataclasses.fields(self)  # type: ignore[arg-type]
                if _spec(type(self), f.name).column}

    def rows(self) -> list[dict[str, Any]]:
        return [self.row(i) for i in range(len(self))]


@dataclass(frozen=True)
class _Spec:
    """What the codec makes of one field."""

    name: str
    how: str  # array | ragged | labels | scalar | enum | record
    typ: Any  # scalar type, enum class, record class or label element type
    optional: bool
    kind: str = "f"
    ndim: int = 1
    units: str = ""

    @property
    def key(self) -> str:
        """The stored name: a trailing underscore (``class_``, a Python keyword) dropped."""
        return self.name[:-1] if self.name.endswith("_") else self.name

    @property
    def column(self) -> bool:
        return self.how in ("array", "ragged", "labels")

    def stack(self, cells: list[Any]) -> Any:
        if self.how == "ragged":
            r = Ragged.of(cells)
            return Ragged(_as_kind(r.values, self.kind, self.ndim), r.offsets)
        if self.how == "labels":
            return list(cells)
        return _as_kind(np.array(cells), self.kind, self.ndim)


_DTYPES = {"f": float, "i": np.int64, "b": bool}


def _as_kind(a: np.ndarray, kind: str, ndim: int) -> np.ndarray:
    """``a`` with the declared dtype kind; an empty array also with the declared rank (an
    empty list stacks to shape (0,) whatever its rows would have been)."""
    if a.size == 0 and a.ndim != ndim:
        return np.zeros((0,) * ndim, dtype=_DTYPES[kind])
    return a.astype(_DTYPES[kind], copy=False) if a.dtype.kind != kind else a


@functools.cache
def _specs(cls: type) -> dict[str, _Spec]:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        typ, optional = hints[f.name], False
        args = typing.get_args(typ)
        if (typing.get_origin(typ) in (typing.Union, types.UnionType)
                and type(None) in args):
            rest = [a for a in args if a is not type(None)]
            if len(rest) != 1:
                raise TypeError(f"{cls.__name__}.{f.name}: one type or None, got {typ}")
            typ, optional = rest[0], True
        m = f.metadata
        meta = {k: m[k] for k in ("kind", "ndim", "units") if k in m}
        if typ is np.ndarray:
            out[f.name] = _Spec(f.name, "array", typ, optional, **meta)
        elif typ is Ragged:
            out[f.name] = _Spec(f.name, "ragged", typ, optional, **meta)
        elif typing.get_origin(typ) is list:
            (elem,) = typing.get_args(typ)
            if elem is not str and not (isinstance(elem, type) and issubclass(elem, enum.Enum)):
                raise TypeError(f"{cls.__name__}.{f.name}: lists hold str or an enum")
            out[f.name] = _Spec(f.name, "labels", elem, optional, units=m.get("units", ""))
        elif isinstance(typ, type) and issubclass(typ, enum.Enum):
            out[f.name] = _Spec(f.name, "enum", typ, optional)
        elif typ in (str, int, float, bool):
            out[f.name] = _Spec(f.name, "scalar", typ, optional)
        elif dataclasses.is_dataclass(typ):
            out[f.name] = _Spec(f.name, "record", typ, optional)
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: the codec cannot store {typ}")
    return out


def _spec(cls: type, name: str) -> _Spec:
    return _specs(cls)[name]


def scalar_fields(cls: type) -> list[str]:
    """Fields of ``cls`` stored as attributes (a file's root record may have none: the root
    attributes are the artifact's metadata)."""
    return [s.name for s in _specs(cls).values() if s.how in ("scalar", "enum")]


# -- writing -----------------------------------------------------------------------------------


def write(group: h5py.Group, record: Any, values: dict[str, np.ndarray] | None = None
          ) -> None:
    """Store ``record`` (a dataclass instance) in ``group`` (``values``: if given, gets
    every numeric array written, by dataset path, for the content digest)."""
    cls = type(record)
    group.attrs[RECORD_ATTR] = cls.__name__
    if getattr(cls, "UNITS", ""):
        group.attrs[UNITS_ATTR] = cls.UNITS
    for name, s in _specs(cls).items():
        value = getattr(record, name)
        if value is None:
            if not s.optional:
                raise TypeError(f"{cls.__name__}.{name} is None but not optional")
            continue
        key = s.key
        if s.how == "record":
            write(group.create_group(key), value, values)
        elif s.how == "ragged":
            g = group.create_group(key)
            _dataset(g, "values", _as_kind(np.asarray(value.values), s.kind, s.ndim), values)
            _dataset(g, "offsets", np.asarray(value.offsets, dtype=np.int64), values)
            if s.units:
                g.attrs[UNITS_ATTR] = s.units
        elif s.how == "array":
            ds = _dataset(group, key, _as_kind(np.asarray(value), s.kind, s.ndim), values)
            if s.units:
                ds.attrs[UNITS_ATTR] = s.units
        elif s.how == "labels":
            items = list(value) if s.typ is str else [s.typ(v).value for v in value]
            if not all(isinstance(v, str) for v in items):
                raise TypeError(f"{cls.__name__}.{name}: labels must be strings")
            ds = group.create_dataset(key, data=np.array(items, dtype=_STR), dtype=_STR)
            if s.units:
                ds.attrs[UNITS_ATTR] = s.units
        elif s.how == "enum":
            group.attrs[key] = s.typ(value).value
        else:
            if not isinstance(value, _ACCEPTS[s.typ]) or (
                    s.typ is not bool and isinstance(value, bool | np.bool_)):
                raise TypeError(f"{cls.__name__}.{name}: expected {s.typ.__name__}, got "
                                f"{type(value).__name__}")
            group.attrs[key] = s.typ(value)


_ACCEPTS = {str: str, int: int | np.integer, float: float | int | np.floating | np.integer,
            bool: bool | np.bool_}


def _dataset(group: h5py.Group, name: str, a: np.ndarray,
             values: dict[str, np.ndarray] | None) -> h5py.Dataset:
    if a.dtype.kind not in "fiub":
        raise TypeError(f"{group.name}/{name}: cannot store dtype {a.dtype}")
    kwargs: dict[str, Any] = {}
    if a.size:  # HDF5's fletcher32 checksum needs chunks; an empty dataset has no data
        kwargs = dict(chunks=True, fletcher32=True)
    if a.size >= 1024:
        kwargs.update(compression="gzip", shuffle=True)
    ds = group.create_dataset(name, data=a, **kwargs)
    if values is not None:
        values[ds.name] = a
    return ds


# -- reading -----------------------------------------------------------------------------------


def read(group: h5py.Group, cls: type, metadata: frozenset[str] = frozenset(),
         decoded: Mapping[str, np.ndarray] | None = None) -> Any:
    """The record of class ``cls`` stored in ``group``, checked against its layout
    (``metadata``: attributes of the group that belong to someone else, e.g. a file's
    provenance; ``decoded``: datasets already decoded from this file, by path, e.g. while
    its content digest was checked)."""
    where = group.name
    found = group.attrs.get(RECORD_ATTR)
    if found is None:
        raise CodecError(f"{where}: no '{RECORD_ATTR}' attribute (not written by this codec)")
    if str(found) != cls.__name__:
        raise CodecError(f"{where}: holds a {found} record, expected {cls.__name__}")
    decoded = {} if decoded is None else decoded
    specs = _specs(cls)
    attrs = {k for k in group.attrs if k not in (RECORD_ATTR, UNITS_ATTR, *metadata)}
    members = set(group.keys())
    stored = {s.key for s in specs.values() if s.how in ("scalar", "enum")}
    unknown = sorted((attrs - stored) | (members - ({s.key for s in specs.values()} - stored)))
    if unknown:
        raise CodecError(f"{where}: unexpected member(s) {', '.join(unknown)} for a "
                         f"{cls.__name__}")
    values = {}
    for name, s in specs.items():
        present = s.key in (group.attrs if s.how in ("scalar", "enum") else group)
        if not present:
            if not s.optional:
                raise CodecError(f"{where.rstrip('/')}/{s.key}: missing (a {cls.__name__} "
                                 "needs it)")
            values[name] = None
            continue
        values[name] = _read_field(group, s, f"{where.rstrip('/')}/{s.key}", decoded)
    record = cls(**values)
    if isinstance(record, Table):
        _check_rows(record, specs, where)
    return record


def _read_field(group: h5py.Group, s: _Spec, where: str,
                decoded: Mapping[str, np.ndarray]) -> Any:
    if s.how == "scalar":
        v = group.attrs[s.key]
        v = v.item() if isinstance(v, np.generic) else v
        ok = isinstance(v, s.typ) and (s.typ is bool or not isinstance(v, bool))
        if s.typ is float and isinstance(v, int) and not isinstance(v, bool):
            v, ok = float(v), True
        if not ok:
            raise CodecError(f"{where}: expected {s.typ.__name__}, found {type(v).__name__}")
        return v
    if s.how == "enum":
        return _enum(s.typ, group.attrs[s.key], where)
    item = group[s.key]
    if s.how == "record":
        if not isinstance(item, h5py.Group):
            raise CodecError(f"{where}: expected a group ({s.typ.__name__})")
        return read(item, s.typ, decoded=decoded)
    if s.how == "ragged":
        if not isinstance(item, h5py.Group) or set(item.keys()) != {"values", "offsets"}:
            raise CodecError(f"{where}: expected a ragged group with values and offsets")
        values = _array(item["values"], s.kind, s.ndim, f"{where}/values", decoded)
        offsets = _array(item["offsets"], "i", 1, f"{where}/offsets", decoded)
        if (len(offsets) == 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 0)
                or offsets[-1] != len(values)):
            raise CodecError(f"{where}/offsets: must rise from 0 to the {len(values)} "
                             "rows of values")
        return Ragged(values, offsets)
    if s.how == "labels":
        if not isinstance(item, h5py.Dataset) or h5py.check_string_dtype(item.dtype) is None:
            raise CodecError(f"{where}: expected a string dataset")
        labels = [x.decode() if isinstance(x, bytes) else str(x)
                  for x in _load(item, decoded)]
        if s.typ is str:
            return labels
        return [_enum(s.typ, x, where) for x in labels]
    return _array(item, s.kind, s.ndim, where, decoded)


def _load(item: h5py.Dataset, decoded: Mapping[str, np.ndarray]) -> Any:
    """A dataset's values: decoded already, or read now."""
    a = decoded.get(item.name)
    return item[()] if a is None else a


def _array(item: Any, kind: str, ndim: int, where: str,
           decoded: Mapping[str, np.ndarray]) -> np.ndarray:
    if not isinstance(item, h5py.Dataset):
        raise CodecError(f"{where}: expected a dataset")
    a = np.asarray(_load(item, decoded))
    got = "i" if a.dtype.kind == "u" else a.dtype.kind
    if got != kind:
        raise CodecError(f"{where}: expected {_KIND_NAMES[kind]} values, found dtype "
                         f"{a.dtype}")
    if a.ndim != ndim:
        raise CodecError(f"{where}: expected {ndim} dimension(s), found shape {a.shape}")
    return a


def _enum(typ: type[enum.Enum], raw: Any, where: str) -> enum.Enum:
    text = raw.decode() if isinstance(raw, bytes) else str(raw)
    try:
        return typ(text)
    except ValueError:
        allowed = ", ".join(str(m.value) for m in typ)
        raise CodecError(f"{where}: {text!r} is not one of {allowed}") from None


def _check_rows(record: Any, specs: dict[str, _Spec], where: str) -> None:
    counts = {n: len(getattr(record, n)) for n, s in specs.items()
              if s.column and getattr(record, n) is not None}
    if len(set(counts.values())) > 1:
        listed = ", ".join(f"{n} {c}" for n, c in counts.items())
        raise CodecError(f"{where}: columns disagree in their number of rows ({listed})")
