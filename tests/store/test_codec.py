"""The record codec (pipeline/codec.py) and the stored layouts (pipeline/records.py): every
record type round-trips, empty tables and ragged columns included, and a file that does not
match its layout is refused with a reason naming the member at fault."""

from __future__ import annotations

import dataclasses
import enum
import typing
from dataclasses import dataclass

import h5py
import numpy as np
import pytest

from pipeline.store import codec
from pipeline.store import records as R
from pipeline.store.codec import CodecError, Ragged, Table, col


class Colour(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclass
class Rows(Table):
    UNITS = "test rows"
    name: list[str] = col()
    colour: list[Colour] = col()
    x: np.ndarray = col("f", 2, "[m]")
    n: np.ndarray = col("i")
    ok: np.ndarray = col("b")
    path: Ragged = col("f", 2)


@dataclass
class Outer:
    title: str
    count: int
    ratio: float
    flag: bool
    colour: Colour
    rows: Rows
    extra: Rows | None = None
    note: str | None = None


def _rows(n: int) -> Rows:
    return Rows.of([{"name": f"r{i}", "colour": Colour.RED if i % 2 else Colour.BLUE,
                     "x": [i, -i], "n": i, "ok": i % 2 == 0,
                     "path": np.arange(3.0 * i).reshape(i, 3)} for i in range(n)])


def _round_trip(tmp_path, record, cls=None):
    path = tmp_path / "r.h5"
    with h5py.File(path, "w") as f:
        codec.write(f.create_group("g"), record)
    with h5py.File(path, "r") as f:
        return codec.read(f["g"], cls or type(record))


def _equal(a, b) -> bool:
    """Deep equality of records (arrays exactly, NaNs equal)."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_equal(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, Ragged):
        return _equal(a.values, b.values) and _equal(a.offsets, b.offsets)
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.shape == b.shape
                and a.dtype.kind == b.dtype.kind and np.array_equal(a, b, equal_nan=True))
    if isinstance(a, float):
        return a == b or (np.isnan(a) and np.isnan(b))
    return a == b


def test_round_trip_nested_records_tables_enums(tmp_path):
    rec = Outer("t", 3, 0.25, True, Colour.BLUE, _rows(4), extra=_rows(0))
    back = _round_trip(tmp_path, rec)
    assert _equal(rec, back)
    assert back.note is None and back.colour is Colour.BLUE
    assert back.rows.colour == [Colour.BLUE, Colour.RED, Colour.BLUE, Colour.RED]
    assert [len(p) for p in back.rows.path] == [0, 1, 2, 3]
    assert back.rows.row(2)["name"] == "r2"
    np.testing.assert_array_equal(back.rows.row(3)["path"], np.arange(9.0).reshape(3, 3))


def test_empty_table_keeps_its_layout(tmp_path):
    back = _round_trip(tmp_path, _rows(0))
    assert len(back) == 0 and back.rows() == []
    assert back.name == [] and back.colour == []
    assert back.x.ndim == 2 and back.n.dtype.kind == "i" and back.ok.dtype.kind == "b"
    assert len(back.path) == 0 and back.path.values.ndim == 2
    np.testing.assert_array_equal(back.path.offsets, [0])


def test_ragged_rows_and_missing_rows():
    r = Ragged.of([np.ones((2, 3)), None, np.zeros((0, 3)), np.full((1, 3), 5.0)])
    assert len(r) == 4
    assert [len(x) for x in r] == [2, 0, 0, 1]
    np.testing.assert_array_equal(r.offsets, [0, 2, 2, 2, 3])
    np.testing.assert_array_equal(r[3], [[5.0, 5.0, 5.0]])


def test_layout_is_plain_hdf5(tmp_path):
    path = tmp_path / "r.h5"
    with h5py.File(path, "w") as f:
        codec.write(f.create_group("g"), Outer("t", 1, 1.0, False, Colour.RED, _rows(3)))
    with h5py.File(path, "r") as f:
        g = f["g"]
        assert g.attrs["record"] == "Outer" and g.attrs["colour"] == "red"
        assert "note" not in g.attrs and "extra" not in g  # None is absent, no placeholder
        assert list(g["rows/name"].asstr()[()]) == ["r0", "r1", "r2"]
        assert g["rows"].attrs["units"] == "test rows"
        assert g["rows/x"].attrs["units"] == "[m]"
        np.testing.assert_array_equal(g["rows/path/offsets"][()], [0, 0, 1, 3])
        assert g["rows/path/values"].shape == (3, 3)


def _malformed(tmp_path, edit) -> str:
    path = tmp_path / "r.h5"
    with h5py.File(path, "w") as f:
        codec.write(f.create_group("g"), Outer("t", 1, 1.0, False, Colour.RED, _rows(3)))
    with h5py.File(path, "a") as f:
        edit(f["g"])
    with h5py.File(path, "r") as f, pytest.raises(CodecError) as exc:
        codec.read(f["g"], Outer)
    return str(exc.value)


@pytest.mark.parametrize(("edit", "words"), [
    (lambda g: g.__delitem__("rows/n"), ["/g/rows/n", "missing"]),
    (lambda g: g.attrs.__delitem__("count"), ["/g/count", "missing"]),
    (lambda g: g.attrs.__setitem__("count", "three"), ["/g/count", "expected int"]),
    (lambda g: g.attrs.__setitem__("colour", "green"), ["/g/colour", "'green'", "red, blue"]),
    (lambda g: g.attrs.__setitem__("record", "Other"), ["holds a Other record",
                                                         "expected Outer"]),
    (lambda g: g.create_dataset("surprise", data=[1]), ["unexpected member", "surprise"]),
    (lambda g: (g.__delitem__("rows/n"), g["rows"].create_dataset("n", data=[1.5, 2, 3])),
     ["/g/rows/n", "integer"]),
    (lambda g: (g.__delitem__("rows/x"), g["rows"].create_dataset("x", data=[1.0, 2, 3])),
     ["/g/rows/x", "2 dimension"]),
    (lambda g: (g.__delitem__("rows/ok"), g["rows"].create_dataset("ok", data=[True])),
     ["columns disagree", "ok 1"]),
    (lambda g: g["rows/path/offsets"].__setitem__(slice(None), [0, 2, 1, 3]),
     ["/g/rows/path/offsets", "rise"]),
    (lambda g: (g.__delitem__("rows/colour"),
                g["rows"].create_dataset("colour", data=np.array(["red", "pink", "blue"],
                                                                 dtype=h5py.string_dtype()))),
     ["/g/rows/colour", "'pink'"]),
])
def test_malformed_groups_are_refused_by_name(tmp_path, edit, words):
    msg = _malformed(tmp_path, edit)
    for w in words:
        assert w in msg, msg


def test_write_refuses_what_the_layout_does_not_allow(tmp_path):
    with h5py.File(tmp_path / "r.h5", "w") as f:
        with pytest.raises(TypeError, match="is None but not optional"):
            codec.write(f.create_group("a"), Outer("t", 1, 1.0, False, Colour.RED, None))
        with pytest.raises(TypeError, match="expected int"):
            codec.write(f.create_group("b"), Outer("t", 1.5, 1.0, False, Colour.RED,
                                                   _rows(1)))
        with pytest.raises(ValueError, match="'green'"):
            codec.write(f.create_group("c"), Outer("t", 1, 1.0, False, "green", _rows(1)))


# -- every stored layout -----------------------------------------------------------------------


def _example(typ, rows: int, rng):
    """A value of a field type (tables of ``rows`` rows)."""
    if typing.get_origin(typ) in (typing.Union, __import__("types").UnionType):
        typ = next(a for a in typing.get_args(typ) if a is not type(None))
    if dataclasses.is_dataclass(typ):
        return _record(typ, rows, rng)
    if isinstance(typ, type) and issubclass(typ, enum.Enum):
        return next(iter(typ))
    return {str: "text", int: 7, float: 0.5, bool: True}[typ]


def _record(cls, rows: int, rng):
    hints = typing.get_type_hints(cls)
    specs = codec._specs(cls)
    if issubclass(cls, Table):
        data = []
        for i in range(rows):
            row = {}
            for name, s in specs.items():
                if not s.column:
                    continue
                if s.how == "labels":
                    row[name] = next(iter(s.typ)) if s.typ is not str else f"x{i}"
                else:
                    shape = ((i,) if s.how == "ragged" else ()) + (3,) * (s.ndim - 1)
                    row[name] = (rng.normal(size=shape) if s.kind == "f"
                                 else rng.integers(-3, 3, size=shape) if s.kind == "i"
                                 else rng.random(size=shape) < 0.5)
            data.append(row)
        other = {n: _example(hints[n], rows, rng) for n, s in specs.items() if not s.column}
        return cls.of(data, **other)
    values = {}
    for name, s in specs.items():
        if s.how == "array":
            shape = (rows,) + (3,) * (s.ndim - 1)
            values[name] = (rng.normal(size=shape) if s.kind == "f"
                            else rng.integers(0, 5, size=shape) if s.kind == "i"
                            else rng.random(size=shape) < 0.5)
        elif s.how == "labels":
            values[name] = [f"l{i}" for i in range(rows)]
        else:
            values[name] = _example(hints[name], rows, rng)
    return cls(**values)


@pytest.mark.parametrize("rows", [0, 1, 4])
@pytest.mark.parametrize("stage", sorted(R.FILES))
def test_every_artifact_layout_round_trips(tmp_path, stage, rows):
    rec = _record(R.FILES[stage], rows, np.random.default_rng(rows))
    assert _equal(rec, _round_trip(tmp_path, rec))


def test_deformed_paths_round_trip_to_the_same_objects():
    from pipeline.search.optimize import Deformed

    items = [Deformed(("block", 1, 2, 0, 3), np.linspace(0, 1, 4), np.ones((4, 3)), 1.5, 2.0,
                      1e-12, 1e-9, True, (0, -1), "periodic"),
             Deformed(("class", 0, 1, 2), np.linspace(0, 1, 5), np.zeros((5, 3)), np.inf,
                      np.nan, 0.0, 0.0, False, (0, 1, 2))]
    back = R.DeformedTable.of_deformed(items).deformed()
    assert list(back) == [d.key for d in items]
    for d in items:
        b = back[d.key]
        assert all(_equal(getattr(d, f.name), getattr(b, f.name))
                   for f in dataclasses.fields(d))
    assert R.DeformedTable.of_deformed([]).deformed() == {}
