"""Step 5 (Section 3.5): bounds, pruning and complete-path deformation.

1. The cheapest refined route of Step 4 is deformed into a locally optimal complete path; its
   cost is the first upper bound UB.  Classes whose sub-task bound (sum of the sub-task
   homotopy optimal costs, Step 3) is at most UB are the paper's *promising* classes.
2. Tighter bounds (:mod:`pipeline.search.bounds`): every block class (e_k, …) of a partition of the
   sub-tasks into blocks of 2, then 4 and 8, that lies on some route still within UB is
   deformed with free ends; its cost replaces the sum of its halves' bounds where it is
   higher.  A class with several local optima can land in a costlier one, so where that
   first optimum raised the bound enough to prune, the class is deformed again from other
   initial paths (``block_starts``, :func:`block_alternatives`) and its bound is the least
   optimum found; classes whose optima disagree are reported.
3. Classes are enumerated lazily in increasing bound and deformed in fixed-size batches; UB
   drops as better paths appear, and the search stops when the next bound exceeds UB.  No
   class whose bound is below the best cost found is left undeformed, so the best path is the
   global optimum whenever every class's optimum is its best local optimum (the paper's
   premise for its bounds).
4. The best few optima are deformed again with doubled nodes (the search's costs are those of
   real paths, hence valid upper bounds, and within the node-doubling tolerance of these).

Boundary conditions (:mod:`pipeline.kinematics.boundary`): for ``fixed`` and ``periodic``
tasks a complete
class's initial path has its ends pinned before the deformation (fixed: onto images of the
given configurations; periodic: the end onto the nearest image of the start, which decides
the 2π shift), one candidate per way round each end's self-motion manifold; all candidates
are deformed and the cheapest valid one is the class's result.  Routes whose start (end)
bb-node does not contain the fixed start (end) configuration cannot meet the condition and
are left out of the search graph.  Block and sub-task bounds keep free ends: a free-end
optimum is a relaxation, so they remain lower bounds of the constrained classes.

Work goes to an executor in fixed batches whose composition never depends on it, and every
finished deformation is handed to a checkpoint callback, so a run that is interrupted
resumes without redoing work and ends with the same result.  No I/O here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import networkx as nx
import numpy as np

from pipeline.deform.spline import (
    DeformParams,
    NodeBranch,
    Problem,
    chained_problem,
    deform_many,
    initial_nodes,
    node_spline,
    periodic_shift,
)
from pipeline.kinematics.boundary import (
    BLEND,
    Unpinnable,
    blend_windows,
    blended_moves,
    containing_sets,
    end_moves,
    pin_fixed,
    pin_periodic,
)
from pipeline.kinematics.jointpath import piecewise_cost
from pipeline.kinematics.selfmotion import nearest_on, newton_project
from pipeline.model.params import OptimizeParams
from pipeline.model.task import Task
from pipeline.progress import Progress, silent
from pipeline.refine.network import TWO_PI, RefinedNetwork, piece_cost, route_dp, subtask_edges
from pipeline.roadmap import combinatorics as roadmap
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.roadmap.classify import classify
from pipeline.search import bounds
from pipeline.store.executors import Executor, SerialExecutor

Key = tuple  # ("class", e_0, …, e_{K−1}), ("block", start, k, e_k, …) or ("polish", e_0, …)
MAX_BLOCK_CLASSES = 200_000  # most classes of one block a level lists (else it is not used)


@dataclass
class Deformed:
    """One deformed path (a complete class, a block class or a polished optimum) and what was
    measured on it."""

    key: Key
    t: np.ndarray
    q: np.ndarray
    cost: float
    initial_cost: float
    task_error: float
    residual: float
    converged: bool
    measured: tuple[int, ...]  # measured edge numbers per sub-task (−1: no class)
    bc: str = "free"

    @property
    def in_class(self) -> bool:
        return tuple(self.measured) == tuple(self.key[-len(self.measured):])

    @property
    def shift(self) -> np.ndarray:
        """Periodic: q_last − q_first ∈ 2πℤⁿ (the nodes close on that image); else zeros."""
        if self.bc == "periodic":
            return periodic_shift(self.q)
        return np.zeros(self.q.shape[1])

    def spline(self):
        return node_spline(self.t, self.q, self.bc)


@dataclass
class OptimizeResult:
    """Step 5's output."""

    homotopy_classes: int
    first_upper_bound: float
    promising: int  # classes with sub-task bound ≤ first UB
    promising_exact: bool  # False when counting stopped at count_limit
    deformed: dict[Key, Deformed]  # every deformation, block and complete
    order: list[tuple[float, float, tuple[int, ...]]]  # (block-tightened lb, sub-task lb, class)
    best: Deformed | None
    polished: dict[Key, Deformed]
    needed_with_subtask_bounds: int  # classes with sub-task bound ≤ best cost
    needed_with_subtask_bounds_exact: bool
    unbuildable: list[tuple[float, tuple[int, ...]]]  # promising classes with no refined route
    block_bounds: dict[tuple[int, ...], float]  # (first sub-task, *edges) -> block optimum
    stop_bound: float  # the first bound the search did not deform (> UB)
    upper_bounds: list[float] = field(default_factory=list)  # UB after each round
    block_level: int = 0  # blocks of 2^level sub-tasks bound the search
    search_graph: object = None  # the block graph the search enumerated (edge attr "lb")
    bound_checks: dict = field(default_factory=dict)  # see check_bounds
    resumed: int = 0  # deformations taken from an interrupted run's checkpoint
    feasible_classes: int | None = None  # fixed ends: classes that can meet them (else None)
    unbuildable_reasons: dict[tuple[int, ...], str] = field(default_factory=dict)
    # every valid optimum found in a block class with an optimum of its own: (key of the
    # deformation, cost), its own starts first (see block_minima); bound = the least
    block_optima: dict[tuple[int, ...], list[tuple[Key, float]]] = field(default_factory=dict)
    seed: dict = field(default_factory=dict)  # the DP seed of UB (pipeline.search.seed)

    def blocks_with_several_optima(self, rel_tol: float = 1e-6
                                   ) -> list[tuple[float, tuple[int, ...], list[float]]]:
        """Block classes whose optima disagree by more than ``rel_tol`` (relative to the
        least): (relative spread, block class, costs), widest first.  Their bound is the
        least; a single start could have landed in the costlier basin."""
        out = []
        for bk, found in self.block_optima.items():
            costs = [c for _, c in found]
            lo, hi = min(costs), max(costs)
            spread = (hi - lo) / max(abs(lo), 1e-300)
            if spread > rel_tol:
                out.append((spread, bk, costs))
        return sorted(out, key=lambda e: (-e[0], e[1]))

    def complete(self) -> list[Deformed]:
        """Deformed complete paths (polished where polished), cheapest first."""
        out = [self.polished.get(k, d) for k, d in self.deformed.items() if k[0] == "class"]
        return sorted(out, key=lambda d: (d.cost, d.key))


# -- building the paths to deform ----------------------------------------------------------


def edge_nodes(space: SolutionSpace) -> list[dict[int, tuple[int, int]]]:
    """Per sub-task: edge number -> (start bb-node, end bb-node) of that class."""
    return [{e: (u, v) for u, v, e in subtask_edges(space, k)}
            for k in range(len(space.structure.subtasks))]


def route_problem(task: Task, space: SolutionSpace, pieces: list, ks: list[int],
                  route: list[int], p: OptimizeParams, bc: str, pin: bool = False) -> Problem:
    """Nodes (eq. 12) over the given sub-task pieces, with bifurcation-branch constraints at
    every interior coregular instant (the bb-node the class passes there).

    Pieces that do not meet (Step 3 optima of neighbouring sub-tasks) are joined with
    ``pin``: each piece's first node moves along its coregular branch onto the previous
    piece's last node, the piece's nodes in the first half of its sub-task following by a
    smoothly decaying share (:func:`~pipeline.kinematics.boundary.blended_moves`); raises
    :class:`~pipeline.kinematics.boundary.Unpinnable` when a node is not on its branch."""
    subs = space.structure.subtasks
    nodes = edge_nodes(space)
    robot = task.robot
    W = robot.W
    sets: list[tuple[np.ndarray, np.ndarray]] = []
    ends: list = []
    for i, (k, (t, q, v)) in enumerate(zip(ks, pieces, strict=True)):
        s = subs[k]
        tk, qk = initial_nodes(t, q, v, W, s.t0, s.t1, density=p.nodes_per_unit_time,
                               min_nodes=p.min_nodes, max_step=p.max_node_step)
        if pin and i > 0:
            qk, _ = newton_project(robot, task.path.x(tk), qk)
            prev = sets[-1][1][-1]
            qk = qk + TWO_PI * np.round((prev - qk[0]) / TWO_PI)
            branch = space.nodes[(k, nodes[k][route[i]][0])]
            moves = end_moves(robot, branch, qk[0], prev)[:1]
            ((idx, new),) = blended_moves(robot, task.path, tk, qk, 0, branch, moves,
                                          BLEND * (s.t1 - s.t0))
            qk = qk.copy()
            qk[idx] = new
        sets.append((tk, qk))
        # the coregular instant at the start of sub-task k (none at the task's start)
        ends.append(space.nodes[(k, nodes[k][route[i]][0])] if k > 0 else None)
    last = ks[-1]
    ends.append(space.nodes[(last + 1, nodes[last][route[-1]][1])] if last + 1 < len(subs)
                else None)
    return chained_problem(sets, ends, bc)


@dataclass
class ClassBuild:
    """The deformation problems of one complete class and its refined route's cost.

    Free ends: one problem.  Fixed or periodic ends: one per way of pinning them (the
    windings of :mod:`pipeline.kinematics.boundary`), the shortest moves first.  No problems and a
    ``reason`` when the class has no refined route or cannot meet the boundary condition."""

    problems: list[Problem]
    cost: float
    reason: str = ""


def pinned_problems(task: Task, space: SolutionSpace, route: tuple[int, ...], pr: Problem,
                    both_ways: bool = True) -> list[Problem]:
    """The complete-path problem ``pr`` of class ``route`` with its ends pinned to the task's
    boundary condition (unchanged for free ends); raises :class:`Unpinnable`.

    The blend windows (:func:`~pipeline.kinematics.boundary.blend_windows`) lie in the first
    and last sub-task, so no node moves across a coregular instant."""
    kind = task.boundary.kind
    if kind == "free":
        return [pr]
    subs = space.structure.subtasks
    K = len(subs)
    nodes = edge_nodes(space)
    start_set = space.nodes[(0, nodes[0][route[0]][0])]
    end_set = space.nodes[(K, nodes[K - 1][route[-1]][1])]
    w0, w1 = blend_windows(subs)
    robot, path = task.robot, task.path
    if kind == "fixed":
        cands = pin_fixed(robot, path, pr.t, pr.q, start_set, end_set,
                          np.array(task.boundary.start), np.array(task.boundary.end), w0, w1,
                          both_ways=both_ways)
    else:
        cands = pin_periodic(robot, path, pr.t, pr.q, end_set, w1, both_ways=both_ways)
    return [Problem(c.t, c.q, dict(pr.branches), kind, c.shift) for c in cands]


def class_problems(task: Task, space: SolutionSpace, net: RefinedNetwork,
                   route: tuple[int, ...], p: OptimizeParams) -> ClassBuild:
    """The refined route of a complete class as deformation problems (ends pinned to the
    boundary condition, every way round), with the route's cost."""
    pieces = net.pieces(list(route))
    if pieces is None:
        return ClassBuild([], np.inf, "no refined route (a kept segment or join is missing)")
    cost = piece_cost(net)
    K = len(route)
    c0 = sum(cost(k, route[k - 1] if k else -1, route[k], route[k + 1] if k + 1 < K else -1)
             for k in range(K))
    bc = task.boundary.kind
    pr = route_problem(task, space, pieces, list(range(K)), list(route), p, bc)
    try:
        return ClassBuild(pinned_problems(task, space, tuple(route), pr), c0)
    except Unpinnable as exc:
        return ClassBuild([], c0, str(exc))


def polish_problem(space: SolutionSpace, d: Deformed) -> Problem:
    """A complete class path ``d`` (key ("class", *route)) as the problem that polishes it:
    its nodes, each one nearest a coregular instant pinned to the class's bifurcation
    branch there."""
    route = d.key[1:]
    nodes = edge_nodes(space)
    branches = {}
    for layer in range(1, len(space.structure.subtasks)):
        i = int(np.argmin(np.abs(d.t - space.layer_times[layer])))
        branches[i] = NodeBranch(space.nodes[(layer, nodes[layer][route[layer]][0])])
    return Problem(d.t, d.q, branches, d.bc, d.shift)


def search_params(deform: DeformParams, n_subtasks: int) -> DeformParams:
    """The deformation settings of the search's complete and block classes (no node
    doubling, room for 200 nodes per sub-task): polishing refines the best few."""
    return replace(deform, cost_tol=0.0, max_nodes=max(deform.max_nodes, 200 * n_subtasks))


def polish_params(deform: DeformParams, n_subtasks: int) -> DeformParams:
    """The deformation settings of a polish (node doubling on, room for 400 nodes per
    sub-task)."""
    return replace(deform, max_nodes=max(deform.max_nodes, 400 * n_subtasks))


def fixed_end_nodes(task: Task, space: SolutionSpace) -> tuple[list[int], list[int]] | None:
    """Fixed ends: the start bb-nodes (layer 0) containing boundary.start and the end bb-nodes
    (last layer) containing boundary.end; None for other boundary conditions."""
    if task.boundary.kind != "fixed":
        return None
    K = len(space.structure.subtasks)
    robot = task.robot
    return (containing_sets(robot, space.layer_nodes(0), np.array(task.boundary.start)),
            containing_sets(robot, space.layer_nodes(K), np.array(task.boundary.end)))


def boundary_graph(G: nx.MultiDiGraph, ends: tuple[list[int], list[int]] | None
                   ) -> nx.MultiDiGraph:
    """The bb-roadmap without the edges that leave a start node or reach an end node outside
    ``ends`` (from :func:`fixed_end_nodes`): its routes are the classes that can meet fixed
    ends.  The roadmap itself when ``ends`` is None."""
    if ends is None:
        return G
    lay = roadmap.layers(G)
    first, last = set(lay[0]), set(lay[-1])
    start_ok, end_ok = ends
    H = G.copy()
    drop = [(u, v, k) for u, v, k in G.edges(keys=True)
            if (u in first and u[1] not in start_ok) or (v in last and v[1] not in end_ok)]
    H.remove_edges_from(drop)
    return H


def block_problem(task: Task, space: SolutionSpace, net: RefinedNetwork, block: tuple[int, ...],
                  numbers: tuple[int, ...], p: OptimizeParams) -> tuple[Problem, float] | None:
    """A path of the block class ``numbers`` (edge numbers of sub-tasks ``block``) from the
    refined network, free at both ends; None when no neighbour option has a refined path.

    A joined sub-task's path depends on its neighbours' classes; outside the block the
    cheapest available neighbours are taken (any path of the block class is a valid start).
    """
    options = _neighbour_options(space, net, block, numbers)
    if not options:
        return None
    c, a, b = options[0]
    pieces = net.block_pieces(list(block), [a, *numbers, b])
    if pieces is None:  # not expected: an option of finite cost has every piece
        return None
    return route_problem(task, space, pieces, list(block), list(numbers), p, "free"), c


def _neighbour_options(space: SolutionSpace, net: RefinedNetwork, block: tuple[int, ...],
                       numbers: tuple[int, ...]) -> list[tuple[float, int, int]]:
    """(refined pieces' cost, a, b) of every neighbour option of a block class with a
    refined path, cheapest first (``block_problem`` takes the first)."""
    K = len(space.structure.subtasks)
    cost = piece_cost(net)
    nodes = edge_nodes(space)
    k0, k1 = block[0], block[-1]
    before = [-1] if k0 == 0 else [e for e, (_, v) in nodes[k0 - 1].items()
                                   if v == nodes[k0][numbers[0]][0]]
    after = [-1] if k1 + 1 >= K else [e for e, (u, _) in nodes[k1 + 1].items()
                                      if u == nodes[k1][numbers[-1]][1]]

    def total(a: int, b: int) -> float:
        full = [a, *numbers, b]
        return sum(cost(k, full[i], full[i + 1], full[i + 2]) for i, k in enumerate(block))

    options = [(total(a, b), a, b) for a in before for b in after]
    return sorted(o for o in options if np.isfinite(o[0]))


def cheapest_rank_vectors(costs: list[list[float]], n: int) -> list[tuple[int, ...]]:
    """The ``n`` cheapest choices of one optimum per sub-task (rank vectors; ``costs[i]`` the
    costs of sub-task i's optima, cheapest first) other than the all-best one, in increasing
    total cost (ties by rank vector); best-first, so the product is never listed."""
    import heapq

    if not costs or any(not c for c in costs):
        return []
    zero = (0,) * len(costs)
    heap = [(sum(c[0] for c in costs), zero)]
    seen = {zero}
    out: list[tuple[int, ...]] = []
    while heap and len(out) < n:
        total, r = heapq.heappop(heap)
        if r != zero:
            out.append(r)
        for i in range(len(r)):
            if r[i] + 1 < len(costs[i]):
                nxt = r[:i] + (r[i] + 1,) + r[i + 1:]
                if nxt not in seen:
                    seen.add(nxt)
                    heapq.heappush(heap, (total - costs[i][r[i]] + costs[i][r[i] + 1], nxt))
    return out


CHAIN_ARC = 1.0
"""Largest move (arc length along the coregular branch, W-norm) of a chain's joint: Step 3
optima that end and start further apart on the branch are not chained (a long move of the
joint's neighbours along their own self-motions, which near a bifurcation point are not the
branch's, makes a poor start, and it tends to cross into another class)."""
CHAIN_CANDIDATES = 64
"""Combinations of Step 3 optima examined per block class for chains."""


def block_alternatives(task: Task, space: SolutionSpace, net: RefinedNetwork,
                       block: tuple[int, ...], numbers: tuple[int, ...], p: OptimizeParams,
                       n: int) -> list[tuple[Problem, float]]:
    """Up to ``n`` further initial paths of a block class, besides :func:`block_problem`'s,
    in a fixed order (free ends; each with its initial cost):

    1. chains of Step 3's distinct optima of the block's sub-tasks (one optimum each, the
       next one's start pinned onto the previous one's end, see :func:`route_problem`), only
       where each joint moves at most ``CHAIN_ARC`` along its branch — the cheapest
       combinations other than the all-best one first (the refined network already starts
       from the best segments; a sub-task's other optima lie in other regions of its class,
       Section 3.3), then the all-best one;
    2. the refined pieces with the second, third, … cheapest neighbour option (a, b).
    """
    if n <= 0:
        return []
    robot = task.robot
    nodes = edge_nodes(space)
    out: list[tuple[Problem, float]] = []
    lists = [net.optima.get((k, e), []) for k, e in zip(block, numbers, strict=True)]
    ranks = cheapest_rank_vectors([[g.cost for g in lst] for lst in lists], CHAIN_CANDIDATES)
    if all(lists):
        ranks.append((0,) * len(block))
    psi: dict[tuple[int, int, str], float] = {}  # (position in block, rank, end) -> ψ

    def at(i: int, r: int, end: str) -> float:
        if (i, r, end) not in psi:
            k = block[i]
            branch = space.nodes[(k, nodes[k][numbers[i]][0])] if end == "start" else \
                space.nodes[(k + 1, nodes[k][numbers[i]][1])]
            q = lists[i][r].q[0] if end == "start" else lists[i][r].q[-1]
            psi[(i, r, end)] = nearest_on(robot, branch, q)[0]
        return psi[(i, r, end)]

    for r in ranks:
        if len(out) >= n:
            return out
        if any(abs(at(i, r[i], "start") - at(i - 1, r[i - 1], "end")) > CHAIN_ARC
               for i in range(1, len(block))):
            continue
        pieces: list = []
        for lst, i in zip(lists, r, strict=True):
            piece = lst[i].hermite_data()
            if pieces:
                shift = TWO_PI * np.round((pieces[-1][1][-1] - piece[1][0]) / TWO_PI)
                piece = (piece[0], piece[1] + shift, piece[2])
            pieces.append(piece)
        try:
            pr = route_problem(task, space, pieces, list(block), list(numbers), p, "free",
                               pin=True)
        except Unpinnable:
            continue
        out.append((pr, piecewise_cost(node_spline(pr.t, pr.q).derivative(), pr.t, robot.W,
                                        task.path.drift)))
    for c, a, b in _neighbour_options(space, net, block, numbers)[1:]:
        if len(out) >= n:
            break
        pieces = net.block_pieces(list(block), [a, *numbers, b])
        if pieces is None:  # not expected: an option of finite cost has every piece
            continue
        out.append((route_problem(task, space, pieces, list(block), list(numbers), p, "free"),
                    c))
    return out


# -- deforming in batches ------------------------------------------------------------------


@dataclass
class _Work:
    task: Task
    space: SolutionSpace
    params: DeformParams
    items: list[tuple[Key, Problem, float, list[int]]]  # key, problem(s), initial cost, sub-tasks


def _deform_work(w: _Work) -> list[Deformed]:
    """Deform a batch of paths and measure the class of every sub-task piece.

    An item may hold a list of candidate problems (the windings of pinned ends): all are
    deformed, and the item's result is the cheapest one that stayed in its class and holds
    the task (else the first candidate's)."""
    robot, path = w.task.robot, w.task.path
    groups = [it[1] if isinstance(it[1], list) else [it[1]] for it in w.items]
    results = iter(deform_many(robot, path, [pr for g in groups for pr in g], w.params))
    layer_t = w.space.layer_times
    out = []
    for (key, _, c0, ks), group in zip(w.items, groups, strict=True):
        cands = []
        for res in [next(results) for _ in group]:
            sp = res.spline()
            measured = []
            for k in ks:
                tt = np.linspace(layer_t[k], layer_t[k + 1],
                                 max(200, 20 * len(res.t) // len(ks)))
                m = classify(robot, w.space, k, tt, sp(tt), node_tol=1e-5)
                measured.append(-1 if m.edge is None else m.edge)
            cands.append(Deformed(key, res.t, res.q, res.cost, c0, res.task_error,
                                  res.residual, bool(res.converged), tuple(measured), res.bc))
        valid = [d for d in cands if d.in_class and d.task_error <= w.params.task_tol]
        out.append(min(valid, key=lambda d: d.cost) if valid else cands[0])
    return out


def deform_and_measure(task: Task, space: SolutionSpace, items: list,
                       params: DeformParams) -> list[Deformed]:
    """Deform paths given as (key, problem, initial cost, sub-tasks) in this process and
    measure the class of each sub-task piece of the results."""
    return _deform_work(_Work(task, space, params, items))


def _run(executor: Executor, task: Task, space: SolutionSpace, params: DeformParams,
         items: list, item_size: int, done: dict[Key, Deformed],
         checkpoint: Callable[[dict[Key, Deformed]], None] | None,
         say: Progress, what: str) -> None:
    """Deform the items not yet in ``done`` (work items of ``item_size``), checkpointing
    after each work item."""
    todo = [it for it in items if it[0] not in done]
    if not todo:
        return
    works = [_Work(task, space, params, todo[i:i + item_size])
             for i in range(0, len(todo), item_size)]
    say(what, done=0, total=len(todo))
    finished = [0]

    def collect(part: list[Deformed]) -> None:
        for d in part:
            done[d.key] = d
        finished[0] += len(part)
        say(what, done=finished[0], total=len(todo))
        if checkpoint:
            checkpoint(done)

    executor.map(_deform_work, works, on_result=lambda _i, part: collect(part))


# -- Step 5 --------------------------------------------------------------------------------


def optimize(task: Task, space: SolutionSpace, net: RefinedNetwork,
             best: dict[tuple[int, int], float], deform: DeformParams, p: OptimizeParams, *,
             executor: Executor | None = None, done: dict[Key, Deformed] | None = None,
             checkpoint: Callable[[dict[Key, Deformed]], None] | None = None,
             progress: Progress | None = None) -> OptimizeResult:
    """Run Step 5 on the refined network (``best``: Step 3's sub-task optimal costs).

    ``done`` holds deformations finished by an earlier, interrupted run (from its checkpoint);
    they are reused, never recomputed.  ``checkpoint(done)`` is called as work finishes.
    """
    say = progress or silent
    executor = executor or SerialExecutor()
    done = {} if done is None else dict(done)
    resumed = len(done)
    K = len(space.structure.subtasks)
    ends = fixed_end_nodes(task, space)
    G = boundary_graph(space.graph, ends)  # fixed ends: only the classes that can meet them
    feasible = None if ends is None else roadmap.count_routes(G)
    coarse = search_params(deform, K)

    def ok_cost(d: Deformed) -> float:
        return d.cost if d.task_error <= deform.task_tol else np.inf

    def run(items: list, what: str) -> None:
        _run(executor, task, space, coarse, items, p.item_size, done, checkpoint, say, what)

    # Block bounds: level 0 is the sub-task bound; a block of level L (2^L sub-tasks) is
    # bounded by the larger of its deformed optimum and the sum of its level L−1 halves.
    block_opt: dict[tuple[int, ...], float] = {}  # (first sub-task, *edge numbers) -> cost
    # bound() of a block is a function of block_opt alone: memoised until block_opt changes
    # (the search asks for the same halves hundreds of thousands of times; 2–3 s of Step 5)
    memo: dict[tuple, float] = {}

    def new_block_opt() -> None:
        block_opt.clear()
        block_opt.update(block_minima(done, deform.task_tol)[0])
        memo.clear()

    def halves(level: int, block: tuple[int, ...], numbers: tuple[int, ...]) -> float:
        half = 2 ** (level - 1)
        return sum(bound(level - 1, block[i:i + half], numbers[i:i + half])
                   for i in range(0, len(block), half))

    def bound(level: int, block: tuple[int, ...], numbers: tuple[int, ...]) -> float:
        if level == 0 or len(block) == 1:
            return sum(best[(k, e)] for k, e in zip(block, numbers, strict=True))
        key = (level, block, numbers)
        got = memo.get(key)
        if got is None:
            parts = halves(level, block, numbers)
            got = memo[key] = max(parts, block_opt.get((block[0], *numbers), parts))
        return got

    D_sub = bounds.block_graph(G, bounds.block_partition(K, 1), lambda b, n: bound(0, b, n))

    # 1. first upper bound: the cheapest refined route (that can meet fixed ends), deformed
    c0, r0 = route_dp(space, _feasible_pieces(space, piece_cost(net), ends))
    ub = np.inf
    upper: list[float] = []
    reasons: dict[tuple[int, ...], str] = {}
    if r0 is not None:
        first = class_problems(task, space, net, tuple(r0), p)
        if first.problems:
            key = ("class", *r0)
            run([(key, first.problems, first.cost, list(range(K)))],
                "deforming the cheapest refined route")
            ub = ok_cost(done[key])
        upper.append(ub)  # (a class that cannot be built is filed by the search below)
    first_ub = ub  # the paper's first UB: the promising count is measured against it
    from pipeline.search.seed import dp_seed

    say("seeding the upper bound: grid DP, its path deformed")
    seed = dp_seed(task, space, p, coarse)
    if seed.path is not None and seed.path.cost < ub:
        ub = seed.path.cost
        upper[-1:] = [ub]
    say("counting promising classes")
    promising, exact = bounds.count_below(D_sub, first_ub, p.count_limit)

    # 2. block bounds, level by level, only for block classes on a route that can still beat UB
    level = 0
    for level in range(1, p.block_levels + 1):
        size = 2 ** level
        blocks = bounds.block_partition(K, size)
        if size >= K or max(bounds.block_classes(G, b) for b in blocks) > MAX_BLOCK_CLASSES:
            level -= 1  # (the block graph of 16 sub-tasks at 24 crossings: > 20 GB)
            break
        D_prev = bounds.block_graph(G, blocks, lambda b, n, L=level: bound(L - 1, b, n))
        through = bounds.through_bound(D_prev)
        items, wanted = [], []
        for (u, v, bkey), lb in sorted(through.items(), key=lambda e: e[0][2]):
            block = blocks[bkey[0]]
            if len(block) <= size // 2 or lb > ub:
                continue
            numbers = D_prev.edges[u, v, bkey]["numbers"]
            built = block_problem(task, space, net, block, numbers, p)
            if built is not None:
                items.append((("block", 0, block[0], *numbers), built[0], built[1],
                              list(block)))
                wanted.append((block, numbers))
        run(items, f"bounds of level {level} ({size} sub-tasks): deforming {len(items)} "
                   "block classes")
        # Further starts only where the first start's optimum can have pruned: it raised the
        # class's bound above the sum of its halves (another optimum can only lower it, and
        # not below that sum), and with the class at that sum (every other class as it is)
        # the cheapest route through it would be within UB.
        more = []
        if p.block_starts > 1 and wanted:
            new_block_opt()
            D_now = bounds.block_graph(G, blocks, lambda b, n, L=level: bound(L, b, n))
            through_now = {(blocks[e[2][0]][0], *D_now.edges[e]["numbers"]): lb
                           for e, lb in bounds.through_bound(D_now).items()}
            for block, numbers in wanted:
                d = done[("block", 0, block[0], *numbers)]
                floor = halves(level, block, numbers)
                if not (d.in_class and np.isfinite(ok_cost(d)) and d.cost > floor):
                    continue
                if through_now[(block[0], *numbers)] - (d.cost - floor) > ub:
                    continue
                for s, (pr, c) in enumerate(block_alternatives(
                        task, space, net, block, numbers, p, p.block_starts - 1), start=1):
                    more.append((("block", s, block[0], *numbers), pr, c, list(block)))
        run(more, f"bounds of level {level}: {len(more)} further starts of block classes")
        new_block_opt()
    top = max(level, 0)
    D = bounds.block_graph(G, bounds.block_partition(K, 2 ** top), lambda b, n: bound(top, b, n))

    # 3. ordered search in rounds (UB updated between rounds)
    order: list[tuple[float, float, tuple[int, ...]]] = []
    unbuildable: list[tuple[float, tuple[int, ...]]] = []
    stop = np.inf
    gen = bounds.ordered_classes(D)
    pending = next(gen, None)
    rounds = 0
    while pending is not None and pending[0] <= ub:
        # rounds of 1, 2, 4, … up to p.batch classes: UB drops early when it can, and the
        # schedule is fixed, so the classes deformed never depend on the executor
        size = min(p.batch, 2 ** rounds)
        batch = []
        while pending is not None and pending[0] <= ub and len(batch) < size:
            lb, route = pending
            order.append((lb, bound(0, tuple(range(K)), route), route))
            key = ("class", *route)
            # classes finished earlier (the first UB, a resumed run) are not deformed again
            # but still take part in the round, so UB evolves exactly as in one go
            built = class_problems(task, space, net, route, p)
            if not built.problems:
                unbuildable.append((lb, route))
                reasons[tuple(route)] = built.reason
            else:
                batch.append((key, built.problems, built.cost, list(range(K))))
            pending = next(gen, None)
        rounds += 1
        run(batch, f"search round {rounds}: deforming {len(batch)} classes (UB {ub:.6g})")
        for it in batch:
            ub = min(ub, ok_cost(done[it[0]]))
        upper.append(ub)
    if pending is not None:
        stop = pending[0]

    # 4. polish the best few; the seed's path is its class's result where that is cheaper
    # than the search's own deformation of the class (or the search did not deform it)
    seed_summary = seed.summary()
    if seed.path is not None:
        mine = done.get(seed.path.key)
        taken = mine is None or not (mine.in_class and seed.path.cost >= ok_cost(mine))
        if taken:
            done[seed.path.key] = seed.path
        # what the counts need: a class only the seed deformed is not one the search did,
        # and a class that holds the seed's path is not unbuildable
        seed_summary.update(searched=mine is not None, taken=taken)
        route = tuple(seed.path.key[1:])
        unbuildable = [u for u in unbuildable if tuple(u[1]) != route]
        reasons.pop(route, None)
    complete = sorted((d for k, d in done.items() if k[0] == "class" and d.in_class
                       and np.isfinite(ok_cost(d))), key=lambda d: (d.cost, d.key))
    items = [(("polish", *d.key[1:]), polish_problem(space, d), d.cost, list(range(K)))
             for d in complete[:p.polish]]
    fine = polish_params(deform, K)
    _run(executor, task, space, fine, items, 1, done, checkpoint, say,
         f"polishing the best {len(items)} paths (node doubling)")
    polished = {}
    for k, d in done.items():
        if k[0] == "polish":
            polished[("class", *k[1:])] = replace(d, key=("class", *k[1:]))
    cands = [polished.get(d.key, d) for d in complete]
    cands = [d for d in cands if d.in_class and np.isfinite(ok_cost(d))]
    best_path = min(cands, key=lambda d: (d.cost, d.key)) if cands else None
    best_cost = best_path.cost if best_path else np.inf
    needed, needed_exact = bounds.count_below(D_sub, best_cost, p.count_limit)
    lbs = {o[2]: o[0] for o in order}
    checks = check_bounds(task, space, [polished.get(d.key, d) for d in complete], best,
                          block_opt, lbs)
    return OptimizeResult(int(space.homotopy_classes), float(first_ub), promising, exact,
                          {k: d for k, d in done.items() if k[0] != "polish"}, order,
                          best_path, polished, needed, needed_exact, unbuildable, block_opt,
                          float(stop), upper, top, D, checks, resumed, feasible, reasons,
                          block_minima(done, deform.task_tol)[1], seed_summary)


def block_minima(done: dict[Key, Deformed], task_tol: float
                 ) -> tuple[dict[tuple[int, ...], float],
                            dict[tuple[int, ...], list[tuple[Key, float]]]]:
    """Block bounds from the block deformations in ``done``: the least cost of a valid
    optimum (task error ≤ ``task_tol``) found in each block class (first sub-task, *edge
    numbers) over all its starts.  A start that ended in another class of its block lowers
    that class's bound too, never creates one: a class whose own starts all left it keeps
    the sum of its halves.  Also every optimum per class, (deformation key, cost) in key
    order (the starts of the class first, then those of other classes)."""
    own: dict[tuple[int, ...], list[tuple[Key, float]]] = {}
    other: dict[tuple[int, ...], list[tuple[Key, float]]] = {}
    for key, d in sorted(done.items(), key=lambda e: str(e[0])):
        if key[0] != "block" or d.task_error > task_tol or min(d.measured, default=-1) < 0:
            continue
        (own if d.in_class else other).setdefault((key[2], *d.measured), []).append(
            (key, float(d.cost)))
    found = {bk: v + other.get(bk, []) for bk, v in sorted(own.items())}
    return {bk: min(c for _, c in v) for bk, v in found.items()}, found


def _feasible_pieces(space: SolutionSpace, value: Callable[[int, int, int, int], float],
                     ends: tuple[list[int], list[int]] | None
                     ) -> Callable[[int, int, int, int], float]:
    """Piece values for :func:`route_dp` with the classes that cannot meet fixed ends (see
    :func:`boundary_graph`) priced out: their first or last piece costs inf."""
    if ends is None:
        return value
    K = len(space.structure.subtasks)
    nodes = edge_nodes(space)
    start_ok, end_ok = ends

    def feasible(k: int, e_prev: int, e: int, e_next: int) -> float:
        if (k == 0 and nodes[0][e][0] not in start_ok) or (
                k == K - 1 and nodes[K - 1][e][1] not in end_ok):
            return np.inf
        return value(k, e_prev, e, e_next)

    return feasible


def restricted_cost(d: Deformed, t0: float, t1: float, W: np.ndarray, drift=None) -> float:
    """Exact cost of a deformed path's spline over [t0, t1] (both node times)."""
    i0, i1 = int(np.argmin(np.abs(d.t - t0))), int(np.argmin(np.abs(d.t - t1)))
    return piecewise_cost(d.spline().derivative(), d.t[i0:i1 + 1], W, drift)


def check_bounds(task: Task, space: SolutionSpace, complete: list[Deformed],
                 best: dict[tuple[int, int], float], block_opt: dict[tuple[int, ...], float],
                 search_lb: dict[tuple[int, ...], float], rel_tol: float = 1e-6) -> dict:
    """Test the premise of every bound on every deformed complete path of its class.

    The restriction of the path to sub-task k must cost at least the sub-task optimum of its
    class, its restriction to a block at least the block optimum, and the whole path at least
    its search bound.  A violation means a class optimum was not the best local optimum."""
    W, drift = task.robot.W, task.path.drift
    lt = space.layer_times
    n = bad = 0
    worst = 0.0
    for d in complete:
        route = d.key[1:]
        pairs = [(restricted_cost(d, lt[k], lt[k + 1], W, drift), best[(k, e)])
                 for k, e in enumerate(route)]
        for (k0, *nums), c in block_opt.items():
            if tuple(route[k0:k0 + len(nums)]) == tuple(nums):
                pairs.append((restricted_cost(d, lt[k0], lt[k0 + len(nums)], W, drift), c))
        if route in search_lb:
            pairs.append((d.cost, search_lb[route]))
        for cost, bound in pairs:
            n += 1
            excess = (bound - cost) / max(abs(cost), 1e-300)
            worst = max(worst, excess)
            bad += excess > rel_tol
    return {"checked": n, "violations": int(bad), "worst_excess": worst, "rel_tol": rel_tol}
