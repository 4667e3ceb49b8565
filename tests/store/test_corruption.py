"""Corrupted artifacts are refused, never trusted (issue #14, part B).

Real artifacts of every stage (the five steps, the certificate, a multi-start, a grid DP and
an optimize checkpoint) are made once for a tiny task.  Then single bytes are flipped, one
at a time, at seeded random offsets and in a sweep of every k-th byte, and each flipped file
is judged the way ``bb status`` and ``bb run`` judge it (:func:`runner.freshness`'s
``artifacts.examine``): every flip must be *detected* (an ArtifactError reason, so the stage
is stale and recomputed) or *harmless* (accepted, and every dataset and attribute decodes
bit-identical to the original: the byte was padding or free space).  The reads run in a
subprocess, so a flip that crashed the interpreter inside HDF5 would be reported, not lost.

``BB_FLIPS`` sets the flips per artifact (default 24: 12 random, 12 in the sweep; the
flips are in tests/store/flips.py);
``BB_FLIPS_REPORT=path`` writes the tallies as JSON.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import h5py
import pytest
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.store import artifacts, digest, runner, stages
from pipeline.store import records as R

from .flips import campaign, decoded, flips_for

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
FLIPS = int(os.environ.get("BB_FLIPS", "24"))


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


def _kind(detail: str) -> str:
    for words in ("corrupted", "not a readable HDF5", "incomplete", "not a bb artifact",
                  "schema version", "malformed", "artifact, expected"):
        if words in detail:
            return words
    return detail[:60]


def flip_tallies(rd: Path, n: int, scratch: Path) -> tuple[dict[str, Any], list]:
    """About n flips in each artifact of ``rd``: per file its size and outcome counts (with
    the kinds of reasons given), and every flip that was neither detected nor harmless."""
    files = [(rd / name, stage, cls) for name, stage, cls in ARTIFACTS]
    flips = [(k, o, m) for k, (p, _, _) in enumerate(files)
             for o, m in flips_for(p.stat().st_size, n, seed=1000 + k)]
    results, incidents = campaign(files, flips, scratch)
    tallies = {}
    for k, (p, _, _) in enumerate(files):
        mine = [r for r in results if r["file"] == k]
        tallies[p.name] = {"bytes": p.stat().st_size, "flips": len(mine),
                           **Counter(r["outcome"] for r in mine),
                           "reasons": dict(Counter(_kind(r["detail"]) for r in mine
                                                   if r["outcome"] == "detected"))}
    bad = [(files[r["file"]][0].name, r) for r in results
           if r["outcome"] not in ("detected", "harmless")]
    return tallies, bad + [("worker", i) for i in incidents]


def test_every_byte_flip_is_detected_or_provably_harmless(run, tmp_path):
    """100 % of single-byte flips in every artifact: refused, or decoding to the original."""
    tallies, bad = flip_tallies(run.rd, FLIPS, tmp_path)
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
    was made, how long it took (also in the summary) and so the digest and the seal."""
    out = {}
    for name, (kind, data, attrs) in d.items():
        attrs = {k: v for k, v in attrs.items()
                 if k not in {"created", "elapsed_s", *digest.NOT_DIGESTED}}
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
    # plan's own artifact is fresh (and reused), but recomputing it refuses to read roadmap.h5
    assert json.loads(bb("plan", copy, "--json").stdout)["cached"] is True
    one_line_error(bb("plan", copy, "--force"), "roadmap.h5", "corrupted", "bb roadmap")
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
    for args in (("export", copy), ("compare", copy), ("certify", copy, "--force"),
                 ("inspect", path), ("plot", copy, "--figure", "cost-rate")):
        err = one_line_error(bb(*args), "optimal.h5", "corrupted", fix)
        assert err.count("`bb ") == 1, err  # one fix, not a stale advice around another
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
