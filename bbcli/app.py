"""``bb``: parse arguments, call a stage, print or plot.  No algorithm here."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from contextlib import contextmanager
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from pipeline import __version__, stages
from pipeline.errors import BBError

app = typer.Typer(
    name="bb",
    help=(
        "Globally optimal path planning for manipulators with one degree of redundancy "
        "(the bifurcation branch algorithm).\n\n"
        "Five cached stages, each reading and writing HDF5 artifacts in a run directory "
        "(default runs/<task name>/): roadmap -> plan -> deform -> refine -> optimize.\n\n"
        "Example:  bb roadmap tasks/general.yaml"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)

TargetArg = Annotated[str, typer.Argument(help="A task YAML file, or a run directory that holds "
                                          "task.yaml.", metavar="TASK.yaml|RUN_DIR")]
RunDirOpt = Annotated[Path | None, typer.Option("--run-dir", help="Where artifacts go "
                                                "(default runs/<task name>/).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Recompute even when the artifact is "
                                        "fresh.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of text.")]
JobsOpt = Annotated[int | None, typer.Option("--jobs", "-j", min=1, help="Worker processes "
                                             "(default: all cores; 1 runs serially). Results "
                                             "are identical for any value.")]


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
    try:
        yield
    except BBError as exc:
        fail(exc)


@contextmanager
def progress_line(enabled: bool):
    """A spinner with the stage's latest message on stderr (silent with --json or no TTY)."""
    if not enabled or not err_console.is_terminal:
        yield lambda _msg: None
        return
    with err_console.status("working…") as st:
        yield lambda msg: st.update(msg)


def fmt_radius(r: float) -> str:
    f = Fraction(r).limit_denominator(60)
    return f"{f} ({r:.4f})" if abs(float(f) - r) < 1e-9 else f"{r:.6f}"


def print_json(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=2, default=str, ensure_ascii=False))


def _print_roadmap(summary: dict, path: Path, cached: bool) -> None:
    how = "reused (fresh)" if cached else f"computed in {summary['elapsed_s']:.2f} s"
    typer.echo(f"roadmap  {path}  [{how}]")
    cr = summary["crossings"]
    typer.echo(f"  crossings        {len(cr)}")
    for c in cr:
        typer.echo(f"    t = {c['t']:.6f}   r = {fmt_radius(c['radius'])}")
    typer.echo(f"  sheet manifolds  {' '.join(str(s) for s in summary['sheets'])}")
    typer.echo(f"  sub-tasks        {' '.join(summary['subtasks'])}")
    for k, text in summary.get("connection_constraints", {}).items():
        typer.echo(f"    connection paths of sub-task {k}: {text}")
    typer.echo(f"  bb-roadmap       {summary['bb_nodes']} nodes, {summary['bb_edges']} edges")
    typer.echo(f"  homotopy classes {summary['homotopy_classes']:,}")


def _run_stage(fn: Callable, target: str, run_dir: Path | None, force: bool, as_json: bool,
               jobs: int | None = None):
    with handled():
        task, rd = stages.resolve_target(target, run_dir)
        with progress_line(not as_json) as say:
            return fn(task, rd, force=force, jobs=jobs, progress=say)


def _stage_command(fn: Callable, printer: Callable, target: str, run_dir: Path | None,
                   force: bool, as_json: bool, jobs: int | None = None) -> None:
    res = _run_stage(fn, target, run_dir, force, as_json, jobs)
    if as_json:
        print_json(res.summary)
    else:
        printer(res.summary, res.path, res.cached)


def _print_plan(summary: dict, path: Path, cached: bool) -> None:
    how = "reused (fresh)" if cached else f"computed in {summary['elapsed_s']:.2f} s"
    typer.echo(f"plan     {path}  [{how}]")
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


@app.command("roadmap")
def roadmap_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
                as_json: JsonOpt = False) -> None:
    """Step 1: find the coregular crossings, trace every bb-node self-motion and connection
    path, and build the bb-roadmap (-> roadmap.h5).

    Example:  bb roadmap tasks/general.yaml --json
    """
    _stage_command(stages.run_roadmap, _print_roadmap, target, run_dir, force, as_json)


@app.command("plan")
def plan_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
             jobs: JobsOpt = None, as_json: JsonOpt = False) -> None:
    """Step 2: sample every bb-node, join start and end samples of every sub-task class with
    the bi-directional planner, measure each path's class (-> network.h5).

    Needs roadmap.h5 (run `bb roadmap` first, or `bb run`).

    Example:  bb plan runs/general --jobs 2
    """
    _stage_command(stages.run_plan, _print_plan, target, run_dir, force, as_json, jobs)


def _print_deform(summary: dict, path: Path, cached: bool) -> None:
    how = "reused (fresh)" if cached else f"computed in {summary['elapsed_s']:.2f} s"
    typer.echo(f"deform   {path}  [{how}]")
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


PRINTERS = {"roadmap": _print_roadmap, "plan": _print_plan, "deform": _print_deform}


@app.command("deform")
def deform_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
               jobs: JobsOpt = None, as_json: JsonOpt = False) -> None:
    """Step 3: deform every initial sub-task path into a locally optimal segment with free
    boundary conditions, merge duplicates, and record each class's best cost (-> segments.h5).

    Needs network.h5 (run `bb plan` first, or `bb run`).

    Example:  bb deform runs/task2 --json
    """
    _stage_command(stages.run_deform, _print_deform, target, run_dir, force, as_json, jobs)


@app.command("run")
def run_cmd(target: TargetArg, run_dir: RunDirOpt = None, force: ForceOpt = False,
            jobs: JobsOpt = None, as_json: JsonOpt = False) -> None:
    """Run every stale stage in order, skipping fresh ones, and print a summary.

    Example:  bb run tasks/task2.yaml
    """
    results = {}
    with handled():
        task, rd = stages.resolve_target(target, run_dir)
        with progress_line(not as_json) as say:
            for name, fn in stages.IMPLEMENTED.items():
                results[name] = fn(task, rd, force=force, jobs=jobs, progress=say)
    if as_json:
        print_json({name: r.summary for name, r in results.items()})
        return
    for name, r in results.items():
        PRINTERS[name](r.summary, r.path, r.cached)


@app.command("status")
def status_cmd(target: TargetArg, run_dir: RunDirOpt = None, as_json: JsonOpt = False) -> None:
    """List every stage as fresh, stale (and why) or missing; exit 1 unless all are fresh.

    Example:  bb status runs/general
    """
    with handled():
        task, rd = stages.resolve_target(target, run_dir)
        rows = stages.status(task, rd)
    if as_json:
        print_json({"run_dir": str(rd), "stages": [{"stage": s, "state": st, "reason": r}
                                                   for s, st, r in rows]})
    else:
        typer.echo(f"run directory {rd}")
        for s, st, r in rows:
            typer.echo(f"  {s:<9} {st:<8} {r}")
    raise typer.Exit(0 if all(st == "fresh" for _, st, _ in rows) else 1)


@app.command("inspect")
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
    for k, v in info["params"].items():
        typer.echo(f"  params.{k} = {v}")
    for k, v in info["summary"].items():
        text = json.dumps(v, default=str)
        typer.echo(f"  {k}: {text if len(text) < 200 else text[:197] + '...'}")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
