"""Step 1 (Section 3.1): characterise the solution space of a task and build the bb-roadmap.

1. Crossings, W-sheets and sub-tasks from the geometry (:mod:`pipeline.structure`).
2. Self-motion paths of every bb-node: the closed manifolds of regular task endpoints and the
   two bifurcation branches at each coregular crossing (:mod:`pipeline.selfmotion`).
3. Connection paths of every sub-task between two coregular values (:mod:`pipeline.homotopy`).
4. The local names of each sub-task roadmap (S_a, T_a, A, B of Tables 1–2) are tied to the
   physical branches by measurement: a probe path from the middle of start branch 0, resolved
   instantaneously across the sub-task, shows which end branch is "direct" and which
   connection path bounds which strip.
5. Concatenate the sub-task roadmaps (:mod:`pipeline.roadmap`) and count routes.

No I/O: the result is a :class:`SolutionSpace`; :mod:`pipeline.stages` stores it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from . import homotopy, roadmap
from .params import RoadmapParams
from .planner import resolve
from .robots import PlanarArm
from .selfmotion import (
    SelfMotionPath,
    analytic_configurations,
    nearest_on,
    torus_distance,
    trace_batch,
    trace_branches,
    trace_manifolds,
)
from .structure import Subtask, TaskStructure, analyse, singular_configuration
from .task import Task

Progress = Callable[[str], None]


@dataclass
class SubtaskLabels:
    """How a sub-task's local names map to physical objects.

    ``a_solution`` is the connection-path solution (0/1) named A (B is the other);
    ``end_perm`` maps local end names (a, b) to physical end-layer indices.
    """

    a_solution: int = 0
    end_perm: tuple[int, int] = (0, 1)
    probe_events: list[homotopy.CrossingEvent] = field(default_factory=list)


@dataclass
class SolutionSpace:
    """Everything Step 1 knows about a task."""

    structure: TaskStructure
    nodes: dict[tuple[int, int], SelfMotionPath]  # (layer, physical index) -> self-motion path
    layer_times: list[float]
    connections: dict[int, list[homotopy.ConnectionPath]]  # sub-task index -> [sol 0, sol 1]
    labels: dict[int, SubtaskLabels]
    specs: list[roadmap.SubtaskSpec]
    graph: nx.MultiDiGraph
    homotopy_classes: int

    def layer_nodes(self, layer: int) -> list[SelfMotionPath]:
        out = []
        i = 0
        while (layer, i) in self.nodes:
            out.append(self.nodes[(layer, i)])
            i += 1
        return out


def regular_manifolds(robot: PlanarArm, x: np.ndarray, expected: int, *,
                      step: float, tol: float) -> list[SelfMotionPath]:
    """All self-motion manifolds at a regular task point, by tracing from analytic seeds.

    Seeds cover the analytic parametrisation (φ3 grid, both elbows); each traced manifold claims
    the seeds it passes, and an unclaimed seed starts the next one.
    """
    phi = np.linspace(-np.pi, np.pi, 73)[:-1]
    seeds = analytic_configurations(robot.links, x, phi).reshape(-1, 3)
    seeds = seeds[~np.isnan(seeds[:, 0])]
    # Avoid seeds at the folds of the parametrisation (where the elbows meet).
    seeds = seeds[np.abs(np.sin(seeds[:, 1])) > 1e-3]
    found: list[SelfMotionPath] = []
    unclaimed = np.ones(len(seeds), dtype=bool)
    while np.any(unclaimed) and len(found) < 4:
        seed = seeds[np.flatnonzero(unclaimed)[0]]
        m = trace_manifolds(robot, x, seed[None], step=step, tol=tol)[0]
        found.append(m)
        for j in np.flatnonzero(unclaimed):
            d = torus_distance(robot, m.q, seeds[j]).min()
            if d < 2 * step:
                unclaimed[j] = False
    if len(found) != expected:
        raise RuntimeError(f"traced {len(found)} self-motion manifolds at x={x.tolist()}, "
                           f"but the W-sheet has {expected}")
    return found


def nearest_node(robot: PlanarArm, candidates: list[SelfMotionPath], q: np.ndarray) -> int:
    """Index of the self-motion path (mod 2π) nearest to configuration q."""
    d = [nearest_on(robot, c, q)[1] for c in candidates]
    return int(np.argmin(d))


def _branch_midpoint(b: SelfMotionPath) -> np.ndarray:
    return b.at(0.5 * b.length)


def characterize(task: Task, params: RoadmapParams, progress: Progress | None = None
                 ) -> SolutionSpace:
    """Run Step 1 on a task."""
    say = progress or (lambda _msg: None)
    robot, path = task.robot, task.path
    st = analyse(path, robot.links, endpoint_tol=params.endpoint_tol,
                 tangency_tol=params.tangency_tol)
    subs = st.subtasks
    K = len(subs)
    layer_times = [subs[0].t0] + [s.t1 for s in subs]
    say(f"{len([c for c in st.crossings if c.direction])} crossings, {K} sub-tasks")

    # -- bb-node self-motions ----------------------------------------------------------------
    nodes: dict[tuple[int, int], SelfMotionPath] = {}
    for layer in range(K + 1):
        t = layer_times[layer]
        x = path.x(t)
        crossing = subs[0].start if layer == 0 else subs[layer - 1].end
        if crossing is None:
            w = subs[0].w if layer == 0 else subs[-1].w
            paths = regular_manifolds(robot, x, w, step=params.step, tol=params.newton_tol)
        else:
            theta = float(np.arctan2(x[1], x[0]))
            q_s = singular_configuration(st.coregular[crossing.coregular], theta)
            paths = trace_branches(robot, x, q_s, step=params.step,
                                   first_step=params.singular_step, tol=params.newton_tol)
        for i, p in enumerate(paths):
            p.t = float(t)
            nodes[(layer, i)] = p
    say(f"traced {len(nodes)} bb-node self-motions")

    # -- connection paths --------------------------------------------------------------------
    connections = {
        s.index: homotopy.connection_paths(robot, s.constraint, path.x, s.t0, s.t1,
                                           params.connection_samples)
        for s in subs if s.kind == "C"
    }

    # -- physical labelling ------------------------------------------------------------------
    labels: dict[int, SubtaskLabels] = {}
    for s in subs:
        labels[s.index] = _label_subtask(robot, task, s, nodes, params)
        _order_regular_endpoints(robot, task, s, nodes, K)
    specs = [roadmap.SubtaskSpec(s.kind, s.w, end_perm=labels[s.index].end_perm) for s in subs]
    periodic = task.boundary.kind == "periodic"
    G = roadmap.build_bb_roadmap(specs, periodic=periodic)
    n_classes = roadmap.count_routes(G, periodic=periodic)
    say(f"{n_classes:,} homotopy classes")
    return SolutionSpace(st, nodes, layer_times, connections, labels, specs, G, n_classes)


def _probe(robot: PlanarArm, task: Task, q0: np.ndarray, t0: float, t1: float,
           steps: int = 600):
    res = resolve(robot, task.path, q0, t0, t1, steps=steps, singular_threshold=0.0)
    return res.t[0], res.q[0]


def _order_regular_endpoints(robot: PlanarArm, task: Task, s: Subtask,
                             nodes: dict[tuple[int, int], SelfMotionPath], K: int) -> None:
    """Number regular endpoint manifolds after the branch (or manifold) they connect to.

    S2: start manifold k reaches branch k.  T2: branch k reaches end manifold k.  F2: start
    manifold k reaches end manifold k.  (With one manifold there is nothing to order.)
    """
    if s.w != 2 or s.kind == "C":
        return
    if s.kind in ("S", "F"):
        # start manifold -> which node at the end of this sub-task
        ends = [nodes[(s.index + 1, i)] for i in range(2)]
        starts = [nodes[(0, i)] for i in range(2)]
        reach = []
        for m in starts:
            _, q = _probe(robot, task, m.q[0], s.t0, s.t1)
            reach.append(nearest_node(robot, ends, q[-1]))
        if sorted(reach) != [0, 1]:
            raise RuntimeError("both start manifolds reach the same bb-node")
        if s.kind == "S":
            nodes[(0, 0)], nodes[(0, 1)] = starts[reach.index(0)], starts[reach.index(1)]
        else:
            nodes[(K, 0)], nodes[(K, 1)] = ends[reach[0]], ends[reach[1]]
    if s.kind == "T":
        starts = [nodes[(s.index, i)] for i in range(2)]
        ends = [nodes[(K, i)] for i in range(2)]
        reach = []
        for b in starts:
            _, q = _probe(robot, task, _branch_midpoint(b), s.t0, s.t1)
            reach.append(nearest_node(robot, ends, q[-1]))
        if sorted(reach) != [0, 1]:
            raise RuntimeError("both branches reach the same end manifold")
        nodes[(K, 0)], nodes[(K, 1)] = ends[reach[0]], ends[reach[1]]


def _label_subtask(robot: PlanarArm, task: Task, s: Subtask,
                   nodes: dict[tuple[int, int], SelfMotionPath], params: RoadmapParams
                   ) -> SubtaskLabels:
    """Measure A/B naming and the end permutation of a C sub-task (identity otherwise)."""
    if s.kind != "C":
        return SubtaskLabels()
    start_branch = nodes[(s.index, 0)]
    ends = [nodes[(s.index + 1, i)] for i in range(2)]
    t, q = _probe(robot, task, _branch_midpoint(start_branch), s.t0, s.t1)
    events = homotopy.find_crossings(robot, s.constraint, t, q)
    arrival = nearest_node(robot, ends, q[-1])
    # At mid-sub-task, find which connection solution bounds the probe's current strip (C1) or
    # lies on its manifold (C2), by tracing the self-motion through the probe point.
    i_mid = len(t) // 2
    t_mid, q_mid = t[i_mid], q[i_mid]
    x_mid = task.path.x(t_mid)
    traced = trace_batch(robot, x_mid[None], q_mid[None], robot.null_vector(q_mid)[None],
                         step=params.step, close=True, tol=params.newton_tol)[0]
    loop = traced[1]
    sols = [homotopy.connection_configurations(robot, s.constraint, x_mid[None], sg)[0]
            for sg in (1.0, -1.0)]
    if s.w == 2:
        d = [torus_distance(robot, loop, sol).min() for sol in sols]
        a_solution = int(np.argmin(d))
        if min(d) > 2 * params.step or max(d) < 2 * params.step:
            raise RuntimeError(f"sub-task {s.index}: connection paths do not separate cylinders")
        end_perm = (arrival, 1 - arrival)
        return SubtaskLabels(a_solution, end_perm, events)
    parity_mid = sum(1 for e in events if e.t <= t_mid) % 2
    g = homotopy.constraint_value(robot, s.constraint, loop)
    al = homotopy.constraint_alignment(robot, s.constraint, loop)
    hits = np.flatnonzero((np.sign(g[:-1]) != np.sign(g[1:])) & (al[:-1] > 0) & (al[1:] > 0))
    if hits.size == 0:
        raise RuntimeError(f"sub-task {s.index}: self-motion misses both connection paths")
    q_hit = loop[hits[0]]
    first = 0 if homotopy.triangle_orientation(robot, s.constraint, q_hit) > 0 else 1
    a_solution = first if parity_mid == 0 else 1 - first
    parity = len(events) % 2
    t_a = arrival if parity == 0 else 1 - arrival
    return SubtaskLabels(a_solution, (t_a, 1 - t_a), events)
