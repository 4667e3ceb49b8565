"""The fast subset of the randomised verification campaign (``make verify`` runs the rest):
one generated task of every family (at most two crossings, to keep it quick), run end to
end and judged against the task, its boundary condition, the certified bound and a
multi-start."""

import numpy as np
import pytest

from benchmarks.campaign import FAMILIES, generate, run_one
from pipeline.model.task import parse_task


@pytest.mark.parametrize("family", FAMILIES)
def test_generated_tasks_load_and_reproduce(family):
    a, b = generate(family, 3), generate(family, 3)
    assert a == b  # a pure function of (family, seed)
    task = parse_task(a)
    assert task.boundary.kind == {"open-fixed": "fixed", "closed-periodic": "periodic"}.get(
        family, task.boundary.kind)
    if family.startswith("closed"):
        assert np.allclose(task.path.x(0.0), task.path.x(1.0))


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_generated_task_is_certified_optimal(family, tmp_path):
    out = run_one(family, 0, tmp_path, starts=8, max_crossings=2)
    assert out.verdict in ("optimal", "repaired", "within-gap"), (out.verdict, out.reason,
                                                                  out.problems)
    assert out.task_error <= 1e-6 and out.boundary_error <= 1e-7
    assert out.lower_bound <= out.best_cost <= out.lower_bound / (1 - 0.005) + 1e-12
    assert out.multistart_best >= out.lower_bound  # no path below the certified bound


def test_resume_keeps_judged_tasks_of_the_same_campaign_only(tmp_path):
    from benchmarks.verify import _record, _resumed, _to_run

    rows = [{"family": "open-free", "seed": 0, "verdict": "optimal", "commit": "abc"},
            {"family": "open-free", "seed": 9, "verdict": "optimal", "commit": "abc"},
            {"family": "open-fixed", "seed": 0, "verdict": "error", "commit": "abc",
             "reason": "timed out after 900 s"}]
    for r in rows[:2]:
        r["reason"] = "certified: ..."
    old = tmp_path / "verify.json"
    old.write_text(__import__("json").dumps({"rows": rows, "elapsed_s": 12.5}))
    jobs = [("open-free", 0), ("open-free", 1), ("open-fixed", 0)]
    kept, elapsed = _resumed(old, jobs)
    # seed 9 is not in this campaign; the time-out stays in the table until its rerun ends
    assert kept == [rows[0], rows[2]] and elapsed == 12.5
    assert _to_run(jobs, kept) == [("open-free", 1), ("open-fixed", 0)]  # new tasks first
    again = frozenset({("open-free", 0)})  # --rerun open-free:0: judged, but run again
    assert _to_run(jobs, kept, again) == [("open-free", 1), ("open-free", 0), ("open-fixed", 0)]
    rerun = {"family": "open-fixed", "seed": 0, "verdict": "optimal", "reason": "certified"}
    assert _record(kept, rerun) == [rows[0], rerun]
    with pytest.raises(SystemExit, match="--resume"):
        _resumed(tmp_path / "missing.json", [])
    from benchmarks.verify import _task_name

    assert _task_name("closed-periodic:11") == ("closed-periodic", 11)
    with pytest.raises(Exception, match="FAMILY:SEED"):
        _task_name("open:3")


@pytest.mark.slow
def test_crossings_crowded_at_one_end_are_bracketed_by_time_levels(tmp_path):
    """open-free seed 7 (a time-out of the campaign).  The best path's own chord deficit on
    32 uniform steps is small (0.07 of a 1.5 gap), so the deficit rule only split cells,
    and the bound stalled at 8.74 of the best 10.25 (14.7 %): the cheapest cell path cut
    across between two grid times near t = 0.38.  A stalled space level now bisects where
    that path's projected midpoints add most to its chord cost, and repeats while that
    pays: measured, the gap closes to 0.2 % in 8 levels, 5.5 s (it never closed before)."""
    from dataclasses import replace

    from pipeline.certify.bound import certify
    from pipeline.store import analysis, runner, stages

    raw = generate("open-free", 7)
    (tmp_path / "t.yaml").write_text(__import__("yaml").safe_dump(
        {k: v for k, v in raw.items() if k != "description"}))
    task, rd = stages.resolve_target(tmp_path / "t.yaml", tmp_path / "run")
    for stage in runner.STAGES:
        runner.run_stage(stage, task, rd, jobs=1, executor="serial")
    upper, best_q = analysis.best_path_function(rd)
    params = replace(task.params.certify, max_levels=14, time_budget_s=1e9)
    cert = certify(task.robot, task.path, upper, params, best_q=best_q)
    assert sum(r.kind == "time" for r in cert.levels) >= 3
    assert cert.stop_reason == "gap" and 0 < cert.gap <= params.gap
