"""The five steps as cached stages: (task, params, upstream artifacts) -> artifact.

This is the only module that knows the order of the steps and where their files live.  Each
``run_<stage>`` returns a :class:`StageResult`; when the stage's artifact is fresh (same task,
parameters, upstream hash and schema version) it is reused and nothing is recomputed.
"""

from __future__ import annotations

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
from .errors import InputError
from .executors import make_executor
from .initial_paths import plan_network
from .params import params_dict
from .segments import PathRecord, SegmentSet, deform_segments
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
        except Exception:  # missing or broken upstream: stale by construction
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
def _executor(jobs: int | None):
    """The executor for ``--jobs`` (this process single-threaded in BLAS, like the workers)."""
    ex = make_executor("processes" if jobs != 1 else "serial", jobs)
    try:
        with threadpool_limits(1):
            yield ex
    finally:
        ex.close()


# -- Step 1 ------------------------------------------------------------------------------------


def run_roadmap(task: Task, run_dir: Path, *, force: bool = False, jobs: int | None = None,
                progress: Progress | None = None) -> StageResult:
    """Step 1: solution-space structure and the bb-roadmap -> ``roadmap.h5``."""

    def compute():
        space = characterize(task, task.params["roadmap"], progress)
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
    p = task.params["roadmap"]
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
             progress: Progress | None = None) -> StageResult:
    """Step 2: initial path network (configuration roadmap) -> ``network.h5``."""

    def compute():
        space = load_solution_space(task, run_dir)
        with _executor(jobs) as ex:
            net = plan_network(task, space, task.params["plan"], executor=ex,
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
               progress: Progress | None = None) -> StageResult:
    """Step 3: locally optimal sub-task segments -> ``segments.h5``."""

    def compute():
        space = load_solution_space(task, run_dir)
        records = load_network(run_dir)
        with _executor(jobs) as ex:
            segs = deform_segments(task, space, records, task.params["deform"], executor=ex,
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
                            "classes_covered": sum(np.isfinite(segs.best[k]) for k in keys),
                            "classes": len(keys)})
    res = [g.result for g in segs.segments]
    return {
        "segments": len(segs.segments),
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


IMPLEMENTED = {"roadmap": run_roadmap, "plan": run_plan, "deform": run_deform}


def inspect_summary(path: Path) -> dict[str, Any]:
    """Metadata and summary of any artifact of this project (for ``bb inspect``)."""
    info = artifacts.open_info(path)
    return {
        "file": str(path), "stage": info.stage, "schema_version": info.schema_version,
        "bb_version": info.bb_version, "created": info.created, "elapsed_s": info.elapsed_s,
        "input_hash": info.input_hash, "params": info.params, "summary": info.summary,
    }


def params_yaml(task: Task, stage: str) -> str:
    return yaml.safe_dump(params_dict(task.params[stage]), sort_keys=True)
