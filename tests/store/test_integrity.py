"""What the content digest covers, and files that carry a bb schema but cannot be trusted
(pipeline/store/digest.py, artifacts.py; issue #14 part B): every attribute and dataset is
covered, old artifacts are refused as old, malformed metadata is refused in one line.
Fast: small hand-made artifacts only (tests/store/test_corruption.py flips real ones)."""

from __future__ import annotations

from dataclasses import dataclass

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.model.errors import ArtifactError
from pipeline.store import artifacts, digest, seal
from pipeline.store.artifacts import open_info, provenance, read_artifact, staleness
from pipeline.store.codec import Table, col

PARAMS = {"step": 0.005}
SUMMARY = {"best_cost": 1.5, "homotopy_classes": 2}


@dataclass
class Rows(Table):
    cost: np.ndarray = col()
    label: list[str] = col()


@dataclass
class Small:
    rows: Rows
    big: np.ndarray = col("f", 2)


def prov():
    return provenance("roadmap", "a" * 64, PARAMS)


@pytest.fixture()
def artifact(tmp_path):
    path = tmp_path / "roadmap.h5"
    artifacts.write_artifact(path, prov(), params=PARAMS, summary=SUMMARY, elapsed_s=0.5,
                             record=Small(Rows.of([{"cost": 1.0, "label": "a"},
                                                   {"cost": 2.0, "label": "b"}]),
                                          np.arange(3000.0).reshape(1000, 3)))
    return path


def _resealed(f, path):
    """Seal an edited file again (as if bb had written it so): what is tested is then the
    digest alone."""
    f.flush()
    seal.seal(f, path.read_bytes())


def _members(path):
    """(object path, attribute name or None) of everything in the file but the digest and
    the seal."""
    out = []
    with h5py.File(path, "r") as f:
        objs = [("/", f)]
        f.visititems(lambda n, o: objs.append((n, o)))
        for name, obj in objs:
            out += [(name, k) for k in obj.attrs
                    if name != "/" or k not in digest.NOT_DIGESTED]
            if isinstance(obj, h5py.Dataset):
                out.append((name, None))
    return out


def _changed(v):
    if isinstance(v, str):
        return v + " "
    a = np.asarray(v)
    if a.dtype.kind == "b":
        return np.logical_not(a)
    if a.dtype.kind == "O":
        return np.array([x + b"x" if isinstance(x, bytes) else x + "x" for x in a.ravel()],
                        dtype=a.dtype).reshape(a.shape)
    return a + 1


def test_every_attribute_and_dataset_is_covered(artifact):
    """Change any one attribute (provenance, summary, units, record names) or dataset in
    place through HDF5 itself, and seal the file again: it is refused (by the digest, or by
    the check of that very attribute); put it back: accepted."""
    members = _members(artifact)
    assert ("/", "summary") in members and ("/", "input_hash") in members
    assert ("/", "complete") in members and ("rows/label", None) in members
    for name, attr in members:
        with h5py.File(artifact, "a") as f:
            obj = f[name]
            before = obj.attrs[attr] if attr else obj[()]
            if attr:
                obj.attrs[attr] = _changed(before)
            else:
                obj[...] = _changed(before)
            _resealed(f, artifact)
        with pytest.raises(ArtifactError) as err:
            read_artifact(artifact, Small, "roadmap")
        assert "roadmap.h5: " in str(err.value), (name, attr)
        with h5py.File(artifact, "a") as f:
            if attr:
                f[name].attrs[attr] = before
            else:
                f[name][...] = before
            _resealed(f, artifact)
        assert staleness(artifact, prov(), Small) is None, (name, attr)


HANGS = """
import sys
from pipeline.model.errors import ArtifactError
from pipeline.store import artifacts
try:
    artifacts.open_info(sys.argv[1])
except ArtifactError as exc:
    print(exc)
"""


def test_a_damaged_string_heap_is_refused_not_parsed(artifact):
    """The flip that made HDF5 2.0 spin forever in a string attribute's heap (a heap
    object's size byte, measured in optimal.h5): refused by the seal at once."""
    import subprocess
    import sys

    raw = bytearray(artifact.read_bytes())
    at = raw.find(b"GCOL")
    assert at >= 0
    raw[at + 16 + 8] ^= 0xAD  # the size of the collection's first object
    artifact.write_bytes(bytes(raw))
    done = subprocess.run([sys.executable, "-c", HANGS, str(artifact)], capture_output=True,
                          text=True, timeout=120, cwd=artifacts.PACKAGE.parent)
    assert done.returncode == 0, done.stderr
    assert "corrupted" in done.stdout and "seal" in done.stdout


def test_a_flip_in_an_attribute_value_says_corrupted_and_how_to_fix_it(artifact):
    raw = bytearray(artifact.read_bytes())
    at = raw.find(b'"best_cost": 1.5')
    raw[at + len('"best_cost": ')] ^= 0x01  # 1.5 -> 0.5: valid JSON, only the digest tells
    artifact.write_bytes(bytes(raw))
    reason = staleness(artifact, prov())
    assert reason == (f"corrupted: recompute with `bb roadmap {artifact.parent} --force` "
                      "(its string heaps do not match their seal)")
    with pytest.raises(ArtifactError, match="corrupted: recompute with `bb roadmap"):
        open_info(artifact)


def test_digest_is_of_the_content_not_the_layout(artifact, tmp_path):
    """The same content copied into another file (other chunks, no filters, another order of
    creation) has the same digest: it is what a reader decodes that is checked."""
    other = tmp_path / "copy.h5"
    with h5py.File(artifact, "r") as src, h5py.File(other, "w") as dst:
        objs = []
        src.visititems(lambda n, o: objs.append((n, o)))
        for name, obj in reversed(objs):  # another order of creation
            if isinstance(obj, h5py.Group):
                dst.require_group(name)
            else:  # contiguous, unfiltered
                dst.create_dataset(name, data=obj[()], dtype=obj.dtype)
        for name, obj in [("/", src), *objs]:
            for k in reversed(list(obj.attrs)):
                dst[name].attrs[k] = obj.attrs[k]
        assert not dst["big"].chunks and src["big"].chunks
        assert digest.content_digest(src) == digest.content_digest(dst)
        assert src.attrs[digest.DIGEST_ATTR] == digest.content_digest(src)


def test_a_dataset_larger_than_its_file_is_refused_unread(tmp_path):
    """A damaged dataspace can declare terabytes: refused before anything is allocated."""
    path = tmp_path / "huge.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", shape=(10**12,), dtype="f8", chunks=(1024,))
    with h5py.File(path, "r") as f, pytest.raises(digest.DigestError, match="more than"):
        digest.content_digest(f)


# -- files that carry a bb schema but cannot be trusted ----------------------------------------


def test_old_artifact_is_refused_as_old_not_as_corrupted(artifact):
    """Schema version 2 (before the digest and the seal): stale with its reason."""
    with h5py.File(artifact, "a") as f:
        f.attrs["schema_version"] = 2
        for name in (digest.DIGEST_ATTR, *seal.ATTRS):
            del f.attrs[name]
    reason = staleness(artifact, prov())
    assert "schema version 2" in reason and "before artifacts carried a content digest" in reason
    assert "recomputed" in reason
    with pytest.raises(ArtifactError, match="schema version 2.*rerun `bb roadmap`"):
        open_info(artifact)


def test_current_schema_without_digest_is_corrupted(artifact):
    with h5py.File(artifact, "a") as f:
        del f.attrs[digest.DIGEST_ATTR]
        _resealed(f, artifact)
    assert "no content digest" in staleness(artifact, prov())
    with h5py.File(artifact, "a") as f:
        f.attrs[digest.DIGEST_ATTR] = digest.content_digest(f)
        for name in seal.ATTRS:
            del f.attrs[name]
    assert "no seal" in staleness(artifact, prov())


def _forge(path, **attrs):
    """Set root attributes (None: delete), digest and seal again, as a foreign writer
    could."""
    with h5py.File(path, "a") as f:
        for k, v in attrs.items():
            if v is None:
                del f.attrs[k]
            else:
                f.attrs[k] = v
        f.attrs[digest.DIGEST_ATTR] = digest.content_digest(f)
        _resealed(f, path)


BAD_METADATA = [
    ({"stage": None}, "attribute 'stage' is missing"),
    ({"stage": "nonsense"}, "is none of bb's"),
    ({"schema_version": "two"}, "'schema_version' is missing or not an integer"),
    ({"params": "step: [unclosed"}, "params are not YAML"),
    ({"summary": "{not json"}, "the summary is not JSON"),
    ({"summary": "[1, 2]"}, "must be mappings"),
    ({"params": "- a list"}, "must be mappings"),
    ({"elapsed_s": "fast"}, "'elapsed_s'"),
    ({"elapsed_s": float("nan")}, "'elapsed_s'"),
    ({"input_hash": 7}, "'input_hash' is missing or not text"),
    ({"created": None}, "'created' is missing"),
    ({"complete": "yes"}, "incomplete"),
]


@pytest.mark.parametrize(("attrs", "words"), BAD_METADATA)
def test_malformed_metadata_is_one_line_artifact_error(artifact, attrs, words):
    _forge(artifact, **attrs)
    with pytest.raises(ArtifactError) as err:
        open_info(artifact)
    msg = str(err.value)
    assert words in msg and "\n" not in msg and msg.startswith(f"{artifact}: ")
    assert "recompute with `bb roadmap" in msg
    assert words in staleness(artifact, prov())
    res = CliRunner().invoke(app, ["inspect", str(artifact)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    try:
        err_text = res.stderr
    except ValueError:  # older click mixes the streams
        err_text = res.output
    assert err_text.startswith("error: ") and len(err_text.strip().splitlines()) == 1


def test_malformed_record_with_a_valid_digest_is_refused_by_name(artifact):
    with h5py.File(artifact, "a") as f:
        del f["rows/label"]
        f.attrs[digest.DIGEST_ATTR] = digest.content_digest(f)
        _resealed(f, artifact)
    with pytest.raises(ArtifactError, match="malformed roadmap artifact.*rows/label: missing"):
        read_artifact(artifact, Small, "roadmap")
    assert staleness(artifact, prov()) is None  # without the record class: metadata only
    assert "rows/label: missing" in staleness(artifact, prov(), Small)


def test_summary_values_are_checked_where_they_are_read(artifact):
    info = open_info(artifact)
    assert info.get("best_cost", int, float) == 1.5
    with pytest.raises(ArtifactError, match="malformed summary: 'gap' is not"):
        info.get("gap", float)
    with pytest.raises(ArtifactError, match="'homotopy_classes' is not float"):
        info.get("homotopy_classes", float)


def test_recompute_command_names_the_stage_and_its_options(tmp_path):
    cmd = artifacts.recompute_command
    assert cmd(tmp_path / "multistart-12.h5") == f"bb multistart {tmp_path} --starts 12 --force"
    assert cmd(tmp_path / "dp-10x36.h5") == f"bb dp {tmp_path} --steps 10 --phi 36 --force"
    assert cmd(tmp_path / "optimal.checkpoint.h5") == f"bb optimize {tmp_path} --force"
    assert cmd(tmp_path / "notes.h5") is None
    assert cmd(tmp_path / "notes.h5", "plan") == f"bb plan {tmp_path} --force"
