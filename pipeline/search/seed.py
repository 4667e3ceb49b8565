"""A second candidate for Step 5's first upper bound: the grid DP's path, deformed (#13).

Step 5 prunes a block or complete class when its (heuristic) lower bound exceeds the upper
bound UB, the cost of the best real path known.  The paper's first UB is the cheapest route
of the refined network, deformed.  On ``general.yaml`` that is 15.2466 against an optimum of
15.0475; on the general path twice (24 crossings) it is 91.56 against 65.5872 found, and
with so weak a UB Step 5 deforms thousands of block classes before its search can stop.

A coarse grid DP (4 steps per sub-task, 2·360 states per step: 0.4 s on ``general``) is a
cheap heuristic for a good basin.  Its path is deformed free of branch constraints (as the
certificate's repair does with its cheapest cell path), settling in a local optimum of the
class it lies in, and then once more as a path of that class (:func:`class_path`):
15.047502 on ``general``, 65.5872 on the 24-crossing path.  Its cost is a real path's, so
``min(paper's UB, seed)`` is as valid an upper bound as the paper's, and every class whose
bound is below the final best is still deformed.

No I/O here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pipeline.baselines.grid_dp import grid_dp
from pipeline.deform.spline import DeformParams, Problem, initial_nodes
from pipeline.model.params import OptimizeParams
from pipeline.model.robots import is_planar_3r
from pipeline.model.task import Task
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.search.optimize import Deformed, deform_and_measure, route_problem

MIN_STEPS = 26  # fewest DP steps in all: a one-sub-task task still needs its turns resolved


@dataclass(frozen=True)
class Seed:
    """The DP seed of Step 5's upper bound, or why there is none."""

    path: Deformed | None  # the deformed DP path, keyed ("class", *its measured class)
    dp_cost: float  # the DP's discrete cost (nan when not run)
    steps: int
    phi: int
    elapsed_s: float
    reason: str = ""  # why there is no seed path ('' when there is one)

    def summary(self) -> dict:
        return {"cost": None if self.path is None else float(self.path.cost),
                "class": None if self.path is None else list(self.path.key[1:]),
                "dp_cost": None if not np.isfinite(self.dp_cost) else float(self.dp_cost),
                "dp_grid": (f"{self.steps} x 2*{self.phi}" if np.isfinite(self.dp_cost)
                            else None),
                "elapsed_s": round(self.elapsed_s, 4),
                "reason": self.reason}


def seed_problem(task: Task, space: SolutionSpace, t: np.ndarray, q: np.ndarray) -> Problem:
    """A sampled path (t, q) of the whole task as a deformation problem without branch
    constraints: the deformed path may settle in any class, which is measured afterwards.

    With joint limits (``task.limits``) the deformation keeps them.

    Its points are resampled onto the nodes Step 5 gives a complete path (eq. 12's monitor
    over the whole task: denser where the path moves fast).  A spline through every point
    of a jagged path (a certificate's cell path, a grid path) oscillates between them
    (open-fixed seed 9 of the campaign: Newton's objective 5·10⁹ against a best path of 35,
    still in its dense Newton steps after 40 minutes)."""
    p = task.params.optimize
    t, q = np.asarray(t, float), np.asarray(q, float)
    n = len(space.structure.subtasks)
    tk, qk = initial_nodes(t, q, np.gradient(q, t, axis=0), task.robot.W, float(t[0]),
                           float(t[-1]), density=p.nodes_per_unit_time,
                           min_nodes=p.min_nodes * n, max_step=p.max_node_step,
                           max_nodes=max(600, 100 * n))
    if task.boundary.kind == "fixed":  # the ends exactly as the given path has them
        qk[0], qk[-1] = q[0], q[-1]
    return Problem(tk, qk, {}, task.boundary.kind, limits=getattr(task, "limits", None))


def dp_seed(task: Task, space: SolutionSpace, p: OptimizeParams,
            deform: DeformParams) -> Seed:
    """Step 5's second first upper bound: a coarse grid DP, its path deformed in this
    process (so the result never depends on the executor) and its class measured.

    None (with the reason) when switched off (``seed_steps`` 0), for periodic ends (the
    closed grid DP costs (2N)³·T), a robot the DP does not model, or when the deformed path
    is no valid complete path (it left every class, missed the task's tolerance, or did not
    converge)."""
    K = len(space.structure.subtasks)
    steps = max(MIN_STEPS, p.seed_steps * K)
    t0 = time.perf_counter()

    def none(reason: str, dp_cost: float = float("nan")) -> Seed:
        return Seed(None, dp_cost, steps, p.seed_phi, time.perf_counter() - t0, reason)

    if p.seed_steps == 0:
        return none("off (params.optimize.seed_steps = 0)")
    kind = task.boundary.kind
    if kind == "periodic":
        return none("periodic ends (the closed grid DP is (2N)^3 T operations)")
    if not is_planar_3r(task.robot):
        return none("the grid DP models planar 3R arms only")
    fixed = kind == "fixed"
    dp = grid_dp(task.robot, task.path, steps=steps, phi_samples=p.seed_phi,
                 start=np.array(task.boundary.start) if fixed else None,
                 end=np.array(task.boundary.end) if fixed else None)
    problem = seed_problem(task, space, dp.t, dp.q)
    d = deform_and_measure(task, space, [(("seed",), problem, dp.cost, list(range(K)))],
                           deform)[0]
    if min(d.measured) < 0:
        return none("its deformed path is in no class", dp.cost)
    if not holds(d, deform):
        return none("its deformation did not converge on the task", dp.cost)
    c = class_path(task, space, d, p, deform)
    if c is None:
        return none("its path, deformed again within its class (nodes and branch "
                    "constraints at the coregular instants), left the class or the task",
                    dp.cost)
    return Seed(c, dp.cost, steps, p.seed_phi, time.perf_counter() - t0)


def class_path(task: Task, space: SolutionSpace, d: Deformed, p: OptimizeParams,
               deform: DeformParams) -> Deformed | None:
    """The free seed path ``d`` (measured in class ``d.measured``) as a path of that class
    like the search's own: nodes per sub-task (eq. 12) with one at every coregular instant,
    constrained to the class's bifurcation branch there, deformed again from ``d``.

    Polishing (which puts branch constraints on the node at each coregular instant) and the
    bound checks (which restrict a path to sub-tasks and blocks at its nodes) need those
    nodes; the free seed's nodes are placed over the whole task and miss the instants (on a
    closed 3-sub-task path by 0.007 in t: the polish then pinned the wrong node to the branch
    and the bound checks reported 2 violations that the exact restrictions do not have).
    None when the result leaves the class or misses the task's tolerance."""
    K = len(space.structure.subtasks)
    route = [int(e) for e in d.measured]
    sp = d.spline()
    dsp = sp.derivative()
    lt = space.layer_times
    pieces = []
    for k in range(K):
        inner = d.t[(d.t > lt[k]) & (d.t < lt[k + 1])]
        tt = np.concatenate([[lt[k]], inner, [lt[k + 1]]])
        pieces.append((tt, sp(tt), dsp(tt)))
    pr = route_problem(task, space, pieces, list(range(K)), route, p, d.bc)
    if task.boundary.kind == "fixed":  # the ends exactly as the seed has them
        pr.q[0], pr.q[-1] = d.q[0], d.q[-1]
    pr.limits = getattr(task, "limits", None)
    c = deform_and_measure(task, space, [(("class", *route), pr, d.initial_cost,
                                          list(range(K)))], deform)[0]
    return c if c.in_class and holds(c, deform) else None


def holds(d: Deformed, deform: DeformParams) -> bool:
    """A deformed path that converged on the task (to its tolerance) at a finite cost."""
    return bool(d.converged and d.task_error <= deform.task_tol and np.isfinite(d.cost))
