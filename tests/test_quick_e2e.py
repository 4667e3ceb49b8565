"""`bb quick` against the five steps on generated tasks (slow tier): where the quick path's
certificate meets the gap it is Step 5's best path (class, and cost to 1e-6), and each
certificate's bound lies below the other's best path (both hold for every joint path)."""

from __future__ import annotations

import pytest
import yaml

from benchmarks.campaign import generate
from pipeline.store import runner
from pipeline.store.quick_run import run_quick_first
from tests.conftest import certified_run

pytestmark = pytest.mark.slow

# one task per family with a grid DP seed (closed-periodic has none: the five steps decide)
CASES = [("open-free", 1), ("open-fixed", 4), ("on-circle", 1), ("other-arm", 5)]


@pytest.mark.parametrize(("family", "seed"), CASES)
def test_the_quick_path_is_the_five_steps_best(tmp_path, family, seed):
    raw = {k: v for k, v in generate(family, seed).items() if k != "description"}
    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(raw))
    task, rd, cert, best = certified_run(path, tmp_path / "run")
    quick = runner.run_stage("quick", task, rd, time_budget=1e5).summary
    assert quick["lower_bound"] <= best["cost"] * (1 + 1e-12)
    assert cert["lower_bound"] <= quick["best_cost"] * (1 + 1e-12)
    assert quick["certified"], quick["statement"]
    assert quick["best_class_numbers"] == list(best["class"])
    assert quick["best_cost"] == pytest.approx(best["cost"], rel=1e-6)


def test_bb_run_quick_certifies_the_24_crossing_task(tmp_path):
    """tasks/examples/general-twice.yaml (5.2·10¹³ classes): the five steps gave no answer in
    25 minutes (Step 5's block bounds); the quick path is certified within the gap."""
    from pathlib import Path

    from pipeline.store import stages

    task_file = Path(__file__).resolve().parents[1] / "tasks" / "examples" / "general-twice.yaml"
    task, rd = stages.resolve_target(task_file, tmp_path / "run")
    report = run_quick_first(task, rd, jobs=1, executor="serial")
    s = report.summary
    assert s["quick"] is True and s["certified"] is True, s["statement"]
    c = s["certificate"]
    assert 0 < c["lower_bound"] <= s["best_cost"] and c["gap"] <= c["gap_target"]
    assert len(s["best_class"]) == 25 and s["homotopy_classes"] > 5e13
