"""``bb run --quick``: Step 1 and the quick path (``bb quick``), and the run's summary when
the quick path's certificate met the gap (:mod:`pipeline.store.runner` runs the five steps
otherwise).  Beside the runner, which stays the one place that knows the stages."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError
from pipeline.model.task import Task
from pipeline.progress import Progress, silent, tagged
from pipeline.store.lock import run_lock
from pipeline.store.runner import HEADLINE, RunReport, require_fresh, run_all_locked, run_stage


def run_quick_first(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
                    executor: str = "processes", scheduler: str | None = None,
                    progress: Progress | None = None) -> RunReport:
    """``bb run --quick``: Step 1 and the quick path; when its certificate meets the gap that
    is the run (the summary's ``quick`` is true, the counts of Steps 2-5 are None), else the
    five steps and their certificate as :func:`~pipeline.store.runner.run_all` runs them
    (``quick`` false; ``stage_times`` then the five steps', ``elapsed_s`` all of it)."""
    with run_lock(Path(run_dir)):  # one writer across all of it, as bb run
        start = time.perf_counter()
        report, reason, road = run_quick(task, Path(run_dir), force, jobs, executor,
                                         scheduler, progress, start)
        if report is None:  # not enough: the five steps decide
            report = run_all_locked(task, Path(run_dir), True, force, jobs, executor,
                                    scheduler, progress)
            report.elapsed_s = time.perf_counter() - start  # the quick part included
            s = report.summary
            s.update(quick=False, quick_reason=reason, elapsed_s=round(report.elapsed_s, 3))
            if not road.cached and "roadmap" in s["cached"]:  # made by this command after all
                s["cached"].remove("roadmap")
                s["stage_times"]["roadmap"] = round(road.elapsed_s, 3)
        return report


def run_quick(task: Task, run_dir: Path, force: bool, jobs: int | None, executor: str,
              scheduler: str | None, progress: Progress | None, start: float
              ) -> tuple[RunReport | None, str, Any]:
    """Step 1 and the quick path: (its report when its certificate met the gap, else None
    and why not — the caller runs the five steps; Step 1's result)."""
    say = progress or silent
    tell = tagged(say, "[1/2 roadmap]")
    tell("starting")
    road = run_stage("roadmap", task, run_dir, force=force, jobs=jobs, executor=executor,
                     scheduler=scheduler, progress=tell)
    tell("reused (fresh)" if road.cached else f"done in {road.elapsed_s:.1f} s", finished=True)
    tell = tagged(say, "[2/2 quick]")
    tell("starting")
    try:
        q = run_stage("quick", task, run_dir, force=force, progress=tell)
    except InputError as exc:
        if exc.field != "quick":
            raise
        reason = exc.message.split(";")[0]
        tell(f"{reason}: running the five steps", finished=True)
        return None, reason, road
    c = q.summary
    if not c["certified"]:
        reason = (f"the quick path's certificate missed the gap ({100 * c['gap']:.3g} %, "
                  f"target {100 * c['gap_target']:.3g} %; {q.path.name})")
        tell(f"{reason}: running the five steps", finished=True)
        return None, reason, road
    tell("reused (fresh)" if q.cached else f"certified in {q.elapsed_s:.1f} s", finished=True)
    head: dict[str, Any] = {key: None for key in HEADLINE}
    head.update(homotopy_classes=c["homotopy_classes"], best_cost=c["best_cost"],
                best_class=c["best_class"], max_task_error=c["max_task_error"],
                certified=c["certified"], statement=c["statement"], quick=True,
                stage_times={"roadmap": 0.0 if road.cached else round(road.elapsed_s, 3),
                             "quick": 0.0 if q.cached else round(q.elapsed_s, 3)},
                cached=[r.stage for r in (road, q) if r.cached],
                elapsed_s=round(time.perf_counter() - start, 3), duration_s=task.duration,
                stages={"roadmap": road.summary}, certificate=c)
    return RunReport({"roadmap": road}, q, head, time.perf_counter() - start), "", road


def export_source(task: Task, run_dir: Path) -> str:
    """Which best path ``bb export`` takes: ``optimize`` (Step 5's ranking) when
    ``optimal.h5`` is there and fresh, else ``quick`` when a fresh ``quick.h5`` is (a quick
    run in a directory whose five-step files are missing or older) or when it is the only
    one; ``optimize`` otherwise.  A stale choice's own error then names the fix."""
    from pipeline.store import artifacts

    def fresh(stage: str) -> bool:
        try:
            require_fresh(stage, task, run_dir)
        except InputError:
            return False
        return True

    if artifacts.stage_path(run_dir, "quick").exists() and not fresh("optimize"):
        alone = not artifacts.stage_path(run_dir, "optimize").exists()
        return "quick" if alone or fresh("quick") else "optimize"  # whose error names the fix
    return "optimize"
