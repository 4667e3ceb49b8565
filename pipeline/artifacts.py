"""HDF5 artifacts: one file per stage, written atomically, with enough metadata to tell fresh
from stale without recomputing anything.

Root attributes (see ../shared/DESIGN.md): ``schema`` (``bb.<stage>``), ``schema_version``,
``stage``, ``bb_version``, ``input_hash`` with its parts ``task_hash``, ``params_hash`` and
``upstream_hash``, ``params`` (YAML text), ``created``, ``elapsed_s``, ``summary`` (JSON text) and
``complete``, written last.  Data are plain groups and datasets (units and meaning in their
attributes), so ``h5ls -r`` and ``h5dump`` read them without ``bb``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import yaml

from . import __version__
from .errors import ArtifactError
from .task import sha256_of

SCHEMA_VERSIONS = {"roadmap": 1, "plan": 1, "deform": 1, "refine": 1, "optimize": 1,
                   "multistart": 1, "dp": 1, "certify": 1}
STAGE_FILES = {"roadmap": "roadmap.h5", "plan": "network.h5", "deform": "segments.h5",
               "refine": "refined.h5", "optimize": "optimal.h5",
               "multistart": "multistart-{starts}.h5", "dp": "dp-{steps}x{phi}.h5",
               "certify": "certificate.h5"}


@dataclass(frozen=True)
class Provenance:
    """What a stage's output depends on, hashed part by part so staleness can say why."""

    stage: str
    task_hash: str
    params_hash: str
    upstream_hash: str  # the upstream artifact's input_hash ("" for Step 1)
    code_hash: str = ""

    @property
    def input_hash(self) -> str:
        return sha256_of({"stage": self.stage, "schema": SCHEMA_VERSIONS[self.stage],
                          "task": self.task_hash, "params": self.params_hash,
                          "upstream": self.upstream_hash, "code": self.code_hash})


STAGE_ENTRY = {"roadmap": "characterize", "plan": "initial_paths", "deform": "segments",
               "refine": "refine", "optimize": "optimize", "multistart": "baselines",
               "dp": "baselines", "certify": "repair"}
_IMPORT = re.compile(r"^\s*from \.(\w+) import|^\s*from \. import ([\w, ]+)", re.M)


def _closure(module: str) -> list[str]:
    """``module`` and every pipeline module it imports, transitively."""
    here = Path(__file__).parent
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        f = here / f"{m}.py"
        if m in seen or not f.exists():
            continue
        seen.add(m)
        for a, b in _IMPORT.findall(f.read_text()):
            todo.extend([a] if a else [x.strip() for x in b.split(",")])
    return sorted(seen)


@functools.cache
def code_hash(stage: str) -> str:
    """sha256 of the source of the modules a stage's algorithm is made of.

    A result computed by other code is not reused: a reference implementation under
    development must never serve a cached answer its current code would not give.  (Only the
    stage's own import closure counts, so editing Step 3 leaves Step 1's cache valid.)
    """
    h = hashlib.sha256()
    here = Path(__file__).parent
    for m in _closure(STAGE_ENTRY.get(stage, stage)):
        h.update(m.encode())
        h.update((here / f"{m}.py").read_bytes())
    return h.hexdigest()


def provenance(stage: str, task_hash: str, params: Mapping[str, Any],
               upstream_hash: str = "") -> Provenance:
    return Provenance(stage, task_hash, sha256_of(dict(params)), upstream_hash,
                      code_hash(stage))


def _write_tree(group: h5py.Group, tree: Mapping[str, Any]) -> None:
    for key, value in tree.items():
        if isinstance(value, Mapping):
            _write_tree(group.create_group(key), value)
        elif isinstance(value, np.ndarray) and value.dtype.kind in "fiub" and value.size > 0:
            kwargs = {}
            if value.size >= 1024:
                kwargs = dict(compression="gzip", shuffle=True, fletcher32=True,
                              chunks=True)
            group.create_dataset(key, data=value, **kwargs)
        elif isinstance(value, np.ndarray) and value.size == 0:
            group.create_dataset(key, data=value)
        elif isinstance(value, list | tuple) and value and isinstance(value[0], str):
            group.create_dataset(key, data=np.array(value, dtype=h5py.string_dtype()))
        elif isinstance(value, str | int | float | bool | np.integer | np.floating):
            group.attrs[key] = value
        elif value is None:
            group.attrs[key] = "null"
        else:
            group.create_dataset(key, data=np.asarray(value))


def write_artifact(path: Path, prov: Provenance, *, params: Mapping[str, Any],
                   summary: Mapping[str, Any], data: Mapping[str, Any],
                   elapsed_s: float) -> None:
    """Write an artifact to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    for key, value in data.items():
        if not isinstance(value, Mapping | np.ndarray | list | tuple):
            # scalars would become root attributes, mixed with (and able to overwrite) metadata
            raise TypeError(f"top-level data entry {key!r} must be a group (mapping) or an array, "
                            f"got {type(value).__name__}")
    path.parent.mkdir(parents=True, exist_ok=True)
    # A fresh name beside the target, created by h5py itself (not mkstemp, whose 0600 mode
    # would survive the rename): the artifact gets the usual umask permissions.
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    try:
        with h5py.File(tmp, "w-") as f:
            a = f.attrs
            a["schema"] = f"bb.{prov.stage}"
            a["schema_version"] = SCHEMA_VERSIONS[prov.stage]
            a["stage"] = prov.stage
            a["bb_version"] = __version__
            a["input_hash"] = prov.input_hash
            a["task_hash"] = prov.task_hash
            a["params_hash"] = prov.params_hash
            a["upstream_hash"] = prov.upstream_hash
            a["code_hash"] = prov.code_hash
            a["params"] = yaml.safe_dump(dict(params), sort_keys=True)
            a["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            a["elapsed_s"] = float(elapsed_s)
            a["summary"] = json.dumps(summary, default=_json_default)
            _write_tree(f, data)
            f.flush()
            a["complete"] = True
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_tree(group: h5py.Group) -> dict[str, Any]:
    """A group as nested dicts: datasets become arrays (strings decoded), attributes values."""
    out: dict[str, Any] = {}
    for key, value in group.attrs.items():
        out[key] = None if isinstance(value, str) and value == "null" else _plain(value)
    out.update(_read_items(group))
    return out


def _read_items(group: h5py.Group) -> dict[str, Any]:
    """The sub-groups and datasets of a group (not its attributes)."""
    out: dict[str, Any] = {}
    for key, item in group.items():
        if isinstance(item, h5py.Group):
            out[key] = read_tree(item)
        elif item.dtype.kind == "O" or h5py.check_string_dtype(item.dtype):
            out[key] = [s.decode() if isinstance(s, bytes) else s for s in item[()]]
        else:
            out[key] = item[()]
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class ArtifactInfo:
    """Root metadata of an artifact."""

    path: Path
    stage: str
    schema_version: int
    input_hash: str
    task_hash: str
    params_hash: str
    upstream_hash: str
    code_hash: str
    params: dict[str, Any]
    summary: dict[str, Any]
    created: str
    elapsed_s: float
    bb_version: str


def open_info(path: Path, stage: str | None = None) -> ArtifactInfo:
    """Read and check an artifact's metadata; refuse foreign, truncated or unfinished files."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: no such file")
    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
    except OSError:
        raise ArtifactError(f"{path}: not a readable HDF5 file (truncated or foreign)") from None
    schema = str(a.get("schema", ""))
    if not schema.startswith("bb."):
        raise ArtifactError(f"{path}: not a bb artifact (no bb schema attribute)")
    if not a.get("complete", False):
        raise ArtifactError(f"{path}: incomplete artifact (its stage was interrupted); rerun it")
    found = str(a["stage"])
    if stage is not None and found != stage:
        raise ArtifactError(f"{path}: is a {found} artifact, expected {stage}")
    return ArtifactInfo(
        path=path, stage=found, schema_version=int(a["schema_version"]),
        input_hash=str(a["input_hash"]), task_hash=str(a["task_hash"]),
        params_hash=str(a["params_hash"]), upstream_hash=str(a["upstream_hash"]),
        code_hash=str(a.get("code_hash", "")),
        params=yaml.safe_load(str(a["params"])) or {}, summary=json.loads(str(a["summary"])),
        created=str(a["created"]), elapsed_s=float(a["elapsed_s"]),
        bb_version=str(a["bb_version"]),
    )


def read_data(path: Path, stage: str | None = None) -> tuple[ArtifactInfo, dict[str, Any]]:
    """Metadata and the full data tree of an artifact."""
    info = open_info(path, stage)
    with h5py.File(path, "r") as f:
        data = _read_items(f)  # root attributes are the metadata, not data
    return info, data


def staleness(path: Path, prov: Provenance) -> str | None:
    """None when the artifact at ``path`` is fresh for ``prov``, else the reason it is not."""
    path = Path(path)
    if not path.exists():
        return "missing"
    try:
        info = open_info(path, prov.stage)
    except ArtifactError as exc:
        return str(exc).split(": ", 1)[-1]
    if info.schema_version != SCHEMA_VERSIONS[prov.stage]:
        current = SCHEMA_VERSIONS[prov.stage]
        return f"schema version {info.schema_version} is not the current {current}"
    reasons = []
    if info.task_hash != prov.task_hash:
        reasons.append("the task changed")
    if info.params_hash != prov.params_hash:
        reasons.append(f"params.{prov.stage} changed")
    if info.upstream_hash != prov.upstream_hash:
        reasons.append("its upstream artifact changed")
    if info.code_hash != prov.code_hash:
        reasons.append("bb's algorithm code changed since it was computed")
    if not reasons and info.input_hash != prov.input_hash:
        reasons.append("its inputs changed")
    return "; ".join(reasons) or None
