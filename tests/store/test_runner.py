"""The cached-stage runner (pipeline/runner.py): one place for the order of the stages, fresh
artifacts reused, stale ones named with their reason, cache keys that follow code but not
prose."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path
from types import SimpleNamespace

import h5py
import pytest

from pipeline.store import artifacts, runner, stages

ROOT = Path(__file__).resolve().parents[2]


def test_the_stage_order_is_declared_once():
    assert runner.STAGES == ("roadmap", "plan", "deform", "refine", "optimize")
    ups = [s.upstream for s in runner.STEPS]
    assert ups == [None, *runner.STAGES[:-1]]  # each step needs the one before
    assert runner.REGISTRY["certify"].upstream == "optimize"
    assert runner.REGISTRY["multistart"].upstream == "roadmap"
    assert runner.REGISTRY["dp"].upstream is None
    assert set(runner.REGISTRY) == set(artifacts.STAGE_FILES)
    # nobody else lists the steps: the CLI calls the runner, stages.py has no order
    for f in (ROOT / "bbcli" / "app.py", ROOT / "pipeline" / "store" / "stages.py",
              ROOT / "pipeline" / "store" / "analysis.py"):
        text = f.read_text()
        assert "/5" not in text and "IMPLEMENTED" not in text, f
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Tuple | ast.List):
                names = [e.value for e in node.elts if isinstance(e, ast.Constant)]
                assert names[:3] != ["roadmap", "plan", "deform"], f


def test_run_all_runs_the_steps_in_order_then_certifies(monkeypatch, tmp_path):
    calls, said = [], []

    def fake(name, task, run_dir, **kw):
        calls.append(name)
        kw["progress"]("working")
        summary = {"best_cost": 1.0, "certified": True, "statement": "certified: …",
                   "best_source": "optimize", "homotopy_classes": 2}
        return runner.StageResult(name, Path(run_dir) / name, summary, name == "plan", 0.5)

    monkeypatch.setattr(runner, "run_stage", fake)
    kept = []

    def listen(msg, *, done=None, total=None, finished=False):
        (kept if finished else said).append(msg)

    task = SimpleNamespace(duration=2.0)  # run_all reads only the duration itself
    report = runner.run_all(task, tmp_path, progress=listen)
    assert calls == [*runner.STAGES, "certify"]
    assert said[:2] == ["[1/5 roadmap] starting", "[1/5 roadmap] working"]
    assert "[5/5 optimize] working" in said and said[-1] == "[certify] working"
    # the lines a terminal keeps: each stage once it is done, with its time or "reused"
    assert kept[:2] == ["[1/5 roadmap] done in 0.5 s", "[2/5 plan] reused (fresh)"]
    assert kept[-1] == "[certify] done in 0.5 s" and len(kept) == 6
    s = report.summary
    assert list(s["stages"]) == list(runner.STAGES)
    assert s["cached"] == ["plan"] and s["stage_times"]["plan"] == 0.0
    assert s["certified"] is True and s["certificate"]["best_cost"] == 1.0
    assert s["duration_s"] == 2.0
    calls.clear()
    assert "certificate" not in runner.run_all(task, tmp_path, certify=False).summary
    assert calls == list(runner.STAGES)


def test_no_module_imports_another_modules_private_names():
    """Across pipeline/, bbcli/ and benchmarks/ (tests may look inside what they test)."""
    offenders = []
    for f in [*(ROOT / "pipeline").rglob("*.py"), *(ROOT / "bbcli").glob("*.py"),
              *(ROOT / "benchmarks").glob("*.py")]:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pipeline"):
                offenders += [f"{f.name}: {node.module}.{a.name}" for a in node.names
                              if a.name.startswith("_") and a.name != "__version__"]
    assert offenders == []


def test_every_subpackage_names_its_public_api():
    import importlib

    for init in sorted((ROOT / "pipeline").glob("*/__init__.py")):
        pkg = importlib.import_module(f"pipeline.{init.parent.name}")
        assert pkg.__all__, init
        for name in pkg.__all__:  # every exported name resolves
            assert getattr(pkg, name) is not None, (init, name)


def test_runner_module_is_small():
    assert len((ROOT / "pipeline" / "store" / "runner.py").read_text().splitlines()) <= 300


# -- freshness ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def task3_roadmap(tmp_path_factory):
    task, rd = stages.resolve_target(ROOT / "tasks" / "task3.yaml",
                                     tmp_path_factory.mktemp("run") / "task3")
    res = runner.run_stage("roadmap", task, rd)
    assert not res.cached
    return task, rd


def test_fresh_artifact_is_reused(task3_roadmap):
    task, rd = task3_roadmap
    again = runner.run_stage("roadmap", task, rd)
    assert again.cached and again.elapsed_s == 0.0
    assert [row[:2] for row in runner.status(task, rd)][:2] == [("roadmap", "fresh"),
                                                                ("plan", "missing")]


def test_downstream_stage_refuses_a_missing_upstream(task3_roadmap):
    from pipeline.model.errors import InputError

    task, rd = task3_roadmap
    with pytest.raises(InputError, match="network.h5.*missing: run `bb plan` first"):
        runner.run_stage("deform", task, rd)


def test_status_says_an_old_artifact_is_stale_and_why(task3_roadmap, tmp_path):
    task, rd = task3_roadmap
    old = tmp_path / "old"
    shutil.copytree(rd, old)
    with h5py.File(old / "roadmap.h5", "a") as f:
        f.attrs["schema_version"] = 1  # as written by the hand-written layout
    rows = {s: (st, why) for s, st, why in runner.status(task, old)}
    assert rows["roadmap"][0] == "stale"
    assert "schema version 1" in rows["roadmap"][1]
    assert rows["plan"][0] == "missing"


def _copy_package(tmp_path) -> Path:
    pkg = tmp_path / "pipeline"
    shutil.copytree(ROOT / "pipeline", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return pkg


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


@pytest.mark.slow
def test_code_changes_make_stages_stale_prose_does_not(tmp_path):
    pkg = _copy_package(tmp_path)
    before = {s: artifacts.code_hash(s, pkg) for s in artifacts.STAGE_ENTRY}
    assert before == {s: artifacts.code_hash(s) for s in artifacts.STAGE_ENTRY}

    # a docstring and a comment in the glue: every key unchanged
    _edit(pkg / "store" / "stages.py", '"""Rebuild Step 1\'s result',
          '"""Rebuild (reworded) Step 1\'s result')
    _edit(pkg / "store" / "stages.py", "# -- Step 2 ---", "# -- Step 2 (a comment) ---")
    artifacts.code_hash.cache_clear()
    assert {s: artifacts.code_hash(s, pkg) for s in artifacts.STAGE_ENTRY} == before

    # the status filter of Step 3's input (glue code): the steps change, the baselines not
    _edit(pkg / "store" / "stages.py", 'if p["status"] == "ok"]', 'if p["status"] in ("ok",)]')
    artifacts.code_hash.cache_clear()
    after = {s: artifacts.code_hash(s, pkg) for s in artifacts.STAGE_ENTRY}
    assert all(after[s] != before[s] for s in runner.STAGES)
    assert after["dp"] == before["dp"]

    # Step 3's algorithm: Step 1 stays fresh, the deformation's users do not
    base = after
    _edit(pkg / "deform" / "spline.py", "import numpy as np", "import numpy as np\n\nUNUSED = 1")
    artifacts.code_hash.cache_clear()
    after = {s: artifacts.code_hash(s, pkg) for s in artifacts.STAGE_ENTRY}
    assert after["roadmap"] == base["roadmap"]
    assert after["deform"] != base["deform"]


def test_a_code_change_is_reported_as_the_reason(task3_roadmap, monkeypatch):
    task, rd = task3_roadmap
    ctx = runner.Context(task, rd)
    prov = runner.provenance(runner.REGISTRY["roadmap"], ctx)
    assert artifacts.staleness(rd / "roadmap.h5", prov) is None
    monkeypatch.setattr(artifacts, "code_hash", lambda stage: "0" * 64)
    prov = runner.provenance(runner.REGISTRY["roadmap"], ctx)
    assert "algorithm code changed" in artifacts.staleness(rd / "roadmap.h5", prov)
