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
from pipeline.store.runner import HEADLINE, RunReport, run_all_locked, run_stage


def run_quick_first(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
                    executor: str = "processes", scheduler: str | None = None,
                    progress: Progress | None = None) -> RunReport:
    """``bb run --quick``: Step 1 and the quick path; when its certificate meets the gap that
    is the run (the summary's ``quick`` is true, the counts of Steps 2-5 are None), else the
    five steps and their certificate as :func:`~pipeline.store.runner.run_all` runs them
    (``quick`` false; ``stage_times`` then the five steps', ``elapsed_s`` all of it)."""
    with run_lock(Path(run_dir)):  # one writer across all of it, as bb run
        start = time.perf_counter()
        report = run_quick(task, Path(run_dir), force, jobs, executor, scheduler, progress,
                           start)
        if report is None:  # not enough: the five steps decide
            report = run_all_locked(task, Path(run_dir), True, force, jobs, executor,
                                     scheduler, progress)
            report.elapsed_s = time.perf_counter() - start  # the quick part included
            report.summary.update(quick=False, elapsed_s=round(report.elapsed_s, 3))
        return report


def run_quick(task: Task, run_dir: Path, force: bool, jobs: int | None, executor: str,
              scheduler: str | None, progress: Progress | None, start: float
              ) -> RunReport | None:
    """Step 1 and the quick path; its report when its certificate met the gap, else None
    (the caller runs the five steps)."""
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
        tell(f"{exc.message.split(';')[0]}: running the five steps", finished=True)
        return None
    c = q.summary
    if not c["certified"]:
        tell(f"not certified (gap {100 * c['gap']:.3g} %): running the five steps",
             finished=True)
        return None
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
    return RunReport({"roadmap": road}, q, head, time.perf_counter() - start)
