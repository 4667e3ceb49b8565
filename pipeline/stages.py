"""The five steps as cached stages: (task, params, upstream artifacts) -> artifact.

This is the only module that knows the order of the steps and where their files live.  Each
``run_<stage>`` returns a :class:`StageResult`; when the stage's artifact is fresh (same task,
parameters, upstream hash and schema version) it is reused and nothing is recomputed.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from threadpoolctl import threadpool_limits

from . import artifacts, homotopy, roadmap
from .characterize import SolutionSpace, SubtaskLabels, characterize
from .errors import ArtifactError, InputError
from .executors import make_executor
from .initial_paths import plan_network
from .optimize import Deformed, OptimizeResult, optimize
from .params import params_dict
from .refine import (
    Join,
    RefinedNetwork,
    all_optima,
    best_segments,
    joined_classes,
    refine_network,
)
from .segments import PathRecord, SegmentSet, deform_params, deform_segments
from .selfmotion import SelfMotionPath
from .structure import analyse
from .task import Task, load_task

STAGES = ("roadmap", "plan", "deform", "refine", "optimize")
UPSTREAM = {"plan": "roadmap", "deform": "plan", "refine": "deform", "optimize": "refine"}
Progress = Callable[[str], None]


@dataclass
class StageResult:
    stage: str
    path: Path
    summary: dict[str, Any]
    cached: bool
    elapsed_s: float


def default_run_dir(task: Task) -> Path:
    return Path("runs") / task.name


def resolve_target(target: str | Path, run_dir: str | Path | None = None) -> tuple[Task, Path]:
    """A task file or a run directory (holding ``task.yaml``) -> (task, run directory).

    A task file is copied into its run directory so later commands can be given the directory.
    """
    target = Path(target)
    if target.is_dir():
        task_file = target / "task.yaml"
        if not task_file.is_file():
            raise InputError(str(target), "is a directory without task.yaml: give a task file "
                             "or a run directory made by a bb stage")
        return load_task(task_file), Path(run_dir) if run_dir else target
    task = load_task(target)
    # the path's geometry (reach, tangencies) is checked before anything is written
    rp = task.params.roadmap
    analyse(task.path, np.asarray(task.robot.links), endpoint_tol=rp.endpoint_tol,
            tangency_tol=rp.tangency_tol)
    out = Path(run_dir) if run_dir else default_run_dir(task)
    out.mkdir(parents=True, exist_ok=True)
    dest = out / "task.yaml"
    if not dest.exists() or dest.read_text() != target.read_text():
        tmp = dest.with_suffix(".yaml.tmp")
        shutil.copyfile(target, tmp)
        tmp.replace(dest)
    return task, out


def stage_path(run_dir: Path, stage: str) -> Path:
    return Path(run_dir) / artifacts.STAGE_FILES[stage]


def stage_provenance(task: Task, run_dir: Path, stage: str) -> artifacts.Provenance:
    """Provenance of ``stage`` given the task and the upstream artifact on disk (if any)."""
    upstream = ""
    if stage in UPSTREAM:
        up = stage_path(run_dir, UPSTREAM[stage])
        try:
            upstream = artifacts.open_info(up, UPSTREAM[stage]).input_hash
        except ArtifactError:  # missing or broken upstream: stale by construction
            upstream = "<missing>"
    return artifacts.provenance(stage, task.hash(), task.stage_params(stage), upstream)


def status(task: Task, run_dir: Path) -> list[tuple[str, str, str]]:
    """(stage, state, reason) for every stage: state is fresh, stale or missing.

    A stage downstream of a stale or missing one is stale too (it would be recomputed).
    """
    out = []
    upstream_bad = None
    for stage in STAGES:
        path = stage_path(run_dir, stage)
        if stage not in artifacts.SCHEMA_VERSIONS or stage not in IMPLEMENTED:
            out.append((stage, "missing", "not implemented yet"))
            continue
        prov = stage_provenance(task, run_dir, stage)
        reason = artifacts.staleness(path, prov)
        if reason is None and upstream_bad:
            reason = f"upstream {upstream_bad} is not fresh"
        if reason is None:
            out.append((stage, "fresh", ""))
        elif reason == "missing":
            out.append((stage, "missing", f"{path.name} does not exist"))
            upstream_bad = upstream_bad or stage
        else:
            out.append((stage, "stale", reason))
            upstream_bad = upstream_bad or stage
    return out


def _cached_or_run(task: Task, run_dir: Path, stage: str, force: bool,
                   compute: Callable[[], tuple[Callable[[float], dict], dict]]) -> StageResult:
    """Reuse a fresh artifact, or compute the stage and write its artifact atomically.

    ``compute()`` returns a function elapsed -> summary and the data tree to store.
    """
    path = stage_path(run_dir, stage)
    if stage in UPSTREAM:
        _require(task, run_dir, UPSTREAM[stage])
    prov = stage_provenance(task, run_dir, stage)
    if not force and artifacts.staleness(path, prov) is None:
        info = artifacts.open_info(path, stage)
        return StageResult(stage, path, {**info.summary, "cached": True}, True, 0.0)
    start = time.perf_counter()
    summarise, data = compute()
    elapsed = time.perf_counter() - start
    summary = summarise(elapsed)
    artifacts.write_artifact(path, prov, params=task.stage_params(stage), summary=summary,
                             data=data, elapsed_s=elapsed)
    return StageResult(stage, path, {**summary, "cached": False}, False, elapsed)


@contextmanager
def _executor(jobs: int | None, kind: str = "processes", scheduler: str | None = None):
    """The executor for ``--executor``/``--jobs`` (this process single-threaded in BLAS, like
    the workers)."""
    ex = make_executor(kind, jobs, scheduler=scheduler)
    try:
        with threadpool_limits(1):
            yield ex
    finally:
        ex.close()


# -- Step 1 ------------------------------------------------------------------------------------


def run_roadmap(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
                executor: str = "processes", scheduler: str | None = None,
                progress: Progress | None = None) -> StageResult:
    """Step 1: solution-space structure and the bb-roadmap -> ``roadmap.h5``."""

    def compute():
        space = characterize(task, task.params.roadmap, progress)
        return (lambda el: roadmap_summary(space, el)), _roadmap_data(space)

    return _cached_or_run(task, run_dir, "roadmap", force, compute)


def roadmap_summary(space: SolutionSpace, elapsed: float) -> dict[str, Any]:
    st = space.structure
    return {
        "crossings": [{"t": c.t, "radius": c.radius} for c in st.crossings],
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
    }


def _roadmap_data(space: SolutionSpace) -> dict[str, Any]:
    st = space.structure
    subs = st.subtasks
    nodes = {}
    for (layer, i), p in sorted(space.nodes.items()):
        nodes[f"L{layer:02d}_{i}"] = {
            "layer": layer, "index": i, "kind": p.kind, "t": float(p.t),
            "x": np.asarray(p.x, float), "shift": np.asarray(p.shift, float),
            "psi": p.psi, "q": p.q, "tangent": p.tangent, "length": p.length,
            "max_error": float(p.max_error),
            "units": "psi: W-norm arc length; q: joint angles [rad], covering space",
        }
    connections = {
        f"subtask_{k:02d}": {f"solution_{c.solution}": {"t": c.t, "q": c.q} for c in conns}
        for k, conns in space.connections.items()
    }
    G = space.graph
    edges = sorted(G.edges(keys=True, data=True), key=lambda e: e[2])
    return {
        "structure": {
            "coregular_radii": np.array([c.radius for c in st.coregular]),
            "crossing_t": np.array([c.t for c in st.crossings]),
            "crossing_radius": np.array([c.radius for c in st.crossings]),
            "crossing_direction": np.array([c.direction for c in st.crossings], dtype=int),
            "sheet_r_lo": np.array([s.r_lo for s in st.sheets]),
            "sheet_r_hi": np.array([s.r_hi for s in st.sheets]),
            "sheet_manifolds": np.array([s.manifolds for s in st.sheets], dtype=int),
        },
        "subtasks": {
            "t0": np.array([s.t0 for s in subs]), "t1": np.array([s.t1 for s in subs]),
            "type": [s.type_name for s in subs],
            "sheet": np.array([s.sheet for s in subs], dtype=int),
            "constraint": [s.constraint.describe() if s.constraint else "" for s in subs],
            "a_solution": np.array([space.labels[s.index].a_solution for s in subs], dtype=int),
            "end_perm": np.array([space.labels[s.index].end_perm for s in subs], dtype=int),
        },
        "nodes": nodes,
        "connections": connections,
        "bb_roadmap": {
            "subtask": np.array([e[3]["subtask"] for e in edges], dtype=int),
            "number": np.array([e[3]["number"] for e in edges], dtype=int),
            "u": np.array([e[0] for e in edges], dtype=int),
            "v": np.array([e[1] for e in edges], dtype=int),
            "label": [e[3]["label"] for e in edges],
            "h_A": np.array([e[3]["h_A"] for e in edges], dtype=int),
            "h_B": np.array([e[3]["h_B"] for e in edges], dtype=int),
            "homotopy_classes": str(space.homotopy_classes),
        },
    }


def load_solution_space(task: Task, run_dir: Path) -> SolutionSpace:
    """Rebuild Step 1's result from ``roadmap.h5`` (the structure is recomputed: it is exact
    and cheap, and checked against the stored crossings)."""
    path = stage_path(run_dir, "roadmap")
    _, data = artifacts.read_data(path, "roadmap")
    p = task.params.roadmap
    st = analyse(task.path, task.robot.links, endpoint_tol=p.endpoint_tol,
                 tangency_tol=p.tangency_tol)
    stored_t = np.asarray(data["structure"]["crossing_t"])
    if len(stored_t) != len(st.crossings) or not np.allclose(
            stored_t, [c.t for c in st.crossings], atol=1e-12):
        raise artifacts.ArtifactError(f"{path}: crossings differ from the task's; rerun roadmap")
    nodes = {}
    for rec in data["nodes"].values():
        nodes[(int(rec["layer"]), int(rec["index"]))] = SelfMotionPath(
            t=float(rec["t"]), x=np.asarray(rec["x"]), psi=np.asarray(rec["psi"]),
            q=np.asarray(rec["q"]), tangent=np.asarray(rec["tangent"]), kind=str(rec["kind"]),
            shift=np.asarray(rec["shift"]), max_error=float(rec["max_error"]))
    connections = {}
    for key, rec in data.get("connections", {}).items():
        k = int(key.split("_")[1])
        connections[k] = [homotopy.ConnectionPath(j, np.asarray(rec[f"solution_{j}"]["t"]),
                                                  np.asarray(rec[f"solution_{j}"]["q"]))
                          for j in (0, 1)]
    subs = data["subtasks"]
    labels = {i: SubtaskLabels(int(subs["a_solution"][i]), tuple(int(v) for v in
                                                                 subs["end_perm"][i]))
              for i in range(len(st.subtasks))}
    specs = [roadmap.SubtaskSpec(s.kind, s.w, end_perm=labels[s.index].end_perm)
             for s in st.subtasks]
    periodic = task.boundary.kind == "periodic"
    G = roadmap.build_bb_roadmap(specs, periodic=periodic)
    n = roadmap.count_routes(G, periodic=periodic)
    layer_times = [st.subtasks[0].t0] + [s.t1 for s in st.subtasks]
    return SolutionSpace(st, nodes, layer_times, connections, labels, specs, G, n)


# -- Step 2 ------------------------------------------------------------------------------------


def run_plan(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
             executor: str = "processes", scheduler: str | None = None,
             progress: Progress | None = None) -> StageResult:
    """Step 2: initial path network (configuration roadmap) -> ``network.h5``."""

    def compute():
        space = load_solution_space(task, run_dir)
        with _executor(jobs, executor, scheduler) as ex:
            net = plan_network(task, space, task.params.plan, executor=ex,
                               progress=progress)
        return (lambda el: plan_summary(space, net, el)), _plan_data(net)

    return _cached_or_run(task, run_dir, "plan", force, compute)


def _require(task: Task, run_dir: Path, stage: str) -> None:
    """The upstream artifact must exist and be fresh before a downstream stage runs."""
    path = stage_path(run_dir, stage)
    reason = artifacts.staleness(path, stage_provenance(task, run_dir, stage))
    if reason == "missing":
        raise InputError(str(path), f"missing: run `bb {stage}` first (or `bb run`)")
    if reason is not None:
        raise InputError(str(path), f"is stale ({reason}): run `bb {stage}` first "
                         "(or `bb run`, which reruns every stale stage)")


def plan_summary(space: SolutionSpace, net, elapsed: float) -> dict[str, Any]:
    from collections import Counter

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


def _plan_data(net) -> dict[str, Any]:
    samples = {f"L{layer:02d}_{i}": {"psi": psi, "q": q}
               for (layer, i), (psi, q) in sorted(net.samples.items())}
    ps = net.paths
    offsets, ts, qs, vs = [], [], [], []
    n = 0
    for p in ps:
        if p.t is None:
            offsets.append(-1)
            continue
        offsets.append(n)
        n += len(p.t)
        ts.append(p.t)
        qs.append(p.q)
        vs.append(p.qdot)
    lengths = [0 if p.t is None else len(p.t) for p in ps]
    m = [p.measured for p in ps]
    return {
        "samples": samples,
        "paths": {
            "subtask": np.array([p.attempt.subtask for p in ps], dtype=int),
            "start_node": np.array([p.attempt.start_node for p in ps], dtype=int),
            "start_sample": np.array([p.attempt.start_sample for p in ps], dtype=int),
            "end_node": np.array([p.attempt.end_node for p in ps], dtype=int),
            "end_sample": np.array([p.attempt.end_sample for p in ps], dtype=int),
            "kind": [p.attempt.kind for p in ps],
            "planned_edge": np.array([-1 if p.attempt.planned_edge is None
                                      else p.attempt.planned_edge for p in ps], dtype=int),
            "edge": np.array([-1 if p.edge is None else p.edge for p in ps], dtype=int),
            "label": [x.label if x else "" for x in m],
            "h_A": np.array([x.h_A if x else 0 for x in m], dtype=int),
            "h_B": np.array([x.h_B if x else 0 for x in m], dtype=int),
            "status": [p.status for p in ps],
            "reason": [p.reason or "-" for p in ps],
            "cost": np.array([p.cost for p in ps]),
            "task_error": np.array([p.task_error for p in ps]),
            "gap_q": np.array([p.gap_q for p in ps]),
            "gap_qdot": np.array([p.gap_qdot for p in ps]),
            "offset": np.array(offsets, dtype=np.int64),
            "length": np.array(lengths, dtype=np.int64),
            "t": np.concatenate(ts) if ts else np.zeros(0),
            "q": np.concatenate(qs) if qs else np.zeros((0, 3)),
            "qdot": np.concatenate(vs) if vs else np.zeros((0, 3)),
            "units": "t: normalised time; q [rad]; qdot [rad per unit t]; cost: G",
        },
    }


def load_network(run_dir: Path) -> list[PathRecord]:
    """The valid initial paths of ``network.h5`` (Step 3's input)."""
    _, data = artifacts.read_data(stage_path(run_dir, "plan"), "plan")
    p = data["paths"]
    out = []
    for i, status in enumerate(p["status"]):
        if status != "ok":
            continue
        a, n = int(p["offset"][i]), int(p["length"][i])
        out.append(PathRecord(int(p["subtask"][i]), int(p["edge"][i]), int(p["start_node"][i]),
                              int(p["end_node"][i]), float(p["cost"][i]), p["t"][a:a + n],
                              p["q"][a:a + n], p["qdot"][a:a + n]))
    return out


# -- Step 3 ------------------------------------------------------------------------------------


def run_deform(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
               executor: str = "processes", scheduler: str | None = None,
               progress: Progress | None = None) -> StageResult:
    """Step 3: locally optimal sub-task segments -> ``segments.h5``."""

    def compute():
        space = load_solution_space(task, run_dir)
        records = load_network(run_dir)
        with _executor(jobs, executor, scheduler) as ex:
            segs = deform_segments(task, space, records, task.params.deform, executor=ex,
                                   progress=progress)
        return (lambda el: deform_summary(space, segs, el)), _deform_data(space, segs)

    return _cached_or_run(task, run_dir, "deform", force, compute)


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


def _deform_data(space: SolutionSpace, segs: SegmentSet) -> dict[str, Any]:
    gs = segs.segments
    offsets, ts, qs = [], [], []
    n = 0
    for g in gs:
        offsets.append(n)
        n += len(g.result.t)
        ts.append(g.result.t)
        qs.append(g.result.q)
    keys = sorted(segs.best)
    return {
        "segments": {
            "subtask": np.array([g.subtask for g in gs], dtype=int),
            "edge": np.array([g.edge for g in gs], dtype=int),
            "label": [g.label for g in gs] or ["-"],
            "start_node": np.array([g.start_node for g in gs], dtype=int),
            "end_node": np.array([g.end_node for g in gs], dtype=int),
            "cost": np.array([g.cost for g in gs]),
            "task_error": np.array([g.result.task_error for g in gs]),
            "residual": np.array([g.result.residual for g in gs]),
            "transversality": np.array([g.transversality for g in gs]),
            "on_boundary": np.array([g.result.on_boundary for g in gs], dtype=bool),
            "converged": np.array([g.result.converged for g in gs], dtype=bool),
            "sources": np.array([len(g.sources) for g in gs], dtype=int),
            "offset": np.array(offsets, dtype=np.int64),
            "length": np.array([len(g.result.t) for g in gs], dtype=np.int64),
            "t": np.concatenate(ts) if ts else np.zeros(0),
            "q": np.concatenate(qs) if qs else np.zeros((0, 3)),
            "units": "t: node times; q: node configurations [rad]; the joint path is the "
                     "not-a-knot cubic spline through them; cost: G",
        },
        "classes": {
            "subtask": np.array([k[0] for k in keys], dtype=int),
            "edge": np.array([k[1] for k in keys], dtype=int),
            "best_cost": np.array([segs.best[k] for k in keys]),
            "units": "best_cost: sub-task homotopy optimal cost (inf: no segment)",
        },
    }


def load_segments(run_dir: Path) -> tuple[list[dict], dict[tuple[int, int], float]]:
    """Segments (dicts with subtask, edge, nodes, cost, …) and per-class best costs."""
    _, data = artifacts.read_data(stage_path(run_dir, "deform"), "deform")
    s = data["segments"]
    out = []
    for i in range(len(s["cost"])):
        a, n = int(s["offset"][i]), int(s["length"][i])
        out.append({"subtask": int(s["subtask"][i]), "edge": int(s["edge"][i]),
                    "label": s["label"][i], "start_node": int(s["start_node"][i]),
                    "end_node": int(s["end_node"][i]), "cost": float(s["cost"][i]),
                    "t": s["t"][a:a + n], "q": s["q"][a:a + n]})
    c = data["classes"]
    best = {(int(k), int(e)): float(v) for k, e, v in zip(c["subtask"], c["edge"],
                                                         c["best_cost"], strict=True)}
    return out, best


def load_step2_samples(run_dir: Path) -> dict[tuple[int, int], np.ndarray]:
    """The node samples of ``network.h5`` ((layer, node) -> configurations)."""
    _, data = artifacts.read_data(stage_path(run_dir, "plan"), "plan")
    out = {}
    for name, rec in data["samples"].items():
        layer, i = name[1:].split("_")
        out[(int(layer), int(i))] = np.asarray(rec["q"])
    return out


# -- Step 4 ------------------------------------------------------------------------------------


def run_refine(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
               executor: str = "processes", scheduler: str | None = None,
               progress: Progress | None = None) -> StageResult:
    """Step 4: the refined path network -> ``refined.h5``."""

    def compute():
        space = load_solution_space(task, run_dir)
        segments, best = load_segments(run_dir)
        samples = load_step2_samples(run_dir)
        with _executor(jobs, executor, scheduler) as ex:
            net = refine_network(task, space, segments, best, samples, task.params.plan,
                                 task.params.refine, executor=ex, progress=progress)
        return (lambda el: refine_summary(space, net, el)), _refine_data(space, net)

    return _cached_or_run(task, run_dir, "refine", force, compute)


def refine_summary(space: SolutionSpace, net: RefinedNetwork, elapsed: float) -> dict[str, Any]:
    from collections import Counter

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


def _refine_data(space: SolutionSpace, net: RefinedNetwork) -> dict[str, Any]:
    kept = [net.kept[k] for k in sorted(net.kept)]
    joins = [net.joins[k] for k in sorted(net.joins)]
    offsets, ts, qs, vs, n = [], [], [], [], 0
    for j in joins:
        if not j.ok:
            offsets.append(-1)
            continue
        offsets.append(n)
        n += len(j.t)
        ts.append(j.t)
        qs.append(j.q)
        vs.append(j.qdot)
    return {
        "kept": {
            "subtask": np.array([g.subtask for g in kept], dtype=int),
            "edge": np.array([g.edge for g in kept], dtype=int),
            "cost": np.array([g.cost for g in kept]),
            "units": "the best segment of each kept class, stored in segments.h5",
        },
        "joins": {
            "subtask": np.array([j.subtask for j in joins], dtype=int),
            "prev_edge": np.array([j.prev_edge for j in joins], dtype=int),
            "edge": np.array([j.edge for j in joins], dtype=int),
            "next_edge": np.array([j.next_edge for j in joins], dtype=int),
            "status": [j.status for j in joins] or ["-"],
            "reason": [j.reason or "-" for j in joins] or ["-"],
            "kind": [j.kind or "-" for j in joins] or ["-"],
            "cost": np.array([j.cost for j in joins]),
            "task_error": np.array([j.task_error for j in joins]),
            "gap_q": np.array([j.gap_q for j in joins]),
            "gap_qdot": np.array([j.gap_qdot for j in joins]),
            "offset": np.array(offsets, dtype=np.int64),
            "length": np.array([0 if j.t is None else len(j.t) for j in joins], dtype=np.int64),
            "t": np.concatenate(ts) if ts else np.zeros(0),
            "q": np.concatenate(qs) if qs else np.zeros((0, 3)),
            "qdot": np.concatenate(vs) if vs else np.zeros((0, 3)),
            "units": "a join of sub-task j runs from the end of the best segment of class "
                     "prev_edge (sub-task j-1) to the start of the best segment of next_edge "
                     "(sub-task j+1); -1: a free task endpoint; t, q [rad], qdot",
        },
        "mapping": {
            "parity": net.parity,
            "rule": "complete class (e_0..e_K-1) -> refined route: kept k (k % 2 == parity): "
                    "best segment of (k, e_k); joined j: the join (j, e_j-1, e_j, e_j+1)",
        },
    }


def load_refined(task: Task, space: SolutionSpace, run_dir: Path) -> RefinedNetwork:
    """Rebuild Step 4's refined network from ``refined.h5`` and ``segments.h5``."""
    info, data = artifacts.read_data(stage_path(run_dir, "refine"), "refine")
    segments, best = load_segments(run_dir)
    parity = int(data["mapping"]["parity"])
    kept = best_segments(segments, best, parity)
    J = data["joins"]
    joins = {}
    for i in range(len(J["cost"])):
        a, n = int(J["offset"][i]), int(J["length"][i])
        ok = J["status"][i] == "ok"
        j = Join(int(J["subtask"][i]), int(J["prev_edge"][i]), int(J["edge"][i]),
                 int(J["next_edge"][i]), J["status"][i],
                 "" if J["reason"][i] == "-" else J["reason"][i], J["kind"][i],
                 J["t"][a:a + n] if ok else None, J["q"][a:a + n] if ok else None,
                 J["qdot"][a:a + n] if ok else None, float(J["cost"][i]),
                 float(J["task_error"][i]), float(J["gap_q"][i]), float(J["gap_qdot"][i]))
        joins[j.key] = j
    s = info.summary
    return RefinedNetwork(parity, kept, joins, {0: s["joins_needed"]["even"],
                                                1: s["joins_needed"]["odd"]},
                          s["planned_paths"], s["velocity_tol"], optima=all_optima(segments))


# -- Step 5 ------------------------------------------------------------------------------------


def checkpoint_path(run_dir: Path) -> Path:
    return Path(run_dir) / "optimal.checkpoint.h5"


def _deformed_data(items: list[Deformed]) -> dict[str, Any]:
    """Deformed paths as flat arrays (nodes concatenated, offsets per path)."""
    offsets, ts, qs, n = [], [], [], 0
    for d in items:
        offsets.append(n)
        n += len(d.t)
        ts.append(d.t)
        qs.append(d.q)
    return {
        "key": [json.dumps(list(d.key)) for d in items] or ["-"],
        "cost": np.array([d.cost for d in items]),
        "initial_cost": np.array([d.initial_cost for d in items]),
        "task_error": np.array([d.task_error for d in items]),
        "residual": np.array([d.residual for d in items]),
        "converged": np.array([d.converged for d in items], dtype=bool),
        "measured": [json.dumps(list(d.measured)) for d in items] or ["-"],
        "bc": [d.bc for d in items] or ["-"],
        "offset": np.array(offsets, dtype=np.int64),
        "length": np.array([len(d.t) for d in items], dtype=np.int64),
        "t": np.concatenate(ts) if ts else np.zeros(0),
        "q": np.concatenate(qs) if qs else np.zeros((0, 3)),
        "units": "key: [\"class\", e_0..] complete class, [\"block\", start, k, e_k..] a "
                 "start (0, 1, ..) of a block class, "
                 "[\"polish\", ..] node-doubled re-deformation; t, q: spline nodes [rad]",
    }


def _read_deformed(g: dict[str, Any]) -> dict[tuple, Deformed]:
    out = {}
    for i in range(len(g["cost"])):
        a, n = int(g["offset"][i]), int(g["length"][i])
        key = tuple(json.loads(g["key"][i]))
        out[key] = Deformed(key, np.asarray(g["t"][a:a + n]), np.asarray(g["q"][a:a + n]),
                            float(g["cost"][i]), float(g["initial_cost"][i]),
                            float(g["task_error"][i]), float(g["residual"][i]),
                            bool(g["converged"][i]), tuple(json.loads(g["measured"][i])),
                            str(g["bc"][i]))
    return out


def load_checkpoint(run_dir: Path, prov: artifacts.Provenance) -> dict[tuple, Deformed]:
    """Deformations finished by an interrupted ``bb optimize`` with the same inputs."""
    path = checkpoint_path(run_dir)
    try:
        info, data = artifacts.read_data(path, "optimize")
    except Exception:
        return {}
    if info.input_hash != prov.input_hash:
        return {}
    return _read_deformed(data["deformed"])


def run_optimize(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
                 executor: str = "processes", scheduler: str | None = None,
                 progress: Progress | None = None) -> StageResult:
    """Step 5: bounds, ordered search and the globally optimal path -> ``optimal.h5``.

    Finished deformations are checkpointed to ``optimal.checkpoint.h5`` (atomically, at most
    every ``BB_CHECKPOINT_EVERY_S`` seconds, default 2); a rerun with the same inputs resumes
    from it.  ``BB_EXIT_AFTER_CHECKPOINTS=N`` ends the process abruptly after the N-th
    checkpoint (no clean-up, like a kill): the resume test uses it."""
    say = progress or (lambda _m: None)
    checkpoint_every_s = float(os.environ.get("BB_CHECKPOINT_EVERY_S", "2"))
    exit_after = int(os.environ.get("BB_EXIT_AFTER_CHECKPOINTS", "0"))
    written = [0]

    def compute():
        space = load_solution_space(task, run_dir)
        net = load_refined(task, space, run_dir)
        _, best = load_segments(run_dir)
        prov = stage_provenance(task, run_dir, "optimize")
        done = {} if force else load_checkpoint(run_dir, prov)
        if done:
            say(f"resuming: {len(done)} deformations from {checkpoint_path(run_dir).name}")
        last = [time.perf_counter()]

        def save(items: dict, final: bool = False) -> None:
            if not final and time.perf_counter() - last[0] < checkpoint_every_s:
                return
            artifacts.write_artifact(checkpoint_path(run_dir), prov,
                                     params=task.stage_params("optimize"),
                                     summary={"checkpoint": True, "deformations": len(items)},
                                     data={"deformed": _deformed_data(list(items.values()))},
                                     elapsed_s=0.0)
            last[0] = time.perf_counter()
            written[0] += 1
            if exit_after and written[0] >= exit_after:
                os._exit(137)

        with _executor(jobs, executor, scheduler) as ex:
            res = optimize(task, space, net, best, deform_params(task.params.deform),
                           task.params.optimize, executor=ex, done=done, checkpoint=save,
                           progress=progress)
        summary = lambda el: optimize_summary(task, space, res, run_dir, el)  # noqa: E731
        return summary, _optimize_data(task, space, res)

    out = _cached_or_run(task, run_dir, "optimize", force, compute)
    if not out.cached:
        checkpoint_path(run_dir).unlink(missing_ok=True)
    return out


def _labels(space: SolutionSpace, route: tuple[int, ...]) -> list[str]:
    lab = {key: d["label"] for _, _, key, d in space.graph.edges(keys=True, data=True)}
    return [lab[(k, e)] for k, e in enumerate(route)]


def stage_times(run_dir: Path) -> dict[str, float]:
    """Compute time of every stage whose artifact exists (from its metadata)."""
    out = {}
    for stage in STAGES:
        try:
            out[stage] = round(artifacts.open_info(stage_path(run_dir, stage), stage).elapsed_s,
                               3)
        except ArtifactError:  # a stage not run (or interrupted) has no time
            continue
    return out


def optimize_summary(task: Task, space: SolutionSpace, res: OptimizeResult, run_dir: Path,
                     elapsed: float) -> dict[str, Any]:
    complete = res.complete()
    blocks = sum(1 for k in res.deformed if k[0] == "block")
    deformed = sum(1 for k in res.deformed if k[0] == "class")
    best = res.best
    ranking = [{"rank": i + 1, "cost": d.cost, "class": list(d.key[1:]),
                "heuristic_exact": bool(d.cost <= res.stop_bound)}
               for i, d in enumerate(complete[:task.params.optimize.ranking])]
    times = stage_times(run_dir)
    times["optimize"] = round(elapsed, 3)
    several = res.blocks_with_several_optima()
    reasons: dict[str, list] = {}
    for route, why in sorted(res.unbuildable_reasons.items()):
        reasons.setdefault(why, []).append(list(route))
    return {
        "homotopy_classes": res.homotopy_classes,
        "feasible_classes": res.feasible_classes,
        "first_upper_bound": res.first_upper_bound,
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
        "best_class": _labels(space, best.key[1:]) if best else None,
        "best_class_numbers": list(best.key[1:]) if best else None,
        "best_nodes": len(best.t) if best else 0,
        "left_class": sum(1 for d in complete if not d.in_class) + sum(
            1 for k, d in res.deformed.items() if k[0] == "class" and not d.in_class),
        "unbuildable_promising": len(res.unbuildable),
        "unbuildable_reasons": [{"reason": why, "classes": len(routes),
                                 "examples": routes[:5]} for why, routes in reasons.items()],
        "max_task_error": max((d.task_error for d in complete), default=0.0),
        "bound_checks": res.bound_checks,
        "resumed_deformations": res.resumed,
        "ranking": ranking,
        "stage_times": times,
        "elapsed_s": round(elapsed, 4),
    }


def sampled_path(task: Task, sp, t_range: tuple[float, float], samples: int
                 ) -> dict[str, np.ndarray]:
    """A joint path q(t) (a spline with ``derivative``) sampled uniformly: t, q, q̇, the
    end effector f(q) and the cost rate ½ q̇ᵀ W q̇."""
    t = np.linspace(*t_range, samples)
    q, v = sp(t), sp.derivative()(t)
    return {"t": t, "q": q, "qdot": v, "x": task.robot.fk(q),
            "cost_rate": 0.5 * np.einsum("ni,ij,nj->n", v, task.robot.W, v)}


def best_path_data(task: Task, space: SolutionSpace, d: Deformed, samples: int
                   ) -> dict[str, Any]:
    """A best path as stored in an artifact: its nodes, spline and dense samples."""
    sp = d.spline()
    classes = d.key[1:] if d.key[0] == "class" else d.measured
    known = len(classes) and min(classes) >= 0
    return {
        "class": np.array(classes, dtype=int),
        "labels": _labels(space, tuple(classes)) if known else ["-"],
        "cost": d.cost, "task_error": d.task_error,
        "nodes_t": d.t, "nodes_q": d.q, "spline_x": sp.x, "spline_c": sp.c,
        **sampled_path(task, sp, (d.t[0], d.t[-1]), samples),
        "units": "t normalised; q [rad] (covering space); qdot [rad per unit t]; x [m]; "
                 "cost_rate = ½ q̇ᵀ W q̇; spline_c: scipy PPoly coefficients (4, k-1, 3) "
                 "on breakpoints spline_x; class -1: a piece in no class of the roadmap",
    }


def _optimize_data(task: Task, space: SolutionSpace, res: OptimizeResult) -> dict[str, Any]:
    p = task.params.optimize
    K = len(space.structure.subtasks)  # edges per class (explicit: lists may be empty)
    out: dict[str, Any] = {}
    complete = res.complete()
    if res.best is not None:
        out["best"] = best_path_data(task, space, res.best, p.samples)
    ranked = complete[:p.ranking]
    out["ranking"] = {
        "cost": np.array([d.cost for d in ranked]),
        "class": np.array([d.key[1:] for d in ranked], dtype=int).reshape(len(ranked), K),
        "labels": [" ".join(_labels(space, d.key[1:])) for d in ranked] or ["-"],
        "initial_cost": np.array([d.initial_cost for d in ranked]),
        "heuristic_exact": np.array([d.cost <= res.stop_bound for d in ranked], dtype=bool),
        "units": "heuristic_exact: no undeformed class has a heuristic bound (a local optimum "
                 "used as a lower bound) below this cost; a proof needs bb certify",
    }
    out["search"] = {
        "lower_bound": np.array([o[0] for o in res.order]),
        "subtask_lower_bound": np.array([o[1] for o in res.order]),
        "class": np.array([o[2] for o in res.order], dtype=int).reshape(len(res.order), K),
        "upper_bounds": np.array(res.upper_bounds),
        "stop_bound": res.stop_bound, "first_upper_bound": res.first_upper_bound,
        "units": "classes in the order the search took them (bound of the search, sub-task "
                 "bound); upper_bounds after each round",
    }
    keys = sorted(res.block_bounds)
    out["block_bounds"] = {
        "key": [json.dumps(list(k)) for k in keys] or ["-"],
        "cost": np.array([res.block_bounds[k] for k in keys]),
        "units": "key: [first sub-task, edge numbers…]; cost: least free-boundary block "
                 "optimum found (over the block class's starts)",
    }
    out["deformed"] = _deformed_data([d for k, d in sorted(res.deformed.items(),
                                                            key=lambda e: str(e[0]))])
    out["polished"] = _deformed_data([d for _, d in sorted(res.polished.items(),
                                                            key=lambda e: str(e[0]))])
    return out


def load_optimal(run_dir: Path) -> tuple[artifacts.ArtifactInfo, dict[str, Any]]:
    return artifacts.read_data(stage_path(run_dir, "optimize"), "optimize")


IMPLEMENTED = {"roadmap": run_roadmap, "plan": run_plan, "deform": run_deform,
               "refine": run_refine, "optimize": run_optimize}


def inspect_summary(path: Path) -> dict[str, Any]:
    """Metadata and summary of any artifact of this project (for ``bb inspect``)."""
    info = artifacts.open_info(path)
    return {
        "file": str(path), "stage": info.stage, "schema_version": info.schema_version,
        "bb_version": info.bb_version, "created": info.created, "elapsed_s": info.elapsed_s,
        "input_hash": info.input_hash, "params": info.params, "summary": info.summary,
    }


def params_yaml(task: Task, stage: str) -> str:
    return yaml.safe_dump(params_dict(task.params.of(stage)), sort_keys=True)
