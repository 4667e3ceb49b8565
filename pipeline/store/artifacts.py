"""HDF5 artifacts: one file per stage, written atomically, with enough metadata to tell fresh
from stale without recomputing anything.

Root attributes (see ../shared/DESIGN.md): ``schema`` (``bb.<stage>``), ``schema_version``,
``stage``, ``bb_version``, ``input_hash`` with its parts ``task_hash``, ``params_hash`` and
``upstream_hash``, ``params`` (YAML text), ``created``, ``elapsed_s``, ``summary`` (JSON text) and
``complete``, written last.  The data are one typed record (:mod:`pipeline.store.records`) stored
by :mod:`pipeline.store.codec` as plain groups and datasets (units and meaning in their
attributes), so ``h5ls -r`` and ``h5dump`` read them without ``bb``; reading validates them
against the record.  A stage's cache key includes :func:`code_hash`, from the stage's import
graph.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import yaml

from pipeline import __version__
from pipeline.model.errors import ArtifactError
from pipeline.model.task import sha256_of
from pipeline.store import codec, h5image

# Version 2: every artifact is a typed record written by pipeline.store.codec (version 1 was
# written group by group by hand).
SCHEMA_VERSIONS = {"roadmap": 2, "plan": 2, "deform": 2, "refine": 2, "optimize": 2,
                   "multistart": 2, "dp": 2, "certify": 2}
STAGE_FILES = {"roadmap": "roadmap.h5", "plan": "network.h5", "deform": "segments.h5",
               "refine": "refined.h5", "optimize": "optimal.h5",
               "multistart": "multistart-{starts}.h5", "dp": "dp-{steps}x{phi}.h5",
               "certify": "certificate.h5"}


METADATA = frozenset({"schema", "schema_version", "stage", "bb_version", "input_hash",
                      "task_hash", "params_hash", "upstream_hash", "code_hash", "params",
                      "created", "elapsed_s", "summary", "complete"})  # root attributes


def stage_path(run_dir: Path, stage: str, **name: Any) -> Path:
    """Where a stage's artifact lives in a run directory (``name`` fills in the file name of
    multistart and dp, e.g. ``starts=100``)."""
    return Path(run_dir) / STAGE_FILES[stage].format(**name)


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


STAGE_ENTRY = {"roadmap": ("roadmap.characterize",), "plan": ("plan.initial_paths",),
               "deform": ("deform.segments",), "refine": ("refine.network",),
               "optimize": ("search.optimize",), "multistart": ("baselines.multistart",),
               "dp": ("baselines.grid_dp",), "certify": ("certify.repair", "certify.bound")}
# Stage glue: the runner, the per-stage conversions and this store.  Their own code is part
# of every stage's key; their imports are not followed (the glue imports every stage).
GLUE = {"roadmap": "store.stages", "plan": "store.stages", "deform": "store.stages",
        "refine": "store.stages", "optimize": "store.stages", "multistart": "store.analysis",
        "dp": "store.analysis", "certify": "store.analysis"}
STORE = ("store.runner", "store.records", "store.codec", "store.artifacts")
PACKAGE = Path(__file__).parents[1]  # the pipeline package


def module_file(name: str, package_dir: Path = PACKAGE) -> Path | None:
    """The file of module ``name`` (dotted, relative to the package): ``a/b.py`` or the
    package ``a/b/__init__.py``; None when there is no such module."""
    base = package_dir.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def _imports(tree: ast.AST, package: str, here: str, package_dir: Path) -> set[str]:
    """Modules of ``package`` (dotted, relative to it) that the syntax tree of module
    ``here`` imports, anywhere (imports inside functions too).  ``from pipeline.a import b``
    names module ``a.b`` when there is one, else the package ``a`` itself."""
    out = set()

    def add(mod: str, names: list[str]) -> None:
        subs = [f"{mod}.{n}" if mod else n for n in names]
        found = [m for m in subs if module_file(m, package_dir)]
        out.update(found)
        if mod and len(found) < len(subs):
            out.add(mod)

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if node.level:  # relative: from the package that holds ``here``
                f = module_file(here, package_dir)
                pkg = here.split(".") if f and f.name == "__init__.py" else here.split(".")[:-1]
                parts = pkg[:len(pkg) - (node.level - 1)]
                mod = ".".join(parts + ([node.module] if node.module else []))
                add(mod, names)
            elif (node.module or "").split(".")[0] == package:
                add(".".join(node.module.split(".")[1:]), names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == package and len(parts) > 1:
                    out.add(".".join(parts[1:]))
    return out


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return tree


def module_code(path: Path) -> str:
    """A module's code without comments, docstrings or layout: ``ast.dump`` of its syntax
    tree, docstrings removed (so editing prose never invalidates a cached result)."""
    return ast.dump(_strip_docstrings(ast.parse(path.read_text(), str(path))))


def closure(roots: tuple[str, ...], package_dir: Path = PACKAGE,
            follow: bool = True) -> list[str]:
    """``roots`` and, with ``follow``, every module of the package they import, transitively
    (found in the syntax trees, not by pattern matching)."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        m = todo.pop()
        f = module_file(m, package_dir)
        if m in seen or f is None:
            continue
        seen.add(m)
        if follow:
            todo.extend(_imports(ast.parse(f.read_text()), package_dir.name, m, package_dir))
    return sorted(seen)


def stage_modules(stage: str, package_dir: Path = PACKAGE) -> list[str]:
    """The modules a stage's result depends on: the import closure of its algorithm, its
    glue and the store."""
    return sorted(set(closure(STAGE_ENTRY[stage], package_dir))
                  | set(closure((GLUE[stage], *STORE), package_dir, follow=False)))


@functools.cache
def code_hash(stage: str, package_dir: Path = PACKAGE) -> str:
    """sha256 of the code (not the prose) of the modules a stage's result depends on.

    A result computed by other code is not reused: a reference implementation under
    development must never serve a cached answer its current code would not give.  Only the
    stage's own modules count, so editing Step 3 leaves Step 1's cache valid, and a
    docstring or comment edit leaves every cache valid.
    """
    h = hashlib.sha256()
    for m in stage_modules(stage, package_dir):
        h.update(m.encode())
        h.update(module_code(module_file(m, package_dir)).encode())
    return h.hexdigest()


def provenance(stage: str, task_hash: str, params: Mapping[str, Any],
               upstream_hash: str = "") -> Provenance:
    return Provenance(stage, task_hash, sha256_of(dict(params)), upstream_hash,
                      code_hash(stage))


def write_artifact(path: Path, prov: Provenance, *, params: Mapping[str, Any],
                   summary: Mapping[str, Any], record: Any, elapsed_s: float) -> None:
    """Write a stage's record (see :mod:`pipeline.store.codec`) with its provenance to a temporary
    file beside ``path``, then rename it into place."""
    path = Path(path)
    scalars = codec.scalar_fields(type(record))
    if scalars:
        # they would become root attributes, mixed with (and able to overwrite) metadata
        raise TypeError(f"a file's root record has no scalar fields: {type(record).__name__} "
                        f"has {', '.join(scalars)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    # A fresh name beside the target, created by h5py itself (not mkstemp, whose 0600 mode
    # would survive the rename): the artifact gets the usual umask permissions.
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    try:
        with h5image.new_file(tmp) as f:  # built in memory: a full disk is one OSError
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
            codec.write(f, record)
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


def read_artifact(path: Path, cls: type, stage: str | None = None
                  ) -> tuple[ArtifactInfo, Any]:
    """Metadata and the record of an artifact, checked against the record's layout."""
    info = open_info(path, stage)
    if info.schema_version != SCHEMA_VERSIONS[info.stage]:
        raise ArtifactError(f"{path}: {_old_schema(info)}; rerun `bb {info.stage}`")
    try:
        with h5py.File(path, "r") as f:
            return info, codec.read(f, cls, METADATA)
    except codec.CodecError as exc:
        raise ArtifactError(f"{path}: malformed {info.stage} artifact: {exc}") from None
    except OSError as exc:  # damaged after its metadata (HDF5 reports a read error)
        raise ArtifactError(f"{path}: unreadable {info.stage} artifact ({exc})") from None


def _old_schema(info: ArtifactInfo) -> str:
    current = SCHEMA_VERSIONS[info.stage]
    return (f"written with artifact schema version {info.schema_version} (by bb "
            f"{info.bb_version}); this bb reads version {current}, so it is recomputed")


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
        return _old_schema(info)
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
