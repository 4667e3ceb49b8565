"""The five steps as computations for the runner, and their results as stored records.

Each ``compute_<step>(ctx)`` reads its upstream records, runs the step's algorithm and
returns (record, summarise); :mod:`pipeline.store.runner` decides whether to run it and writes the
record through :mod:`pipeline.store.codec`.  The ``*_record`` functions map the algorithm's results
to the layouts of :mod:`pipeline.store.records`; the loaders map stored records back to what the
next step takes.  No HDF5 here, and no knowledge of the order of the steps.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from pipeline.deform.segments import PathRecord, SegmentSet, deform_params, deform_segments
from pipeline.kinematics.jointpath import cost_rate
from pipeline.kinematics.selfmotion import SelfMotionPath
from pipeline.model.errors import ArtifactError, BBError, InputError
from pipeline.model.robots import require_planar_3r
from pipeline.model.task import Task, load_task
from pipeline.plan.initial_paths import Network, plan_network
from pipeline.refine.network import (
    Join,
    RefinedNetwork,
    all_optima,
    best_segments,
    joined_classes,
    refine_network,
)
from pipeline.roadmap import combinatorics as roadmap
from pipeline.roadmap import holes, homotopy
from pipeline.roadmap.characterize import (
    STEP1,
    SolutionSpace,
    SubtaskLabels,
    characterize,
    check_reach,
    task_structure,
)
from pipeline.roadmap.holes import analyse_limits, require_unbound
from pipeline.roadmap.structure import TaskStructure
from pipeline.search.limited import excursion
from pipeline.search.optimize import Deformed, OptimizeResult, optimize
from pipeline.store import artifacts, limited_stages
from pipeline.store import records as R
from pipeline.store.environment import require_creatable, require_writable

if TYPE_CHECKING:
    from pipeline.store.runner import Computed, Context


def default_run_dir(task: Task) -> Path:
    return Path("runs") / task.name


def resolve_target(target: str | Path, run_dir: str | Path | None = None, *,
                   create: bool = True, structure: bool = True,
                   before: Callable[[Task, Path], None] | None = None) -> tuple[Task, Path]:
    """A task file or a run directory (holding ``task.yaml``) -> (task, run directory).

    Everything about the task is checked first — the file, every value, the robot and the
    path's geometry (reach, tangencies) — so a refused task writes nothing.  Then, with
    ``create``, a task file is copied into its run directory (made if needed) so later
    commands can be given the directory; without it (commands that only read, like
    ``bb status``) nothing is made or copied.  ``before(task, run_dir)`` runs after the
    task's checks and before anything is written (a command's own checks of its options).
    ``structure=False`` checks the path's reach only, not its sheet structure: for the grid
    DP, which needs none (a path across coinciding coregular radii, e.g.).
    """
    if run_dir is not None and not str(run_dir).strip():
        raise InputError("--run-dir", "is empty: give a directory, or leave the option out "
                         "for runs/<task name>")
    if not str(target).strip():
        raise InputError("TARGET", "is empty: give a task file or a run directory")
    target = Path(target)
    if run_dir is not None and Path(run_dir).exists() and not Path(run_dir).is_dir():
        raise InputError("--run-dir", f"{run_dir} is a file, not a directory: give a "
                         "directory (it is made if missing)")
    if target.is_dir():
        task_file = target / "task.yaml"
        if task_file.exists() and not task_file.is_file():
            raise InputError(str(task_file), f"is not a file (a directory, device or pipe): "
                             f"remove it (rm -r {task_file}), then give the task file again "
                             f"(bb run TASK.yaml --run-dir {target})")
        if not task_file.is_file():
            raise InputError(str(target), "is a directory without task.yaml: give a task file "
                             "or a run directory made by a bb stage")
        task, out = load_task(task_file), Path(run_dir) if run_dir else target
        if before:
            before(task, out)
        if create and out.resolve() != target.resolve():  # a new home for this run's task
            _copy_task(task, task_file, out)
        return task, out
    task = load_task(target)
    require_planar_3r(task.robot, STEP1)
    (task_structure if structure else check_reach)(task, task.params.roadmap)
    out = Path(run_dir) if run_dir else default_run_dir(task)
    if before:
        before(task, out)
    if not create:
        return task, out
    _copy_task(task, target, out)
    return task, out


def _copy_task(task: Task, task_file: Path, out: Path) -> None:
    """The task file into ``out``/task.yaml (made if needed), atomically; a URDF robot is
    written out so the copy loads without the URDF.  A failed write (a full disk) leaves
    nothing behind, not even the directories it made."""
    if out.exists() and not out.is_dir():
        raise InputError(str(out), "is a file, not a directory: give --run-dir a directory")
    dest = out / "task.yaml"
    if dest.exists() and not dest.is_file():
        raise InputError(str(dest), f"is not a file (a directory, device or pipe) where the "
                         f"run's task file belongs: remove it (rm -r {dest}) and rerun")
    require_creatable(out)  # a full disk or read-only place: refused before anything is made
    made = missing_dirs(out)
    out.mkdir(parents=True, exist_ok=True)
    inline = task.self_contained()  # a URDF robot written out: the copy needs no other file
    text = (task_file.read_bytes() if inline is None  # the bytes load_task checked
            else yaml.safe_dump(inline, sort_keys=False, allow_unicode=True).encode())
    new = not dest.exists()
    if not dest.is_file() or dest.read_bytes() != text:
        tmp = dest.with_suffix(".yaml.tmp")
        try:
            tmp.write_bytes(text)
            tmp.replace(dest)
        except OSError:  # a full disk, say: leave nothing behind, not even the directories
            tmp.unlink(missing_ok=True)
            for d in made:
                d.rmdir()
            raise
    try:  # the copy may have taken the last free block: the stage's own probe would fail
        require_writable(out)
    except BBError:
        if new:
            dest.unlink(missing_ok=True)
            for d in made:
                d.rmdir()
        raise


def missing_dirs(path: Path) -> list[Path]:
    """The directories ``path.mkdir(parents=True)`` would make, deepest first."""
    out = []
    while not path.exists() and path != path.parent:
        out.append(path)
        path = path.parent
    return out


def checkpoint_every_s() -> float:
    """``BB_CHECKPOINT_EVERY_S`` (default 2): how often Step 5 saves its progress; a bad value
    is an InputError naming the variable (checked before any work)."""
    raw = os.environ.get("BB_CHECKPOINT_EVERY_S", "2")
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not 0 <= value <= 86400:  # NaN fails too; 0 saves after every deformation
        raise InputError("BB_CHECKPOINT_EVERY_S", f"must be a number of seconds from 0 to "
                         f"86400, got {raw[:40]!r}: fix or unset it")
    return value


def check_run_dir_task(task: Task, run_dir: Path) -> None:
    """A run directory holds one task: refuse to put another task (by name) into one that
    holds results of a task of another name, before anything is written."""
    held = Path(run_dir) / "task.yaml"
    if not held.is_file():
        return
    try:
        other = load_task(held).name
    except InputError:
        return  # a damaged copy: the task given replaces it
    if other != task.name:
        raise InputError("--run-dir", f"{run_dir} holds task {other!r}, not {task.name!r}: "
                         "give another --run-dir (or delete that directory)")


def class_labels(space: SolutionSpace, route: tuple[int, ...]) -> list[str]:
    """The edge labels of a complete class (edge numbers per sub-task)."""
    lab = {key: d["label"] for _, _, key, d in space.graph.edges(keys=True, data=True)}
    return [lab[(k, e)] for k, e in enumerate(route)]


# -- Step 1 ------------------------------------------------------------------------------------


def compute_roadmap(ctx: Context) -> Computed:
    """Step 1: solution-space structure and the bb-roadmap -> ``roadmap.h5``."""
    space = characterize(ctx.task, ctx.task.params.roadmap, ctx.progress)
    return roadmap_record(space), lambda el: roadmap_summary(space, el, ctx.task)


def roadmap_summary(space: SolutionSpace, elapsed: float, task: Task | None = None
                    ) -> dict[str, Any]:
    st = space.structure
    return {
        "crossings": [{"t": c.t, "radius": c.radius, "singular": 2 if c.double else 1}
                      for c in st.crossings],
        "sheets": [s.w for s in st.subtasks],
        "sheet_indices": [s.sheet for s in st.subtasks],
        "subtasks": [s.type_name for s in st.subtasks],
        "connection_constraints": {str(s.index): s.constraint.describe()
                                   for s in st.subtasks if s.constraint},
        "bb_nodes": len(space.nodes),
        "bb_edges": space.graph.number_of_edges(),
        "homotopy_classes": int(space.homotopy_classes),
        "max_selfmotion_error": max(float(p.max_error) for p in space.nodes.values()),
        "elapsed_s": round(elapsed, 4),
        **_limits_summary(space, task),
    }


def _limits_summary(space: SolutionSpace, task: Task | None) -> dict[str, Any]:
    """``limits``: the holes the joint limits cut (nothing without limits)."""
    if space.limited is None or task is None or task.limits is None:
        return {}
    return {"limits": holes.summary(space.limited, task.limits, task.boundary.kind,
                                    task.boundary.start and np.array(task.boundary.start),
                                    task.boundary.end and np.array(task.boundary.end))}


def roadmap_record(space: SolutionSpace) -> R.RoadmapFile:
    st = space.structure
    edges = sorted(space.graph.edges(keys=True, data=True), key=lambda e: e[2])
    return R.RoadmapFile(
        structure=R.Structure(
            coregular_radii=np.array([c.radius for c in st.coregular]),
            crossing_t=np.array([c.t for c in st.crossings]),
            crossing_radius=np.array([c.radius for c in st.crossings]),
            crossing_direction=np.array([c.direction for c in st.crossings]),
            sheet_r_lo=np.array([s.r_lo for s in st.sheets]),
            sheet_r_hi=np.array([s.r_hi for s in st.sheets]),
            sheet_manifolds=np.array([s.manifolds for s in st.sheets])),
        subtasks=R.SubtaskTable.of([
            {"t0": s.t0, "t1": s.t1, "type": s.type_name, "sheet": s.sheet,
             "constraint": s.constraint.describe() if s.constraint else "",
             "a_solution": space.labels[s.index].a_solution,
             "end_perm": space.labels[s.index].end_perm,
             "start_lobes": space.labels[s.index].start_lobes or (-1,) * 4,
             "end_lobes": space.labels[s.index].end_lobes or (-1,) * 4} for s in st.subtasks]),
        nodes=R.NodeTable.of([
            {"layer": layer, "index": i, "kind": p.kind, "t": p.t, "x": p.x, "shift": p.shift,
             "max_error": p.max_error, "psi": p.psi, "q": p.q, "tangent": p.tangent}
            for (layer, i), p in sorted(space.nodes.items())]),
        connections=R.ConnectionTable.of([
            {"subtask": k, "solution": c.solution, "t": c.t, "q": c.q}
            for k, conns in sorted(space.connections.items()) for c in conns]),
        bb_roadmap=R.EdgeTable.of([
            {"subtask": d["subtask"], "number": d["number"], "u": u, "v": v,
             "label": d["label"], "h_A": d["h_A"], "h_B": d["h_B"]} for u, v, _, d in edges],
            homotopy_classes=str(space.homotopy_classes)))


def _structure(task: Task) -> TaskStructure:
    return task_structure(task, task.params.roadmap)


def check_roadmap(ctx: Context, rec: R.RoadmapFile) -> None:
    """A roadmap record must have the crossings its task has (the runner's freshness and
    the loader below both ask this, so ``bb status`` never calls fresh what Step 2 refuses)."""
    _check_crossings(rec, _structure(ctx.task), ctx.run_dir)


def _check_crossings(rec: R.RoadmapFile, st: TaskStructure, run_dir: Path) -> None:
    stored_t = rec.structure.crossing_t
    if len(stored_t) != len(st.crossings) or not np.allclose(
            stored_t, [c.t for c in st.crossings], atol=1e-12):
        path = artifacts.stage_path(run_dir, "roadmap")
        raise ArtifactError(f"{path}: its crossings differ from the task's; recompute with "
                            f"`{artifacts.recompute_command(path)}`")


def load_solution_space(task: Task, run_dir: Path) -> SolutionSpace:
    """Rebuild Step 1's result from ``roadmap.h5`` (the structure is recomputed: it is exact
    and cheap, and checked against the stored crossings)."""
    _, rec = R.load(run_dir, "roadmap")
    st = _structure(task)
    _check_crossings(rec, st, run_dir)
    nodes = {(int(n["layer"]), int(n["index"])): SelfMotionPath(
        t=float(n["t"]), x=n["x"], psi=n["psi"], q=n["q"], tangent=n["tangent"],
        kind=n["kind"], shift=n["shift"], max_error=float(n["max_error"]))
        for n in rec.nodes.rows()}
    connections: dict[int, list[homotopy.ConnectionPath]] = {}
    for c in rec.connections.rows():
        connections.setdefault(int(c["subtask"]), []).append(
            homotopy.ConnectionPath(int(c["solution"]), c["t"], c["q"]))
    connections = {k: sorted(v, key=lambda c: c.solution) for k, v in connections.items()}
    subs = rec.subtasks
    def lobes(row: np.ndarray) -> tuple[int, int, int, int] | None:
        return None if row[0] < 0 else tuple(int(v) for v in row)

    labels = {i: SubtaskLabels(int(subs.a_solution[i]), tuple(int(v) for v in subs.end_perm[i]),
                               start_lobes=lobes(subs.start_lobes[i]),
                               end_lobes=lobes(subs.end_lobes[i]))
              for i in range(len(st.subtasks))}
    specs = [roadmap.SubtaskSpec(s.kind, s.w, end_perm=labels[s.index].end_perm,
                                 start_lobes=labels[s.index].start_lobes,
                                 end_lobes=labels[s.index].end_lobes) for s in st.subtasks]
    periodic = task.boundary.kind == "periodic"
    G = roadmap.build_bb_roadmap(specs, periodic=periodic)
    n = roadmap.count_routes(G, periodic=periodic)
    layer_times = [st.subtasks[0].t0] + [s.t1 for s in st.subtasks]
    limited = analyse_limits(task.robot.links, task.limits, task.path)  # cheap: recomputed
    return SolutionSpace(st, nodes, layer_times, connections, labels, specs, G, n, limited)


def _inside_limits(space: SolutionSpace, task: Task, what: str) -> None:
    """Steps 2–5 of the bb-roadmap plan inside joint limits only where the limits touch
    nothing; limits that cut every manifold go to :mod:`pipeline.store.limited_stages`, and
    a mix of cut and whole manifolds is refused."""
    require_unbound(space.limited, task.limits, what)


# -- Step 2 ------------------------------------------------------------------------------------


def compute_plan(ctx: Context) -> Computed:
    """Step 2: initial path network (configuration roadmap) -> ``network.h5``."""
    space = load_solution_space(ctx.task, ctx.run_dir)
    if limited_stages.is_arcs(space):  # limits that cut every manifold: the roadmap of arcs
        return limited_stages.compute_plan(ctx, space)
    _inside_limits(space, ctx.task, "Step 2 (bb plan)")
    with ctx.executor() as ex:
        net = plan_network(ctx.task, space, ctx.task.params.plan, executor=ex,
                           progress=ctx.progress)
    return network_record(net), lambda el: plan_summary(space, net, el)


def plan_summary(space: SolutionSpace, net, elapsed: float) -> dict[str, Any]:
    valid = [p for p in net.paths if p.valid]
    covered = sum(c for c, _ in net.coverage.values())
    total = sum(t for _, t in net.coverage.values())
    planned = [p for p in valid if p.attempt.planned_edge is not None]
    return {
        "coverage": covered / total if total else 1.0,
        "covered_classes": covered,
        "total_classes": total,
        "subtask_coverage": [f"{c}/{t}" for _, (c, t) in sorted(net.coverage.items())],
        "uncovered": net.uncovered,
        "paths": len(valid),
        "attempts": len(net.paths),
        "failed": len(net.paths) - len(valid),
        "failures": dict(Counter(p.status for p in net.paths if not p.valid)),
        "mismatched": sum(1 for p in planned if p.edge != p.attempt.planned_edge),
        "max_task_error": max((p.task_error for p in valid), default=0.0),
        "max_meeting_gap": max((p.gap_q for p in valid), default=0.0),
        "elapsed_s": round(elapsed, 4),
    }


def network_record(net: Network) -> R.NetworkFile:
    rows = []
    for p in net.paths:
        a, m = p.attempt, p.measured
        rows.append({
            "subtask": a.subtask, "start_node": a.start_node, "start_sample": a.start_sample,
            "end_node": a.end_node, "end_sample": a.end_sample, "kind": a.kind,
            "planned_edge": -1 if a.planned_edge is None else a.planned_edge,
            "edge": -1 if p.edge is None else p.edge, "label": m.label if m else "",
            "h_A": m.h_A if m else 0, "h_B": m.h_B if m else 0, "status": p.status,
            "reason": p.reason, "cost": p.cost, "task_error": p.task_error,
            "gap_q": p.gap_q, "gap_qdot": p.gap_qdot, "t": p.t, "q": p.q, "qdot": p.qdot})
    return R.NetworkFile(
        samples=R.SampleTable.of([{"layer": layer, "index": i, "psi": psi, "q": q}
                                  for (layer, i), (psi, q) in sorted(net.samples.items())]),
        paths=R.PathTable.of(rows))


def path_records(rec: R.NetworkFile) -> list[PathRecord]:
    """The valid initial paths of a network record (Step 3's input)."""
    return [PathRecord(int(p["subtask"]), int(p["edge"]), int(p["start_node"]),
                       int(p["end_node"]), float(p["cost"]), p["t"], p["q"], p["qdot"])
            for p in rec.paths.rows() if p["status"] == "ok"]


def node_samples(rec: R.NetworkFile) -> dict[tuple[int, int], np.ndarray]:
    """The node samples of a network record ((layer, node) -> configurations)."""
    return {(int(s["layer"]), int(s["index"])): s["q"] for s in rec.samples.rows()}


# -- Step 3 ------------------------------------------------------------------------------------


def compute_deform(ctx: Context) -> Computed:
    """Step 3: locally optimal sub-task segments -> ``segments.h5``."""
    space = load_solution_space(ctx.task, ctx.run_dir)
    if limited_stages.is_arcs(space):  # limits that cut every manifold: the roadmap of arcs
        return limited_stages.compute_deform(ctx, space)
    _inside_limits(space, ctx.task, "Step 3 (bb deform)")
    paths = path_records(R.load(ctx.run_dir, "plan")[1])
    with ctx.executor() as ex:
        segs = deform_segments(ctx.task, space, paths, ctx.task.params.deform, executor=ex,
                               progress=ctx.progress)
    return segments_record(segs), lambda el: deform_summary(space, segs, el)


def deform_summary(space: SolutionSpace, segs: SegmentSet, elapsed: float) -> dict[str, Any]:
    covered = sum(1 for v in segs.best.values() if np.isfinite(v))
    per_subtask = []
    for s in space.structure.subtasks:
        keys = [k for k in segs.best if k[0] == s.index]
        n = sum(1 for g in segs.segments if g.subtask == s.index)
        per_subtask.append({"subtask": s.index, "type": s.type_name, "segments": n,
                            "classes_covered": int(sum(np.isfinite(segs.best[k]) for k in keys)),
                            "classes": len(keys)})
    res = [g.result for g in segs.segments]
    several = _classes_with_several_optima(space, segs)
    return {
        "segments": len(segs.segments),
        "classes_with_several_optima": len(several),
        "several_optima": several[:20],
        "classes_covered": covered,
        "classes_total": len(segs.best),
        "deformed": segs.deformed,
        "jumped": len(segs.jumped),
        "unconverged": segs.unconverged,
        "on_class_boundary": sum(1 for r in res if r.on_boundary),
        "max_task_error": max((r.task_error for r in res), default=0.0),
        "max_point_error": max((r.max_point_error for r in res), default=0.0),
        "max_residual": max((r.residual for r in res), default=0.0),
        "max_transversality": max((g.transversality for g in segs.segments), default=0.0),
        "nodes": [min((len(r.t) for r in res), default=0), max((len(r.t) for r in res),
                                                               default=0)],
        "per_subtask": per_subtask,
        "elapsed_s": round(elapsed, 4),
    }


def _classes_with_several_optima(space: SolutionSpace, segs: SegmentSet) -> list[dict]:
    """Sub-task classes with more than one distinct local optimum, widest cost spread first.

    Their best optimum found stands in for the class optimum in Step 5's (heuristic) bounds;
    where optima disagree, an unfound one could be cheaper still."""
    by_class: dict[tuple[int, int], list[float]] = {}
    for g in segs.segments:
        by_class.setdefault((g.subtask, g.edge), []).append(g.cost)
    lab = {key: d["label"] for _, _, key, d in space.graph.edges(keys=True, data=True)}
    out = [{"subtask": k, "edge": e, "label": lab[(k, e)], "optima": len(c),
            "costs": sorted(c), "spread": (max(c) - min(c)) / max(min(c), 1e-300)}
           for (k, e), c in by_class.items() if len(c) > 1]
    return sorted(out, key=lambda r: -r["spread"])


def segments_record(segs: SegmentSet) -> R.SegmentsFile:
    keys = sorted(segs.best)
    return R.SegmentsFile(
        segments=R.SegmentTable.of([
            {"subtask": g.subtask, "edge": g.edge, "label": g.label, "start_node": g.start_node,
             "end_node": g.end_node, "cost": g.cost, "task_error": g.result.task_error,
             "residual": g.result.residual, "transversality": g.transversality,
             "on_boundary": g.result.on_boundary, "converged": g.result.converged,
             "sources": len(g.sources), "t": g.result.t, "q": g.result.q}
            for g in segs.segments]),
        classes=R.ClassTable.of([{"subtask": k, "edge": e, "best_cost": segs.best[(k, e)]}
                                 for k, e in keys]))


def segment_dicts(rec: R.SegmentsFile) -> list[dict[str, Any]]:
    """Step 3's segments as Step 4 takes them (subtask, edge, label, nodes, cost, t, q)."""
    return [{"subtask": int(s["subtask"]), "edge": int(s["edge"]), "label": s["label"],
             "start_node": int(s["start_node"]), "end_node": int(s["end_node"]),
             "cost": float(s["cost"]), "t": s["t"], "q": s["q"]}
            for s in rec.segments.rows()]


def best_costs(rec: R.SegmentsFile) -> dict[tuple[int, int], float]:
    """Each sub-task class's best cost (inf: no segment)."""
    c = rec.classes
    return {(int(k), int(e)): float(v)
            for k, e, v in zip(c.subtask, c.edge, c.best_cost, strict=True)}


# -- Step 4 ------------------------------------------------------------------------------------


def compute_refine(ctx: Context) -> Computed:
    """Step 4: the refined path network -> ``refined.h5``."""
    task = ctx.task
    space = load_solution_space(task, ctx.run_dir)
    if limited_stages.is_arcs(space):  # limits that cut every manifold: the roadmap of arcs
        return limited_stages.compute_refine(ctx, space)
    _inside_limits(space, task, "Step 4 (bb refine)")
    segs = R.load(ctx.run_dir, "deform")[1]
    samples = node_samples(R.load(ctx.run_dir, "plan")[1])
    with ctx.executor() as ex:
        net = refine_network(task, space, segment_dicts(segs), best_costs(segs), samples,
                             task.params.plan, task.params.refine, executor=ex,
                             progress=ctx.progress)
    return refined_record(net), lambda el: refine_summary(space, net, el)


def refine_summary(space: SolutionSpace, net: RefinedNetwork, elapsed: float) -> dict[str, Any]:
    joins = list(net.joins.values())
    ok = [j for j in joins if j.ok]
    K = len(space.structure.subtasks)
    return {
        "parity": "even" if net.parity == 0 else "odd",
        "kept_subtasks": [k for k in range(K) if net.is_kept(k)],
        "joined_subtasks": [k for k in range(K) if not net.is_kept(k)],
        "joins_needed": {"even": net.triples[0], "odd": net.triples[1]},
        "planned_paths": net.attempts,
        "joins": len(joins),
        "joins_ok": len(ok),
        "joins_failed": len(joins) - len(ok),
        "failures": dict(Counter(j.reason for j in joins if not j.ok)),
        "kept_segments": len(net.kept),
        "homotopy_classes": int(space.homotopy_classes),
        "joined_classes": joined_classes(space, net),
        "max_position_gap": max((j.gap_q for j in ok), default=0.0),
        "max_velocity_gap": max((j.gap_qdot for j in ok), default=0.0),
        "velocity_tol": net.velocity_tol,
        "velocity_gaps_above_tol": sum(1 for j in ok if j.gap_qdot > net.velocity_tol),
        "max_task_error": max((j.task_error for j in ok), default=0.0),
        "elapsed_s": round(elapsed, 4),
    }


def refined_record(net: RefinedNetwork) -> R.RefinedFile:
    kept = [net.kept[k] for k in sorted(net.kept)]
    joins = [net.joins[k] for k in sorted(net.joins)]
    return R.RefinedFile(
        kept=R.KeptTable.of([{"subtask": g.subtask, "edge": g.edge, "cost": g.cost}
                             for g in kept]),
        joins=R.JoinTable.of([
            {"subtask": j.subtask, "prev_edge": j.prev_edge, "edge": j.edge,
             "next_edge": j.next_edge, "status": R.JoinStatus(j.status), "reason": j.reason,
             "kind": j.kind, "cost": j.cost, "task_error": j.task_error, "gap_q": j.gap_q,
             "gap_qdot": j.gap_qdot, "t": j.t if j.ok else None, "q": j.q if j.ok else None,
             "qdot": j.qdot if j.ok else None} for j in joins]),
        mapping=R.Mapping(net.parity, net.triples[0], net.triples[1], net.attempts,
                          net.velocity_tol))


def load_refined(run_dir: Path) -> tuple[RefinedNetwork, dict[tuple[int, int], float]]:
    """Step 4's refined network (from ``refined.h5`` and ``segments.h5``) and Step 3's best
    cost of every sub-task class."""
    rec = R.load(run_dir, "refine")[1]
    segs = R.load(run_dir, "deform")[1]
    segments, best = segment_dicts(segs), best_costs(segs)
    m = rec.mapping
    joins = {}
    for r in rec.joins.rows():
        ok = r["status"] is R.JoinStatus.OK
        j = Join(int(r["subtask"]), int(r["prev_edge"]), int(r["edge"]), int(r["next_edge"]),
                 r["status"].value, r["reason"], r["kind"], r["t"] if ok else None,
                 r["q"] if ok else None, r["qdot"] if ok else None, float(r["cost"]),
                 float(r["task_error"]), float(r["gap_q"]), float(r["gap_qdot"]))
        joins[j.key] = j
    net = RefinedNetwork(m.parity, best_segments(segments, best, m.parity), joins,
                         {0: m.joins_needed_even, 1: m.joins_needed_odd}, m.planned_paths,
                         m.velocity_tol, optima=all_optima(segments))
    return net, best


# -- Step 5 ------------------------------------------------------------------------------------


def checkpoint_path(run_dir: Path) -> Path:
    return Path(run_dir) / "optimal.checkpoint.h5"


def load_checkpoint(run_dir: Path, prov: artifacts.Provenance) -> dict[tuple, Deformed]:
    """Deformations finished by an interrupted ``bb optimize`` with the same inputs (none
    when the checkpoint is missing, damaged, of another schema or of other inputs)."""
    try:
        info, rec = artifacts.read_artifact(checkpoint_path(run_dir), R.CheckpointFile,
                                            "optimize")
    except ArtifactError:
        return {}
    if info.input_hash != prov.input_hash:
        return {}
    return rec.deformed.deformed()


def compute_optimize(ctx: Context) -> Computed:
    """Step 5: bounds, ordered search and the globally optimal path -> ``optimal.h5``.

    Finished deformations are checkpointed to ``optimal.checkpoint.h5`` (atomically, at most
    every ``BB_CHECKPOINT_EVERY_S`` seconds, default 2); a rerun with the same inputs resumes
    from it."""
    task, run_dir, prov = ctx.task, ctx.run_dir, ctx.prov
    if prov is None:
        raise RuntimeError("compute_optimize runs under pipeline.store.runner, which sets ctx.prov")
    save_every_s = checkpoint_every_s()
    space = load_solution_space(task, run_dir)
    if limited_stages.is_arcs(space):  # limits that cut every manifold: the roadmap of arcs
        return limited_stages.compute_optimize(ctx, space)
    _inside_limits(space, task, "Step 5 (bb optimize)")
    net, best = load_refined(run_dir)
    done = {} if ctx.force else load_checkpoint(run_dir, prov)
    if done:
        ctx.say(f"resuming: {len(done)} deformations from {checkpoint_path(run_dir).name}")
    last = [time.perf_counter()]

    def save(items: dict, final: bool = False) -> None:
        if not final and time.perf_counter() - last[0] < save_every_s:
            return
        artifacts.write_artifact(
            checkpoint_path(run_dir), prov, params=task.stage_params("optimize"),
            summary={"checkpoint": True, "deformations": len(items)},
            record=R.CheckpointFile(R.DeformedTable.of_deformed(list(items.values()))),
            elapsed_s=0.0)
        last[0] = time.perf_counter()

    with ctx.executor() as ex:
        res = optimize(task, space, net, best, deform_params(task.params.deform),
                       task.params.optimize, executor=ex, done=done, checkpoint=save,
                       progress=ctx.progress)
    summarise = lambda el: optimize_summary(task, space, res, ctx.stage_times(), el)  # noqa: E731
    return optimal_record(task, space, res), summarise


def finish_optimize(ctx: Context) -> None:
    """Once ``optimal.h5`` is written its checkpoint has served."""
    checkpoint_path(ctx.run_dir).unlink(missing_ok=True)


def optimize_summary(task: Task, space: SolutionSpace, res: OptimizeResult,
                     times: dict[str, float], elapsed: float) -> dict[str, Any]:
    """Step 5's summary; ``times`` are the other steps' compute times."""
    complete = res.complete()
    blocks = sum(1 for k in res.deformed if k[0] == "block")
    # classes the search deformed (a class only the DP seed's path was deformed in is not one)
    deformed = sum(1 for k in res.deformed if k[0] == "class") - int(
        res.seed.get("taken", False) and not res.seed.get("searched", True))
    best = res.best
    ranking = [{"rank": i + 1, "cost": d.cost, "class": list(d.key[1:]),
                "heuristic_exact": bool(d.cost <= res.stop_bound)}
               for i, d in enumerate(complete[:task.params.optimize.ranking])]
    times = {**times, "optimize": round(elapsed, 3)}
    several = res.blocks_with_several_optima()
    reasons: dict[str, list] = {}
    for route, why in sorted(res.unbuildable_reasons.items()):
        reasons.setdefault(why, []).append(list(route))
    return {
        "homotopy_classes": res.homotopy_classes,
        "feasible_classes": res.feasible_classes,
        "first_upper_bound": res.first_upper_bound,
        "upper_bound_seed": res.seed,
        "promising_classes": res.promising,
        "promising_exact": res.promising_exact,
        "deformed_classes": deformed,
        "block_deformations": blocks,
        "block_level": res.block_level,
        "block_extra_starts": sum(1 for k in res.deformed if k[0] == "block" and k[1] > 0),
        "blocks_with_several_optima": len(several),
        "several_optima_widest": [{"block": list(bk), "spread": spread, "costs": costs,
                                   "starts": [list(k) for k, _ in res.block_optima[bk]]}
                                  for spread, bk, costs in several[:20]],
        "needed_with_subtask_bounds": res.needed_with_subtask_bounds,
        "deformations_saved": res.needed_with_subtask_bounds - deformed - blocks,
        "search_rounds": max(len(res.upper_bounds) - 1, 0),
        "stop_bound": res.stop_bound,
        "best_cost": best.cost if best else None,
        "best_class": class_labels(space, best.key[1:]) if best else None,
        "best_class_numbers": list(best.key[1:]) if best else None,
        "best_nodes": len(best.t) if best else 0,
        "left_class": sum(1 for d in complete if not d.in_class) + sum(
            1 for k, d in res.deformed.items() if k[0] == "class" and not d.in_class),
        "unbuildable_promising": len(res.unbuildable),
        "unbuildable_reasons": [{"reason": why, "classes": len(routes),
                                 "examples": routes[:5]} for why, routes in reasons.items()],
        "max_task_error": max((d.task_error for d in complete), default=0.0),
        **_best_inside_limits(task, best),
        "bound_checks": res.bound_checks,
        "resumed_deformations": res.resumed,
        "ranking": ranking,
        "stage_times": times,
        "elapsed_s": round(elapsed, 4),
    }


def _best_inside_limits(task: Task, best: Deformed | None) -> dict[str, Any]:
    """With joint limits the limits touch nowhere (else Step 5 ran on the arcs): the best
    path's largest excursion outside them on a mesh 200× its nodes, which must be 0."""
    if task.limits is None or best is None:
        return {}
    return {"best_excursion_rad": excursion(task, best)}


def sampled_path(task: Task, sp, t_range: tuple[float, float], samples: int | np.ndarray
                 ) -> dict[str, np.ndarray]:
    """A joint path q(t) (a spline with ``derivative``) sampled uniformly over ``t_range``
    (``samples`` points) or at the normalised times ``samples``: t, q, q̇, q̈, the end
    effector f(q) and the cost rate ½ q̇ᵀ W q̇."""
    t = np.linspace(*t_range, samples) if np.ndim(samples) == 0 else np.asarray(samples, float)
    q, v, a = sp(t), sp.derivative()(t), sp.derivative(2)(t)
    return {"t": t, "q": q, "qdot": v, "qddot": a, "x": task.robot.fk(q),
            "cost_rate": cost_rate(t, v, task.robot.W, task.path.drift)}


def best_path_record(task: Task, space: SolutionSpace, d: Deformed, samples: int
                     ) -> R.BestPath:
    """A best path as stored in an artifact: its nodes, spline and dense samples."""
    sp = d.spline()
    classes = d.key[1:] if d.key[0] == "class" else d.measured
    known = len(classes) and min(classes) >= 0
    s = sampled_path(task, sp, (d.t[0], d.t[-1]), samples)
    return R.BestPath(cost=d.cost, task_error=d.task_error,
                      labels=class_labels(space, tuple(classes)) if known else [],
                      class_=np.array(classes, dtype=int), nodes_t=d.t, nodes_q=d.q,
                      spline_x=sp.x, spline_c=sp.c, t=s["t"], q=s["q"], qdot=s["qdot"],
                      x=s["x"], cost_rate=s["cost_rate"])


def optimal_record(task: Task, space: SolutionSpace, res: OptimizeResult) -> R.OptimalFile:
    p = task.params.optimize
    K = len(space.structure.subtasks)  # edges per class (explicit: lists may be empty)
    ranked = res.complete()[:p.ranking]
    by_key = lambda items: [d for _, d in sorted(items, key=lambda e: str(e[0]))]  # noqa: E731
    return R.OptimalFile(
        best=None if res.best is None else best_path_record(task, space, res.best, p.samples),
        ranking=R.RankingTable.of([
            {"cost": d.cost, "class_": d.key[1:], "labels": " ".join(class_labels(space,
                                                                                 d.key[1:])),
             "initial_cost": d.initial_cost, "heuristic_exact": d.cost <= res.stop_bound}
            for d in ranked]),
        search=R.Search(
            stop_bound=res.stop_bound, first_upper_bound=res.first_upper_bound,
            lower_bound=np.array([o[0] for o in res.order]),
            subtask_lower_bound=np.array([o[1] for o in res.order]),
            class_=np.array([o[2] for o in res.order], dtype=int).reshape(len(res.order), K),
            upper_bounds=np.array(res.upper_bounds)),
        block_bounds=R.BlockBoundTable.of([{"block": np.array(k, dtype=np.int64),
                                            "cost": res.block_bounds[k]}
                                           for k in sorted(res.block_bounds)]),
        deformed=R.DeformedTable.of_deformed(by_key(res.deformed.items())),
        polished=R.DeformedTable.of_deformed(by_key(res.polished.items())))


def inspect_summary(path: Path) -> dict[str, Any]:
    """Metadata and summary of any artifact of this project (for ``bb inspect``)."""
    path = Path(path)
    if path.is_dir():
        found = sorted(p.name for p in path.glob("*.h5"))
        hint = (f"artifacts there: {', '.join(found)}" if found
                else "it holds no .h5 artifacts; `bb status` shows a run directory's stages")
        raise InputError(str(path), f"is a directory, not an artifact: give one file ({hint})")
    info = artifacts.open_info(path)
    return {
        "file": str(path), "stage": info.stage, "schema_version": info.schema_version,
        "bb_version": info.bb_version, "created": info.created, "elapsed_s": info.elapsed_s,
        "input_hash": info.input_hash, "params": info.params, "summary": info.summary,
    }
