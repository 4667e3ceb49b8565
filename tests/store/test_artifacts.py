"""Tests of the HDF5 artifacts (pipeline/artifacts.py): round trip, atomic writes, refusal of
foreign, broken or old files, staleness reasons, and code hashes from the import graph."""

from __future__ import annotations

import json
import shutil
import stat
from dataclasses import dataclass

import h5py
import numpy as np
import pytest
import yaml

from pipeline import __version__
from pipeline.model.errors import ArtifactError
from pipeline.store import artifacts
from pipeline.store.artifacts import (
    SCHEMA_VERSIONS,
    STAGE_FILES,
    open_info,
    provenance,
    read_artifact,
    staleness,
    write_artifact,
)
from pipeline.store.codec import Ragged, Table, col

TASK_HASH = "a" * 64
PARAMS = {"step": 0.005, "newton_tol": 1e-12, "connection_samples": 401}
SUMMARY = {"crossings": [{"t": 0.25, "radius": 7 / 15}], "homotopy_classes": 10,
           "subtasks": ["S1", "C2", "T1"], "count": np.int64(3), "max": np.float64(2.5),
           "array": np.arange(3)}
BIG = np.linspace(0.0, 1.0, 6000).reshape(2000, 3)  # >= 1024 entries: chunked + gzip


@dataclass
class Deeper:
    label: str
    q: np.ndarray = col("f", 2)


@dataclass
class Subtasks(Table):
    type: list[str] = col()
    sheet: np.ndarray = col("i")
    path: Ragged = col("f", 2)


@dataclass
class Structure:
    note: str
    count: int
    ratio: float
    ok: bool
    coregular_radii: np.ndarray = col()
    crossing_direction: np.ndarray = col("i")
    flags: np.ndarray = col("b")
    empty: np.ndarray = col("f", 2)
    nested: Deeper | None = None
    missing: Deeper | None = None


@dataclass
class Example:
    structure: Structure
    subtasks: Subtasks


@dataclass
class WithScalar:
    stage: str


def make_data() -> Example:
    return Example(
        structure=Structure(note="units: radians", count=3, ratio=0.5, ok=True,
                            coregular_radii=np.array([1 / 5, 1 / 3, 7 / 15]),
                            crossing_direction=np.array([1, -1]),
                            flags=np.array([True, False]), empty=np.zeros((0, 3)),
                            nested=Deeper("δψ [W-norm]", BIG)),
        subtasks=Subtasks.of([{"type": t, "sheet": i, "path": np.ones((i, 3))}
                              for i, t in enumerate(["S1", "C2", "T1"])]))


def prov(task_hash=TASK_HASH, params=PARAMS, upstream="", stage="roadmap"):
    return provenance(stage, task_hash, params, upstream)


def write(path, p=None, data=None, summary=SUMMARY):
    write_artifact(path, p or prov(), params=PARAMS, summary=summary,
                   record=make_data() if data is None else data, elapsed_s=1.25)


@pytest.fixture()
def artifact(tmp_path):
    path = tmp_path / STAGE_FILES["roadmap"]
    write(path)
    return path


# -- round trip ------------------------------------------------------------------------------


def test_round_trip_metadata(artifact):
    p = prov()
    info = open_info(artifact)
    assert info.path == artifact
    assert info.stage == "roadmap"
    assert info.schema_version == SCHEMA_VERSIONS["roadmap"]
    assert info.bb_version == __version__
    assert info.input_hash == p.input_hash
    assert info.task_hash == TASK_HASH
    assert info.params_hash == p.params_hash
    assert info.upstream_hash == ""
    assert info.params == PARAMS
    assert info.elapsed_s == 1.25
    assert info.created
    assert info.summary == {"crossings": [{"t": 0.25, "radius": 7 / 15}], "homotopy_classes": 10,
                            "subtasks": ["S1", "C2", "T1"], "count": 3, "max": 2.5,
                            "array": [0, 1, 2]}
    assert open_info(artifact, "roadmap").input_hash == p.input_hash


def test_round_trip_data(artifact):
    info, data = read_artifact(artifact, Example, "roadmap")
    assert info.stage == "roadmap"
    expected = make_data()
    s = data.structure
    np.testing.assert_array_equal(s.coregular_radii, expected.structure.coregular_radii)
    np.testing.assert_array_equal(s.crossing_direction, [1, -1])
    assert s.crossing_direction.dtype.kind == "i"
    np.testing.assert_array_equal(s.flags, [True, False])
    assert s.empty.shape == (0, 3)
    assert s.note == "units: radians" and isinstance(s.note, str)
    assert s.count == 3 and isinstance(s.count, int)
    assert s.ratio == 0.5
    assert s.ok is True
    assert s.missing is None
    np.testing.assert_array_equal(s.nested.q, BIG)
    assert s.nested.label == "δψ [W-norm]"
    sub = data.subtasks
    assert sub.type == ["S1", "C2", "T1"]
    assert all(isinstance(x, str) for x in sub.type)
    assert [len(p) for p in sub.path] == [0, 1, 2]
    np.testing.assert_array_equal(sub.path[2], np.ones((2, 3)))


def test_root_records_have_no_scalars(tmp_path):
    """A root scalar would be a root attribute: it could overwrite the metadata."""
    path = tmp_path / "roadmap.h5"
    with pytest.raises(TypeError, match="root record has no scalar fields.*stage"):
        write(path, data=WithScalar("oops"))
    assert list(tmp_path.iterdir()) == []


def test_old_schema_is_refused_with_its_reason(artifact):
    """An artifact of the hand-written layout (schema version 1) is stale, and reading it
    says why instead of failing on a missing member."""
    with h5py.File(artifact, "a") as f:
        f.attrs["schema_version"] = 1
    reason = staleness(artifact, prov())
    assert reason is not None and "schema version 1" in reason and "recomputed" in reason
    with pytest.raises(ArtifactError, match="schema version 1.*rerun `bb roadmap`"):
        read_artifact(artifact, Example, "roadmap")


def test_malformed_data_is_refused_by_name(artifact):
    with h5py.File(artifact, "a") as f:
        del f["structure/flags"]
    with pytest.raises(ArtifactError, match="malformed roadmap artifact.*structure/flags: "
                                            "missing"):
        read_artifact(artifact, Example, "roadmap")


def test_layout_is_plain_hdf5(artifact):
    """Readable without bb: root attributes as documented, big datasets compressed."""
    with h5py.File(artifact, "r") as f:
        a = f.attrs
        assert a["schema"] == "bb.roadmap"
        assert a["stage"] == "roadmap"
        assert bool(a["complete"]) is True
        assert yaml.safe_load(a["params"]) == PARAMS
        assert json.loads(a["summary"])["homotopy_classes"] == 10
        big = f["structure/nested/q"]
        assert big.compression == "gzip" and big.fletcher32 and big.shuffle
        assert f["structure/coregular_radii"].compression is None


# -- atomic writes ---------------------------------------------------------------------------


def test_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "roadmap.h5"
    bad = make_data()
    bad.subtasks.type = ["S1", 2, "T1"]  # labels must be strings: fails mid-write
    with pytest.raises(TypeError, match="labels must be strings"):
        write(target, data=bad)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_older_artifact(artifact):
    before = artifact.read_bytes()
    newer = prov(task_hash="b" * 64)
    bad = make_data()
    bad.subtasks.type = ["S1", 2, "T1"]
    with pytest.raises(TypeError):
        write(artifact, newer, data=bad)
    assert artifact.read_bytes() == before
    assert [p.name for p in artifact.parent.iterdir()] == [artifact.name]
    assert open_info(artifact).task_hash == TASK_HASH
    assert staleness(artifact, prov()) is None


def test_failed_summary_leaves_nothing(tmp_path):
    target = tmp_path / "roadmap.h5"
    with pytest.raises(TypeError):
        write(target, summary={"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_rewrite_replaces(artifact):
    write(artifact, prov(task_hash="c" * 64))
    assert open_info(artifact).task_hash == "c" * 64
    assert [p.name for p in artifact.parent.iterdir()] == [artifact.name]


def test_artifact_has_ordinary_permissions(artifact):
    """Same mode as any file created in the directory (umask), not a temporary file's 0600."""
    plain = artifact.parent / "plain.txt"
    plain.write_text("x")
    assert stat.S_IMODE(artifact.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode)


def test_write_creates_directory(tmp_path):
    target = tmp_path / "runs" / "new" / "roadmap.h5"
    write(target)
    assert open_info(target).stage == "roadmap"


# -- refusing foreign or broken files --------------------------------------------------------


def test_refuses_missing_file(tmp_path):
    with pytest.raises(ArtifactError, match="no such file"):
        open_info(tmp_path / "nope.h5")


def test_refuses_non_hdf5(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("just some text\n" * 100)
    with pytest.raises(ArtifactError, match="not a readable HDF5"):
        open_info(path)


def test_refuses_hdf5_without_schema(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.attrs["stage"] = "roadmap"
        f.create_dataset("x", data=np.arange(10))
    with pytest.raises(ArtifactError, match="not a bb artifact"):
        open_info(path)
    with h5py.File(path, "a") as f:
        f.attrs["schema"] = "netcdf"
    with pytest.raises(ArtifactError, match="not a bb artifact"):
        open_info(path)


def test_refuses_truncated_file(artifact, tmp_path):
    raw = artifact.read_bytes()
    assert len(raw) > 10_000
    path = tmp_path / "truncated.h5"
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ArtifactError, match="truncated"):
        open_info(path)
    with pytest.raises(ArtifactError):
        read_artifact(path, Example)


@pytest.mark.parametrize("how", ["deleted", "false"])
def test_refuses_incomplete_file(artifact, how):
    with h5py.File(artifact, "a") as f:
        if how == "deleted":
            del f.attrs["complete"]
        else:
            f.attrs["complete"] = False
    with pytest.raises(ArtifactError, match="incomplete"):
        open_info(artifact)
    with pytest.raises(ArtifactError, match="incomplete"):
        read_artifact(artifact, Example)
    reason = staleness(artifact, prov())
    assert reason is not None and "incomplete" in reason


def test_refuses_wrong_stage(artifact):
    with pytest.raises(ArtifactError, match="is a roadmap artifact, expected plan"):
        open_info(artifact, "plan")


# -- staleness -------------------------------------------------------------------------------


def test_fresh_and_missing(artifact, tmp_path):
    assert staleness(artifact, prov()) is None
    assert staleness(tmp_path / "none.h5", prov()) == "missing"


def test_stale_reasons(artifact):
    reason = staleness(artifact, prov(task_hash="b" * 64))
    assert reason is not None and "task" in reason
    assert "params" not in reason
    reason = staleness(artifact, prov(params={**PARAMS, "step": 0.006}))
    assert reason is not None and "params.roadmap" in reason
    assert "task" not in reason
    reason = staleness(artifact, prov(task_hash="b" * 64, params={}))
    assert "task" in reason and "params" in reason


def test_stale_upstream(tmp_path):
    path = tmp_path / STAGE_FILES["plan"]
    write(path, prov(stage="plan", upstream="u" * 64))
    assert staleness(path, prov(stage="plan", upstream="u" * 64)) is None
    reason = staleness(path, prov(stage="plan", upstream="v" * 64))
    assert reason is not None and "upstream" in reason
    # an artifact of another stage at the path is not fresh either
    assert staleness(path, prov(stage="roadmap")) is not None


def test_stale_schema_version(artifact):
    with h5py.File(artifact, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSIONS["roadmap"] + 1
    reason = staleness(artifact, prov())
    assert reason is not None and "schema version" in reason


def test_stale_foreign_file(tmp_path):
    path = tmp_path / "roadmap.h5"
    path.write_text("not hdf5")
    reason = staleness(path, prov())
    assert reason is not None and "HDF5" in reason


def test_copy_of_artifact_is_fresh(artifact, tmp_path):
    other = tmp_path / "copy" / "roadmap.h5"
    other.parent.mkdir()
    shutil.copyfile(artifact, other)
    assert staleness(other, prov()) is None


# -- code hashes from the import graph -------------------------------------------------------


def _package(tmp_path, modules: dict[str, str]):
    pkg = tmp_path / "pipeline"
    pkg.mkdir()
    for name, text in modules.items():
        (pkg / f"{name}.py").write_text(text)
    return pkg


def test_closure_follows_every_import_form(tmp_path):
    pkg = _package(tmp_path, {
        "entry": "from . import a, b\nfrom .c import x\n\ndef f():\n    from .d import y\n",
        "a": "import pipeline.e\n", "b": "from pipeline import f\n", "c": "", "d": "",
        "e": "", "f": "from pipeline.g import z\n", "g": "import numpy\n",
        "unused": "x = 'from . import entry'\n"})  # text that looks like an import is none
    assert artifacts.closure(("entry",), pkg) == ["a", "b", "c", "d", "e", "entry", "f", "g"]
    assert artifacts.closure(("entry",), pkg, follow=False) == ["entry"]


def test_module_code_ignores_prose_not_code(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('"""Doc."""\n\ndef g(x):\n    """What g does."""\n    return x + 1  # one\n')
    base = artifacts.module_code(f)
    f.write_text('"""Another doc."""\n# a comment\n\ndef g(x):\n    """Changed."""\n\n'
                 '    return x + 1  # two\n')
    assert artifacts.module_code(f) == base
    f.write_text('"""Doc."""\n\ndef g(x):\n    return x + 2\n')
    assert artifacts.module_code(f) != base


def test_every_stage_hashes_its_glue_and_the_store():
    for stage in artifacts.STAGE_ENTRY:
        mods = artifacts.stage_modules(stage)
        assert {*artifacts.STORE, artifacts.GLUE[stage]} <= set(mods)
    assert "store.stages" in artifacts.stage_modules("deform")
    assert "certify.bound" in artifacts.stage_modules("certify")
    # Step 1 does not depend on the deformation code, so editing Step 3 keeps it fresh
    assert "deform.spline" not in artifacts.stage_modules("roadmap")
    assert "deform.spline" in artifacts.stage_modules("deform")
    # every module named is a real file of the package
    assert all(artifacts.module_file(m) is not None
               for st in artifacts.STAGE_ENTRY for m in artifacts.stage_modules(st))
