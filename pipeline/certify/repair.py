"""Certificate-guided repair: close the certified gap, or say that it stays open.

Step 5's pruning rests on *heuristic* bounds: the best local optimum found in a sub-task or
block class stands in for that class's optimum.  A class with several local optima (or a
class whose only deformation missed its best basin) can then be pruned although it holds a
cheaper path.  ``bb certify``'s bound, by contrast, holds for every joint path of the task.
When its gap to the best path found is above the target, the cheapest path through the
certificate's cells (where a cheaper path would have to run) seeds a new deformation: it
lands in a new class, or in a new basin of a known one.  A cheaper result becomes the new
upper bound and the task is certified again, with the tighter pruning that bound allows,
until the gap closes or the rounds run out.

With joint limits (``task.limits``) the certificate bounds the paths within them, and its
tube holds no cell wholly outside them, so the seed runs through cells that may hold limited
configurations.  The seed is deformed within the limits (``Problem.limits``: each node kept
on its self-motion's stretch inside them, the spline checked between nodes), and the result
is checked once more on a dense mesh (:func:`~pipeline.certify.limited.path_violation`): a
path past a limit by more than the deformation's ``limit_tol`` is not adopted.

No I/O: the certify stage (:func:`pipeline.store.analysis.compute_certify`) stores what this
returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.certify.bound import Certificate, certify, cheapest_path, chord_cost
from pipeline.certify.limited import path_violation
from pipeline.deform.spline import DeformParams, Problem, node_spline
from pipeline.kinematics.jointpath import cost_rate
from pipeline.model.limits import JointLimits
from pipeline.model.params import CertifyParams
from pipeline.model.task import Task
from pipeline.progress import Progress, silent
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.search.optimize import Deformed, deform_and_measure
from pipeline.search.seed import seed_problem as _seed_problem

MIN_GAIN = 0.05  # a repair that closes less of the gap than this ends the early rounds
HOPELESS = 100.0  # a seed spline costing this many times the best path is not deformed


@dataclass
class RepairRound:
    """One certificate and what its cheapest cell path gave when deformed."""

    upper: float  # best cost known when the certificate was made
    lower: float  # its certified bound
    gap: float
    certify_s: float
    seed_cost: float = np.nan  # discrete cost of the cheapest cell path (a heuristic seed)
    deformed_cost: float = np.nan  # cost of the deformed seed (nan: not deformed)
    task_error: float = np.nan
    improved: bool = False  # the deformed seed became the new best path
    measured: tuple[int, ...] = ()  # its class, measured per sub-task (−1: none)
    reason: str = ""  # why the loop stopped after this round, if it did


@dataclass
class Repaired:
    """The final certificate, the best path it certifies and the rounds that led there."""

    certificate: Certificate  # the last one, its bound raised to the best of all rounds
    best: Deformed | None  # a path cheaper than Step 5's, found by repair (None: none found)
    target: float  # the gap asked for
    rounds: list[RepairRound] = field(default_factory=list)
    elapsed_s: float = 0.0
    bound_round: int = 0  # the round whose certificate proved the reported bound

    @property
    def certified(self) -> bool:
        """The best path is within ``target`` of a bound that holds for every joint path."""
        return bool(self.certificate.gap <= self.target)


def _open_gap_reason(cert: Certificate, repair: str) -> str:
    """Why the gap stayed open: the certificate's own limit when it hit one, else what the
    last repair found."""
    limit = {"cell_budget": "its cell budget (params.certify.cell_budget, --cell-budget)",
             "time_budget": "its time budget (params.certify.time_budget_s, --time-budget)",
             "max_levels": "its level limit (params.certify.max_levels, --max-levels)",
             "cell_limit": "its cell limit (2,000,000 cells in one layer: the next level "
                           "would not fit in memory)"}
    if cert.stop_reason in limit:
        return (f"the certificate stopped at {limit[cert.stop_reason]} with the gap at "
                f"{100 * cert.gap:.3g} %; repair: {repair or 'none'}")
    return repair or "gap open"


def _with_best_bound(cert: Certificate, rounds: list[RepairRound]) -> tuple[Certificate, int]:
    """The last certificate with the best bound any round proved, and that round's index.

    Every round's bound holds for every joint path of the task: a cell pruned against the
    upper bound of its round costs more than that upper bound, which is at least the best
    cost found, so min(upper, bound) = bound is a lower bound whatever the later rounds
    found.  A later certificate can prove less (it ran out of budget sooner), and a proven
    bound is not given up for it.  The tube stays the last certificate's: it is sound for the
    last (lowest) upper bound."""
    lowers = [r.lower for r in rounds]
    k = len(lowers) - 1 - int(np.argmax(lowers[::-1]))  # the latest round on a tie
    if rounds[k].lower <= cert.lower_bound:
        return cert, k
    lower = rounds[k].lower
    gap = ((cert.best_cost - lower) / cert.best_cost
           if np.isfinite(cert.best_cost) and cert.best_cost > 0 else np.inf)
    return replace(cert, lower_bound=lower, gap=gap), k


def _start_cost(task: Task, problem: Problem) -> float:
    """The cost of the spline a deformation starts from (on a dense mesh)."""
    sp = node_spline(problem.t, problem.q, problem.bc)
    tt = np.linspace(problem.t[0], problem.t[-1], 20 * len(problem.t) + 1)
    rate = cost_rate(tt, sp.derivative()(tt), task.robot.W, task.path.drift)
    return float(np.sum(0.5 * (rate[1:] + rate[:-1]) * np.diff(tt)))


def _leaves_limits(limits: JointLimits | None, d: Deformed, tol: float) -> str:
    """Why a deformed seed is no path within the joint limits ('' when every sample of a
    dense mesh is inside them up to ``tol`` [rad], or there are none)."""
    if limits is None:
        return ""
    size, t, joint = path_violation(limits, d.spline())
    if size <= tol:
        return ""
    return (f"the deformed seed ({d.cost:.6g}) leaves the joint limits ({limits.text(joint)} "
            f"by {size:.3g} rad at t = {t:.4g}): not adopted")


def certify_with_repair(task: Task, space: SolutionSpace, upper: float,
                        best_q: Callable[[np.ndarray], np.ndarray] | None,
                        params: CertifyParams, deform: DeformParams, *,
                        progress: Progress | None = None) -> Repaired:
    """Certify; while the gap is above ``params.gap`` and rounds remain, deform the
    certificate's cheapest cell path and certify again if it beat the best known cost.

    ``upper`` and ``best_q`` describe Step 5's best path (finite: the certificate's first
    time grid is sized so that no jump to a far 2π image can beat it).  With joint limits
    (``task.limits``) every certificate bounds the paths within them, seeds are deformed
    within them, and a deformed seed past them by more than ``deform.limit_tol`` is not
    adopted.
    """
    say = progress or silent
    start = time.perf_counter()
    robot, path = task.robot, task.path
    limits = getattr(task, "limits", None)
    best: Deformed | None = None
    rounds: list[RepairRound] = []
    fine = replace(deform, max_nodes=max(deform.max_nodes, 400 * len(space.structure.subtasks)))
    # while repairs are left, a certificate whose bound stalls well below the best cost stops
    # early and repair goes first; once repair has nothing more to offer (no rounds left, or
    # a seed that found nothing cheaper), one certificate runs to its full budget
    early = params.repair_rounds > 0
    repairs = 0
    cells_used = 0  # over all rounds' levels, against params.cell_budget
    while True:
        t0 = time.perf_counter()
        # one cell budget and one wall-clock budget for the whole repair loop, not one per
        # certificate (with none left, a certificate still makes its first level)
        left = replace(params, time_budget_s=max(params.time_budget_s - (t0 - start), 1e-6),
                       cell_budget=max(params.cell_budget - cells_used, 1))
        cert = certify(robot, path, upper, left, best_q=best_q, progress=say,
                       boundary=task.boundary, stop_on_stall=early, limits=limits)
        cells_used += sum(r.cells for r in cert.levels)
        rnd = RepairRound(upper, cert.lower_bound, cert.gap, time.perf_counter() - t0)
        rounds.append(rnd)
        cert, _ = _with_best_bound(cert, rounds)
        if cert.gap <= params.gap:
            rnd.reason = "gap closed"
            break
        if not early and len(rounds) > 1:
            rnd.reason = _open_gap_reason(cert, rounds[-2].reason)
            break
        if repairs >= params.repair_rounds:
            if early:
                early = False
                rnd.reason = f"gap open after {repairs} repair rounds"
                continue
            rnd.reason = _open_gap_reason(cert, f"{params.repair_rounds} repair rounds "
                                          "allowed")
            break
        repairs += 1
        t, q = cheapest_path(cert, robot, path)
        rnd.seed_cost = chord_cost(t, q, robot.W, getattr(path, "drift", None))
        say(f"repair {repairs}: gap {100 * cert.gap:.3f} %, deforming the certificate's "
            f"cheapest cell path (discrete cost {rnd.seed_cost:.6g})")
        key = ("repair", repairs)
        seed = _seed_problem(task, space, t, q)
        start_cost = _start_cost(task, seed) if seed is not None else 0.0
        if start_cost > HOPELESS * upper:  # a deformation only descends: nothing to find
            rnd.reason = (f"the cheapest cell path, as a spline, costs {start_cost:.3g}, over "
                          f"{HOPELESS:g}× the best path: no seed for a repair")
            early = False  # certify again, to the full budget
            continue
        d = deform_and_measure(task, space, [(key, seed, rnd.seed_cost,
                                              list(range(len(space.structure.subtasks))))],
                               fine)[0]
        rnd.deformed_cost, rnd.task_error, rnd.measured = d.cost, d.task_error, d.measured
        ok = d.converged and d.task_error <= deform.task_tol and np.isfinite(d.cost)
        outside = (_leaves_limits(limits, d, deform.limit_tol)
                   if ok and d.cost < upper * (1 - 1e-9) else "")
        if outside:
            rnd.reason = outside
            early = False  # certify again, to the full budget
            continue
        if ok and d.cost < upper * (1 - 1e-9):
            rnd.improved = True
            gain = (upper - d.cost) / max(upper - cert.lower_bound, 1e-300)
            best, upper, best_q = d, d.cost, d.spline()
            say(f"repair {repairs}: new best path {d.cost:.8g}")
            if gain >= MIN_GAIN:
                continue
            rnd.reason = (f"the deformed seed was cheaper by only {100 * gain:.2g} % of the "
                          "gap: the open gap is mostly the bound's own slack")
            early = False  # certify again with the new best, to the full budget
            continue
        rnd.reason = ("the cheapest cell path, deformed, did not converge on the task" if not ok
                      else "the cheapest cell path settled in a basin no cheaper than the "
                      "best path: the open gap is the bound's own slack")
        early = False  # certify again, to the full budget
    cert, k = _with_best_bound(cert, rounds)
    return Repaired(cert, best, params.gap, rounds, time.perf_counter() - start, k)
