"""Work on top of the five steps: the certified lower bound and the baselines (multi-start,
grid DP) as computations for :mod:`pipeline.store.runner`, exporting a path, and the comparison
table.  The algorithms are in :mod:`pipeline.certify.bound`, :mod:`pipeline.certify.repair`,
:mod:`pipeline.baselines.multistart` and :mod:`pipeline.baselines.grid_dp`; what is stored is
declared in :mod:`pipeline.store.records`."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.interpolate import PPoly

from pipeline.baselines.grid_dp import GRID_DP, grid_dp, periodic_dp_work
from pipeline.baselines.multistart import MultiStartResult, multistart
from pipeline.certify.bound import CERTIFY, Certificate, cheapest_path, chord_cost
from pipeline.certify.limited import path_violation
from pipeline.certify.repair import Repaired, certify_with_repair
from pipeline.deform.segments import deform_params
from pipeline.model import units
from pipeline.model.errors import InputError
from pipeline.model.limits import JointLimits
from pipeline.model.params import CertifyParams, params_dict
from pipeline.model.robots import require_planar_3r
from pipeline.model.task import Task
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.store import artifacts
from pipeline.store import records as R
from pipeline.store.stages import best_path_record, class_labels, load_solution_space, sampled_path

if TYPE_CHECKING:
    from pipeline.store.runner import Computed, Context


def repaired_best(run_dir: Path) -> R.BestPath | None:
    """The best path found by certificate-guided repair (``certificate.h5``'s ``best/``),
    when the certificate exists, belongs to the current ``optimal.h5`` and holds one."""
    if not artifacts.stage_path(run_dir, "certify").is_file():
        return None
    info, rec = R.load(run_dir, "certify")
    return rec.best if _made_from_current_optimum(info, run_dir) else None


def _made_from_current_optimum(info: artifacts.ArtifactInfo, run_dir: Path) -> bool:
    """Whether a certificate (its metadata) was made from the ``optimal.h5`` there now."""
    return info.upstream_hash == artifacts.open_info(
        artifacts.stage_path(run_dir, "optimize"), "optimize").input_hash


def require_current_certificate(run_dir: Path) -> None:
    """Refuse a ``certificate.h5`` that was not made from the current ``optimal.h5`` (its
    own parameters may differ: a certificate under ``--gap`` is still this run's)."""
    path = artifacts.stage_path(run_dir, "certify")
    if not _made_from_current_optimum(artifacts.open_info(path, "certify"), run_dir):
        raise InputError(str(path), "was made from other Step 5 results than optimal.h5 "
                         "holds now: run `bb certify` again (or `bb run`)")


def _stored_best(task: Task, best: R.BestPath, samples: int | np.ndarray, source: str
                 ) -> dict[str, Any]:
    """A stored best path (repair's, or a quick run's) as :func:`ranked_path` gives it, rank 1."""
    sp = PPoly(best.spline_c, best.spline_x)
    return {**sampled_path(task, sp, (0.0, 1.0), samples), "cost": best.cost, "rank": 1,
            "class": [int(e) for e in best.class_], "labels": best.labels, "task": task.name,
            "source": source}


def ranked_path(task: Task, run_dir: Path, rank: int = 1, samples: int | np.ndarray = 2001,
                source: str = "optimize") -> dict[str, Any]:
    """The rank-th best complete path sampled densely (``samples`` points, or at the given
    normalised times): t, q, q̇, q̈, x and the cost rate ½ q̇ᵀ W q̇, with its class and cost
    (for export to controllers and tools; in normalised time, D = 1).

    Rank 1 is the best path known.  When the certificate's repair found a path cheaper than
    Step 5's, that path is rank 1 and Step 5's ranking follows it (rank K + 1 is Step 5's
    K-th, so every path stays exportable); otherwise the ranks are Step 5's.  ``source``
    "quick": the best path of ``quick.h5`` (``bb quick``, no ranking: rank 1 only)."""
    from pipeline.deform.spline import node_spline

    if source == "quick":
        if rank != 1:
            raise InputError("--rank", f"must be 1 for a quick run (quick.h5 holds one path, "
                             f"no ranking: `bb run` makes Step 5's), got {rank}")
        return _stored_best(task, R.load(run_dir, "quick")[1].best, samples, "quick")
    _, rec = R.load(run_dir, "optimize")
    ranking = rec.ranking
    fixed = repaired_best(run_dir)
    shift = int(fixed is not None)
    if fixed is not None and rank == 1:
        return _stored_best(task, fixed, samples, "repair")
    if len(ranking) + shift == 0:
        raise InputError(str(run_dir / "optimal.h5"), "holds no complete path: Step 5 could "
                         "not build one (see `bb optimize` and `bb refine`'s summaries), so "
                         "there is nothing to export or plot")
    if not 1 <= rank - shift <= len(ranking):
        raise InputError("--rank", f"must be between 1 and {len(ranking) + shift} (the "
                         f"ranking of {run_dir / 'optimal.h5'}"
                         f"{' after the repaired best path' if shift else ''}), got {rank}")
    k = rank - shift  # Step 5's rank
    cls = [int(e) for e in ranking.class_[k - 1]]
    paths = {**rec.deformed.deformed(), **rec.polished.deformed()}
    key = ("polish", *cls) if ("polish", *cls) in paths else ("class", *cls)
    label = ranking.labels[k - 1]
    if label.startswith("arcs "):  # inside cutting joint limits: keyed by its route of arcs
        key = ("arcs", *(int(a) for a in label[5:].split("-")))
    d = paths[key]
    sp = node_spline(d.t, d.q, d.bc)
    return {**sampled_path(task, sp, (d.t[0], d.t[-1]), samples),
            "cost": float(ranking.cost[k - 1]), "rank": rank, "class": cls,
            "labels": ranking.labels[k - 1].split(" "), "task": task.name,
            "source": "optimize", "optimize_rank": k}


def robot_view(task: Task, path_data: dict[str, Any]) -> dict[str, Any]:
    """A sampled path in the robot's own joints: for a 4R pose task
    (:mod:`pipeline.model.pose`) q and q̇ get the fourth joint (q₄ = φ − Σqᵢ) and x is the end
    effector, not the wrist the algorithm planned for; a URDF robot's angles are in its own
    zeros and directions (:class:`~pipeline.model.urdf.JointMap`), with its joint names.  The
    cost rate is the same either way (both maps are exact)."""
    out = dict(path_data)
    if task.pose is not None:
        pose = task.pose
        t = np.asarray(path_data["t"], dtype=float)
        q = pose.joints(path_data["q"], t)
        out.update(q=q, qdot=pose.joint_rates(path_data["qdot"], t),
                   qddot=pose.joint_rates(path_data["qddot"], t, order=2), x=pose.arm.fk(q),
                   wrist_x=path_data["x"], orientation=np.asarray(pose.phi(t)) if pose.varying
                   else pose.orientation)
    if task.joints is not None:  # the robot's own zeros and directions (a URDF robot)
        rates = task.joints.rates_to_robot
        out.update(q=task.joints.to_robot(out["q"]), qdot=rates(out["qdot"]),
                   qddot=rates(out["qddot"]), joint_names=list(task.joints.names))
    return out


# -- multi-start --------------------------------------------------------------------------------


def check_multistart(ctx: Context) -> None:
    starts = ctx.options["starts"]
    if starts < 1:
        raise InputError("--starts", f"must be a positive number of starts, got {starts}")


def multistart_params(ctx: Context) -> dict[str, Any]:
    return {"starts": ctx.options["starts"], "deform": ctx.task.stage_params("deform"),
            "optimize": ctx.task.stage_params("optimize")}


def compute_multistart(ctx: Context) -> Computed:
    """The multi-start method of Section 7.3 -> ``multistart-N.h5``.  Fixed ends: one start,
    boundary.start."""
    task = ctx.task
    space = load_solution_space(task, ctx.run_dir)
    with ctx.executor() as ex:
        res = multistart(task, space, ctx.options["starts"],
                         deform_params(task.params.deform), task.params.optimize,
                         executor=ex, progress=ctx.progress)
    return (multistart_record(space, res),
            lambda el: multistart_summary(space, res, el, task.boundary.kind, task.limits))


def multistart_summary(space: SolutionSpace, res: MultiStartResult, elapsed: float,
                       boundary: str = "free", limits: JointLimits | None = None) -> dict:
    ok = [s for s in res.starts if s.result is not None]
    before = [s.initial_cost for s in res.starts]
    after = [o.cost for o in res.optima]
    summary = {
        "starts": len(res.starts),
        "boundary": boundary,
        "note": res.note,
        "deformed": len(ok),
        "failed": {status: sum(s.status == status for s in res.starts)
                   for status in ("not-on-a-bb-node", "cannot-meet-boundary")},
        "distinct_optima": len(res.optima),
        "best_cost": res.best.cost if res.best else None,
        "best_class": class_labels(space, res.best.route) if res.best else None,
        "best_class_numbers": list(res.best.route) if res.best else None,
        "cost_range_before": [float(np.nanmin(before)), float(np.nanmax(before))],
        "cost_range_after": [min(after), max(after)] if after else None,
        "left_initial_class": sum(1 for s in ok if tuple(s.result.measured) != s.initial_class),
        "optima": [{"cost": o.cost, "class": list(o.route), "starts": len(o.starts)}
                   for o in res.optima],
        "elapsed_s": round(elapsed, 4),
    }
    if limits is not None:  # only then: an unlimited task's summary is as before
        summary.update(limits=limits.describe(), rejected_for_limits=res.rejected_for_limits)
    return summary


def multistart_record(space: SolutionSpace, res: MultiStartResult) -> R.MultistartFile:
    return R.MultistartFile(
        starts=R.StartTable.of([
            {"q0": s.q0, "initial_cost": s.initial_cost, "initial_class": s.initial_class,
             "status": s.status, "cost": np.nan if s.result is None else s.result.cost}
            for s in res.starts]),
        optima=R.OptimumTable.of(
            [{"starts": len(o.starts), "labels": " ".join(class_labels(space, o.route))}
             for o in res.optima],
            paths=R.DeformedTable.of_deformed([o.result for o in res.optima])))


# -- grid dynamic programming ----------------------------------------------------------------

PERIODIC_DP_WORK = 2e10  # (2N)³·T operations the periodic grid DP may take (≲ a minute)
DP_WORK = 2e11  # (2N)²·T transitions the free or fixed grid DP may take (several minutes)


def check_dp(ctx: Context) -> None:
    steps, phi = ctx.options["steps"], ctx.options["phi"]
    for name, v in (("--steps", steps), ("--phi", phi)):
        if v < 2:
            raise InputError(name, f"must be at least 2, got {v}")
    task = ctx.task
    require_planar_3r(task.robot, GRID_DP)
    work = float(2 * phi) ** 2 * steps
    if work > DP_WORK:
        raise InputError("--steps", f"the grid DP takes (2N)²·T = {work:.2g} transitions "
                         f"here, more than {DP_WORK:.0e}: use fewer --steps or --phi (the "
                         "README's figures use --steps 50 --phi 1440)")
    if task.boundary.kind == "periodic" and periodic_dp_work(steps, phi) > PERIODIC_DP_WORK:
        most = int((PERIODIC_DP_WORK / steps) ** (1 / 3) / 2)
        raise InputError("--phi", f"the periodic DP runs one DP per start state, (2N)³·T = "
                         f"{periodic_dp_work(steps, phi):.2g} operations here; with --steps "
                         f"{steps} use --phi {most} or less (or fewer --steps)")


def compute_dp(ctx: Context) -> Computed:
    """The grid dynamic-programming reference -> ``dp-TxN.h5`` (needs only the task).

    Fixed ends: the first and last layers are boundary.start and boundary.end.  Periodic: the
    best closed grid path."""
    task, steps, phi = ctx.task, ctx.options["steps"], ctx.options["phi"]
    kind = task.boundary.kind
    fixed = kind == "fixed"
    if task.limits is not None:  # a grid path may jump a gap no continuous path crosses
        from pipeline.roadmap.holes import analyse_limits, require_a_path

        s = analyse_limits(task.robot.links, task.limits, task.path)
        require_a_path(s, kind, np.array(task.boundary.start) if fixed else None,
                       np.array(task.boundary.end) if fixed else None)
    ctx.say(f"dynamic programming over {steps} steps × {2 * phi} states")
    res = grid_dp(task.robot, task.path, steps=steps, phi_samples=phi,
                  start=np.array(task.boundary.start) if fixed else None,
                  end=np.array(task.boundary.end) if fixed else None,
                  periodic=kind == "periodic", limits=task.limits, progress=ctx.progress)

    def summary(el: float) -> dict[str, Any]:
        out = {"best_cost": res.cost, "boundary": res.boundary, "steps": steps,
               "phi_samples": phi, "states_per_step": res.states,
               "min_feasible_states": int(res.feasible.min()),
               "grid_step_phi": 2 * np.pi / phi, "elapsed_s": round(el, 4)}
        if task.limits is not None:  # only then: an unlimited task's summary is as before
            out.update(limits=task.limits.describe(),
                       states_outside_limits=int(res.removed.sum()))
        return out

    return R.DPFile(R.GridPath(res.t, res.q)), summary


# -- the certificate ---------------------------------------------------------------------------


def dp_params(ctx: Context) -> dict[str, Any]:
    """The grid DP's parameters, its cache key and its file name's (dp-STEPSxPHI.h5)."""
    return {k: ctx.options[k] for k in ("steps", "phi")}


def _check_gap(gap: float | None) -> None:
    """``--gap`` of bb certify and bb quick: a fraction of the best cost, 0 < gap < 1."""
    if gap is not None and not gap > 0:
        raise InputError("--gap", f"must be positive, got {gap} (e.g. --gap 0.005)")
    if gap is not None and gap >= 1:
        raise InputError("--gap", f"is a fraction of the best cost (0.005 = 0.5 %), got {gap}")


def check_certify(ctx: Context) -> None:
    require_planar_3r(ctx.task.robot, CERTIFY)
    o = ctx.options
    time_budget, max_levels = o.get("time_budget"), o.get("max_levels")
    _check_gap(o.get("gap"))
    if time_budget is not None and not time_budget > 0:
        raise InputError("--time-budget", f"must be positive, got {time_budget} (e.g. "
                         "--time-budget 60)")
    if max_levels is not None and max_levels < 1:
        raise InputError("--max-levels", f"must be at least 1, got {max_levels}")
    cells = o.get("cell_budget")
    if cells is not None and cells < 1:
        raise InputError("--cell-budget", f"must be at least 1, got {cells} (e.g. "
                         "--cell-budget 1000000)")


def _certify_params(ctx: Context) -> CertifyParams:
    o = ctx.options
    overrides = {"gap": o.get("gap"), "time_budget_s": o.get("time_budget"),
                 "max_levels": o.get("max_levels"), "cell_budget": o.get("cell_budget")}
    return dataclasses.replace(ctx.task.params.certify,
                               **{k: v for k, v in overrides.items() if v is not None})


def certify_params(ctx: Context) -> dict[str, Any]:
    """The certificate's parameters (its cache key): the task's, with the command line's
    overrides — but not the wall-clock budget.  A certificate made under another budget
    proves the same kind of bound (its summary says where it stopped and why); keying on
    the budget made `bb certify --time-budget 30` stale at once for `bb status` and threw
    it away in the next `bb run`."""
    params = params_dict(_certify_params(ctx))
    params.pop("time_budget_s", None)
    return params


def best_path_function(run_dir: Path) -> tuple[float, PPoly | None]:
    """The best path of ``optimal.h5`` as (cost, q(t)), its stored cubic spline; (inf, None)
    when Step 5 found no complete path."""
    best = R.load(run_dir, "optimize")[1].best
    if best is None:
        return np.inf, None
    return best.cost, PPoly(best.spline_c, best.spline_x)


def compute_certify(ctx: Context) -> Computed:
    """A certified lower bound on every joint path's cost, with certificate-guided repair
    while the gap is open -> ``certificate.h5`` (Step 5's best path is the first upper bound
    and the pruning threshold)."""
    task = ctx.task
    upper, best_q = best_path_function(ctx.run_dir)
    if not np.isfinite(upper):
        raise InputError("optimize", "Step 5 found no complete path that meets the task and "
                         "its boundary condition, so there is nothing to certify (bb optimize "
                         "--json lists why under unbuildable_reasons)")
    space = load_solution_space(task, ctx.run_dir)
    rep = certify_with_repair(task, space, upper, best_q, _certify_params(ctx),
                              deform_params(task.params.deform), progress=ctx.progress)
    seed = cheapest_path(rep.certificate, task.robot, task.path)
    record = certificate_record(rep, seed, task.robot.W, task.path.drift)
    if rep.best is not None:
        record.best = best_path_record(task, space, rep.best, task.params.optimize.samples)

    final_q = rep.best.spline() if rep.best is not None else best_q

    def summarise(elapsed: float) -> dict[str, Any]:
        summary = certificate_summary(task, space, rep, elapsed, final_q)
        summary["cheapest_cost"] = chord_cost(*seed, task.robot.W, task.path.drift)
        return summary

    return record, summarise


def check_quick(ctx: Context) -> None:
    """The certificate's options (a robot the seed does not model is no error here: the
    computation says so, and ``bb run --quick`` then runs the five steps)."""
    _check_gap(ctx.options.get("gap"))


def quick_params(ctx: Context) -> dict[str, Any]:
    """What the quick path and its certificate depend on (their cache key): the seed's and
    polish's settings (``params.optimize``, ``params.deform``) and the certificate's, as
    :func:`certify_params` (without the wall-clock budget)."""
    return {"optimize": params_dict(ctx.task.params.optimize),
            "deform": params_dict(ctx.task.params.deform), "certify": certify_params(ctx)}


def compute_quick(ctx: Context) -> Computed:
    """The grid DP's path deformed in its class and polished, then certified (with repair)
    -> ``quick.h5``, a certificate file whose ``best/`` is the quick path (or repair's)."""
    from pipeline.search.quick import quick_path

    task = ctx.task
    space = load_solution_space(task, ctx.run_dir)
    ctx.say("seeding: grid DP, its path deformed in its class and polished")
    deform = deform_params(task.params.deform)
    quick = quick_path(task, space, task.params.optimize, deform)
    if quick.best is None:
        raise InputError("quick", f"no quick path: the grid DP seed gave none ({quick.reason}); "
                         "run the five steps instead (bb run without --quick)")
    best = quick.best
    rep = certify_with_repair(task, space, best.cost, best.spline(), _certify_params(ctx),
                              deform, progress=ctx.progress)
    seed = cheapest_path(rep.certificate, task.robot, task.path)
    record = certificate_record(rep, seed, task.robot.W, task.path.drift)
    final = rep.best if rep.best is not None else best
    record.best = best_path_record(task, space, final, task.params.optimize.samples)
    labels = record.best.labels or None

    def summarise(elapsed: float) -> dict[str, Any]:
        summary = certificate_summary(task, space, rep, elapsed, final.spline())
        summary.update(
            cheapest_cost=chord_cost(*seed, task.robot.W, task.path.drift),
            best_source="repair" if rep.best is not None else "quick",
            best_class=labels, best_class_numbers=[int(c) for c in record.best.class_],
            homotopy_classes=int(space.homotopy_classes), max_task_error=final.task_error,
            quick={"seed": quick.seed.summary(), "polished": quick.polished,
                   "quick_cost": best.cost})
        return summary | {"statement": certified_statement(summary)}

    return record, summarise


def certified_statement(s: dict[str, Any]) -> str:
    """One sentence that claims exactly what a certificate's summary ``s`` backs (made from
    the summary, so that it quotes the costs the user sees: see :func:`in_task_time`)."""
    ends = {"free": "", "fixed": " with the given end configurations",
            "periodic": " that is periodic"}[s["boundary"]]
    lim = s.get("limits")
    within = " within the joint limits" if lim else ""
    bound = (f"no joint path of this task{ends}{within}, in any homotopy class, costs less "
             f"than {s['lower_bound']:.8g}")
    if s["best_cost"] is None or not np.isfinite(s["best_cost"]):
        return f"not certified: no path was found; {bound}"
    if lim and not lim["best_path_inside"]:
        return (f"NOT certified: the best path ({s['best_cost']:.8g}) leaves the joint limits "
                f"({lim['violation_joint']} by {lim['best_path_violation']:.3g} rad at t = "
                f"{lim['violation_t']:.4g}), so it is no solution of this task; {bound}")
    if s["certified"]:
        return (f"certified: the best path ({s['best_cost']:.8g}) is within "
                f"{100 * s['gap']:.3g} % of the global optimum; {bound}")
    return (f"NOT certified: the best path ({s['best_cost']:.8g}) may be up to "
            f"{100 * s['gap']:.3g} % above the global optimum (target "
            f"{100 * s['gap_target']:.3g} %); {bound}")


def in_task_time(task: Task, summary: dict[str, Any]) -> dict[str, Any]:
    """A stage's summary as the user reads it: its costs (stored for t ∈ [0, 1]) for the
    task's duration, and a certificate's statement quoting those costs."""
    out = units.costs_of(summary, task.duration)
    if "statement" in out and "lower_bound" in out:
        out["statement"] = certified_statement(out)
    return out


PATH_SAMPLES = 20001  # the dense mesh a best path is checked against the limits on


def limits_summary(task: Task, cert: Certificate, best_q) -> dict[str, Any]:
    """What the certificate did with the task's joint limits: honoured (the bound is over
    paths within them), the cells it removed as wholly outside them, and whether the best
    path stays within them on a dense mesh, up to the deformation's ``limit_tol`` (a check
    on samples, which the certified statement needs)."""
    lim = task.limits
    tol = deform_params(task.params.deform).limit_tol
    size, t, joint = (path_violation(lim, best_q, PATH_SAMPLES) if best_q is not None
                      else (math.inf, math.nan, -1))
    return {"honoured": cert.limited, "joints": lim.describe(),
            "cells_removed": cert.limit_removed, "best_path_inside": size <= tol,
            "best_path_violation": size if math.isfinite(size) else None,
            "violation_t": t if math.isfinite(t) else None,
            "violation_joint": lim.names[joint] if joint >= 0 else None,
            "samples": PATH_SAMPLES, "tolerance_rad": tol}


def certificate_summary(task: Task, space: SolutionSpace, rep: Repaired,
                        elapsed: float, best_q=None) -> dict[str, Any]:
    """The certificate's summary (``best_q``: the best path, checked against the joint
    limits when the task has them)."""
    cert = rep.certificate
    last = cert.levels[-1]
    comps = cert.tube_components
    repaired = rep.best is not None
    summary = {
        "best_cost": cert.best_cost, "lower_bound": cert.lower_bound, "gap": cert.gap,
        "gap_target": rep.target, "gap_met": rep.certified, "certified": rep.certified,
        "boundary": task.boundary.kind,
        "best_source": "repair" if repaired else "optimize",
        "best_class": (class_labels(space, rep.best.measured)
                       if repaired and min(rep.best.measured) >= 0 else None),
        "best_class_numbers": list(rep.best.measured) if repaired else None,
        "repair_rounds": len(rep.rounds) - 1,
        "bound_round": rep.bound_round,  # the round whose certificate proved lower_bound
        "repair": [dataclasses.asdict(r) | {"measured": list(r.measured)} for r in rep.rounds],
        "tube_contains_only_best": cert.tube_contains_only_best,
        "best_path_in_tube": bool(np.all(cert.best_inside)) if cert.best_inside is not None
        else None,
        "max_tube_components": int(comps.max()) if comps is not None and comps.size else 0,
        "tube_max_radius": float(cert.tube_radius.max()) if cert.tube_radius is not None
        and cert.tube_radius.size else 0.0,
        "levels": len(cert.levels), "steps": last.steps, "tube_cells": int(sum(
            len(L.cells.cells) for L in cert.layers)),
        "stop_reason": cert.stop_reason,
        "statement": "",  # made from these figures, below
        "elapsed_s": round(elapsed, 4),
    }
    if task.limits is not None:  # only then: an unlimited task's summary stays as it was
        summary["limits"] = limits_summary(task, cert, best_q)
        summary["certified"] = rep.certified and summary["limits"]["best_path_inside"]
    return summary | {"statement": certified_statement(summary)}


def certificate_record(rep: Repaired, seed: tuple[np.ndarray, np.ndarray], W: np.ndarray,
                       drift=None) -> R.CertificateFile:
    cert: Certificate = rep.certificate
    layers = cert.layers
    cells = [L.cells.cells for L in layers]
    tube = {f: np.concatenate([getattr(c, f) for c in cells])
            for f in ("j", "sigma", "a", "b", "a2", "b2", "start", "end", "eps")}
    sizes = [len(c) for c in cells]
    for name in ("come", "go"):
        tube[f"{name}_m"] = np.concatenate([getattr(L, name)[0] for L in layers])
        tube[f"{name}_g"] = np.concatenate([getattr(L, name)[1] for L in layers])
    levels = R.LevelTable.of([dataclasses.asdict(r) for r in cert.levels])
    return R.CertificateFile(
        levels=levels,
        grid=R.Grid(t=np.array([L.t for L in layers]), cells=np.array(sizes),
                    components=cert.tube_components, best_inside=cert.best_inside,
                    radius=cert.tube_radius),
        tube=R.TubeTable(time_index=np.repeat(np.arange(len(layers)), sizes), **tube),
        cheapest=R.Cheapest(cost=chord_cost(*seed, W, drift), boundary=R.Boundary(cert.boundary),
                            t=seed[0], q=seed[1]),
        repair=R.RepairTable.of([{k: getattr(r, k) for k in (
            "upper", "lower", "gap", "certify_s", "seed_cost", "deformed_cost", "task_error",
            "improved", "reason")} for r in rep.rounds]))


# -- comparison --------------------------------------------------------------------------------


def compare(task: Task, run_dir: Path, times: dict[str, float]) -> dict[str, Any]:
    """bb against the baselines found in the run directory: best cost, class, time (bb's:
    the sum of the steps' ``times``), and the rank of each multi-start best among bb's
    locally optimal complete paths."""
    info, rec = R.load(run_dir, "optimize")
    s = _summary(info, best_cost=MAYBE_NUM, best_class=MAYBE_LIST, deformed_classes=(int,),
                 block_deformations=(int,), stop_bound=NUM)
    d = rec.deformed
    bb_costs = sorted(float(c) for k, c in zip(d.kind, d.cost, strict=True) if k == "class")
    fixed = repaired_best(run_dir)
    best_cost = fixed.cost if fixed is not None else s["best_cost"]
    detail = f"{s['deformed_classes']} classes + {s['block_deformations']} blocks deformed"
    if fixed is not None:
        bb_costs = sorted([*bb_costs, best_cost])
        detail += ("; best path from certificate-guided repair (Step 5: "
                   f"{units.cost(s['best_cost'], task.duration):.6g})")
    rows = [{"method": "bb", "best_cost": best_cost,
             "best_class": fixed.labels if fixed is not None else s["best_class"],
             "time_s": round(sum(times.values()), 3), "detail": detail}]
    for f in sorted((p for p in Path(run_dir).glob("multistart-*.h5")
                     if p.stem.split("-")[1].isdigit()), key=lambda p: int(p.stem.split("-")[1])):
        m = _summary(artifacts.open_info(f, "multistart"), best_cost=MAYBE_NUM, starts=(int,),
                     elapsed_s=NUM, best_class=MAYBE_LIST, distinct_optima=(int,),
                     failed=(dict,))
        if m["best_cost"] is None:  # no start reached an optimum (e.g. fixed ends unmet)
            rows.append({"method": f"multi-start {m['starts']}", "best_cost": None,
                         "best_class": None, "time_s": m["elapsed_s"],
                         "detail": "no optimum: " + _no_optimum_reason(m)})
            continue
        cheaper = sum(1 for c in bb_costs if c < m["best_cost"] * (1 - 1e-9))
        # exact only as far as Step 5's heuristic bounds hold
        heuristic_exact = m["best_cost"] <= s["stop_bound"]
        rows.append({"method": f"multi-start {m['starts']}", "best_cost": m["best_cost"],
                     "best_class": m["best_class"], "time_s": m["elapsed_s"],
                     "rank_among_bb": cheaper + 1, "rank_exact": heuristic_exact,
                     "detail": f"{m['distinct_optima']} distinct optima"})
    for f in sorted(Path(run_dir).glob("dp-*.h5")):
        g = _summary(artifacts.open_info(f, "dp"), best_cost=MAYBE_NUM, steps=(int,),
                     phi_samples=(int,), elapsed_s=NUM)
        # the DP's cost is discrete (Σ ½ Δqᵀ W Δq / Δt): compare it with bb's best path
        # sampled at the same times, which no grid path through on-task points can beat by
        # more than the angle grid's error
        bb_path = ranked_path(task, run_dir, 1, g["steps"] + 1)
        bb_discrete = chord_cost(bb_path["t"], bb_path["q"], task.robot.W, task.path.drift)
        rows.append({"method": f"DP {g['steps']}×{g['phi_samples']}", "best_cost":
                     g["best_cost"], "best_class": None, "time_s": g["elapsed_s"],
                     "bb_discrete": bb_discrete,
                     "detail": f"discrete cost on the grid; bb's path at the same "
                               f"{g['steps']} steps: "
                               f"{units.cost(bb_discrete, task.duration):.6f}"})
    cert_file = artifacts.stage_path(run_dir, "certify")
    if cert_file.is_file():
        c = _summary(artifacts.open_info(cert_file, "certify"), lower_bound=NUM,
                     elapsed_s=NUM, gap=NUM)
        rows.append({"method": "certified lower bound", "best_cost": c["lower_bound"],
                     "best_class": None, "time_s": c["elapsed_s"],
                     "detail": f"no path costs less; gap {100 * c['gap']:.3f} %"})
    for r in rows:
        ok = r["best_cost"] is not None and best_cost and math.isfinite(best_cost)
        r["vs_bb"] = (r["best_cost"] / best_cost - 1) if ok else None
    return {"task": task.name, "duration_s": task.duration,
            "rows": units.costs_of(rows, task.duration)}


NUM, MAYBE_NUM, MAYBE_LIST = (int, float), (int, float, type(None)), (list, type(None))


def _summary(info: artifacts.ArtifactInfo, **types: tuple[type, ...]) -> dict[str, Any]:
    """The named values of an artifact's summary, each checked for its type: a summary is
    parsed, never trusted (another bb may have written other keys)."""
    return {k: info.get(k, *t) for k, t in types.items()}


def _no_optimum_reason(m: dict[str, Any]) -> str:
    """Why a multi-start found no optimum, from its summary's failure counts."""
    failed = m.get("failed", {})
    why = [f"{n} of {m['starts']} starts {what}" for key, what in
           (("cannot-meet-boundary", "cannot meet the boundary condition"),
            ("not-on-a-bb-node", "crossed a layer off its bb-nodes")) if (n := failed.get(key))]
    return "; ".join(why) or "no deformation converged on the task"


def compare_cells(row: dict[str, Any]) -> tuple[str, str]:
    """A comparison row's rank among bb's optima ("≥ n" when bb did not deform every class
    that could be cheaper) and its cost relative to bb, as text."""
    rank = "" if "rank_among_bb" not in row else (
        f"{row['rank_among_bb']}" if row["rank_exact"] else f"≥ {row['rank_among_bb']}")
    vs = "" if row["vs_bb"] is None else f"{100 * row['vs_bb']:+.1f} %"
    return rank, vs
