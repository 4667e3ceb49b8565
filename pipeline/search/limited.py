"""Steps 2–5 inside joint limits that cut the self-motion manifolds.

The roadmap of arcs (:mod:`pipeline.roadmap.holes`) has one node per *tube* (an arc followed
between two limit events); a homotopy class of limited paths is a route, one tube per
sub-task.  Where some manifolds stay whole inside the limits, a whole one is a tube as well,
and a route stands for every winding round it (the restricted DP of Steps 2 and 5 and the
deformation take the cheapest they reach; ``bb certify`` bounds every path).  The steps
follow the paper's:

2. an initial path through the middle of every tube (:func:`plan_tubes`);
3. every tube's path deformed with free ends, inside the limits: its cost is the tube's
   optimum, the sub-task bound of every route through it (:func:`deform_tubes`);
4. no joins are planned: a route's tubes meet at their event on a shared node, so its
   initial path is built whole in Step 5 (:func:`pipeline.plan.arcs.route_path`);
5. routes cheapest sub-task bound first, each deformed whole inside the limits, until the
   next bound reaches the best cost (:func:`optimize_routes`).

Every deformed path is checked against the limits on a mesh ``LIMIT_CHECK``× denser than its
nodes, and its route is measured (the arc it is on at every sampled time of every sub-task).
No I/O.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.deform.spline import DeformParams, DeformResult, Problem, deform_many, initial_nodes
from pipeline.model.limits import LIMIT_TOL
from pipeline.model.params import DeformSettings
from pipeline.model.task import Task
from pipeline.plan.arcs import Tube, route_path, tube_path, tubes
from pipeline.progress import Progress, silent
from pipeline.roadmap.holes import (
    LimitedStructure,
    end_mask,
    grid_node,
    layer_links,
    overlap,
)
from pipeline.search.arc_routes import RouteSearch, periodic_routes, routes_by_bound, search
from pipeline.search.bounds import count_bounded

LIMIT_CHECK = 200  # mesh density (per node interval) of the stored paths' limit check


@dataclass
class TubePath:
    """A path through one tube: (sub-task, arc), its samples or nodes (t, q), its cost, and
    what was checked."""

    subtask: int
    arc: int
    t: np.ndarray
    q: np.ndarray
    cost: float = np.nan
    task_error: float = np.nan
    residual: float = np.nan
    converged: bool = False
    on_boundary: bool = False
    excursion: float = 0.0  # largest excursion outside the limits on the check mesh [rad]
    measured: tuple[int, ...] = ()  # the arc measured per sub-task it spans (−1: none)


@dataclass
class LimitedResult:
    """Step 5 inside the limits: every complete deformation and the search."""

    search: RouteSearch
    paths: dict[tuple[int, ...], TubePath] = field(default_factory=dict)  # route -> path

    @property
    def best(self) -> TubePath | None:
        return None if self.search.best is None else self.paths[self.search.best]


def plan_tubes(task: Task, s: LimitedStructure) -> tuple[list[list[Tube]], list[TubePath]]:
    """Step 2: the tubes and an initial path through the middle of each one that some path
    from t = 0 to t = 1 can use (the others are dead ends)."""
    tb = tubes(s)
    out = []
    for j, layer in enumerate(tb):
        live = s.live_at(s.layers[j])
        for tube in layer:
            if not live[tube.arc]:
                continue
            t, q = tube_path(task.robot.links, task.robot.W, task.path, tube)
            out.append(TubePath(tube.subtask, tube.arc, t, q))
    return tb, out


def _nodes(task: Task, t: np.ndarray, q: np.ndarray, _: DeformSettings | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (12)'s nodes on a sampled initial path (the task's Step 3 node settings)."""
    p = task.params.deform
    qd = np.gradient(q, t, axis=0)
    return initial_nodes(t, q, qd, task.robot.W, float(t[0]), float(t[-1]),
                         density=p.nodes_per_unit_time, min_nodes=p.min_nodes,
                         max_step=p.max_node_step)


def excursion(task: Task, res: DeformResult) -> float:
    """The largest excursion of a deformed path outside the limits [rad] on a mesh
    :data:`LIMIT_CHECK`× denser than its nodes (0 inside)."""
    sp = res.spline()
    tt = np.linspace(res.t[0], res.t[-1], LIMIT_CHECK * (len(res.t) - 1) + 1)
    return float(max(0.0, -task.limits.slack(sp(tt), tt).min()))


def measure_route(s: LimitedStructure, tb: list[list[Tube]], sp, subtasks: range
                  ) -> tuple[int, ...]:
    """The arc a path (spline ``sp``) is on in each sub-task: the tube whose component holds
    it at every sampled fiber of the sub-task (−1 where no one tube does)."""
    out = []
    for j in subtasks:
        live = s.live_at(s.layers[j])
        layer = [tube for tube in tb[j] if live[tube.arc]]
        fibers = layer[0].fibers if layer else ()
        seen = set()
        for k, f in enumerate(fibers):
            if k % 4 and k != len(fibers) - 1:
                continue  # every 4th fiber and the last suffice
            i, b = grid_node(sp(f.t), f.samples)
            c = _nearest_label(f, b, i)
            seen.add(next((tube.arc for tube in layer if tube.components[k] == c), -1))
        out.append(seen.pop() if len(seen) == 1 else -1)
    return tuple(out)


def _nearest_label(f, b: int, i: int, reach: int = 3) -> int:
    """The component at grid node (b, i), or at the nearest feasible node of that branch
    within ``reach`` (a path on a limit lies between grid nodes)."""
    for d in range(reach + 1):
        for j in ((i + d) % f.samples, (i - d) % f.samples):
            if f.label[b, j] >= 0:
                return int(f.label[b, j])
    return -1


MAX_NODES = 1500  # of a deformation inside the limits: a path pressing on a limit along a
# stretch needs nodes close together at its ends for the spline not to swing past it


def initial_dps(s: LimitedStructure) -> tuple[str, ...]:
    """The initial-path DPs every tube and route starts from (pipeline.plan.arcs.DPS); the
    cheapest valid deformation is kept.  Where whole manifolds are tubes ("mixed") the coarse
    DP too: the dense one's short steps can pick a dearer winding round them."""
    return ("dense", "coarse") if s.regime == "mixed" else ("dense",)


def limited_params(params: DeformParams) -> DeformParams:
    """The deformation settings inside the limits (:data:`MAX_NODES`)."""
    return replace(params, max_nodes=max(params.max_nodes, MAX_NODES))


def _deformed(task: Task, s: LimitedStructure, tb: list[list[Tube]], problems: list[Problem],
              params: DeformParams, subtasks: range, keys: list[tuple[int, int]]
              ) -> list[TubePath]:
    """Deform ``problems`` inside the limits and measure each result: its cost, checks and
    route over ``subtasks`` (a deformation that fails numerically is kept as invalid)."""
    params = limited_params(params)
    try:
        results = deform_many(task.robot, task.path, problems, params, limits=task.limits)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):
        results = []
        for pr in problems:  # one by one: only the one that failed is lost
            try:
                results.append(deform_many(task.robot, task.path, [pr], params,
                                           limits=task.limits)[0])
            except (ValueError, FloatingPointError, np.linalg.LinAlgError):
                results.append(None)
    out = []
    for (j, a), pr, res in zip(keys, problems, results, strict=True):
        if res is None or not np.isfinite(res.q).all():
            out.append(TubePath(j, a, pr.t, pr.q, np.inf, np.inf, np.inf, False, False,
                                np.inf, (-1,) * len(subtasks)))
            continue
        out.append(TubePath(j, a, res.t, res.q, res.cost, res.task_error, res.residual,
                            bool(res.converged), bool(res.on_boundary), excursion(task, res),
                            measure_route(s, tb, res.spline(), subtasks)))
    return out


def _best(candidates: list[TubePath], want: tuple[int, ...], task_tol: float) -> TubePath:
    """The cheapest candidate that holds the task, the limits and its route (else the
    first)."""
    ok = [c for c in candidates if c.task_error <= task_tol and c.excursion <= LIMIT_TOL
          and tuple(c.measured) == tuple(want)]
    return min(ok, key=lambda c: c.cost) if ok else candidates[0]


def deform_tubes(task: Task, s: LimitedStructure, tb: list[list[Tube]],
                 initial: list[TubePath], params: DeformParams,
                 progress: Progress | None = None) -> list[TubePath]:
    """Step 3: every tube's path deformed with free ends inside the limits, from the stored
    initial path (the dense DP's) and from the coarse DP's; the cheaper valid one is the
    tube's optimum."""
    say = progress or silent
    problems, keys = [], []
    kinds = initial_dps(s)
    for tp in initial:
        tube = tb[tp.subtask][tp.arc]
        for kind in kinds:
            t, q = (tp.t, tp.q) if kind == "dense" else tube_path(
                task.robot.links, task.robot.W, task.path, tube, dp=kind)
            problems.append(Problem(*_nodes(task, t, q, params)))
            keys.append((tp.subtask, tp.arc))
    say("deforming tube paths", done=0, total=len(initial))
    results = []
    for j in sorted({k[0] for k in keys}):
        idx = [i for i, k in enumerate(keys) if k[0] == j]
        results += list(zip(idx, _deformed(task, s, tb, [problems[i] for i in idx], params,
                                           range(j, j + 1), [keys[i] for i in idx]),
                            strict=True))
    results = [r for _, r in sorted(results, key=lambda e: e[0])]
    out = [_best(results[n * len(kinds):(n + 1) * len(kinds)], (tp.arc,),
                 params.task_tol) for n, tp in enumerate(initial)]
    say("deforming tube paths", done=len(initial), total=len(initial))
    return out


def tube_costs(s: LimitedStructure, segments: list[TubePath], task_tol: float
               ) -> list[np.ndarray]:
    """Each tube's sub-task bound, by sub-task and arc: its optimum when its deformation
    held the task, the limits and its tube; 0 (a bound, if a useless one) for a live tube
    whose deformation did not, so its routes are still searched; inf for dead tubes."""
    costs = [np.where(s.live_at(f), 0.0, np.inf) for f in s.layers]
    for sg in segments:
        if valid_segment(sg, task_tol):
            costs[sg.subtask][sg.arc] = sg.cost
    return costs


def valid_segment(sg: TubePath, task_tol: float) -> bool:
    """A deformed tube path that holds the task, stays inside the limits and in its tube."""
    return (sg.task_error <= task_tol and sg.excursion <= LIMIT_TOL
            and sg.measured == (sg.arc,))


def _route_problem(task: Task, tb: list[list[Tube]], route: tuple[int, ...],
                   params: DeformParams, dp: str = "dense") -> Problem:
    """The deformation problem of a route's whole path from the initial-path DP ``dp``,
    with the task's boundary condition."""
    bc = task.boundary.kind
    tubes_ = [tb[j][a] for j, a in enumerate(route)]
    ends = (None, None)
    if bc == "fixed":
        ends = (_on_arc(tubes_[0], 0, np.array(task.boundary.start)),
                _on_arc(tubes_[-1], -1, np.array(task.boundary.end)))
    t, q = route_path(task.robot.links, task.robot.W, task.path, tubes_, *ends, dp=dp)
    tn, qn = _nodes(task, t, q, params)
    if bc == "fixed":
        qn[0], qn[-1] = _near_image(task.boundary.start, qn[0]), _near_image(
            task.boundary.end, qn[-1])
    if bc == "periodic":
        qn[-1] = qn[0] + 2 * np.pi * np.round((qn[-1] - qn[0]) / (2 * np.pi))
    return Problem(tn, qn, bc=bc)


def _on_arc(tube: Tube, k: int, q: np.ndarray) -> int:
    """The grid node of a tube's arc at fiber ``k`` nearest to the configuration ``q``."""
    f = tube.fibers[k]
    i, b = grid_node(q, f.samples)
    order = tube.order[k]
    bb, ii = np.divmod(order, f.samples)
    dist = np.where(bb == b, np.abs((ii - i + f.samples // 2) % f.samples - f.samples // 2),
                    f.samples)
    return int(order[int(np.argmin(dist))])


def _near_image(q_end: tuple[float, ...], q: np.ndarray) -> np.ndarray:
    """A fixed end configuration, taken at the 2π image of each joint nearest to ``q``
    (a fixed end holds modulo whole turns of the joints it does not limit)."""
    e = np.asarray(q_end, dtype=float)
    return e + 2 * np.pi * np.round((q - e) / (2 * np.pi))


def _routes(task: Task, s: LimitedStructure, tb: list[list[Tube]], costs: list[np.ndarray]):
    """The task's routes (its boundary condition's) in nondecreasing order of bound."""
    links = layer_links(s)
    bc = task.boundary.kind
    if bc == "periodic":
        return periodic_routes(costs, links, _closing(s, tb))
    first = end_mask(s.layers[0], None, s.samples)
    last = end_mask(s.layers[-1], None, s.samples)
    if bc == "fixed":
        first = _end_arcs(s, tb, 0, np.array(task.boundary.start))
        last = _end_arcs(s, tb, -1, np.array(task.boundary.end))
    return routes_by_bound(costs, links, first, last)


def promising_routes(task: Task, s: LimitedStructure, tb: list[list[Tube]],
                     costs: list[np.ndarray], upper: float, limit: int) -> tuple[int, bool]:
    """Routes whose bound is at most ``upper`` (the first upper bound), counted up to
    ``limit``: (count, exact)."""
    return count_bounded(_routes(task, s, tb, costs), upper, limit)


def optimize_routes(task: Task, s: LimitedStructure, tb: list[list[Tube]],
                    costs: list[np.ndarray], params: DeformParams, *, max_routes: int,
                    progress: Progress | None = None,
                    on_path: Callable[[TubePath], None] | None = None) -> LimitedResult:
    """Step 5: routes cheapest bound first, each deformed whole inside the limits; a route
    whose path leaves the limits, the task or its route counts as not built (cost inf)."""
    say = progress or silent
    routes = _routes(task, s, tb, costs)
    result = LimitedResult(RouteSearch())

    def deform_route(route: tuple[int, ...]) -> float:
        problems = [_route_problem(task, tb, route, params, dp) for dp in initial_dps(s)]
        tp = _best(_deformed(task, s, tb, problems, params, range(len(tb)),
                             [(-1, -1)] * len(problems)), route, params.task_tol)
        result.paths[route] = tp
        say("deforming routes, cheapest bound first", done=len(result.paths))
        if on_path:
            on_path(tp)
        valid = (tp.task_error <= params.task_tol and tp.excursion <= LIMIT_TOL
                 and tuple(tp.measured) == tuple(route))
        return tp.cost if valid else np.inf

    result.search = search(routes, deform_route, max_routes=max_routes)
    return result


def _end_arcs(s: LimitedStructure, tb: list[list[Tube]], end: int, q: np.ndarray
              ) -> np.ndarray:
    """The arcs of the first (``end`` 0) or last (−1) sub-task whose tube holds the fixed
    configuration ``q`` at t = 0 or 1."""
    layer = tb[end]
    f = layer[0].fibers[end]
    i, b = grid_node(q, f.samples)
    c = _nearest_label(f, b, i)
    k = 0 if end == 0 else len(layer[0].fibers) - 1
    return np.array([tube.components[k] == c for tube in layer])


def _closing(s: LimitedStructure, tb: list[list[Tube]]) -> np.ndarray:
    """(last arcs, first arcs): the last sub-task's arc at t = 1 is the first sub-task's at
    t = 0 (a closed task path: the same fiber)."""
    f0, f1 = tb[0][0].fibers[0], tb[-1][0].fibers[-1]
    M = overlap(f1, f0) > 0
    return np.array([[M[lt.components[-1], ft.components[0]] for ft in tb[0]]
                     for lt in tb[-1]])

