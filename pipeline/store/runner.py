"""The cached-stage runner: the one place that knows the stages, their order and their
upstreams, and reuses a fresh artifact instead of recomputing it (computations: :mod:`.stages`,
:mod:`.analysis`).  A :class:`Stage` is a ``compute(ctx)`` returning (record, summarise), its
upstream, and how its parameters and file name come from the :class:`Context`.  :func:`run_stage`
runs any of them (the five steps, ``certify``, ``multistart``, ``dp``, ``quick``), :func:`run_all`
the five steps and the certificate (``--quick``: :mod:`.quick_run`), :func:`status` what's fresh."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from pipeline.model.errors import ArtifactError, InputError
from pipeline.model.task import Task
from pipeline.progress import Progress, silent, tagged
from pipeline.store import analysis, artifacts, stages
from pipeline.store import records as R
from pipeline.store.environment import require_writable
from pipeline.store.executors import Executor, make_executor
from pipeline.store.lock import run_lock


@dataclass
class Context:
    """What a stage's computation is given: the task, where its files are, how to run."""

    task: Task
    run_dir: Path
    force: bool = False
    progress: Progress | None = None
    jobs: int | None = None
    executor_kind: str = "processes"
    scheduler: str | None = None
    options: dict[str, Any] = field(default_factory=dict)  # starts, steps, phi, gap, …
    prov: artifacts.Provenance | None = None  # set before compute

    def say(self, msg: str, *, done: int | None = None, total: int | None = None) -> None:
        if self.progress:
            self.progress(msg, done=done, total=total)

    @contextmanager
    def executor(self) -> Iterator[Executor]:
        """The executor for ``--executor``/``--jobs`` (this process 1-thread BLAS, too)."""
        ex = make_executor(self.executor_kind, self.jobs, scheduler=self.scheduler)
        try:
            with threadpool_limits(1):
                yield ex
        finally:
            ex.close()

    def stage_times(self) -> dict[str, float]:
        return stage_times(self.run_dir)


Computed = tuple[Any, Callable[[float], dict[str, Any]]]  # (record, elapsed -> summary)


@dataclass(frozen=True)
class Stage:
    """One cached stage."""

    name: str
    compute: Callable[[Context], Computed]
    upstream: str | None = None
    params: Callable[[Context], dict[str, Any]] | None = None  # default: the task's own
    file_name: Callable[[Context], dict[str, Any]] = lambda ctx: {}
    check: Callable[[Context], None] | None = None  # refuse bad options before anything
    finish: Callable[[Context], None] | None = None  # after a computed artifact is written
    validate: Callable[[Context, Any], None] | None = None  # its loader's test of a record

    def stage_params(self, ctx: Context) -> dict[str, Any]:
        return self.params(ctx) if self.params else ctx.task.stage_params(self.name)

    def path(self, ctx: Context) -> Path:
        return artifacts.stage_path(ctx.run_dir, self.name, **self.file_name(ctx))


STEPS = (
    Stage("roadmap", stages.compute_roadmap, validate=stages.check_roadmap),
    Stage("plan", stages.compute_plan, "roadmap"),
    Stage("deform", stages.compute_deform, "plan"),
    Stage("refine", stages.compute_refine, "deform"),
    Stage("optimize", stages.compute_optimize, "refine", finish=stages.finish_optimize),
)
STAGES = tuple(s.name for s in STEPS)  # the five steps, in order
EXTRAS = (
    Stage("certify", analysis.compute_certify, "optimize", params=analysis.certify_params,
          check=analysis.check_certify),
    Stage("multistart", analysis.compute_multistart, "roadmap", params=analysis.multistart_params,
          file_name=lambda ctx: {"starts": ctx.options["starts"]},
          check=analysis.check_multistart),
    Stage("dp", analysis.compute_dp, params=analysis.dp_params, file_name=analysis.dp_params,
          check=analysis.check_dp),
    Stage("quick", analysis.compute_quick, "roadmap", params=analysis.quick_params,
          check=analysis.check_quick),
)
REGISTRY = {s.name: s for s in (*STEPS, *EXTRAS)}


@dataclass
class StageResult:
    stage: str
    path: Path
    summary: dict[str, Any]
    cached: bool
    elapsed_s: float


def provenance(stage: Stage, ctx: Context) -> artifacts.Provenance:
    """Provenance of ``stage`` from the task, the code and its upstream's provenance (not
    the upstream file: an upstream recomputed from the same inputs has the same input hash,
    so what is fresh does not depend on which files happen to exist)."""
    upstream = provenance(REGISTRY[stage.upstream], ctx).input_hash if stage.upstream else ""
    return artifacts.provenance(stage.name, ctx.task.hash(), stage.stage_params(ctx),
                                upstream, ctx.task.name)


def freshness(stage: Stage, ctx: Context) -> tuple[artifacts.ArtifactInfo | None, str | None]:
    """(metadata, None) when ``stage``'s artifact is fresh, else (None, why not).

    The one decision ``bb status``, ``bb run`` and every stage's upstream check share (the
    file's digest, its record read and checked as its loader and the stage's ``validate`` do,
    its provenance): a file ``bb status`` calls fresh is one ``bb run`` reuses and the next
    stage can read."""
    check = (lambda rec: stage.validate(ctx, rec)) if stage.validate else None
    return artifacts.examine(stage.path(ctx), provenance(stage, ctx), R.FILES[stage.name], check)


def _require(ctx: Context, name: str) -> None:
    """The upstream artifact must exist and be fresh before a downstream stage runs."""
    stage = REGISTRY[name]
    path = stage.path(ctx)
    reason = freshness(stage, ctx)[1]
    run = "bb run --quick" if name == "quick" else "bb run"
    if reason == "missing":
        raise InputError(str(path), f"missing: run `bb {name}` first (or `{run}`)")
    if reason is not None:  # a reason with its own fix (a corrupted file's command) as it is
        raise InputError(str(path), reason if "`bb " in reason else f"is stale ({reason}): run "
                         f"`bb {name}` first (or `{run}`, which reruns every stale stage)")


def require_fresh(name: str, task: Task, run_dir: Path) -> None:
    """For commands that only read artifacts (export, compare, plot): refuse the stage, or
    one it was made from, when missing or stale for ``task`` (upstream first), instead of
    showing another task's results (a hand-edited task.yaml, another task's files)."""
    chain = [name]
    while REGISTRY[chain[-1]].upstream:
        chain.append(REGISTRY[chain[-1]].upstream)
    for stage in reversed(chain):
        _require(Context(task, Path(run_dir)), stage)


def check_stage(name: str, task: Task, run_dir: Path, force: bool = False,
                **options: Any) -> None:
    """Option checks, and the upstream if the stage will compute: the CLI's, before writing."""
    stage, ctx = REGISTRY[name], Context(task, Path(run_dir), options=options)
    if stage.check:
        stage.check(ctx)
    if stage.upstream and (force or freshness(stage, ctx)[1] is not None):
        _require(ctx, stage.upstream)


def run_stage(name: str, task: Task, run_dir: Path, *, force: bool = False,
              progress: Progress | None = None, jobs: int | None = None,
              executor: str = "processes", scheduler: str | None = None,
              **options: Any) -> StageResult:
    """Reuse the stage's fresh artifact, or compute it and write it atomically.  ``options``:
    the stage's own (``starts`` of multistart; ``steps``, ``phi`` of dp; ``gap``,
    ``time_budget``, ``max_levels``, ``cell_budget`` of certify and quick)."""
    stage = REGISTRY[name]
    ctx = Context(task, Path(run_dir), force, progress, jobs, executor, scheduler, options)
    if stage.check:
        stage.check(ctx)
    with run_lock(ctx.run_dir):  # one writer per run directory; a second one waits
        res = _run_locked(stage, ctx)
    return replace(res, summary=analysis.in_task_time(task, res.summary))  # the task's time


def _run_locked(stage: Stage, ctx: Context) -> StageResult:
    """:func:`run_stage` with the run directory's lock held."""
    name, force = stage.name, ctx.force
    ctx.prov = provenance(stage, ctx)
    path = stage.path(ctx)
    info = None if force else freshness(stage, ctx)[0]
    if info is not None:  # fresh whatever became of its upstream, as bb status says
        return StageResult(name, path, {**info.summary, "cached": True}, True, 0.0)
    if stage.upstream:
        _require(ctx, stage.upstream)
    require_writable(ctx.run_dir)  # before the work, not after it
    start = time.perf_counter()
    record, summarise = stage.compute(ctx)
    elapsed = time.perf_counter() - start
    summary = summarise(elapsed)
    artifacts.write_artifact(path, ctx.prov, params=stage.stage_params(ctx), summary=summary,
                             record=record, elapsed_s=elapsed)
    if stage.finish:
        stage.finish(ctx)
    return StageResult(name, path, {**summary, "cached": False}, False, elapsed)


@dataclass
class RunReport:
    """What ``bb run`` did: each step's result, the certificate's, one summary."""

    results: dict[str, StageResult]
    certificate: StageResult | None
    summary: dict[str, Any]
    elapsed_s: float


HEADLINE = ("homotopy_classes", "promising_classes", "deformed_classes", "block_deformations",
            "best_cost", "best_class", "max_task_error")


def run_all(task: Task, run_dir: Path, *, certify: bool = True, force: bool = False,
            jobs: int | None = None, executor: str = "processes",
            scheduler: str | None = None, progress: Progress | None = None) -> RunReport:
    """The five steps in order (fresh ones reused), then the certificate unless
    ``certify`` is false, and one summary: the optimize headline, with the certificate the
    best known path and the verdict, every stage's own summary under ``stages``."""
    with run_lock(Path(run_dir)):  # held across the steps: no other bb writes in between
        return run_all_locked(task, Path(run_dir), certify, force, jobs, executor,
                               scheduler, progress)


def run_all_locked(task: Task, run_dir: Path, certify: bool, force: bool, jobs: int | None,
                   executor: str, scheduler: str | None, progress: Progress | None) -> RunReport:
    say = progress or silent
    start = time.perf_counter()
    results = {}
    for n, name in enumerate(STAGES, start=1):
        tell = tagged(say, f"[{n}/{len(STAGES)} {name}]")
        tell("starting")
        results[name] = r = run_stage(name, task, run_dir, force=force, jobs=jobs,
                                      executor=executor, scheduler=scheduler, progress=tell)
        tell("reused (fresh)" if r.cached else f"done in {r.elapsed_s:.1f} s", finished=True)
    cert = None
    if certify:
        tell = tagged(say, "[certify]")
        cert = run_stage("certify", task, run_dir, force=force, progress=tell)
        tell("reused (fresh)" if cert.cached else f"done in {cert.elapsed_s:.1f} s", finished=True)
    elapsed = time.perf_counter() - start
    opt = results["optimize"].summary
    head: dict[str, Any] = {key: opt.get(key) for key in HEADLINE}
    head.update(stage_times={n: (0.0 if r.cached else round(r.elapsed_s, 3))
                             for n, r in results.items()},
                cached=[n for n, r in results.items() if r.cached],
                elapsed_s=round(elapsed, 3), duration_s=task.duration)
    if cert:
        c = cert.summary
        head.update(best_cost=c["best_cost"], certified=c["certified"],
                    statement=c["statement"])
        if c["best_source"] == "repair":
            head.update(best_class=c["best_class"])
    head["stages"] = {n: r.summary for n, r in results.items()}
    if cert:
        head["certificate"] = cert.summary
    return RunReport(results, cert, head, elapsed)


def status(task: Task, run_dir: Path) -> list[tuple[str, str, str]]:
    """(stage, state, reason) for every step, the certificate (with the task's own certify
    parameters, as ``bb run`` makes it) and a quick run's: fresh, stale or missing.

    Fresh is what ``bb run`` reuses (:func:`freshness`): a stage whose upstream changed is
    stale in its own right (its provenance names the upstream's inputs), while one whose
    upstream is only missing or corrupted is fresh, since recomputing the upstream from the
    same inputs leaves it valid."""
    ctx = Context(task, Path(run_dir))
    out = []
    quick = REGISTRY["quick"]  # listed once a quick run made one
    for stage in (*STEPS, REGISTRY["certify"], *([quick] if quick.path(ctx).exists() else [])):
        path = stage.path(ctx)
        reason = freshness(stage, ctx)[1]
        if reason is None:
            out.append((stage.name, "fresh", ""))
            continue
        if reason == "missing":
            out.append((stage.name, "missing", f"{path.name} does not exist"))
        else:
            out.append((stage.name, "stale", reason))
    return out


def stage_times(run_dir: Path) -> dict[str, float]:
    """Compute time of every step whose artifact exists (from its metadata)."""
    out = {}
    for stage in STAGES:
        try:
            info = artifacts.open_info(artifacts.stage_path(run_dir, stage), stage)
        except ArtifactError:
            continue
        out[stage] = round(info.elapsed_s, 3)
    return out
