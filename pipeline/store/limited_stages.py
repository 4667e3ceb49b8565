"""Steps 2–5 of a task whose joint limits cut every self-motion manifold into arcs.

The same five artifacts as without limits, filled by :mod:`pipeline.search.limited`: in
``network.h5``, ``segments.h5`` and ``refined.h5`` a *sub-task* is one between two limit
events and an *edge* is an arc of it (a tube), labelled ``arc j.a``; ``optimal.h5`` holds
the complete deformations (kind ``arcs``, numbers = the route's arcs) with, as ``measured``
and ``class``, the class of the unlimited bb-roadmap each path lies in, so certify, export and
the figures read it as they read any run.  Each summary says ``limited: true``.

Called by :mod:`pipeline.store.stages` when the limits cut the manifolds; the tubes
are rebuilt from the limited structure (cheap and deterministic), not stored.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.deform.segments import deform_params
from pipeline.kinematics.jointpath import chord_costs
from pipeline.model.limits import LIMIT_TOL
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.roadmap.classify import classify
from pipeline.roadmap.holes import count_classes
from pipeline.search.limited import (
    TubePath,
    deform_tubes,
    optimize_routes,
    plan_tubes,
    promising_routes,
    tube_costs,
    valid_segment,
)
from pipeline.search.optimize import Deformed
from pipeline.store import records as R

if TYPE_CHECKING:
    from pipeline.store.runner import Computed, Context

MAX_ROUTES = 5000  # complete deformations Step 5 makes at most (then it says it stopped)


def is_arcs(space: SolutionSpace) -> bool:
    """Whether Steps 2–5 plan on the roadmap of arcs: limits that cut the manifolds ("arcs";
    "mixed" where some stay whole, which are nodes of it too: :mod:`pipeline.search.limited`)."""
    return space.limited is not None and space.limited.regime in ("arcs", "mixed")


def _label(j: int, a: int) -> str:
    return f"arc {j}.{a}"


# -- Step 2 --------------------------------------------------------------------------------


def compute_plan(ctx: Context, space: SolutionSpace) -> Computed:
    """One initial path through the middle of every tube -> ``network.h5``."""
    task, s = ctx.task, space.limited
    ctx.say("tubes of the roadmap of arcs")
    _, paths = plan_tubes(task, s)
    rows = []
    for p in paths:
        err = float(np.abs(task.robot.fk(p.q) - task.path.x(p.t)).max())
        rows.append({
            "subtask": p.subtask, "start_node": p.arc, "start_sample": -1, "end_node": p.arc,
            "end_sample": -1, "kind": "arc", "planned_edge": p.arc, "edge": p.arc,
            "label": _label(p.subtask, p.arc), "h_A": 0, "h_B": 0, "status": "ok",
            "reason": "", "cost": float(chord_costs(p.t, p.q, task.robot.W, task.path.drift).sum()),
            "task_error": err,
            "gap_q": 0.0, "gap_qdot": 0.0, "t": p.t, "q": p.q,
            "qdot": np.gradient(p.q, p.t, axis=0)})
    record = R.NetworkFile(samples=R.SampleTable.of([]), paths=R.PathTable.of(rows))

    def summary(el: float) -> dict[str, Any]:
        return {"limited": True, "subtasks": len(s.layers), "arcs_per_subtask": s.arcs,
                "paths": len(paths), "attempts": len(paths), "failed": 0,
                "max_task_error": max((r["task_error"] for r in rows), default=0.0),
                "elapsed_s": round(el, 4)}
    return record, summary


# -- Step 3 --------------------------------------------------------------------------------


def compute_deform(ctx: Context, space: SolutionSpace) -> Computed:
    """Every tube's path deformed with free ends inside the limits -> ``segments.h5``."""
    task, s = ctx.task, space.limited
    tb, initial = plan_tubes(task, s)  # the stored ones are these (deterministic)
    params = deform_params(task.params.deform)
    segs = deform_tubes(task, s, tb, initial, params, progress=ctx.progress)
    costs = tube_costs(s, segs, params.task_tol)
    record = R.SegmentsFile(
        segments=R.SegmentTable.of([
            {"subtask": g.subtask, "edge": g.arc, "label": _label(g.subtask, g.arc),
             "start_node": g.arc, "end_node": g.arc, "cost": g.cost,
             "task_error": g.task_error, "residual": g.residual, "transversality": 0.0,
             "on_boundary": g.on_boundary, "converged": g.converged, "sources": 1,
             "t": g.t, "q": g.q} for g in segs]),
        classes=R.ClassTable.of([{"subtask": j, "edge": a, "best_cost": float(costs[j][a])}
                                 for j in range(len(costs)) for a in range(len(costs[j]))]))

    def summary(el: float) -> dict[str, Any]:
        valid = sum(1 for g in segs if valid_segment(g, params.task_tol))
        return {"limited": True, "segments": len(segs), "tubes_with_optimum": valid,
                "tubes": len(segs),
                "tube_costs": [[None if not np.isfinite(v) else float(v) for v in c]
                               for c in costs],
                "off_tube": sum(1 for g in segs if g.measured != (g.arc,)),
                "on_limit": sum(1 for g in segs if g.on_boundary),
                "max_excursion_rad": max((g.excursion for g in segs), default=0.0),
                "max_task_error": max((g.task_error for g in segs), default=0.0),
                "elapsed_s": round(el, 4)}
    return record, summary


# -- Step 4 --------------------------------------------------------------------------------


def compute_refine(ctx: Context, space: SolutionSpace) -> Computed:
    """No joins: a route's tubes meet at their events -> ``refined.h5`` keeps every tube
    with an optimum."""
    _, rec = R.load(ctx.run_dir, "deform")
    kept = [{"subtask": int(r["subtask"]), "edge": int(r["edge"]), "cost": float(r["best_cost"])}
            for r in rec.classes.rows() if np.isfinite(r["best_cost"])]
    record = R.RefinedFile(kept=R.KeptTable.of(kept), joins=R.JoinTable.of([]),
                           mapping=R.Mapping(0, 0, 0, 0, 0.0))

    def summary(el: float) -> dict[str, Any]:
        return {"limited": True, "kept_segments": len(kept), "joins": 0,
                "elapsed_s": round(el, 4)}
    return record, summary


# -- Step 5 --------------------------------------------------------------------------------


def compute_optimize(ctx: Context, space: SolutionSpace) -> Computed:
    """Routes cheapest sub-task bound first, deformed whole -> ``optimal.h5``."""
    from pipeline.store.stages import best_path_record, class_labels

    task, s = ctx.task, space.limited
    _, rec = R.load(ctx.run_dir, "deform")
    costs = [np.full(f.count, np.inf) for f in s.layers]
    for r in rec.classes.rows():
        costs[int(r["subtask"])][int(r["edge"])] = float(r["best_cost"])
    tb, _ = plan_tubes(task, s)
    params = deform_params(task.params.deform)
    res = optimize_routes(task, s, tb, costs, params, max_routes=MAX_ROUTES,
                          progress=ctx.progress)
    start = None if task.boundary.start is None else np.array(task.boundary.start)
    end = None if task.boundary.end is None else np.array(task.boundary.end)
    n_classes = count_classes(s, boundary=task.boundary.kind, start=start, end=end)
    deformed = {route: _deformed(task, space, route, p) for route, p in res.paths.items()}
    order = res.search.order
    best = None if res.search.best is None else deformed[res.search.best]
    ranked = sorted((d for d in deformed.values() if _valid(d, res.paths, params.task_tol)),
                    key=lambda d: d.cost)
    K = len(space.structure.subtasks)
    first_ub = float(order[0][2]) if order else np.inf
    promising, promising_exact = promising_routes(task, s, tb, costs, first_ub,
                                                  task.params.optimize.count_limit)
    running = np.minimum.accumulate([c for _, _, c in order]) if order else np.zeros(0)
    record = R.OptimalFile(
        best=None if best is None else best_path_record(task, space, best,
                                                        task.params.optimize.samples),
        ranking=R.RankingTable.of([
            {"cost": d.cost, "class_": d.measured, "labels": _route_text(d.key[1:]),
             "initial_cost": d.initial_cost,
             "heuristic_exact": d.cost <= res.search.stop_bound}
            for d in ranked[:task.params.optimize.ranking]]),
        search=R.Search(
            stop_bound=res.search.stop_bound,
            first_upper_bound=first_ub,
            lower_bound=np.array([b for b, _, _ in order]),
            subtask_lower_bound=np.array([b for b, _, _ in order]),
            class_=np.array([deformed[r].measured for _, r, _ in order],
                            dtype=int).reshape(len(order), K),
            upper_bounds=running),
        block_bounds=R.BlockBoundTable.of([]),
        deformed=R.DeformedTable.of_deformed(list(deformed.values())),
        polished=R.DeformedTable.of_deformed([]))

    def summary(el: float) -> dict[str, Any]:
        b = res.best
        return {
            "limited": True,
            "homotopy_classes": n_classes,  # of limited paths: routes of the roadmap of arcs
            "unlimited_classes": int(space.homotopy_classes),
            "limited_classes": n_classes,
            "whole_manifolds": s.regime == "mixed",  # routes: windings not told apart
            "promising_classes": promising,
            "promising_exact": promising_exact,
            "first_upper_bound": first_ub,
            "deformed_classes": len(order),
            "block_deformations": 0,
            "deformed_routes": len(order),
            "capped": res.search.capped,
            "stop_bound": res.search.stop_bound,
            "best_cost": None if b is None else b.cost,
            "best_route": None if best is None else _route_text(best.key[1:]),
            "best_class": (None if best is None else
                           [_label(j, a) for j, a in enumerate(best.key[1:])]),
            "best_unlimited_class": (None if best is None or min(best.measured) < 0 else
                                     class_labels(space, best.measured)),
            "best_class_numbers": None if best is None else list(best.measured),
            "best_nodes": 0 if b is None else len(b.t),
            "best_excursion_rad": None if b is None else b.excursion,
            "max_task_error": max((p.task_error for p in res.paths.values()), default=0.0),
            "not_built": sum(1 for _, _, c in order if not np.isfinite(c)),
            "ranking": [{"rank": i + 1, "cost": d.cost, "route": _route_text(d.key[1:]),
                         "class": list(d.measured)}
                        for i, d in enumerate(ranked[:task.params.optimize.ranking])],
            "stage_times": {**ctx.stage_times(), "optimize": round(el, 3)},
            "elapsed_s": round(el, 4),
        }
    return record, summary


def _route_text(route) -> str:
    return "arcs " + "-".join(str(int(a)) for a in route)


def _valid(d: Deformed, paths: dict[tuple[int, ...], TubePath], task_tol: float) -> bool:
    p = paths[tuple(int(a) for a in d.key[1:])]
    return (p.task_error <= task_tol and p.excursion <= LIMIT_TOL
            and tuple(p.measured) == tuple(int(a) for a in d.key[1:]))


def _deformed(task, space: SolutionSpace, route: tuple[int, ...], p: TubePath) -> Deformed:
    """A complete deformation as Step 5 stores it, with the unlimited class it lies in."""
    from pipeline.deform.spline import node_spline

    sp = node_spline(p.t, p.q, task.boundary.kind)
    layer_t = space.layer_times
    measured = []
    for k in range(len(space.structure.subtasks)):
        tt = np.linspace(layer_t[k], layer_t[k + 1], max(200, 20 * len(p.t)))
        m = classify(task.robot, space, k, tt, sp(tt), node_tol=1e-5)
        measured.append(-1 if m.edge is None else m.edge)
    key = ("arcs", *(int(a) for a in route))
    return Deformed(key, p.t, p.q, p.cost, np.nan, p.task_error, p.residual, p.converged,
                    tuple(measured), task.boundary.kind)
