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

No I/O: the stage wrapper (:func:`pipeline.analysis.run_certify`) stores what this returns.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .certify import Certificate, certify, cheapest_path
from .characterize import SolutionSpace
from .deform import DeformParams, Problem
from .optimize import Deformed, deform_and_measure
from .params import CertifyParams
from .task import Task

Progress = Callable[[str], None]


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

    certificate: Certificate
    best: Deformed | None  # a path cheaper than Step 5's, found by repair (None: none found)
    target: float  # the gap asked for
    rounds: list[RepairRound] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def certified(self) -> bool:
        """The best path is within ``target`` of a bound that holds for every joint path."""
        return bool(self.certificate.gap <= self.target)


def _seed_problem(task: Task, t: np.ndarray, q: np.ndarray) -> Problem:
    """The cheapest cell path as a deformation problem (no branch constraints: the deformed
    path may settle in any class, which is measured afterwards)."""
    return Problem(np.asarray(t, float), np.asarray(q, float), {}, task.boundary.kind)


def certify_with_repair(task: Task, space: SolutionSpace, upper: float,
                        best_q: Callable[[np.ndarray], np.ndarray] | None,
                        params: CertifyParams, deform: DeformParams, *,
                        progress: Progress | None = None) -> Repaired:
    """Certify; while the gap is above ``params.gap`` and rounds remain, deform the
    certificate's cheapest cell path and certify again if it beat the best known cost.

    ``upper`` and ``best_q`` describe Step 5's best path (``inf`` and None when it found
    none: the first certificate then bounds without pruning and its seed gives a first path).
    """
    say = progress or (lambda _m: None)
    start = time.perf_counter()
    robot, path = task.robot, task.path
    best: Deformed | None = None
    rounds: list[RepairRound] = []
    fine = replace(deform, max_nodes=max(deform.max_nodes, 400 * len(space.structure.subtasks)))
    while True:
        t0 = time.perf_counter()
        cert = certify(robot, path, upper, params, best_q=best_q, progress=say,
                       boundary=task.boundary)
        rnd = RepairRound(upper, cert.lower_bound, cert.gap, time.perf_counter() - t0)
        rounds.append(rnd)
        if cert.gap <= params.gap:
            rnd.reason = "gap closed"
            break
        if len(rounds) > params.repair_rounds:
            rnd.reason = f"gap open after {params.repair_rounds} repair rounds"
            break
        t, q = cheapest_path(cert, robot, path)
        W = robot.W
        dq = np.diff(q, axis=0)
        rnd.seed_cost = float(np.sum(0.5 * np.einsum("ni,ij,nj->n", dq, W, dq)
                                     / np.diff(t)))
        say(f"repair {len(rounds)}: gap {100 * cert.gap:.3f} %, deforming the certificate's "
            f"cheapest cell path (discrete cost {rnd.seed_cost:.6g})")
        key = ("repair", len(rounds))
        d = deform_and_measure(task, space, [(key, _seed_problem(task, t, q), rnd.seed_cost,
                                              list(range(len(space.structure.subtasks))))],
                               fine)[0]
        rnd.deformed_cost, rnd.task_error, rnd.measured = d.cost, d.task_error, d.measured
        ok = d.converged and d.task_error <= deform.task_tol and np.isfinite(d.cost)
        if not ok:
            rnd.reason = "the deformed seed did not converge on the task"
            break
        if not d.cost < upper * (1 - 1e-9):
            rnd.reason = ("the seed settled in a basin no cheaper than the best path: the "
                          "open gap is the bound's own slack")
            break
        rnd.improved = True
        best, upper = d, d.cost
        best_q = d.spline()
        say(f"repair {len(rounds)}: new best path {d.cost:.8g}")
    return Repaired(cert, best, params.gap, rounds, time.perf_counter() - start)
