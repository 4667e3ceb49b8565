"""Corrupted artifacts are refused, never trusted (issue #14, part B).

Real artifacts of every stage (the five steps, the certificate, a multi-start, a grid DP and
an optimize checkpoint) are made once for a tiny task.  Then single bytes are flipped, one
at a time, at seeded random offsets and in a sweep of every k-th byte, and each flipped file
is judged the way ``bb status`` and ``bb run`` judge it (:func:`runner.freshness`'s
``artifacts.examine``): every flip must be *detected* (an ArtifactError reason, so the stage
is stale and recomputed) or *harmless* (accepted, and every dataset and attribute decodes
bit-identical to the original: the byte was padding or free space).  The reads run in a
subprocess, so a flip that crashed the interpreter inside HDF5 would be reported, not lost.

``BB_FLIPS`` sets the flips per artifact (default 40: 20 random, 20 in the sweep);
``BB_FLIPS_REPORT=path`` writes the tallies as JSON.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.store import artifacts, runner, stages
from pipeline.store import records as R

ROOT = Path(__file__).resolve().parents[2]
TINY = """\
name: tiny
robot: paper-3r
path:
  waypoints: [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]
params:
  roadmap: {step: 0.01, connection_samples: 51}
  plan: {steps: 40, guides: 2}
  deform: {nodes_per_unit_time: 20, min_nodes: 8}
  optimize: {samples: 51, nodes_per_unit_time: 20, min_nodes: 8}
  certify: {max_levels: 1, repair_rounds: 0, steps: 4, width: 0.5}
"""
SERIAL = {"jobs": 1, "executor": "serial"}
# file, stage, record class
ARTIFACTS = [("roadmap.h5", "roadmap", "RoadmapFile"), ("network.h5", "plan", "NetworkFile"),
             ("segments.h5", "deform", "SegmentsFile"), ("refined.h5", "refine", "RefinedFile"),
             ("optimal.h5", "optimize", "OptimalFile"),
             ("certificate.h5", "certify", "CertificateFile"),
             ("multistart-1.h5", "multistart", "MultistartFile"), ("dp-10x36.h5", "dp", "DPFile"),
             ("optimal.checkpoint.h5", "optimize", "CheckpointFile")]
FLIPS = int(os.environ.get("BB_FLIPS", "40"))
STALL_S = 60.0  # a read silent this long is a hang


def make_run(where: Path) -> SimpleNamespace:
    """Every stage's artifact for the tiny task in ``where``/run (serial, about 10 s)."""
    where.mkdir(parents=True, exist_ok=True)
    (where / "tiny.yaml").write_text(TINY)
    task, rd = stages.resolve_target(where / "tiny.yaml", where / "run")
    report = runner.run_all(task, rd, **SERIAL)
    runner.run_stage("multistart", task, rd, starts=1, **SERIAL)
    runner.run_stage("dp", task, rd, steps=10, phi=36)
    # the checkpoint is deleted once optimal.h5 is written: make one from its table
    info, rec = R.load(rd, "optimize")
    prov = runner.provenance(runner.REGISTRY["optimize"], runner.Context(task, rd))
    artifacts.write_artifact(stages.checkpoint_path(rd), prov, params=info.params,
                             summary={"checkpoint": True, "deformations": len(rec.deformed)},
                             record=R.CheckpointFile(rec.deformed), elapsed_s=0.0)
    return SimpleNamespace(task=task, rd=rd, report=report)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> SimpleNamespace:
    return make_run(tmp_path_factory.mktemp("corrupt"))


# -- what a file decodes to, independently of the digest's code --------------------------------


def _decoded(v: Any) -> Any:
    if isinstance(v, str | bytes):
        return (type(v).__name__, v)
    a = np.asarray(v)
    if a.dtype.kind == "O":
        return ("objects", a.shape, tuple(_decoded(x) for x in a.ravel()))
    return (a.dtype.str, str(a.dtype.descr), a.shape, a.tobytes())


def decoded(path: Path) -> dict[str, Any]:
    """Every object of an HDF5 file: its kind, values and attributes (a flip is harmless when
    this is unchanged)."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        items = [("/", f)]
        f.visititems(lambda name, obj: items.append((name, obj)))
        for name, obj in items:
            attrs = {k: _decoded(obj.attrs[k]) for k in obj.attrs}
            data = _decoded(obj[()]) if isinstance(obj, h5py.Dataset) else None
            out[name] = (type(obj).__name__, data, attrs)
    return out


# -- the flip worker (a subprocess: HDF5 runs in C, a crash must not take pytest along) --------


def _judge(path: Path, stage: str, cls: type, prov: artifacts.Provenance,
           original: dict[str, Any]) -> tuple[str, str]:
    """(outcome, detail) of the flipped file at ``path``: detected, harmless, undetected or
    error (a reader raised something other than an ArtifactError)."""
    try:
        info, reason = artifacts.examine(path, prov, cls)
    except Exception as exc:  # noqa: BLE001 - the thing under test
        return "error", f"{type(exc).__name__}: {exc}"
    if reason is not None:
        return "detected", reason
    try:
        same = decoded(path) == original
    except Exception as exc:  # noqa: BLE001
        return "undetected", f"accepted, but does not decode: {type(exc).__name__}: {exc}"
    return ("harmless", "") if same else ("undetected", "accepted with other content")


def serve() -> None:
    """Read jobs (JSON lines: file, stage, cls, flips) on stdin; for each flip print a
    "start" line, then its outcome, flushed, so the parent knows which flip a crash hit."""
    for line in sys.stdin:
        job = json.loads(line)
        src, stage, cls = Path(job["path"]), job["stage"], getattr(R, job["cls"])
        raw = src.read_bytes()
        info = artifacts.open_info(src, stage)
        prov = artifacts.Provenance(stage, info.task_hash, info.params_hash,
                                    info.upstream_hash, info.code_hash)
        original = decoded(src)
        scratch = Path(job["scratch"]) / src.name
        for i, (offset, mask) in enumerate(job["flips"]):
            print(json.dumps({"start": i}), flush=True)
            b = bytearray(raw)
            b[offset] ^= mask
            scratch.write_bytes(b)
            outcome, detail = _judge(scratch, stage, cls, prov, original)
            print(json.dumps({"i": i, "outcome": outcome, "detail": detail[:300]}), flush=True)
        print(json.dumps({"done": True}), flush=True)


def flips_for(size: int, n: int, seed: int) -> list[tuple[int, int]]:
    """n // 2 seeded random (offset, xor mask) pairs and a sweep of every k-th byte (random
    masks) that covers the file with the other half."""
    rng = np.random.default_rng(seed)
    half = max(n // 2, 1)
    offsets = [*rng.integers(0, size, half), *range(0, size, max(size // half, 1))]
    return [(int(o), int(m)) for o, m in zip(offsets, rng.integers(1, 256, len(offsets)),
                                             strict=True)]


def flip_campaign(path: Path, stage: str, cls: str, flips: list[tuple[int, int]],
                  scratch: Path) -> list[dict[str, Any]]:
    """Each flip's outcome; a flip during which the worker died or stalled is a crash or a
    hang, and the worker is restarted after it."""
    results: list[dict[str, Any]] = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = "from tests.store.test_corruption import serve; serve()"
    while len(results) < len(flips):
        todo = flips[len(results):]
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        proc.stdin.write(json.dumps({"path": str(path), "stage": stage, "cls": cls,
                                     "flips": todo, "scratch": str(scratch)}) + "\n")
        proc.stdin.close()
        started = None
        while True:
            ready, _, _ = select.select([proc.stdout], [], [], STALL_S)
            line = proc.stdout.readline() if ready else None
            if not line:  # died, or silent too long
                hung = line is None
                if hung:
                    proc.kill()
                code_ = proc.wait()
                if started is None:
                    raise RuntimeError(f"flip worker failed before any flip (exit {code_})")
                offset, mask = todo[started]
                results.append({"offset": offset, "mask": mask,
                                "outcome": "hang" if hung else "crash",
                                "detail": f"worker exit code {code_}"})
                break
            msg = json.loads(line)
            if "done" in msg:
                proc.wait()
                break
            if "start" in msg:
                started = msg["start"]
                continue
            offset, mask = todo[msg["i"]]
            results.append({"offset": offset, "mask": mask, "outcome": msg["outcome"],
                            "detail": msg["detail"]})
            started = None
    return results


def _kind(detail: str) -> str:
    for words in ("corrupted", "not a readable HDF5", "incomplete", "not a bb artifact",
                  "schema version", "malformed", "artifact, expected"):
        if words in detail:
            return words
    return detail[:60]


def test_every_byte_flip_is_detected_or_provably_harmless(run, tmp_path):
    """100 % of single-byte flips in every artifact: refused, or decoding to the original."""
    tallies, bad = {}, []
    for n, (name, stage, cls) in enumerate(ARTIFACTS):
        path = run.rd / name
        flips = flips_for(path.stat().st_size, FLIPS, seed=1000 + n)
        results = flip_campaign(path, stage, cls, flips, tmp_path)
        count = Counter(r["outcome"] for r in results)
        tallies[name] = {"bytes": path.stat().st_size, "flips": len(results), **count,
                         "reasons": dict(Counter(_kind(r["detail"]) for r in results
                                                 if r["outcome"] == "detected"))}
        bad += [(name, r) for r in results if r["outcome"] not in ("detected", "harmless")]
    if os.environ.get("BB_FLIPS_REPORT"):
        Path(os.environ["BB_FLIPS_REPORT"]).write_text(json.dumps(tallies, indent=1))
    assert not bad, bad[:10]
    for name, t in tallies.items():  # the campaign reached every file
        assert t["flips"] >= FLIPS and t.get("detected", 0) > 0, (name, t)


# -- the CLI on a corrupted run directory ------------------------------------------------------


def bb(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def one_line_error(res, *words: str) -> str:
    """The command failed with exit code 2 and one line on stderr holding ``words``."""
    assert res.exit_code == 2, res.output
    try:
        err = res.stderr.strip()
    except ValueError:  # stderr mixed into output (older click)
        err = res.output.strip()
    assert err.startswith("error:") and "\n" not in err, err
    assert "Traceback" not in res.output
    for w in words:
        assert w in err, err
    return err


def _chunk_offset(path: Path, dataset: str) -> int:
    """Where a dataset's (first chunk of) data lies in the file."""
    with h5py.File(path, "r") as f:
        ds = f[dataset]
        return ds.id.get_chunk_info(0).byte_offset if ds.chunks else ds.id.get_offset()


def _summary_digit(path: Path) -> int:
    """Where the first digit of the summary's elapsed_s lies (flipping its lowest bit keeps
    it a digit, so the JSON stays valid and only the digest can tell)."""
    raw = path.read_bytes()
    key = b'"elapsed_s": '
    at = raw.find(key)
    assert at > 0 and raw[at + len(key):at + len(key) + 1].isdigit()
    return at + len(key)


def _flip_at(path: Path, offset: int, mask: int = 0x10) -> None:
    b = bytearray(path.read_bytes())
    b[offset] ^= mask
    path.write_bytes(b)


def _without_timing(d: dict[str, Any]) -> dict[str, Any]:
    """A decoded file with what differs between two computations of it left out: when it
    was made, how long it took (also in the summary) and so the digest."""
    out = {}
    for name, (kind, data, attrs) in d.items():
        attrs = {k: v for k, v in attrs.items() if k not in ("created", "elapsed_s", "digest")}
        if "summary" in attrs:
            summary = json.loads(attrs["summary"][1])
            summary.pop("elapsed_s", None)
            attrs["summary"] = summary
        out[name] = (kind, data, attrs)
    return out


@pytest.fixture()
def copy(run, tmp_path) -> Path:
    rd = tmp_path / "run"
    shutil.copytree(run.rd, rd)
    return rd


def test_status_says_corrupted_and_run_recomputes_to_the_identical_result(run, copy):
    """The issue's case: a flipped crossing_t byte.  bb status calls roadmap.h5 corrupted and
    names the command; bb run recomputes exactly what bb status called not fresh, to the
    same content; afterwards everything is fresh."""
    original = decoded(copy / "roadmap.h5")
    _flip_at(copy / "roadmap.h5", _chunk_offset(copy / "roadmap.h5", "structure/crossing_t"))
    res = bb("status", copy, "--json")
    assert res.exit_code == 1, res.output
    rows = {r["stage"]: r for r in json.loads(res.stdout)["stages"]}
    assert rows["roadmap"]["state"] == "stale"
    assert rows["roadmap"]["reason"].startswith(
        f"corrupted: recompute with `bb roadmap {copy} --force`"), rows["roadmap"]
    fresh = {s for s, r in rows.items() if r["state"] == "fresh"}
    assert fresh == {"plan", "deform", "refine", "optimize", "certify"}
    # a downstream command refuses to read it, naming it
    one_line_error(bb("plan", copy), "roadmap.h5", "corrupted", "bb roadmap")
    res = bb("run", copy, "--json", "--jobs", "1", "--executor", "serial")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert set(out["cached"]) == fresh - {"certify"}  # bb run reuses what status calls fresh
    assert out["certificate"]["cached"] is True
    assert _without_timing(decoded(copy / "roadmap.h5")) == _without_timing(original)
    assert out["best_cost"] == run.report.summary["best_cost"]
    rows = json.loads(bb("status", copy, "--json").stdout)["stages"]
    assert all(r["state"] == "fresh" for r in rows), rows


def test_a_flipped_summary_is_refused_not_printed(run, copy):
    """A digit of optimal.h5's summary flipped (the digest's case: no checksum of HDF5
    covers an attribute's value in place): every reader refuses it in one line."""
    path = copy / "optimal.h5"
    raw = path.read_bytes()
    at = raw.find(b'"homotopy_classes": 2')
    assert at > 0 and raw.count(b'"homotopy_classes": 2') == 1
    _flip_at(path, at + len('"homotopy_classes": '), 0x01)  # 2 -> 3
    fix = f"recompute with `bb optimize {copy} --force`"
    for args in (("export", copy), ("compare", copy), ("certify", copy),
                 ("inspect", path), ("plot", copy, "--figure", "cost-rate")):
        one_line_error(bb(*args), "optimal.h5", "corrupted", fix)
    rows = {r["stage"]: r for r in json.loads(bb("status", copy, "--json").stdout)["stages"]}
    assert rows["optimize"]["reason"].startswith(f"corrupted: {fix}")


def test_a_flipped_ranking_cost_is_not_exported(run, copy):
    """The issue's case: a flipped ranking/cost byte exported a wrong cost with exit 0."""
    path = copy / "optimal.h5"
    _flip_at(path, _chunk_offset(path, "ranking/cost") + 3)
    one_line_error(bb("export", copy, "--rank", "1"), "optimal.h5", "corrupted")
    assert not (copy / "path-rank1.csv").exists()


@pytest.mark.parametrize("name", ["multistart-1.h5", "dp-10x36.h5", "certificate.h5"])
def test_compare_refuses_a_corrupted_baseline_with_its_command(run, copy, name):
    path = copy / name
    _flip_at(path, _summary_digit(path), 0x01)
    cmd = artifacts.recompute_command(path)
    assert cmd and cmd.endswith("--force") and str(copy) in cmd
    one_line_error(bb("compare", copy), name, "corrupted", cmd)


def test_one_function_decides_what_is_fresh(run, copy):
    """A roadmap.h5 with a valid digest whose crossings are not the task's (written by other
    code or copied from elsewhere): stale for bb status, recomputed by bb run (before, bb
    status said fresh, bb run reused it and Step 2 said "rerun roadmap")."""
    info, rec = R.load(copy, "roadmap")
    rec.structure.crossing_t = rec.structure.crossing_t + 1e-3
    prov = runner.provenance(runner.REGISTRY["roadmap"], runner.Context(run.task, copy))
    artifacts.write_artifact(copy / "roadmap.h5", prov, params=info.params,
                             summary=info.summary, record=rec, elapsed_s=info.elapsed_s)
    rows = {r["stage"]: r for r in json.loads(bb("status", copy, "--json").stdout)["stages"]}
    assert rows["roadmap"]["state"] == "stale"
    assert "crossings differ" in rows["roadmap"]["reason"]
    assert "bb roadmap" in rows["roadmap"]["reason"]
    res = bb("run", copy, "--json", "--jobs", "1", "--executor", "serial", "--no-certify")
    assert res.exit_code == 0, res.output
    assert "roadmap" not in json.loads(res.stdout)["cached"]
    assert runner.status(run.task, copy)[0][1] == "fresh"
