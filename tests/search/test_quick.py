"""The quick path (``bb quick``): the grid DP seed deformed in its class and polished.  On
every shipped task it is Step 5's best path (class, and cost to 1e-6), and when its
certificate meets the gap ``bb run --quick`` stops there; otherwise the five steps run."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from pipeline.deform.segments import deform_params
from pipeline.model.errors import InputError
from pipeline.search.quick import quick_path
from pipeline.store import quick_run, runner
from pipeline.store.stages import class_labels
from tests.conftest import optimized, solution_space

GOLDEN = Path(__file__).resolve().parents[2] / "benchmarks" / "golden.json"


def _quick(name: str):
    task, space = solution_space(name)
    return quick_path(task, space, task.params.optimize, deform_params(task.params.deform))


@pytest.mark.parametrize("name", ["task1", "task2", "task3"])
def test_the_quick_path_is_step_5s_best_path(name):
    """Independent routes to one answer: the grid DP seed polished in its class, and the
    whole search over the promising classes (Steps 2-5)."""
    q = _quick(name)
    best = optimized(name).best
    task, _ = solution_space(name)
    assert q.best is not None and q.polished and q.best.in_class
    assert tuple(q.best.key[1:]) == tuple(best.key[1:])
    assert q.best.cost == pytest.approx(best.cost, rel=1e-6)
    assert q.best.task_error <= deform_params(task.params.deform).task_tol


def test_the_quick_path_of_general_is_the_recorded_optimum():
    """general.yaml's best class and cost as benchmarks/golden.json records Step 5's (the
    search takes minutes there; the record is of the same code's five steps)."""
    rec = json.loads(GOLDEN.read_text())["general"]
    q = _quick("general")
    _, space = solution_space("general")

    assert class_labels(space, tuple(q.best.key[1:])) == rec["best_class"]
    assert q.best.cost == pytest.approx(rec["best_cost"], rel=1e-6)


def _report(certified: bool):
    return SimpleNamespace(stage="quick", path=Path("quick.h5"), cached=False, elapsed_s=1.0,
                           summary={"certified": certified, "gap": 0.02, "gap_target": 0.005})


@pytest.mark.parametrize("outcome", ["no seed", "gap open"])
def test_bb_run_quick_falls_back_to_the_five_steps(monkeypatch, tmp_path, outcome):
    """No quick path (e.g. periodic ends: the closed grid DP is not run), or a certificate
    short of the gap: the five steps decide, and the summary says quick was not enough."""
    calls = []

    def fake_stage(name, task, run_dir, **kw):
        calls.append(name)
        if name == "quick":
            assert kw["force"] is False
            if outcome == "no seed":
                raise InputError("quick", "no quick path: the grid DP seed gave none (periodic "
                                 "ends); run the five steps instead")
            return _report(False)
        return SimpleNamespace(stage=name, path=Path(f"{name}.h5"), cached=False,
                               elapsed_s=1.0, summary={})

    def fake_full(task, run_dir, certify, *args):
        calls.append("five steps")
        assert certify is True  # the five steps, and their certificate
        return runner.RunReport({}, None, {"best_cost": 1.0, "cached": ["roadmap"],
                                           "stage_times": {"roadmap": 0.0}}, 0.0)

    monkeypatch.setattr(quick_run, "run_stage", fake_stage)
    monkeypatch.setattr(quick_run, "run_all_locked", fake_full)
    task = SimpleNamespace(duration=1.0)
    report = quick_run.run_quick_first(task, tmp_path)
    assert calls == ["roadmap", "quick", "five steps"]
    s = report.summary
    assert s["quick"] is False
    assert ("periodic" if outcome == "no seed" else "missed the gap") in s["quick_reason"]
    # Step 1 was made by this command (its quick part), not reused
    assert s["cached"] == [] and s["stage_times"]["roadmap"] == 1.0


def test_bb_run_quick_stops_at_a_certified_quick_path(monkeypatch, tmp_path):
    calls = []
    summary = {"certified": True, "gap": 0.003, "homotopy_classes": 7, "best_cost": 2.5,
               "best_class": ["S,T"], "max_task_error": 1e-12, "statement": "certified: …"}

    def fake_stage(name, task, run_dir, **kw):
        calls.append(name)
        return SimpleNamespace(stage=name, path=Path(f"{name}.h5"), cached=False,
                               elapsed_s=1.0, summary=summary if name == "quick" else {})

    monkeypatch.setattr(quick_run, "run_stage", fake_stage)
    monkeypatch.setattr(quick_run, "run_all_locked", lambda *a: pytest.fail("five steps ran"))
    report = quick_run.run_quick_first(SimpleNamespace(duration=1.0), tmp_path)
    assert calls == ["roadmap", "quick"]
    s = report.summary
    assert s["quick"] is True and s["certified"] is True and s["best_cost"] == 2.5
    assert s["promising_classes"] is None and set(s["stage_times"]) == {"roadmap", "quick"}


@pytest.mark.parametrize(("fresh", "files", "source"), [
    ({"optimize", "quick"}, {"optimal", "quick"}, "optimize"),  # Step 5's ranking first
    ({"quick"}, {"optimal", "quick"}, "quick"),  # a quick run over stale five-step files
    ({"quick"}, {"quick"}, "quick"),  # a quick run alone
    (set(), {"quick"}, "quick"),  # alone and stale: its own error says `bb run --quick`
    (set(), {"optimal", "quick"}, "optimize"),  # neither fresh: Step 5's error names the fix
    (set(), set(), "optimize"),
])
def test_export_takes_the_fresh_quick_path_over_stale_step_5_files(monkeypatch, tmp_path, fresh,
                                                                   files, source):
    def require_fresh(stage, task, run_dir):
        if stage not in fresh:
            raise InputError(f"{stage}.h5", "is stale")

    monkeypatch.setattr(quick_run, "require_fresh", require_fresh)
    for name in files:
        (tmp_path / f"{name}.h5").write_bytes(b"")
    assert quick_run.export_source(SimpleNamespace(), tmp_path) == source
