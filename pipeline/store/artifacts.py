"""HDF5 artifacts: one file per stage, written atomically, with enough metadata to tell fresh
from stale without recomputing anything.

Root attributes (see ../shared/DESIGN.md): ``schema`` (``bb.<stage>``), ``schema_version``,
``stage``, ``bb_version``, ``input_hash`` with its parts ``task_hash``, ``params_hash`` and
``upstream_hash``, ``params`` (YAML text), ``created``, ``elapsed_s``, ``summary`` (JSON text),
``complete`` and, written last, ``digest``: a hash of every dataset and attribute
(:mod:`pipeline.store.digest`), checked by every read, so a corrupted artifact is refused (and
recomputed by ``bb run``) instead of being trusted.  Every numeric dataset also carries
HDF5's fletcher32 checksum, the metadata HDF5's own checksums (file format of HDF5 1.10 on),
and what HDF5 parses unchecked (the string heaps) the seal of :mod:`pipeline.store.seal`,
checked before anything else.
The data are one typed record (:mod:`pipeline.store.records`) stored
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
import math
import os
import re
import shlex
import time
import typing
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
from pipeline.store import codec, h5image, seal
from pipeline.store.digest import DIGEST_ATTR, content_digest

# Version 3: a content digest and checksums (version 2, without them, cannot be verified, so
# it is recomputed); version 2: every artifact is a typed record written by
# pipeline.store.codec (version 1 was written group by group by hand).
SCHEMA_VERSIONS = {"roadmap": 4, "plan": 3, "deform": 3, "refine": 3, "optimize": 3,
                   "multistart": 3, "dp": 3, "certify": 3, "quick": 3}
DIGEST_SINCE = 3  # the first version with a content digest
STAGE_FILES = {"roadmap": "roadmap.h5", "plan": "network.h5", "deform": "segments.h5",
               "refine": "refined.h5", "optimize": "optimal.h5",
               "multistart": "multistart-{starts}.h5", "dp": "dp-{steps}x{phi}.h5",
               "certify": "certificate.h5", "quick": "quick.h5"}


METADATA = frozenset({"schema", "schema_version", "stage", "bb_version", "input_hash",
                      "task_hash", "task_name", "params_hash", "upstream_hash", "code_hash",
                      "params", "created", "elapsed_s", "summary", "complete", DIGEST_ATTR,
                      *seal.ATTRS})  # root attributes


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
    task_name: str = ""  # for messages only (not part of the key): whose file this is

    @property
    def input_hash(self) -> str:
        return sha256_of({"stage": self.stage, "schema": SCHEMA_VERSIONS[self.stage],
                          "task": self.task_hash, "params": self.params_hash,
                          "upstream": self.upstream_hash, "code": self.code_hash})


# Steps 2–5 inside cutting joint limits run search.limited (and what it imports) instead.
STAGE_ENTRY = {"roadmap": ("roadmap.characterize",),
               "plan": ("plan.initial_paths", "search.limited"),
               "deform": ("deform.segments", "search.limited"),
               "refine": ("refine.network", "search.limited"),
               "optimize": ("search.optimize", "search.limited"),
               "multistart": ("baselines.multistart",),
               "dp": ("baselines.grid_dp",), "certify": ("certify.repair", "certify.bound"),
               "quick": ("search.quick", "certify.repair", "certify.bound")}
# Stage glue: the runner, the per-stage conversions and this store.  Their own code is part
# of every stage's key; their imports are not followed (the glue imports every stage).
GLUE = {"roadmap": "store.stages", "plan": "store.stages", "deform": "store.stages",
        "refine": "store.stages", "optimize": "store.stages", "multistart": "store.analysis",
        "dp": "store.analysis", "certify": "store.analysis", "quick": "store.analysis"}
STORE = ("store.runner", "store.records", "store.codec", "store.artifacts", "store.digest",
         "store.seal", "store.limited_stages")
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
    return _module_code(str(path), *_stamp(path))


def _stamp(path: Path) -> tuple[int, int]:
    """(mtime in ns, size) of a file: the key of the per-process parse caches below, so an
    edited module is parsed again."""
    st = path.stat()
    return st.st_mtime_ns, st.st_size


@functools.lru_cache(maxsize=1024)
def _module_code(path: str, mtime_ns: int, size: int) -> str:
    """:func:`module_code`, parsed once per process and version of the file (``bb run`` hashes
    six stages whose closures share most modules: parsing them again and again was 3 s)."""
    return ast.dump(_strip_docstrings(ast.parse(Path(path).read_text(), path)))


@functools.lru_cache(maxsize=1024)
def _module_imports(path: str, mtime_ns: int, size: int, package: str, here: str,
                    package_dir: Path) -> frozenset[str]:
    """:func:`_imports` of a module file, once per process and version of the file."""
    return frozenset(_imports(ast.parse(Path(path).read_text()), package, here, package_dir))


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
            todo.extend(_module_imports(str(f), *_stamp(f), package_dir.name, m, package_dir))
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
               upstream_hash: str = "", task_name: str = "") -> Provenance:
    return Provenance(stage, task_hash, sha256_of(dict(params)), upstream_hash,
                      code_hash(stage), task_name)


# The HDF5 file format of 1.10 on: its object headers, heaps and B-trees carry checksums, so a
# damaged metadata block is a read error instead of a silently different file.
LIBVER = ("v110", "latest")


def write_artifact(path: Path, prov: Provenance, *, params: Mapping[str, Any],
                   summary: Mapping[str, Any], record: Any, elapsed_s: float) -> None:
    """Write a stage's record (see :mod:`pipeline.store.codec`) with its provenance to a
    temporary file beside ``path``, digest what it holds, then rename it into place."""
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
        # built in memory: a full disk is one OSError
        with h5image.new_file(tmp, libver=LIBVER) as f:
            a = f.attrs
            a["schema"] = f"bb.{prov.stage}"
            a["schema_version"] = SCHEMA_VERSIONS[prov.stage]
            a["stage"] = prov.stage
            a["bb_version"] = __version__
            a["input_hash"] = prov.input_hash
            a["task_hash"] = prov.task_hash
            a["task_name"] = prov.task_name
            a["params_hash"] = prov.params_hash
            a["upstream_hash"] = prov.upstream_hash
            a["code_hash"] = prov.code_hash
            a["params"] = yaml.safe_dump(dict(params), sort_keys=True)
            a["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            a["elapsed_s"] = float(elapsed_s)
            a["summary"] = json.dumps(summary, default=_json_default)
            written: dict[str, np.ndarray] = {}
            codec.write(f, record, written)
            a["complete"] = True
            f.flush()
            a[DIGEST_ATTR] = content_digest(f, written)  # it covers everything above
            f.flush()
            seal.seal(f, f.id.get_file_image())  # last: the bytes HDF5 does not check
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
    """Root metadata of an artifact (read only from a file whose digest matched)."""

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
    task_name: str = ""  # "" in files written before bb stored it

    def get(self, key: str, *types: type) -> Any:
        """``summary[key]``, refused unless present and of one of ``types`` (a summary is
        parsed, not trusted: an artifact of another bb may lack a key this one reads)."""
        value = self.summary.get(key, _ABSENT)
        if value is _ABSENT or (types and (not isinstance(value, types) or (
                isinstance(value, bool) and bool not in types))):
            want = " or ".join(t.__name__ for t in types) or "a value"
            _refuse(self.path, self.stage, f"malformed summary: {key!r} is not {want}")
        return value


_ABSENT = object()


def recompute_command(path: Path, stage: str | None = None) -> str | None:
    """The command that recomputes the artifact at ``path`` (its stage from ``stage`` or
    the file name; None for a file that is no stage's)."""
    path = Path(path)
    options: dict[str, str] = {}
    for name, pattern in {**STAGE_FILES, "optimize-checkpoint": "optimal.checkpoint.h5"}.items():
        regex = re.sub(r"\\\{(\w+)\\\}", r"(?P<\1>\\d+)", re.escape(pattern))
        m = re.fullmatch(regex, path.name)
        if m and stage in (None, name.split("-")[0]):
            stage, options = name.split("-")[0], m.groupdict()
            break
    if stage not in SCHEMA_VERSIONS:
        return None
    opts = "".join(f" --{k} {v}" for k, v in options.items())
    return f"bb {stage} {shlex.quote(str(path.parent))}{opts} --force"


def _refuse(path: Path, stage: str | None, what: str, detail: str = "") -> typing.NoReturn:
    """Raise the ArtifactError of ``path``: what is wrong and the command that fixes it."""
    cmd = recompute_command(path, stage)
    fix = f"recompute with `{cmd}`" if cmd else ""
    if what == "corrupted":
        text = "corrupted" + (f": {fix}" if fix else "") + (f" ({detail})" if detail else "")
    else:
        text = what + (f"; {fix}" if fix else "")
    raise ArtifactError(f"{path}: {text}")


def open_info(path: Path, stage: str | None = None) -> ArtifactInfo:
    """An artifact's metadata, from a file whose content digest matches (so the whole file
    is read); foreign, truncated, unfinished, old, corrupted or malformed files are refused
    with the reason and the command that recomputes them."""
    return _read(Path(path), None, stage)[0]


def read_artifact(path: Path, cls: type, stage: str | None = None
                  ) -> tuple[ArtifactInfo, Any]:
    """Metadata and the record of an artifact: its digest checked, then the record checked
    against its layout."""
    return _read(Path(path), cls, stage)


def _read(path: Path, cls: type | None, stage: str | None) -> tuple[ArtifactInfo, Any]:
    """Verify, then parse: nothing of the file is interpreted before its digest matched.

    Whatever a damaged file makes h5py or numpy raise while it is read (OSError from a failed
    checksum or filter, KeyError, ValueError, MemoryError, …) is corruption, reported as an
    ArtifactError: no reader ever sees a traceback from a bad file."""
    if not path.is_file():
        if path.is_dir():  # no stage can write over it: the fix is to remove it
            cmd = recompute_command(path, stage) or "bb run"
            raise ArtifactError(f"{path}: is a directory, not an artifact: remove it "
                                f"(rm -r {path}), then `{cmd}`")
        raise ArtifactError(f"{path}: " + ("not a regular file (a device or pipe)"
                                           if path.exists() else "no such file"))
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        if exc.errno is not None:  # the machine's fault (EACCES, EIO, …), not the file's
            raise
        _refuse(path, stage, "not a readable HDF5 file (truncated, corrupted or foreign)")
    except Exception:  # noqa: BLE001 - see the docstring
        _refuse(path, stage, "not a readable HDF5 file (truncated, corrupted or foreign)")
    with f:
        try:  # first of all: HDF5 must not parse a damaged string heap (it can hang)
            broken = seal.check(f, path)
        except Exception as exc:  # noqa: BLE001
            broken = f"its seal cannot be read: {_short(exc)}"
        if broken:
            _refuse(path, stage, "corrupted", broken)
        try:
            attrs = dict(f.attrs)
        except Exception as exc:  # noqa: BLE001
            _refuse(path, stage, "corrupted", f"its attributes cannot be read: {_short(exc)}")
        schema = _text(attrs.get("schema"))
        if schema is None or not schema.startswith("bb."):
            _refuse(path, stage, "not a bb artifact (no bb schema attribute)")
        _check_version(path, stage, attrs)
        if not _is_true(attrs.get("complete")):
            _refuse(path, stage, "incomplete artifact (its stage was interrupted)")
        stored = _text(attrs.get(DIGEST_ATTR))
        if stored is None:
            _refuse(path, stage, "corrupted", "it has no content digest")
        if not seal.is_sealed(f):
            _refuse(path, stage, "corrupted", "it has no seal")
        decoded: dict[str, np.ndarray] = {}
        try:
            actual = content_digest(f, decoded)
        except Exception as exc:  # noqa: BLE001
            _refuse(path, stage, "corrupted", f"its content cannot be read: {_short(exc)}")
        if actual != stored:
            _refuse(path, stage, "corrupted", "its content digest does not match"
                    + _malformed(f, cls, stage or _text(attrs.get("stage"))))
        info = _metadata(path, stage, attrs)
        if stage is not None and info.stage != stage:
            _refuse(path, stage, f"is a {info.stage} artifact, expected {stage}")
        if cls is None:
            return info, None
        try:
            return info, codec.read(f, cls, METADATA, decoded)  # the values verified
        except Exception as exc:  # noqa: BLE001 - a digest-valid file of another layout
            _refuse(path, stage, f"malformed {info.stage} artifact: {_short(exc)}")


def _malformed(f: h5py.File, cls: type | None, stage: str | None) -> str:
    """What the codec finds wrong with a mismatching file, if anything (for the message)."""
    if cls is None:
        return ""
    try:
        codec.read(f, cls, METADATA)
    except codec.CodecError as exc:
        return f"; malformed {stage} artifact: {exc}"
    except Exception:  # noqa: BLE001 - it is corrupted anyway
        return ""
    return ""


def _check_version(path: Path, stage: str | None, attrs: dict[str, Any]) -> None:
    """Refuse an artifact of another schema version: it has no digest to check, or one of
    another layout, and is recomputed."""
    found, version = _text(attrs.get("stage")), attrs.get("schema_version")
    if found in SCHEMA_VERSIONS and _is_int(version) and int(version) != SCHEMA_VERSIONS[found]:
        raise ArtifactError(f"{path}: {_old_schema(found, int(version), attrs)}; "
                            f"rerun `bb {found}`")


def _old_schema(stage: str, version: int, attrs: Mapping[str, Any]) -> str:
    current = SCHEMA_VERSIONS[stage]
    by = _text(attrs.get("bb_version")) or "an unknown version"
    why = ", before artifacts carried a content digest" if version < DIGEST_SINCE else ""
    return (f"written with artifact schema version {version} (by bb {by}){why}; this bb "
            f"reads version {current}, so it is recomputed")


def _metadata(path: Path, stage: str | None, a: dict[str, Any]) -> ArtifactInfo:
    """The root attributes, each parsed and checked for its type."""

    def bad(what: str) -> typing.NoReturn:
        _refuse(path, stage, f"malformed metadata: {what}")

    def text(key: str) -> str:
        v = _text(a.get(key))
        if v is None:
            bad(f"attribute {key!r} is missing or not text")
        return v

    found = text("stage")
    if found not in SCHEMA_VERSIONS:
        bad(f"stage {found[:40]!r} is none of bb's")
    if not _is_int(a.get("schema_version")):
        bad("attribute 'schema_version' is missing or not an integer")
    elapsed = a.get("elapsed_s")
    if not _is_number(elapsed) or not math.isfinite(elapsed) or elapsed < 0:
        bad("attribute 'elapsed_s' is missing or not a non-negative number")
    try:
        params = yaml.safe_load(text("params"))
    except yaml.YAMLError as exc:
        bad(f"params are not YAML ({_short(exc)})")
    try:
        summary = json.loads(text("summary"))
    except ValueError as exc:
        bad(f"the summary is not JSON ({_short(exc)})")
    params = {} if params is None else params
    if not isinstance(params, dict) or not isinstance(summary, dict):
        bad("params and summary must be mappings")
    return ArtifactInfo(
        path=path, stage=found, schema_version=int(a["schema_version"]),
        input_hash=text("input_hash"), task_hash=text("task_hash"),
        params_hash=text("params_hash"), upstream_hash=text("upstream_hash"),
        code_hash=text("code_hash"), params=params, summary=summary, created=text("created"),
        elapsed_s=float(elapsed), bb_version=text("bb_version"),
        task_name=_text(a.get("task_name")) or "")


def _text(v: Any) -> str | None:
    if isinstance(v, bytes):
        try:
            return v.decode()
        except UnicodeDecodeError:
            return None
    return str(v) if isinstance(v, str) else None


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_number(v: Any) -> bool:
    return _is_int(v) or isinstance(v, float | np.floating)


def _is_true(v: Any) -> bool:
    return isinstance(v, bool | np.bool_) and bool(v)


def _short(exc: BaseException, width: int = 120) -> str:
    """An exception as at most ``width`` characters of one line (it may quote file content)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= width else text[:width - 1] + "…"


def staleness(path: Path, prov: Provenance, cls: type | None = None,
              check: typing.Callable[[Any], None] | None = None) -> str | None:
    """None when the artifact at ``path`` is fresh for ``prov``, else the reason it is not."""
    return examine(path, prov, cls, check)[1]


def examine(path: Path, prov: Provenance, cls: type | None = None,
            check: typing.Callable[[Any], None] | None = None
            ) -> tuple[ArtifactInfo | None, str | None]:
    """(metadata, None) when the artifact at ``path`` is fresh for ``prov``, else (None, why
    not): missing; unreadable, old, incomplete, corrupted or malformed (with ``cls``, its
    record is read and checked against the layout too); made from other inputs; or refused
    by ``check(record)``, a stage's own test of its record (raising ArtifactError)."""
    path = Path(path)
    if not path.exists():
        return None, "missing"
    try:
        info, record = _read(path, cls, prov.stage)
    except ArtifactError as exc:
        return None, str(exc).removeprefix(f"{path}: ")
    reasons = []
    if info.task_hash != prov.task_hash:
        other = info.task_name and prov.task_name and info.task_name != prov.task_name
        reasons.append(f"it was computed for another task, {info.task_name!r}, not "
                       f"{prov.task_name!r}" if other else "the task changed")
    if info.params_hash != prov.params_hash:
        reasons.append(f"params.{prov.stage} changed")
    if info.upstream_hash != prov.upstream_hash:
        reasons.append("its upstream artifact changed")
    if info.code_hash != prov.code_hash:
        reasons.append("bb's algorithm code changed since it was computed")
    if not reasons and info.input_hash != prov.input_hash:
        reasons.append("its inputs changed")
    if not reasons and check is not None and record is not None:
        try:
            check(record)
        except ArtifactError as exc:
            reasons.append(str(exc).removeprefix(f"{path}: "))
    return (None, "; ".join(reasons)) if reasons else (info, None)
