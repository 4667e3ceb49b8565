"""Work on top of the five stages: exporting a path, the baselines (multi-start, grid DP)
and the certified lower bound as cached artifacts of their own, and the comparison table.
Artifact I/O goes through :mod:`pipeline.artifacts`; the algorithms are in
:mod:`pipeline.baselines` and :mod:`pipeline.certify`."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import PPoly

from . import artifacts
from .baselines import MultiStartResult, grid_dp, multistart, periodic_dp_work
from .certify import Certificate, cheapest_path, chord_cost
from .characterize import SolutionSpace
from .errors import InputError
from .params import params_dict
from .repair import Repaired, certify_with_repair
from .segments import deform_params
from .stages import (
    Progress,
    StageResult,
    _deformed_data,
    _executor,
    _labels,
    _read_deformed,
    _require,
    best_path_data,
    load_optimal,
    load_solution_space,
    sampled_path,
    stage_path,
    stage_times,
)
from .task import Task


def repaired_best(run_dir: Path) -> dict[str, Any] | None:
    """The best path found by certificate-guided repair (``certificate.h5``'s ``best/``),
    when the certificate exists, belongs to the current ``optimal.h5`` and holds one."""
    cert_file = stage_path(run_dir, "certify")
    if not cert_file.is_file():
        return None
    info, data = artifacts.read_data(cert_file, "certify")
    if info.upstream_hash != artifacts.open_info(stage_path(run_dir, "optimize"),
                                                 "optimize").input_hash:
        return None
    return data.get("best")


def ranked_path(task: Task, run_dir: Path, rank: int = 1, samples: int = 2001
                ) -> dict[str, Any]:
    """The rank-th best complete path sampled densely: t, q, q̇, x and the cost rate
    ½ q̇ᵀ W q̇, with its class and cost (for export to controllers and tools).

    Rank 1 is the best path known: the certificate's repaired path when repair found one
    cheaper than Step 5's, else Step 5's best; ranks 2… are Step 5's ranking."""
    from .deform import node_spline

    info, data = load_optimal(run_dir)
    ranking = data["ranking"]
    fixed = repaired_best(run_dir) if rank == 1 else None
    if fixed is not None:
        sp = PPoly(np.asarray(fixed["spline_c"]), np.asarray(fixed["spline_x"]))
        return {**sampled_path(task, sp, (0.0, 1.0), samples), "cost": float(fixed["cost"]),
                "rank": 1, "class": [int(e) for e in fixed["class"]],
                "labels": [str(x) for x in fixed["labels"]], "task": task.name,
                "source": "repair"}
    if not 1 <= rank <= len(ranking["cost"]):
        raise InputError("--rank", f"must be between 1 and {len(ranking['cost'])} (the "
                         f"ranking of {run_dir / 'optimal.h5'}), got {rank}")
    cls = [int(e) for e in ranking["class"][rank - 1]]
    paths = {**_read_deformed(data["deformed"]),
             **(_read_deformed(data["polished"]) if "polished" in data else {})}
    key = ("polish", *cls) if ("polish", *cls) in paths else ("class", *cls)
    d = paths[key]
    sp = node_spline(d.t, d.q, d.bc)
    return {**sampled_path(task, sp, (d.t[0], d.t[-1]), samples),
            "cost": float(ranking["cost"][rank - 1]), "rank": rank, "class": cls,
            "labels": str(ranking["labels"][rank - 1]).split(" "), "task": task.name,
            "source": "optimize"}


def write_export(path_data: dict[str, Any], out: Path, fmt: str) -> None:
    """Write a sampled path as csv (one row per sample), json or npz, atomically."""
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    n = path_data["q"].shape[1]
    if fmt == "csv":
        cols = (["t"] + [f"q{i + 1}" for i in range(n)] + [f"qdot{i + 1}" for i in range(n)]
                + ["x", "y", "cost_rate"])
        table = np.column_stack([path_data["t"], path_data["q"], path_data["qdot"],
                                 path_data["x"], path_data["cost_rate"]])
        header = (f"bb path of task {path_data['task']}, rank {path_data['rank']}, cost "
                  f"{path_data['cost']!r}, class {' '.join(path_data['labels'])}; t normalised, "
                  "q [rad], qdot [rad per unit t], x y [m]\n" + ",".join(cols))
        np.savetxt(tmp, table, delimiter=",", header=header, comments="# ", fmt="%.17g")
    elif fmt == "json":
        tmp.write_text(json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                   for k, v in path_data.items()}))
    elif fmt == "npz":
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in path_data.items()})
    else:
        raise InputError("--format", f"must be csv, json or npz, got {fmt!r}")
    tmp.replace(out)


def run_multistart(task: Task, run_dir: Path, starts: int, *, force: bool = False,
                   jobs: int | None = None, executor: str = "processes",
                   scheduler: str | None = None, progress: Progress | None = None
                   ) -> StageResult:
    """The multi-start method of Section 7.3 with ``starts`` starts -> ``multistart-N.h5``
    (cached like a stage; needs roadmap.h5).  Fixed ends: one start, boundary.start."""
    if starts < 1:
        raise InputError("--starts", f"must be a positive number of starts, got {starts}")
    _require(task, run_dir, "roadmap")
    path = Path(run_dir) / artifacts.STAGE_FILES["multistart"].format(starts=starts)
    params = {"starts": starts, "deform": task.stage_params("deform"),
              "optimize": task.stage_params("optimize")}
    up = artifacts.open_info(stage_path(run_dir, "roadmap"), "roadmap").input_hash
    prov = artifacts.provenance("multistart", task.hash(), params, up)
    if not force and artifacts.staleness(path, prov) is None:
        info = artifacts.open_info(path, "multistart")
        return StageResult("multistart", path, {**info.summary, "cached": True}, True, 0.0)
    start = time.perf_counter()
    space = load_solution_space(task, run_dir)
    with _executor(jobs, executor, scheduler) as ex:
        res = multistart(task, space, starts, deform_params(task.params.deform),
                         task.params.optimize, executor=ex, progress=progress)
    elapsed = time.perf_counter() - start
    summary = multistart_summary(space, res, elapsed, task.boundary.kind)
    artifacts.write_artifact(path, prov, params=params, summary=summary,
                             data=_multistart_data(space, res), elapsed_s=elapsed)
    return StageResult("multistart", path, {**summary, "cached": False}, False, elapsed)


def multistart_summary(space: SolutionSpace, res: MultiStartResult, elapsed: float,
                       boundary: str = "free") -> dict:
    ok = [s for s in res.starts if s.result is not None]
    before = [s.initial_cost for s in res.starts]
    after = [o.cost for o in res.optima]
    return {
        "starts": len(res.starts),
        "boundary": boundary,
        "note": res.note,
        "deformed": len(ok),
        "failed": {status: sum(s.status == status for s in res.starts)
                   for status in ("not-on-a-bb-node", "cannot-meet-boundary")},
        "distinct_optima": len(res.optima),
        "best_cost": res.best.cost if res.best else None,
        "best_class": _labels(space, res.best.route) if res.best else None,
        "best_class_numbers": list(res.best.route) if res.best else None,
        "cost_range_before": [float(np.nanmin(before)), float(np.nanmax(before))],
        "cost_range_after": [min(after), max(after)] if after else None,
        "left_initial_class": sum(1 for s in ok if tuple(s.result.measured) != s.initial_class),
        "optima": [{"cost": o.cost, "class": list(o.route), "starts": len(o.starts)}
                   for o in res.optima],
        "elapsed_s": round(elapsed, 4),
    }


def _multistart_data(space: SolutionSpace, res: MultiStartResult) -> dict[str, Any]:
    return {
        "starts": {
            "q0": np.array([s.q0 for s in res.starts]),
            "initial_cost": np.array([s.initial_cost for s in res.starts]),
            "initial_class": np.array([s.initial_class for s in res.starts], dtype=int),
            "status": [s.status for s in res.starts],
            "cost": np.array([np.nan if s.result is None else s.result.cost
                              for s in res.starts]),
            "units": "q0: start configurations [rad]; costs: G before / after deformation",
        },
        "optima": {
            "starts": np.array([len(o.starts) for o in res.optima], dtype=int),
            "labels": [" ".join(_labels(space, o.route)) for o in res.optima] or ["-"],
            **_deformed_data([o.result for o in res.optima]),
        },
    }


PERIODIC_DP_WORK = 2e10  # (2N)³·T operations the periodic grid DP may take (≲ a minute)


def run_dp(task: Task, run_dir: Path, steps: int, phi: int, *, force: bool = False,
           progress: Progress | None = None) -> StageResult:
    """The grid dynamic-programming reference -> ``dp-TxN.h5`` (cached; needs only the task).

    Fixed ends: the first and last layers are boundary.start and boundary.end.  Periodic: the
    best closed grid path, refused when its (2N)³·T work exceeds ``PERIODIC_DP_WORK``."""
    for name, v in (("--steps", steps), ("--phi", phi)):
        if v < 2:
            raise InputError(name, f"must be at least 2, got {v}")
    if task.robot.dof != 3 or len(task.robot.links) != 3:
        raise InputError("robot", "bb dp samples the planar 3R arm's analytic self-motions")
    kind = task.boundary.kind
    if kind == "periodic" and periodic_dp_work(steps, phi) > PERIODIC_DP_WORK:
        most = int((PERIODIC_DP_WORK / steps) ** (1 / 3) / 2)
        raise InputError("--phi", f"the periodic DP runs one DP per start state, (2N)³·T = "
                         f"{periodic_dp_work(steps, phi):.2g} operations here; with --steps "
                         f"{steps} use --phi {most} or less (or fewer --steps)")
    path = Path(run_dir) / artifacts.STAGE_FILES["dp"].format(steps=steps, phi=phi)
    params = {"steps": steps, "phi": phi}
    prov = artifacts.provenance("dp", task.hash(), params, "")
    if not force and artifacts.staleness(path, prov) is None:
        info = artifacts.open_info(path, "dp")
        return StageResult("dp", path, {**info.summary, "cached": True}, True, 0.0)
    if progress:
        progress(f"dynamic programming over {steps} steps × {2 * phi} states")
    start = time.perf_counter()
    fixed = kind == "fixed"
    res = grid_dp(task.robot, task.path, steps=steps, phi_samples=phi,
                  start=np.array(task.boundary.start) if fixed else None,
                  end=np.array(task.boundary.end) if fixed else None,
                  periodic=kind == "periodic")
    elapsed = time.perf_counter() - start
    summary = {"best_cost": res.cost, "boundary": res.boundary, "steps": steps,
               "phi_samples": phi,
               "states_per_step": res.states,
               "min_feasible_states": int(res.feasible.min()),
               "grid_step_phi": 2 * np.pi / phi, "elapsed_s": round(elapsed, 4)}
    artifacts.write_artifact(path, prov, params=params, summary=summary,
                             data={"path": {"t": res.t, "q": res.q,
                                            "units": "the best grid path; q [rad]"}},
                             elapsed_s=elapsed)
    return StageResult("dp", path, {**summary, "cached": False}, False, elapsed)


def best_path_function(run_dir: Path) -> tuple[float, PPoly | None]:
    """The best path of ``optimal.h5`` as (cost, q(t)), its stored cubic spline; (inf, None)
    when Step 5 found no complete path."""
    _, data = load_optimal(run_dir)
    best = data.get("best")
    if best is None:
        return np.inf, None
    return float(best["cost"]), PPoly(np.asarray(best["spline_c"]), np.asarray(best["spline_x"]))


def run_certify(task: Task, run_dir: Path, *, gap: float | None = None,
                time_budget: float | None = None, max_levels: int | None = None,
                force: bool = False, progress: Progress | None = None) -> StageResult:
    """A certified lower bound on every joint path's cost, with certificate-guided repair
    while the gap is open -> ``certificate.h5`` (cached; needs optimal.h5, whose best path is
    the first upper bound and the pruning threshold)."""
    if len(task.robot.links) != 3:
        raise InputError("robot", "bb certify covers the self-motions of planar 3R arms only")
    overrides = {"gap": gap, "time_budget_s": time_budget, "max_levels": max_levels}
    for name, v in (("--gap", gap), ("--time-budget", time_budget)):
        if v is not None and not v > 0:
            raise InputError(name, f"must be positive, got {v}")
    if gap is not None and gap >= 1:
        raise InputError("--gap", f"is a fraction of the best cost (0.005 = 0.5 %), got {gap}")
    if max_levels is not None and max_levels < 1:
        raise InputError("--max-levels", f"must be at least 1, got {max_levels}")
    params = dataclasses.replace(task.params.certify,
                                 **{k: v for k, v in overrides.items() if v is not None})
    _require(task, run_dir, "optimize")
    path = stage_path(run_dir, "certify")
    up = artifacts.open_info(stage_path(run_dir, "optimize"), "optimize").input_hash
    prov = artifacts.provenance("certify", task.hash(), params_dict(params), up)
    if not force and artifacts.staleness(path, prov) is None:
        info = artifacts.open_info(path, "certify")
        return StageResult("certify", path, {**info.summary, "cached": True}, True, 0.0)
    start = time.perf_counter()
    upper, best_q = best_path_function(run_dir)
    if not np.isfinite(upper):
        raise InputError("optimize", "Step 5 found no complete path that meets the task and "
                         "its boundary condition, so there is nothing to certify (bb optimize "
                         "--json lists why under unbuildable_reasons)")
    space = load_solution_space(task, run_dir)
    rep = certify_with_repair(task, space, upper, best_q, params,
                              deform_params(task.params.deform), progress=progress)
    elapsed = time.perf_counter() - start
    summary = certificate_summary(task, space, rep, elapsed)
    seed = cheapest_path(rep.certificate, task.robot, task.path)
    summary["cheapest_cost"] = chord_cost(*seed, task.robot.W)
    data = _certificate_data(rep.certificate, seed, task.robot.W)
    data["repair"] = _repair_data(rep)
    if rep.best is not None:
        data["best"] = best_path_data(task, space, rep.best, task.params.optimize.samples)
    artifacts.write_artifact(path, prov, params=params_dict(params), summary=summary,
                             data=data, elapsed_s=elapsed)
    return StageResult("certify", path, {**summary, "cached": False}, False, elapsed)


def certified_statement(task: Task, rep: Repaired) -> str:
    """One sentence that claims exactly what the certificate backs."""
    cert = rep.certificate
    ends = {"free": "", "fixed": " with the given end configurations",
            "periodic": " that is periodic"}[task.boundary.kind]
    bound = (f"no joint path of this task{ends}, in any homotopy class, costs less than "
             f"{cert.lower_bound:.8g}")
    if not np.isfinite(cert.best_cost):
        return f"not certified: no path was found; {bound}"
    if rep.certified:
        return (f"certified: the best path ({cert.best_cost:.8g}) is within "
                f"{100 * cert.gap:.3g} % of the global optimum; {bound}")
    return (f"NOT certified: the best path ({cert.best_cost:.8g}) may be up to "
            f"{100 * cert.gap:.3g} % above the global optimum (target "
            f"{100 * rep.target:.3g} %); {bound}")


def certificate_summary(task: Task, space: SolutionSpace, rep: Repaired,
                        elapsed: float) -> dict[str, Any]:
    cert = rep.certificate
    last = cert.levels[-1]
    comps = cert.tube_components
    repaired = rep.best is not None
    return {
        "best_cost": cert.best_cost, "lower_bound": cert.lower_bound, "gap": cert.gap,
        "gap_target": rep.target, "gap_met": rep.certified, "certified": rep.certified,
        "boundary": task.boundary.kind,
        "best_source": "repair" if repaired else "optimize",
        "best_class": (_labels(space, rep.best.measured)
                       if repaired and min(rep.best.measured) >= 0 else None),
        "best_class_numbers": list(rep.best.measured) if repaired else None,
        "repair_rounds": len(rep.rounds) - 1,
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
        "statement": certified_statement(task, rep),
        "elapsed_s": round(elapsed, 4),
    }


def _repair_data(rep: Repaired) -> dict[str, Any]:
    rows = rep.rounds
    return {name: np.array([getattr(r, name) for r in rows], dtype=float)
            for name in ("upper", "lower", "gap", "certify_s", "seed_cost", "deformed_cost",
                         "task_error")} | {
        "improved": np.array([r.improved for r in rows], dtype=bool),
        "reason": [r.reason or "-" for r in rows],
        "units": "one row per certificate: the best cost it pruned with (upper), its bound, "
                 "gap, time; the cheapest cell path's discrete cost, its deformed cost and "
                 "task error, whether it became the best path"}


def _certificate_data(cert: Certificate, seed: tuple[np.ndarray, np.ndarray],
                      W: np.ndarray) -> dict[str, Any]:
    lv = cert.levels
    tube = {f: np.concatenate([getattr(L.cells.cells, f) for L in cert.layers])
            for f in ("j", "sigma", "a", "b", "a2", "b2", "start", "end", "eps")}
    sizes = [len(L.cells.cells) for L in cert.layers]
    tube["time_index"] = np.repeat(np.arange(len(cert.layers)), sizes)
    for name in ("come", "go"):
        tube[f"{name}_m"] = np.concatenate([getattr(L, name)[0] for L in cert.layers])
        tube[f"{name}_g"] = np.concatenate([getattr(L, name)[1] for L in cert.layers])
    tube["units"] = ("cells at grid time time_index: j 0-2 = parameter cell (absolute angle of "
                     "link j in [a, b], branch sigma), j 3 = box q2 in [a, b], q3 in [a2, b2]; "
                     "enclosure = segment start-end (absolute link angles, rad) thickened by "
                     "eps (W-norm); cost to come/go >= m + g*lambda along the segment "
                     "(lambda in [-1, 1])")
    return {
        "levels": {"level": np.array([r.level for r in lv]),
                   "kind": [r.kind for r in lv], "steps": np.array([r.steps for r in lv]),
                   "cells": np.array([r.cells for r in lv]),
                   "eps_target": np.array([r.eps_target for r in lv]),
                   "raw_bound": np.array([r.raw_bound for r in lv]),
                   "lower_bound": np.array([r.lower_bound for r in lv]),
                   "certified": np.array([r.certified for r in lv]),
                   "elapsed_s": np.array([r.elapsed_s for r in lv]),
                   "survivors": np.array([r.survivors for r in lv]),
                   "units": "per refinement level; certified = max of lower_bound so far; "
                            "survivors = cells a path cheaper than the best may pass"},
        "grid": {"t": np.array([L.t for L in cert.layers]),
                 "cells": np.array(sizes),
                 "components": cert.tube_components,
                 "best_inside": cert.best_inside,
                 "radius": cert.tube_radius,
                 "units": "final time grid; per time: tube cells, connected pieces, whether the "
                          "best path lies in the tube, farthest tube point from it (W-norm)"},
        "tube": tube,
        "cheapest": {"t": seed[0], "q": seed[1], "cost": chord_cost(*seed, W),
                     "boundary": cert.boundary,
                     "units": "the cheapest cell path (a seed for deformations, not a bound): "
                              "final grid times t, joint angles q [rad] on the task, unwrapped; "
                              "cost = sum of 1/2 dq^T W dq / dt"},
    }


def compare(task: Task, run_dir: Path) -> dict[str, Any]:
    """bb against the baselines found in the run directory: best cost, class, time, and the
    rank of each multi-start best among bb's locally optimal complete paths."""
    info, data = load_optimal(run_dir)
    s = info.summary
    times = stage_times(run_dir)
    d = data["deformed"]
    bb_costs = sorted(float(c) for k, c in zip(d["key"], d["cost"], strict=True)
                      if k.startswith('["class"'))
    fixed = repaired_best(run_dir)
    best_cost = float(fixed["cost"]) if fixed is not None else s["best_cost"]
    detail = f"{s['deformed_classes']} classes + {s['block_deformations']} blocks deformed"
    if fixed is not None:
        bb_costs = sorted([*bb_costs, best_cost])
        detail += f"; best path from certificate-guided repair (Step 5: {s['best_cost']:.6g})"
    rows = [{"method": "bb", "best_cost": best_cost,
             "best_class": [str(x) for x in fixed["labels"]] if fixed is not None
             else s["best_class"], "time_s": round(sum(times.values()), 3), "detail": detail}]
    for f in sorted(Path(run_dir).glob("multistart-*.h5"),
                    key=lambda p: int(p.stem.split("-")[1])):
        m = artifacts.open_info(f, "multistart").summary
        cheaper = sum(1 for c in bb_costs if c < m["best_cost"] * (1 - 1e-9))
        # exact only as far as Step 5's heuristic bounds hold
        heuristic_exact = m["best_cost"] <= s["stop_bound"]
        rows.append({"method": f"multi-start {m['starts']}", "best_cost": m["best_cost"],
                     "best_class": m["best_class"], "time_s": m["elapsed_s"],
                     "rank_among_bb": cheaper + 1, "rank_exact": heuristic_exact,
                     "detail": f"{m['distinct_optima']} distinct optima"})
    for f in sorted(Path(run_dir).glob("dp-*.h5")):
        g = artifacts.open_info(f, "dp").summary
        # the DP's cost is discrete (Σ ½ Δqᵀ W Δq / Δt): compare it with bb's best path
        # sampled at the same times, which no grid path through on-task points can beat by
        # more than the angle grid's error
        bb_path = ranked_path(task, run_dir, 1, g["steps"] + 1)
        dq = np.diff(bb_path["q"], axis=0)
        bb_discrete = float(np.sum(0.5 * np.einsum("ni,ij,nj->n", dq, task.robot.W, dq))
                            * g["steps"])
        rows.append({"method": f"DP {g['steps']}×{g['phi_samples']}", "best_cost":
                     g["best_cost"], "best_class": None, "time_s": g["elapsed_s"],
                     "bb_discrete": bb_discrete,
                     "detail": f"discrete cost on the grid; bb's path at the same "
                               f"{g['steps']} steps: {bb_discrete:.6f}"})
    cert_file = stage_path(run_dir, "certify")
    if cert_file.is_file():
        c = artifacts.open_info(cert_file, "certify").summary
        rows.append({"method": "certified lower bound", "best_cost": c["lower_bound"],
                     "best_class": None, "time_s": c["elapsed_s"],
                     "detail": f"no path costs less; gap {100 * c['gap']:.3f} %"})
    for r in rows:
        r["vs_bb"] = (r["best_cost"] / best_cost - 1) if best_cost else None
    return {"task": task.name, "rows": rows}


def compare_cells(row: dict[str, Any]) -> tuple[str, str]:
    """A comparison row's rank among bb's optima ("≥ n" when bb did not deform every class
    that could be cheaper) and its cost relative to bb, as text."""
    rank = "" if "rank_among_bb" not in row else (
        f"{row['rank_among_bb']}" if row["rank_exact"] else f"≥ {row['rank_among_bb']}")
    vs = "" if row["vs_bb"] is None else f"{100 * row['vs_bb']:+.1f} %"
    return rank, vs
