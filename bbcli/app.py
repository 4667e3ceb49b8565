"""``bb``: parse arguments, call a stage, print or plot.  No algorithm here."""

from __future__ import annotations

import importlib
import inspect
import json
import math
import re
import signal
import sys
from collections.abc import Callable
from contextlib import contextmanager
from fractions import Fraction
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from pipeline import __version__
from pipeline.model.errors import BBError
from pipeline.store import environment

if TYPE_CHECKING:
    from pipeline.model.task import Task


class _OnFirstUse(ModuleType):
    """A module imported when a command first uses it: ``bb --help`` and ``bb --version`` do
    not pay for numpy, scipy and numba (seconds of start-up)."""

    def __init__(self, name: str) -> None:
        super().__init__(name)

    def __getattr__(self, attr: str) -> Any:
        return getattr(importlib.import_module(self.__name__), attr)


analysis, artifacts, runner, stages = (_OnFirstUse(f"pipeline.store.{m}") for m in (
    "analysis", "artifacts", "runner", "stages"))


class OneLineErrors(TyperGroup):
    """The command group with click's usage errors (a bad option value, an unknown option, a
    missing argument) as one line ``error: …`` and exit code 2, like every other bad input,
    instead of typer's multi-line box."""

    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except typer.TyperException as exc:  # click's exceptions (typer vendors click)
            if type(exc).__name__ == "NoArgsIsHelpError":  # bare `bb`: the help, as before
                exc.show()
                sys.exit(exc.exit_code)
            where = exc.ctx.command_path if getattr(exc, "ctx", None) else "bb"
            msg = " ".join(exc.format_message().split())
            err_console.print(f"[bold red]error:[/] {escape(msg)} (see {where} --help)",
                              highlight=False, soft_wrap=True)
            sys.exit(exc.exit_code)
        except typer.Abort:  # Ctrl-C, which click turns into Abort
            err_console.print("interrupted")
            sys.exit(130)
        if rv == 130:  # Ctrl-C inside a command: the vendored click returns Exit(130) silently
            err_console.print("interrupted")
        sys.exit(rv if isinstance(rv, int) else 0)


def _flags_without_a_type() -> None:
    """typer 0.29 labels every flag ``<bool>`` in the help (``--help <bool>``, ``--version
    <bool>``), which reads as if the flag took a value: flags show no type here."""
    from typer.core import TyperOption

    shown = TyperOption.display_type_rich
    TyperOption.display_type_rich = lambda self, ctx: None if self.is_flag else shown(self, ctx)


def _long_words_fold() -> None:
    """rich cuts a word wider than its column of typer's option tables with an ellipsis
    (``trajectory_msgs/JointTrajec…`` in bb export's help at 80 columns, ``--no-certi…`` at
    60), losing what it said: such a word folds onto the next line instead."""
    from rich.columns import Columns
    from rich.table import Table
    from typer import rich_utils

    def fold(table: Table) -> Table:
        for column in table.columns:
            column.overflow = "fold"
        return table

    class FoldingTable(Table):  # the options table
        def add_row(self, *renderables: Any, **kwargs: Any) -> None:
            super().add_row(*renderables, **kwargs)
            fold(self)  # a header-less table makes its columns here

    class FoldingColumns(Columns):  # an option's help cell: its own grid of text pieces
        def __rich_console__(self, console, options):
            for part in super().__rich_console__(console, options):
                yield fold(part) if isinstance(part, Table) else part

    parameter_help = rich_utils._get_parameter_help

    def folding_help(**kwargs: Any) -> Columns:
        cell = parameter_help(**kwargs)
        if type(cell) is Columns:
            cell.__class__ = FoldingColumns
        return cell

    rich_utils.Table, rich_utils._get_parameter_help = FoldingTable, folding_help


_flags_without_a_type()
_long_words_fold()

app = typer.Typer(
    cls=OneLineErrors,
    name="bb",
    help=(
        "Globally optimal path planning for manipulators with one degree of redundancy "
        "(the bifurcation branch algorithm).\n\n"
        "Five cached stages, each reading and writing HDF5 artifacts in a run directory "
        "(default runs/NAME/, NAME the task's name): roadmap -> plan -> deform -> refine -> "
        "optimize.\n\n"
        "Example:  bb roadmap tasks/general.yaml"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
)
err_console = Console(stderr=True)


def command(name: str) -> Callable:
    """``app.command`` with the first sentence of the docstring as the line in ``bb --help``'s
    list (the whole first paragraph made that list a wall of text)."""
    def register(fn: Callable) -> Callable:
        paragraph = inspect.cleandoc(fn.__doc__ or "").split("\n\n")[0]
        sentence = re.split(r"\.(?: {2,}|\n)", paragraph)[0].rstrip(".")
        return app.command(name, short_help=" ".join(sentence.split()) + ".")(fn)
    return register

TargetArg = Annotated[str, typer.Argument(help="A task YAML file, or a run directory that holds "
                                          "task.yaml.", metavar="TASK.yaml|RUN_DIR")]
RunDirOpt = Annotated[str | None, typer.Option("--run-dir", metavar="DIR",
                                                help="Where artifacts go (default "
                                                "runs/NAME/, NAME the task's name).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Recompute even when the artifact is "
                                        "fresh.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")]
JobsOpt = Annotated[int | None, typer.Option(
    "--jobs", "-j", min=1, max=1024, help="Worker processes (default: all cores; 1 runs "
    "serially; at most 1024). Results are identical for any value.")]


ExecutorOpt = Annotated[str, typer.Option(
    "--executor", help="Where the work runs: processes (local pool, default), serial, or "
    "dask (a Dask distributed cluster; see --scheduler). Results are identical for all.")]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (with --executor "
    "dask; without it a local cluster is started on 127.0.0.1).", metavar="tcp://HOST:PORT")]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"bb {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Show the version and exit.")] = False,
) -> None:
    """Globally optimal path planning for one degree of redundancy."""


def fail(exc: BBError) -> None:
    err_console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
    raise typer.Exit(exc.exit_code)


@contextmanager
def handled():
    """Every error a user or the machine causes as one line and its exit code (see the
    README's "Errors and exit codes"): BBError as it is, OSError (a read-only or missing
    directory, a full disk, …) as environment.fault words it."""
    try:
        yield
    except BBError as exc:
        _remove_new_run_dir()
        fail(exc)
    except OSError as exc:
        fail(environment.fault(exc))
    else:
        _MADE.clear()  # the command succeeded: its run directory is its own


# The run directory (and the parents) this command made, deepest first: a command refused
# after the task was copied in (Step 1 finding the task unplannable, say) removes them again
# when they hold nothing else, so a refused task leaves nothing behind.
_MADE: list[Path] = []


def _remove_new_run_dir() -> None:
    made, _MADE[:] = list(_MADE), []
    if not made or not made[0].is_dir():
        return
    if {p.name for p in made[0].iterdir()} - {"task.yaml", ".lock"}:
        return  # the command wrote something else: not ours to remove
    for name in ("task.yaml", ".lock"):
        (made[0] / name).unlink(missing_ok=True)
    for d in made:
        try:
            d.rmdir()
        except OSError:  # not empty: another run's directory
            break


def resolve(target: str, run_dir: str | None, *, create: bool = True, stage: str | None = None,
            force: bool = False, structure: bool = True, **options: Any) -> tuple[Task, Path]:
    """stages.resolve_target (which refuses ``--run-dir`` naming a file), after refusing an
    artifact given as the target, before anything is written; ``create=False`` for commands
    that only read.  With ``stage``, that stage's checks of ``options`` run first too, so a
    refused option leaves no run directory behind."""
    from pipeline.model.errors import InputError

    t = Path(target)
    if t.suffix == ".h5" and t.is_file():
        holder = t.parent if (t.parent / "task.yaml").is_file() else None
        raise InputError(str(t), "is an .h5 file, not a task file or run directory: give "
                         + (f"the run directory that holds it ({holder})" if holder else
                            "a task YAML file"))
    stages.checkpoint_every_s()  # a bad environment variable, before any work

    def before(task: Task, rd: Path) -> None:
        if stage:  # the stage's own checks and its upstream, before anything is written
            runner.check_stage(stage, task, rd, force, **options)
        if create:
            stages.check_run_dir_task(task, rd)
            _MADE[:] = stages.missing_dirs(rd)

    return stages.resolve_target(target, run_dir, create=create, structure=structure,
                                 before=before)


def progress_line(enabled: bool):
    """The progress bar on stderr (silent with --json or when stderr is not a terminal)."""
    from bbcli.progress import progress_bar

    return progress_bar(enabled, err_console)


def fmt_radius(r: float) -> str:
    f = Fraction(r).limit_denominator(60)
    return f"{f} ({r:.4f})" if abs(float(f) - r) < 1e-9 else f"{r:.6f}"


def strict_json(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float as null: strict JSON has no NaN (JavaScript's
    JSON.parse and many other readers refuse it)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def print_json(obj: Any) -> None:
    typer.echo(json.dumps(strict_json(obj), indent=2, default=str, ensure_ascii=False,
                          allow_nan=False))


def _headline(stage: str, path: Path, cached: bool, summary: dict) -> None:
    """First line of a stage's report: its artifact and whether it was reused or computed."""
    how = "reused (fresh)" if cached else f"computed in {summary['elapsed_s']:.2f} s"
    typer.echo(f"{stage:<8} {path}  [{how}]")


def _print_roadmap(summary: dict, path: Path, cached: bool) -> None:
    _headline("roadmap", path, cached, summary)
    cr = summary["crossings"]
    typer.echo(f"  crossings        {len(cr)}")
    for c in cr:
        double = ("   (double: two coregular values, two singular configurations)"
                  if c.get("singular", 1) == 2 else "")
        typer.echo(f"    t = {c['t']:.6f}   r = {fmt_radius(c['radius'])}{double}")
    typer.echo(f"  sheet manifolds  {' '.join(str(s) for s in summary['sheets'])}")
    typer.echo(f"  sub-tasks        {' '.join(summary['subtasks'])}")
    for k, text in summary.get("connection_constraints", {}).items():
        typer.echo(f"    connection paths of sub-task {k}: {text}")
    typer.echo(f"  bb-roadmap       {summary['bb_nodes']} nodes, {summary['bb_edges']} edges")
    typer.echo(f"  homotopy classes {summary['homotopy_classes']:,}"
               + ("  (without the joint limits)" if "limits" in summary else ""))
    if "limits" in summary:
        _print_roadmap_limits(summary["limits"])


REGIMES = {
    "unbound": "touch no configuration the task can take: the unlimited problem",
    "arcs": "cut every self-motion manifold into arcs",
    "mixed": "cut some self-motion manifolds and leave others whole (a whole one is a node "
             "of the roadmap of arcs too)",
}


EVENT_WORDS = {
    "born": "an arc is born", "dies": "an arc ends", "merge": "two arcs merge",
    "split": "an arc splits in two", "opens": "a whole manifold opens into an arc",
    "closes": "an arc closes into a whole manifold", "changes": "the arcs change",
}


def _print_roadmap_limits(lim: dict) -> None:
    """The holes the joint limits cut: events, arcs per sub-task, limited classes."""
    joints = ", ".join(f"{j['joint']} ∈ [{j['lo']:.4g}, {j['hi']:.4g}]" for j in lim["joints"])
    typer.echo(f"  joint limits     {joints}")
    margin = lim["min_margin_rad"]
    depth = ("" if margin is None else f" (closest approach {margin:.4f} rad)" if margin >= 0
             else f" (up to {-margin:.4f} rad deep)")
    typer.echo(f"    they {REGIMES[lim['regime']]}{depth}")
    dead = lim.get("dead_end_events", 0)
    if lim["events"] or dead:
        more = f"; {dead} more among dead-end arcs no path uses" if dead else ""
        typer.echo(f"    limit events   {len(lim['events'])} (located to Δt = "
                   f"{lim['event_resolution_t']:g}{more})")
        for e in lim["events"]:
            at = "" if e["joint"] is None else (
                " at a singular configuration" if e["joint"] == "singular" else
                f" at the {e['joint']} limit")
            typer.echo(f"      t = {e['t']:.6f}   {EVENT_WORDS[e['kind']]}{at}")
    if lim["regime"] != "unbound":
        what = "arcs" if lim["regime"] == "arcs" else "arcs and whole manifolds"
        typer.echo(f"    {what} per sub-task between events  "
                   f"{' '.join(str(a) for a in lim['arcs_per_subtask'])}")
    if "limited_classes" in lim and lim["regime"] == "arcs":
        typer.echo(f"    homotopy classes inside the limits {lim['limited_classes']:,}")
    elif "limited_classes" in lim:
        typer.echo(f"    routes inside the limits {lim['limited_classes']:,} (each with every "
                   "winding round a whole manifold: those are not told apart; the certificate "
                   "bounds them all)")


def _print_limited_plan(summary: dict) -> None:
    """Step 2 on the roadmap of arcs (joint limits that cut every manifold)."""
    typer.echo(f"  tubes            {summary['paths']} initial paths, one through the middle "
               f"of each arc of {summary['subtasks']} sub-tasks between limit events "
               f"({' '.join(str(a) for a in summary['arcs_per_subtask'])})")
    typer.echo(f"  task error       ≤ {summary['max_task_error']:.1e} (closed-form "
               "self-motions)")


def _print_limited_deform(summary: dict) -> None:
    typer.echo(f"  tubes            {summary['tubes_with_optimum']}/{summary['tubes']} have a "
               "free-end optimum inside the limits (their sub-task bounds; the others "
               "bound 0)")
    typer.echo(f"    on a limit     {summary['on_limit']}; off their tube "
               f"{summary['off_tube']}; largest excursion outside the limits "
               f"{summary['max_excursion_rad']:.1e} rad; task error ≤ "
               f"{summary['max_task_error']:.1e}")


def _print_limited_refine(summary: dict) -> None:
    typer.echo(f"  kept tubes       {summary['kept_segments']} (no joins: a route's tubes meet "
               "at their limit events, Step 5 builds its path whole)")


def _print_limited_optimize(summary: dict) -> None:
    what = ("routes (windings round whole manifolds not told apart)"
            if summary.get("whole_manifolds") else "homotopy classes")
    typer.echo(f"  inside limits    {summary['limited_classes']:,} {what} "
               f"({summary['unlimited_classes']:,} homotopy classes without the limits)")
    stop = summary["stop_bound"]
    exact = "" if summary["promising_exact"] else "≥ "
    typer.echo(f"  promising        {exact}{summary['promising_classes']:,} (sub-task bound ≤ "
               f"first upper bound {summary['first_upper_bound']:.6g})")
    typer.echo(f"  deformed         {summary['deformed_routes']} routes, cheapest sub-task "
               f"bound first ({summary['not_built']} left the limits, the task or their route)")
    if summary["best_cost"] is None:
        typer.echo("  best             none: no route gave a path inside the limits")
        return
    typer.echo(f"  best             G = {summary['best_cost']:.10g}   {summary['best_route']}"
               + ("" if summary["best_unlimited_class"] is None else
                  f"   (unlimited class {' '.join(summary['best_unlimited_class'])})"))
    typer.echo(f"    inside limits  largest excursion {summary['best_excursion_rad']:.1e} rad "
               f"on a mesh 200× its {summary['best_nodes']} nodes")
    if summary["capped"]:
        typer.echo(f"  stopped          at {summary['deformed_routes']} deformations with "
                   f"routes of bound {stop:.6g} below the best left: not a search to the end")
    elif math.isfinite(stop):
        typer.echo(f"  search ended     next route's bound {stop:.6g} ≥ the best cost "
                   "(a heuristic bound: bb certify proves it)")
    else:
        typer.echo("  search ended     every route deformed (bb certify proves the optimum)")


def _check_executor(executor: str, scheduler: str | None) -> None:
    from pipeline.model.errors import InputError
    from pipeline.store.executors import EXECUTORS, check_scheduler_address, probe_scheduler

    if executor not in EXECUTORS:
        fail(InputError("--executor", f"must be one of {', '.join(EXECUTORS)}, got {executor!r}"))
    if scheduler is not None and executor != "dask":
        fail(InputError("--scheduler", "only goes with --executor dask"))
    if scheduler is not None:
        try:
            check_scheduler_address(scheduler)
            probe_scheduler(scheduler)  # a web server or dashboard port: before any work
        except BBError as exc:
            fail(exc)
    if executor == "dask":
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            fail(InputError("--executor", "dask needs dask[distributed]: pip install "
                            "'bb[dask]' (make install does)"))


def _stage_command(stage: str, printer: Callable, target: str, run_dir: str | None,
                   force: bool, as_json: bool, jobs: int | None = None,
                   executor: str = "processes", scheduler: str | None = None,
                   **options: Any) -> None:
    """Resolve the target, run one cached stage, print its summary."""
    _check_executor(executor, scheduler)
    with handled():
        task, rd = resolve(target, run_dir, stage=stage, force=force, **options)
        with progress_line(not as_json) as say:
            res = runner.run_stage(stage, task, rd, force=force, jobs=jobs, executor=executor,
                                   scheduler=scheduler, progress=say, **options)
    if as_json:
        print_json(res.summary)
    else:
        printer(res.summary, res.path, res.cached)


def _print_plan(summary: dict, path: Path, cached: bool) -> None:
    _headline("plan", path, cached, summary)
    if summary.get("limited"):
        return _print_limited_plan(summary)
    typer.echo(f"  coverage         {summary['covered_classes']}/{summary['total_classes']} "
               f"sub-task classes ({100 * summary['coverage']:.1f} %)")
    typer.echo(f"    per sub-task   {' '.join(summary['subtask_coverage'])}")
    for u in summary["uncovered"]:
        typer.echo(f"    missing: sub-task {u['subtask']} class {u['edge']} ({u['label']}): "
                   f"{u['reason']}")
    fails = ", ".join(f"{v} {k}" for k, v in sorted(summary["failures"].items())) or "none"
    typer.echo(f"  paths            {summary['paths']} valid of {summary['attempts']} attempts "
               f"(failed: {fails}); {summary['mismatched']} filed under another class than "
               "planned")
    typer.echo(f"  max task error   {summary['max_task_error']:.2e}   max meeting gap "
               f"{summary['max_meeting_gap']:.2e}")


@command("roadmap")
def roadmap_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
                as_json: JsonOpt = False) -> None:
    """Step 1: find the coregular crossings, trace every bb-node self-motion and connection
    path, and build the bb-roadmap (-> roadmap.h5).

    Example:  bb roadmap tasks/general.yaml --json
    """
    _stage_command("roadmap", _print_roadmap, target, run_dir, force, as_json)


@command("plan")
def plan_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
             jobs: JobsOpt = None, executor: ExecutorOpt = "processes",
             scheduler: SchedulerOpt = None, as_json: JsonOpt = False) -> None:
    """Step 2: sample every bb-node, join start and end samples of every sub-task class with
    the bi-directional planner, measure each path's class (-> network.h5).

    Needs roadmap.h5 (run `bb roadmap` first, or `bb run`).

    Example:  bb plan runs/general --jobs 2
    """
    _stage_command("plan", _print_plan, target, run_dir, force, as_json, jobs,
                   executor, scheduler)


def _print_deform(summary: dict, path: Path, cached: bool) -> None:
    _headline("deform", path, cached, summary)
    if summary.get("limited"):
        return _print_limited_deform(summary)
    typer.echo(f"  segments         {summary['segments']} distinct locally optimal segments from "
               f"{summary['deformed']} initial paths")
    typer.echo(f"  classes          {summary['classes_covered']}/{summary['classes_total']} "
               "sub-task classes have an optimum")
    typer.echo("    per sub-task   " + " ".join(
        f"{p['type']}:{p['segments']}" for p in summary["per_subtask"]))
    typer.echo(f"  checks           {summary['jumped']} left their class, "
               f"{summary['unconverged']} unconverged, {summary['on_class_boundary']} on a "
               "class boundary (pressing towards a bifurcation point)")
    typer.echo(f"  max eq. (14)     {summary['max_task_error']:.2e}   max |x − f(q)| "
               f"{summary['max_point_error']:.2e}   max residual {summary['max_residual']:.1e}")
    several = summary.get("several_optima", [])
    if several:
        w = several[0]
        typer.echo(f"  several optima   {summary['classes_with_several_optima']} classes have "
                   f"more than one local optimum (widest: sub-task {w['subtask']} {w['label']}, "
                   f"{w['optima']} optima, costs {w['costs'][0]:.6g}–{w['costs'][-1]:.6g}); "
                   "Step 5's bounds take the best found as the class optimum (heuristic)")


@command("deform")
def deform_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
               jobs: JobsOpt = None, executor: ExecutorOpt = "processes",
               scheduler: SchedulerOpt = None, as_json: JsonOpt = False) -> None:
    """Step 3: deform every initial sub-task path into a locally optimal segment with free
    boundary conditions, merge duplicates, and record each class's best cost (-> segments.h5).

    Needs network.h5 (run `bb plan` first, or `bb run`).

    Example:  bb deform runs/task2 --json
    """
    _stage_command("deform", _print_deform, target, run_dir, force, as_json, jobs,
                   executor, scheduler)


def _print_refine(summary: dict, path: Path, cached: bool) -> None:
    _headline("refine", path, cached, summary)
    if summary.get("limited"):
        return _print_limited_refine(summary)
    typer.echo(f"  kept sub-tasks   {summary['parity']}: {summary['kept_subtasks']} (best "
               f"segment of each of {summary['kept_segments']} classes); joins needed: even "
               f"{summary['joins_needed']['even']}, odd {summary['joins_needed']['odd']}")
    typer.echo(f"  joins            {summary['joins_ok']}/{summary['joins']} planned "
               f"({summary['planned_paths']} planned paths)")
    for reason, n in summary["failures"].items():
        typer.echo(f"    missing {n}: {reason}")
    typer.echo(f"  complete classes {summary['joined_classes']:,} of "
               f"{summary['homotopy_classes']:,} have a refined route")
    typer.echo(f"  joints           position gap ≤ {summary['max_position_gap']:.1e} rad, "
               f"velocity gap ≤ {summary['max_velocity_gap']:.3f} (relative; "
               f"{summary['velocity_gaps_above_tol']} above {summary['velocity_tol']}), "
               f"task error ≤ {summary['max_task_error']:.1e}")


def _print_optimize(summary: dict, path: Path, cached: bool) -> None:
    _headline("optimize", path, cached, summary)
    if summary.get("limited"):
        return _print_limited_optimize(summary)
    typer.echo(f"  homotopy classes {summary['homotopy_classes']:,}")
    feasible = summary.get("feasible_classes")
    if feasible is not None and feasible != summary["homotopy_classes"]:
        typer.echo(f"  feasible         {feasible:,} (classes that can meet the fixed ends)")
    exact = "" if summary["promising_exact"] else "≥ "
    typer.echo(f"  promising        {exact}{summary['promising_classes']:,} (sub-task bound ≤ "
               f"first upper bound {summary['first_upper_bound']:.6g})")
    seed = summary.get("upper_bound_seed") or {}
    if seed.get("cost") is not None:
        typer.echo(f"  UB seed          {seed['cost']:.6g} (grid DP {seed['dp_grid']}, its path "
                   f"deformed, {seed['elapsed_s']:.1f} s): the search prunes against the "
                   f"lower of the two")
    elif seed.get("reason"):
        typer.echo(f"  UB seed          none: {seed['reason']}")
    typer.echo(f"  deformed         {summary['deformed_classes']:,} complete classes + "
               f"{summary['block_deformations']:,} blocks for bounds (level "
               f"{summary['block_level']}); sub-task bounds alone would need ≥ "
               f"{summary['needed_with_subtask_bounds']:,}")
    if summary.get("block_extra_starts") or summary.get("blocks_with_several_optima"):
        several = summary["blocks_with_several_optima"]
        widest = summary["several_optima_widest"]
        tail = (f"; widest {widest[0]['spread']:.1%} ("
                + ", ".join(f"{c:.6g}" for c in widest[0]["costs"]) + ")") if widest else ""
        typer.echo(f"  block starts     {summary['block_extra_starts']:,} further starts; "
                   f"{several:,} block classes with several optima (bound: the least){tail}")
    for r in summary.get("unbuildable_reasons", []):
        typer.echo(f"  unbuildable      {r['classes']:,} promising: {r['reason']}")
    if summary["best_cost"] is None:
        typer.echo("  best             none (no complete path could be built)")
        return
    typer.echo(f"  best cost        {summary['best_cost']:.8g}  (every other class has a "
               f"heuristic bound ≥ {summary['stop_bound']:.6g} or was deformed; heuristic: "
               "local optima stand in for class optima, bb certify proves)")
    typer.echo(f"  best class       {' '.join(summary['best_class'])}")
    checks = summary.get("bound_checks") or {}
    if checks.get("violations"):
        typer.echo(f"  bound checks     {checks['violations']} of {checks['checked']:,} bounds "
                   f"exceed a deformed path they bound (worst by "
                   f"{checks['worst_excess']:.2%}): a class optimum was not the best local "
                   "optimum, so Step 5's pruning is weaker than it says (bb certify decides)")
    typer.echo(f"  max eq. (14)     {summary['max_task_error']:.2e}")
    typer.echo("  ranking          " + ", ".join(
        f"{r['rank']}: {r['cost']:.5f}" for r in summary["ranking"][:5]) + " …")


PRINTERS = {"roadmap": _print_roadmap, "plan": _print_plan, "deform": _print_deform,
            "refine": _print_refine, "optimize": _print_optimize}


@command("refine")
def refine_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
               jobs: JobsOpt = None, executor: ExecutorOpt = "processes",
               scheduler: SchedulerOpt = None, as_json: JsonOpt = False) -> None:
    """Step 4: keep the best segment of every class of every other sub-task and join them
    with the bi-directional planner across the sub-tasks between (-> refined.h5).

    Needs segments.h5 (run `bb deform` first, or `bb run`).

    Example:  bb refine runs/general --json
    """
    _stage_command("refine", _print_refine, target, run_dir, force, as_json, jobs,
                   executor, scheduler)


@command("optimize")
def optimize_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
                 jobs: JobsOpt = None, executor: ExecutorOpt = "processes",
                 scheduler: SchedulerOpt = None, as_json: JsonOpt = False) -> None:
    """Step 5: deform the cheapest refined route (the paper's first upper bound) and a coarse
    grid DP's path (a second one: the search prunes against the lower), tighten the lower
    bounds with block optima, then deform classes in increasing lower bound until the next
    bound exceeds the best cost (-> optimal.h5).  Checkpoints as it goes; an interrupted run
    resumes where it stopped.

    Needs refined.h5 (run `bb refine` first, or `bb run`).

    Example:  bb optimize runs/general --executor dask
    """
    _stage_command("optimize", _print_optimize, target, run_dir, force, as_json, jobs,
                   executor, scheduler)


@command("run")
def run_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
            jobs: JobsOpt = None, executor: ExecutorOpt = "processes",
            scheduler: SchedulerOpt = None,
            certify: Annotated[bool, typer.Option(
                "--certify/--no-certify", help="Afterwards certify the result (bb certify "
                "with the task's defaults, repairing while the gap is open); --no-certify "
                "stops after Step 5, whose bounds are heuristic.")] = True,
            quick: Annotated[bool, typer.Option(
                "--quick", help="After Step 1, certify the grid DP's path deformed in its "
                "class (bb quick); when that meets the gap it is the result and Steps 2-5 "
                "are not run (their counts are then absent), otherwise they run as "
                "usual.")] = False,
            as_json: JsonOpt = False) -> None:
    """Run all five stages in order, skipping fresh ones, and print a summary (--quick: Step 1
    and bb quick first, the other four only if its certificate misses the gap).

    By default the result is then certified (bb certify): the last line says whether the
    best path is within the target gap of a bound that holds for every joint path
    ("certified") or not ("NOT certified"), never more than that bound backs.

    --json prints the optimize summary's headline figures (homotopy_classes,
    promising_classes, deformed_classes, best_cost, best_class, max_task_error, stage_times,
    elapsed_s), every stage's own summary under "stages", and the certificate's summary
    under "certificate" (with "certified" and "statement"); with the certificate,
    best_cost and best_class are the best known path's (repair may have found it).

    With --quick, "quick" says whether the quick path settled it (true: the counts of
    Steps 2-5 are null, "stages" holds Step 1 only and "certificate" is quick.h5's).

    Example:  bb run tasks/task2.yaml
    """
    _check_executor(executor, scheduler)
    with handled():
        if quick and not certify:
            from pipeline.model.errors import InputError

            raise InputError("--quick", "needs the certificate (it decides whether Steps 2-5 "
                             "can be skipped): drop --no-certify")
        task, rd = resolve(target, run_dir)
        with progress_line(not as_json) as say:
            if quick:
                from pipeline.store.quick_run import run_quick_first

                report = run_quick_first(task, rd, force=force, jobs=jobs, executor=executor,
                                         scheduler=scheduler, progress=say)
            else:
                report = runner.run_all(task, rd, certify=certify, force=force, jobs=jobs,
                                        executor=executor, scheduler=scheduler, progress=say)
    if as_json:
        print_json(report.summary)
        return
    if report.summary.get("quick"):
        _print_quick_run(task, rd, report)
        return
    results, cert, elapsed = report.results, report.certificate, report.elapsed_s
    opt, times = results["optimize"].summary, report.summary["stage_times"]
    for name, r in results.items():
        PRINTERS[name](r.summary, r.path, r.cached)
    if cert:
        _print_certify(cert.summary, cert.path, cert.cached)
    typer.echo("")
    typer.echo(f"summary  {rd}")
    if report.summary.get("quick") is False:
        typer.echo(f"  --quick  not settled: {report.summary['quick_reason']}; the five steps "
                   "ran")
    if task.duration != 1.0:
        typer.echo(f"  costs are for the task's duration, {task.duration:g} s (path.duration; "
                   "a cost scales as 1/duration, the optimal path's shape does not change)")
    typer.echo(f"  classes {opt['homotopy_classes']:,}   promising {opt['promising_classes']:,}"
               f"   deformed {opt['deformed_classes']:,} (+{opt['block_deformations']} blocks)")
    if opt["best_cost"] is not None:
        typer.echo(f"  best cost {opt['best_cost']:.8g}   class {' '.join(opt['best_class'])}"
                   + ("   (Step 5)" if cert else "   (Step 5; heuristic bounds, not certified)"))
    if cert:
        c = cert.summary
        if c["best_source"] == "repair":
            cls = " ".join(c["best_class"]) if c["best_class"] else "(no roadmap class)"
            below = ("" if opt["best_cost"] is None else
                     f", {100 * (1 - c['best_cost'] / opt['best_cost']):.2g} % below Step 5's")
            typer.echo(f"  best cost {c['best_cost']:.8g}   class {cls}   (certificate-guided "
                       f"repair{below})")
        typer.echo(f"  certified lower bound {c['lower_bound']:.8g}   gap "
                   f"{100 * c['gap']:.3f} %")
        typer.echo(f"  {c['statement']}")
    typer.echo("  time    " + "   ".join(
        f"{n} {'cached' if results[n].cached else f'{t:.1f} s'}" for n, t in times.items())
        + (f"   certify {'cached' if cert.cached else f'{cert.elapsed_s:.1f} s'}"
           if cert else "") + f"   total {elapsed:.1f} s")


def _print_quick_run(task, rd: Path, report) -> None:
    """``bb run --quick`` when the quick path settled the task."""
    road, q = report.results["roadmap"], report.certificate
    PRINTERS["roadmap"](road.summary, road.path, road.cached)
    _print_quick(q.summary, q.path, q.cached)
    c, times = q.summary, report.summary["stage_times"]
    typer.echo("")
    typer.echo(f"summary  {rd}")
    if task.duration != 1.0:
        typer.echo(f"  costs are for the task's duration, {task.duration:g} s (path.duration)")
    cls = " ".join(c["best_class"]) if c["best_class"] else "(no roadmap class)"
    typer.echo(f"  classes {c['homotopy_classes']:,}   Steps 2-5 not run: the quick path's "
               "certificate met the gap")
    typer.echo(f"  best cost {c['best_cost']:.8g}   class {cls}   ({c['best_source']})")
    typer.echo(f"  certified lower bound {c['lower_bound']:.8g}   gap {100 * c['gap']:.3f} %")
    typer.echo(f"  {c['statement']}")
    typer.echo("  time    " + "   ".join(
        f"{n} {'cached' if n in report.summary['cached'] else f'{t:.1f} s'}"
        for n, t in times.items()) + f"   total {report.elapsed_s:.1f} s")


def _print_quick(summary: dict, path: Path, cached: bool) -> None:
    q = summary["quick"]
    seed = q["seed"]
    _print_certify(summary, path, cached, headline="quick")
    typer.echo(f"  quick path       grid DP {seed['dp_grid']} (discrete "
               f"{seed['dp_cost']:.8g}), deformed in its class to {seed['cost']:.8g}"
               + (f", polished to {q['quick_cost']:.8g}" if q["polished"] else
                  " (its polish did not hold: kept unpolished)"))


def _print_certify(summary: dict, path: Path, cached: bool, headline: str = "certify") -> None:
    _headline(headline, path, cached, summary)
    s = summary
    met = "met" if s["gap_met"] else "not met"
    verdict = {True: "yes", False: "no", None: "unknown"}[s["tube_contains_only_best"]]
    source = {"optimize": "bb optimize", "repair": "certificate-guided repair",
              "quick": "bb quick: the grid DP's path deformed in its class"}
    typer.echo(f"  best cost        {s['best_cost']:.8g} ({source[s['best_source']]})")
    within = " within the joint limits" if s.get("limits") else ""
    typer.echo(f"  lower bound      {s['lower_bound']:.8g} (no joint path of the task{within}, in "
               f"any class, costs less; ends: {s['boundary']})")
    if s.get("limits"):
        _print_certificate_limits(s["limits"])
    if "cheapest_cost" in s:
        typer.echo(f"  cheapest cells   {s['cheapest_cost']:.8g} (of the final certificate: a "
                   "path along its cells of least bound, discrete cost: a seed, not a bound)")
    typer.echo(f"  gap              {100 * s['gap']:.3f} % (target {100 * s['gap_target']:.2g} "
               f"%: {met}; stopped: {s['stop_reason']})")
    for i, r in enumerate(s["repair"]):
        if math.isfinite(r["deformed_cost"]):
            typer.echo(f"  repair {i + 1}         gap {100 * r['gap']:.3f} %: that certificate's "
                       f"cheapest cell path {r['seed_cost']:.6g} deformed to "
                       f"{r['deformed_cost']:.8g}"
                       + (" (new best)" if r["improved"] else ""))
    if s["repair"] and s["repair"][-1]["reason"]:
        typer.echo(f"  stopped because  {s['repair'][-1]['reason']}")
    typer.echo(f"  refinement       {s['levels']} levels, {s['steps']} time steps, "
               f"{s['tube_cells']:,} cells in the final tube")
    typer.echo(f"  tube             ≤ {s['max_tube_components']} pieces per time; best path "
               f"inside: {'yes' if s['best_path_in_tube'] else 'NO'}; only the best path's "
               f"basin: {verdict}")
    typer.echo(f"  verdict          {s['statement']}")


def _print_certificate_limits(lim: dict) -> None:
    """The certificate's joint-limit lines: the limits it honoured, the cells it removed as
    wholly outside them, and whether the best path stays within them (on a dense mesh)."""
    given = ", ".join(f"{j['joint']} ∈ [{j['lo']:.6g}, {j['hi']:.6g}]" for j in lim["joints"])
    typer.echo(f"  joint limits     honoured: {given}; {lim['cells_removed']:,} cells wholly "
               "outside them removed")
    if lim["best_path_inside"]:
        typer.echo(f"  best path        within the limits (at {lim['samples']:,} samples, to "
                   f"{lim['tolerance_rad']:g} rad)")
    elif lim["best_path_violation"] is not None:
        typer.echo(f"  best path        LEAVES the limits: {lim['violation_joint']} by "
                   f"{lim['best_path_violation']:.3g} rad at t = {lim['violation_t']:.4g}")


GapOpt = Annotated[float | None, typer.Option(
    "--gap", help="Stop at this relative gap (best − bound)/best (default: the task's "
    "params.certify.gap, 0.005).")]


@command("certify")
def certify_cmd(
    target: TargetArg,
    gap: GapOpt = None,
    cell_budget: Annotated[int | None, typer.Option(
        "--cell-budget", help="Cells summed over all levels; no level after the first starts "
        "that is predicted to go beyond (deterministic: the same certificate on any machine) "
        "(default: params.certify.cell_budget, 1000000).")] = None,
    time_budget: Annotated[float | None, typer.Option(
        "--time-budget", help="Seconds, a safety net; no level starts that is predicted to "
        "end later (a certificate it stops may differ under another load) (default: "
        "params.certify.time_budget_s, 600).")] = None,
    max_levels: Annotated[int | None, typer.Option(
        "--max-levels", help="Refinement levels at most (deterministic, unlike the time "
        "budget) (default: params.certify.max_levels).")] = None,
    run_dir: RunDirOpt = None, force: ForceOpt = False, as_json: JsonOpt = False,
) -> None:
    """A certified lower bound on the global optimum -> certificate.h5.

    Any joint path satisfies G ≥ Σ ½‖q(t_k+1) − q(t_k)‖²_W / Δt (Cauchy–Schwarz); every
    q(t_k) lies in a cell of a cover of the self-motion set with a proven enclosure, so
    dynamic programming over cells bounds the cost of every path, in every homotopy class,
    from below.  Cells and time steps are refined where a path cheaper than the best known
    one (bb optimize) could still pass: the surviving cells are the tube.  Prints the best
    cost, the bound, the gap and whether the tube holds only the best path's basin.

    With joint limits (robot.limits), cells proven wholly outside them are removed, so the
    bound holds for every path within the limits; the output says how many cells went and
    whether the best path stays within the limits.

    Example:  bb certify runs/general --gap 0.005 --cell-budget 2000000 --json
    """
    with handled():
        task, rd = resolve(target, run_dir, stage="certify", gap=gap, time_budget=time_budget,
                           max_levels=max_levels, cell_budget=cell_budget)
        with progress_line(not as_json) as say:
            res = runner.run_stage("certify", task, rd, gap=gap, time_budget=time_budget,
                                   max_levels=max_levels, cell_budget=cell_budget,
                                   force=force, progress=say)
    if as_json:
        print_json(res.summary)
        return
    _print_certify(res.summary, res.path, res.cached)


def _ffmpeg_note() -> str | None:
    from bbcli.animation import ffmpeg_note

    return ffmpeg_note()


def _print_multistart(summary: dict, path: Path, cached: bool) -> None:
    _headline("multistart", path, cached, summary)
    lo, hi = summary["cost_range_before"]
    failed = summary["failed"]
    typer.echo(f"  starts           {summary['starts']} ({summary['deformed']} deformed; "
               f"{failed['not-on-a-bb-node']} crossed a layer off its bb-nodes"
               + (f"; {failed['cannot-meet-boundary']} cannot meet the boundary condition"
                  if failed.get("cannot-meet-boundary") else "") + ")")
    if summary.get("note"):
        typer.echo(f"  note             {summary['note']}")
    if summary.get("limits"):
        typer.echo(f"  joint limits     {_limits_text(summary['limits'])} "
                   f"({summary['rejected_for_limits']} starts rejected for leaving them)")
    unmet = (" (of paths that need not meet the fixed end yet)"
             if summary.get("boundary") == "fixed" else "")
    typer.echo(f"  cost range       {lo:.4g}–{hi:.4g} before deformation{unmet}"
               + ("" if not summary["cost_range_after"] else
                  f", {summary['cost_range_after'][0]:.4g}–{summary['cost_range_after'][1]:.4g}"
                  " after"))
    typer.echo(f"  distinct optima  {summary['distinct_optima']} ({summary['left_initial_class']}"
               " deformations ended in another class than their initial path)")
    for i, o in enumerate(summary["optima"][:10], start=1):
        typer.echo(f"    {i:2d}. {o['cost']:.6f}  from {o['starts']} starts")
    if summary["best_class"]:
        typer.echo(f"  best             {summary['best_cost']:.8g}  class "
                   f"{' '.join(summary['best_class'])}")


@command("multistart")
def multistart_cmd(target: TargetArg,
                   starts: Annotated[int, typer.Option(
                       "--starts", "-n", min=1, max=100_000,
                       help="Start configurations (at most 100000).")] = 100,
                   run_dir: RunDirOpt = None, force: ForceOpt = False, jobs: JobsOpt = None,
                   executor: ExecutorOpt = "processes", scheduler: SchedulerOpt = None,
                   as_json: JsonOpt = False) -> None:
    """Baseline: the multi-start method of Section 7.3 — N starts equally spaced on the start
    self-motion manifold(s), instantaneous resolution with zero self-motion, each path deformed
    to a local optimum, duplicates merged (-> multistart-N.h5).  A fixed boundary has one
    start, boundary.start (the end pinned to boundary.end); a periodic one pins each path's
    end to its start's nearest image.

    Needs roadmap.h5 (for the bifurcation branches the deformation holds nodes on).

    Example:  bb multistart runs/general --starts 1000 --json
    """
    _check_executor(executor, scheduler)
    with handled():
        task, rd = resolve(target, run_dir, stage="multistart", starts=starts)
        with progress_line(not as_json) as say:
            res = runner.run_stage("multistart", task, rd, starts=starts, force=force,
                                   jobs=jobs, executor=executor, scheduler=scheduler,
                                   progress=say)
    if as_json:
        print_json(res.summary)
    else:
        _print_multistart(res.summary, res.path, res.cached)


@command("quick")
def quick_cmd(
    target: TargetArg,
    gap: GapOpt = None,
    run_dir: RunDirOpt = None, force: ForceOpt = False, as_json: JsonOpt = False,
) -> None:
    """The grid DP's path, deformed in its class and polished, and its certificate ->
    quick.h5 (after Step 1 only).

    The certificate's bound holds for every joint path of the task, in every homotopy
    class, so when the quick path is within the target gap of it, it is certified exactly
    as Step 5's best path would be: often in seconds, against minutes for Steps 2-5.  When
    it is not, or there is no quick path (periodic ends, a robot the grid DP does not model,
    a seed whose deformation left every class), run the five steps (bb run); bb run --quick
    makes this choice for you.  The certificate takes params.certify (cell_budget,
    max_levels, ...) from the task file.

    Example:  bb roadmap tasks/general.yaml && bb quick tasks/general.yaml --json
    """
    with handled():
        task, rd = resolve(target, run_dir, stage="quick", gap=gap)
        with progress_line(not as_json) as say:
            res = runner.run_stage("quick", task, rd, gap=gap, force=force, progress=say)
    if as_json:
        print_json(res.summary)
        return
    _print_quick(res.summary, res.path, res.cached)


@command("dp")
def dp_cmd(target: TargetArg,
           steps: Annotated[int, typer.Option("--steps", "-T", min=2,
                                              help="Time steps T over t ∈ [0, 1].")] = 200,
           phi: Annotated[int, typer.Option("--phi", "-N", min=2, help="Samples N of the "
                                            "absolute link-3 angle per elbow branch.")] = 720,
           run_dir: RunDirOpt = None, force: ForceOpt = False,
           as_json: JsonOpt = False) -> None:
    """Baseline: dynamic programming over a time × self-motion grid (Ferrentino and
    Chiacchio's approach) -> dp-TxN.h5.  Free ends by default; a fixed boundary makes the first
    and last layers the given configurations; a periodic one takes the best closed grid path
    ((2N)³·T work: refused beyond about a minute).  Shares only the kinematics with the bb
    stages.  On a fixed grid a path moves in whole grid steps, so the cost depends on T/N
    (staircasing): compare several grids.

    Example:  bb dp tasks/general.yaml --steps 200 --phi 720 --json
    """
    with handled():
        task, rd = resolve(target, run_dir, stage="dp", steps=steps, phi=phi,
                           structure=False)  # the DP needs no sheet structure
        with progress_line(not as_json) as say:
            res = runner.run_stage("dp", task, rd, steps=steps, phi=phi, force=force,
                                   progress=say)
    s = res.summary
    if as_json:
        print_json(s)
        return
    _headline("dp", res.path, res.cached, s)
    typer.echo(f"  grid             {s['steps']} steps × {s['states_per_step']} states "
               f"(φ3 step {s['grid_step_phi']:.4f} rad)")
    typer.echo(f"  best cost        {s['best_cost']:.8g} (discrete Σ ½ Δqᵀ W Δq / Δt; "
               f"{s.get('boundary', 'free')} ends)")
    if s.get("limits"):
        typer.echo(f"  joint limits     {_limits_text(s['limits'])} "
                   f"({s['states_outside_limits']} grid states outside them removed)")


def _limits_text(limits: list[dict]) -> str:
    """``q2 ∈ [-2.618, 2.618], q3 ∈ [-1, 1]``: a summary's joint limits."""
    return ", ".join(f"{d['joint']} ∈ [{d['lo']:.4g}, {d['hi']:.4g}]" for d in limits)


@command("plot")
def plot_cmd(target: TargetArg,
             figure: Annotated[list[str] | None, typer.Option(
                 "--figure", help="cost-rate (Fig. 15), arm (Fig. 14, stroboscopic), pruning "
                 "(bounds of the search), solution-space (Figs. 11-13, top view), "
                 "solution-space-3d (the same as a surface over (t, φ3)), roadmap "
                 "(Figs. 5/8), certificate (gap by level and the tube; needs bb certify), "
                 "animation (the arm following the task: GIF, MP4 with ffmpeg, a PNG frame) "
                 "or all (default; certificate only if certificate.h5 exists); repeat for "
                 "several.")] = None,
             out: Annotated[Path | None, typer.Option("--out", help="Directory (default "
                                                      "RUN_DIR/figures).")] = None,
             run_dir: RunDirOpt = None) -> None:
    """Draw figures of a run directory as PNG and PDF.  The best multi-start path is drawn
    beside bb's when a multistart-N.h5 exists (run `bb multistart` first).

    Example:  bb plot runs/general --figure cost-rate --figure arm
    """
    from bbcli.plots import FIGURES, plot

    with handled():
        task, rd = resolve(target, run_dir, create=False)
        out = out or rd / "figures"
        environment.require_creatable(out)  # before drawing anything
        names = figure if figure and "all" not in figure else [
            f for f in FIGURES
            if f != "certificate" or artifacts.stage_path(rd, "certify").exists()]
        for name in names:
            try:
                written = plot(task, rd, name, out)
            except OSError as exc:  # matplotlib's failed writes name no file
                raise environment.fault(exc, exc.filename or out / name) from None
            for p in written:
                typer.echo(f"wrote {p}")
            if name == "animation" and (note := _ffmpeg_note()):
                typer.echo(f"note: {note}")


@command("compare")
def compare_cmd(target: TargetArg, run_dir: RunDirOpt = None, as_json: JsonOpt = False) -> None:
    """One table: bb against the baselines computed in the run directory (bb multistart,
    bb dp): best cost, its class, time, and the rank of the multi-start best among bb's
    locally optimal complete paths.

    Example:  bb compare runs/general
    """
    from pipeline.model.errors import InputError

    with handled():
        task, rd = resolve(target, run_dir, create=False)
        if not artifacts.stage_path(rd, "optimize").exists():
            raise InputError(str(artifacts.stage_path(rd, "optimize")),
                             "missing: run `bb run` first")
        runner.require_fresh("optimize", task, rd)  # this task's results, not another's
        table = analysis.compare(task, rd, runner.stage_times(rd))
    if as_json:
        print_json(table)
        return
    typer.echo(f"{'method':<18} {'best cost':>12} {'vs bb':>8} {'time [s]':>9}  "
               f"{'rank among bb':>13}  detail")
    for r in table["rows"]:
        rank, vs = analysis.compare_cells(r)
        cost = "none" if r["best_cost"] is None else f"{r['best_cost']:.6f}"
        typer.echo(f"{r['method']:<18} {cost:>12} {vs:>8} {r['time_s']:>9.1f}  "
                   f"{rank:>13}  {r['detail']}")


@command("export")
def export_cmd(target: TargetArg,
               fmt: Annotated[str, typer.Option(
                   "--format", "-f", help="csv (a header row with units), json, npz, or "
                   "joint-trajectory (a trajectory_msgs/JointTrajectory as YAML; JSON when "
                   "--out ends in .json).")] = "csv",
               samples: Annotated[int | None, typer.Option(
                   "--samples", min=2, max=1_000_000, help="Samples evenly spaced over the "
                   "task's duration, at most 10⁶ (default 1001).")] = None,
               period: Annotated[float | None, typer.Option(
                   "--period", help="Instead of --samples: one sample every PERIOD seconds "
                   "from 0 (the end is added when the duration is not a multiple).")] = None,
               angles: Annotated[str, typer.Option(
                   "--angles", help="unwrap (continuous, as planned) or wrap (each angle in "
                   "[−π, π); the path then jumps by 2π).")] = "unwrap",
               rank: Annotated[int, typer.Option("--rank", min=1, help="1 = the best path "
                                                 "known; K = the K-th of the ranking (after a "
                                                 "repair, K = Step 5's (K-1)-th).")] = 1,
               out: Annotated[Path | None, typer.Option("--out", "-o", help="Output file "
                                                        "(default RUN_DIR/path-rankK.csv, "
                                                        ".json, .npz or .trajectory.yaml)."
                                                        )] = None,
               run_dir: RunDirOpt = None) -> None:
    """Write the best (or K-th best) joint path as samples in the task's time (path.duration
    seconds): t [s], the robot's joint angles [rad], velocities [rad/s] and accelerations
    [rad/s²], the end effector and the cost rate, for a controller or another tool.

    The exported joints are checked against the task on the export grid (the largest task
    error is printed), and each joint's peak velocity and acceleration (on a dense mesh,
    between the samples too) are shown, so you can see whether the robot can follow it.

    Example:  bb export runs/general --format joint-trajectory --period 0.01
    """
    from pipeline.model.errors import InputError
    from pipeline.store import export

    dest_fmt = _export_checks(fmt, samples, period, angles, out)
    with handled():
        task, rd = resolve(target, run_dir, create=False)
        from pipeline.store.quick_run import export_source

        source = export_source(task, rd)  # Step 5's ranking, or a quick run's one path
        if source == "optimize" and not artifacts.stage_path(rd, "optimize").exists():
            raise InputError(str(artifacts.stage_path(rd, "optimize")),
                             "missing: run `bb optimize` first (or `bb run`, or `bb run "
                             "--quick`)")
        dest = out or rd / f"path-rank{rank}.{dest_fmt}"
        if dest.is_dir():
            raise InputError("--out", f"{dest} is a directory: give a file name")
        if dest.exists() and not dest.is_file():  # renaming over /dev/null replaced it
            raise InputError("--out", f"{dest} is a device or pipe, not a file: give a file "
                             "name (the export is written to a new file, renamed into place)")
        if dest.resolve().parent == Path(rd).resolve() and (
                dest.name == "task.yaml" or dest.suffix == ".h5"):
            raise InputError("--out", f"{dest} is the run's own {dest.name}: give another "
                             "file name")
        environment.require_writable(dest.parent)  # cheap checks first, then the reading
        runner.require_fresh(source, task, rd)  # this task's results, not another's
        times = export.export_times(task, samples, period)
        data = export.in_seconds(task, analysis.robot_view(
            task, analysis.ranked_path(task, rd, rank, times, source)))
        if angles == "wrap":
            data["q"] = export.wrap_angles(data["q"])
        dense = export.in_seconds(task, analysis.robot_view(  # peaks between the samples too
            task, analysis.ranked_path(task, rd, rank, export.PEAK_SAMPLES, source)))
        error, top = export.task_error(task, data), export.peaks(dense)
        export.write_export(data, dest, fmt)
    grid = "evenly spaced" if period is None else f"every {period:g} s" + (
        ", so only the start and the end" if period > task.duration else "")
    typer.echo(f"wrote {dest}: rank {rank}, cost {data['cost']:.8g} over {task.duration:g} s, "
               f"{len(times)} samples ({grid})")
    typer.echo(f"  max task error {error:.2e} on the export grid (in the links' length unit)")
    first, last = export.end_speeds(data)
    if max(first, last) > 1e-6:
        typer.echo(f"  not at rest: the path starts at |q̇| ≤ {first:.4g} and ends at ≤ "
                   f"{last:.4g} rad/s, as the task's spline moves there (path.spline: clamped "
                   "makes the task, and with free ends its optimum, start and end at rest)")
    names = export.joint_names(data)
    typer.echo(f"  peaks on a {export.PEAK_SAMPLES:,}-point mesh of the path:")
    typer.echo("  peak |velocity|      " + "  ".join(
        f"{n} {v:.4g}" for n, v in zip(names, top["velocity"], strict=True)) + " rad/s")
    typer.echo("  peak |acceleration|  " + "  ".join(
        f"{n} {a:.4g}" for n, a in zip(names, top["acceleration"], strict=True)) + " rad/s²")


def _export_checks(fmt: str, samples: int | None, period: float | None, angles: str,
                   out: Path | None) -> str:
    """``bb export``'s option checks, before anything is read; the default file extension."""
    from pipeline.model.errors import InputError
    from pipeline.store.export import ANGLES, FORMATS

    if fmt not in FORMATS:
        fail(InputError("--format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}"))
    if angles not in ANGLES:
        fail(InputError("--angles", f"must be unwrap or wrap, got {angles!r}"))
    if samples is not None and period is not None:
        fail(InputError("--period", "goes instead of --samples, not with it: give one"))
    if period is not None and not (math.isfinite(period) and period > 0):
        fail(InputError("--period", f"must be a positive number of seconds, got {period:g}"))
    ext = "trajectory.yaml" if fmt == "joint-trajectory" else fmt
    given = out.suffix.lower().lstrip(".") if out else ext
    fits = {"csv": ("csv",), "json": ("json",), "npz": ("npz",),
            "joint-trajectory": ("yaml", "yml", "json")}[fmt]
    if out and given in ("csv", "json", "npz") and given not in fits:  # npz bytes in a .csv
        fail(InputError("--out", f"{out.name} names a .{given} file but --format is {fmt}: "
                        f"give --format {given}, or --out {out.stem}.{fits[0]}"))
    return ext


@command("status")
def status_cmd(target: TargetArg, run_dir: RunDirOpt = None, as_json: JsonOpt = False) -> None:
    """List the five steps and the certificate as fresh, stale (and why) or missing; exit 1
    unless the five steps are fresh (a run made with --no-certify has no certificate).

    Example:  bb status runs/general
    """
    with handled():
        task, rd = resolve(target, run_dir, create=False)
        rows = runner.status(task, rd)
    if as_json:
        print_json({"run_dir": str(rd), "stages": [{"stage": s, "state": st, "reason": r}
                                                   for s, st, r in rows]})
    else:
        typer.echo(f"run directory {rd}")
        for s, st, r in rows:
            typer.echo(f"  {s:<9} {st:<8} {r}")
    raise typer.Exit(0 if all(st == "fresh" for s, st, _ in rows if s in runner.STAGES) else 1)


@command("inspect")
def inspect_cmd(
    file: Annotated[Path, typer.Argument(help="An artifact: roadmap.h5, network.h5, …")],
    as_json: JsonOpt = False,
) -> None:
    """Summarise any bb artifact (refuses foreign or truncated files).

    Example:  bb inspect runs/general/roadmap.h5 --json
    """
    with handled():
        info = stages.inspect_summary(file)
    if as_json:
        print_json(info)
        return
    typer.echo(f"{info['file']}: {info['stage']} artifact (schema v{info['schema_version']}, "
               f"bb {info['bb_version']}, created {info['created']}, {info['elapsed_s']:.2f} s)")
    typer.echo(f"  input hash {info['input_hash'][:16]}…")
    typer.echo("  costs as stored: for t in [0, 1] (a duration of 1 s); bb's other commands "
               "divide them by the task's path.duration")
    for k, v in info["params"].items():
        typer.echo(f"  params.{k} = {v}")
    for k, v in info["summary"].items():
        text = json.dumps(v, default=str)
        typer.echo(f"  {k}: {text if len(text) < 200 else text[:197] + '...'}")


def main() -> None:
    """The ``bb`` console script: what escapes a command's own handling still ends in one
    line.  SIGXFSZ is ignored so that a file size limit (``ulimit -f``) fails the write with
    EFBIG, reported as such, instead of killing the process."""
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        app()
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except OSError as exc:  # raised outside a command's handled() block
        try:
            fail(environment.fault(exc))
        except typer.Exit as ex:
            sys.exit(ex.exit_code)
