"""The quick path (``bb quick``): the grid DP's path, deformed in its class and polished —
a candidate for the certificate before Steps 2–5 have run.

Step 5 already seeds its upper bound this way (:func:`pipeline.search.seed.dp_seed`).  On
the shipped tasks that seed lands in the best class the search finds, so certifying it
directly often settles the task in seconds: the certificate's bound holds for every joint
path of the task, in every homotopy class, whatever path it is compared with, so a quick
path within the target gap of it is certified exactly as Step 5's would be.  When it is not
(no seed, or the gap stays open), the five steps decide.  No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from pipeline.deform.spline import DeformParams
from pipeline.model.params import OptimizeParams
from pipeline.model.task import Task
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.search.optimize import (
    Deformed,
    deform_and_measure,
    polish_params,
    polish_problem,
    search_params,
)
from pipeline.search.seed import Seed, dp_seed, holds


@dataclass
class QuickPath:
    """The grid DP seed and the best path made of it (None: no valid seed)."""

    seed: Seed
    best: Deformed | None
    polished: bool  # best is the seed's polish (else the seed's class path itself)

    @property
    def reason(self) -> str:
        """Why there is no quick path ('' when there is one)."""
        return "" if self.best is not None else self.seed.reason


def quick_path(task: Task, space: SolutionSpace, p: OptimizeParams,
               deform: DeformParams) -> QuickPath:
    """The grid DP seed as a path of its class (deformed with the search's settings), then
    polished with node doubling like Step 5's best few (whose polish it then equals); the
    polish is taken when it converged on the task in the class, as Step 5 takes it."""
    K = len(space.structure.subtasks)
    seed = dp_seed(task, space, p, search_params(deform, K))
    d = seed.path
    if d is None:
        return QuickPath(seed, None, False)
    fine = polish_params(deform, K)
    polished = deform_and_measure(task, space, [(("polish", *d.key[1:]),
                                                 polish_problem(space, d), d.cost,
                                                 list(range(K)))], fine)[0]
    if polished.in_class and holds(polished, deform):
        return QuickPath(seed, replace(polished, key=d.key), True)
    return QuickPath(seed, d, False)
