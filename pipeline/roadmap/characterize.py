"""Step 1 (Section 3.1): characterise the solution space of a task and build the bb-roadmap.

1. Crossings, W-sheets and sub-tasks from the geometry (:mod:`pipeline.roadmap.structure`).
2. Self-motion paths of every bb-node: the closed manifolds of regular task endpoints, the
   two bifurcation branches at each coregular crossing, and the four edges between the two
   singular configurations of a double crossing (:mod:`pipeline.kinematics.selfmotion`).
3. Connection paths of every sub-task between two coregular values
(:mod:`pipeline.roadmap.homotopy`).
4. The local names of each sub-task roadmap (S_a, T_a, A, B of Tables 1–2) are tied to the
   physical branches by measurement: a probe path from the middle of start branch 0, resolved
   instantaneously across the sub-task, shows which end branch is "direct" and which
   connection path bounds which strip.
5. Concatenate the sub-task roadmaps (:mod:`pipeline.roadmap.combinatorics`) and count routes.

Planar 3R only (:class:`~pipeline.model.robots.PlanarThreeR`): :func:`characterize` is the
door, checked by :func:`~pipeline.model.robots.require_planar_3r`; everything downstream that
classifies a path (Steps 2–5, the multi-start) works on the :class:`SolutionSpace` it returns.

No I/O: the result is a :class:`SolutionSpace`; :mod:`pipeline.store.stages` stores it.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from pipeline.kinematics.planner import resolve
from pipeline.kinematics.selfmotion import (
    SelfMotionPath,
    analytic_configurations,
    double_crossing_pairs,
    nearest_on,
    torus_distance,
    trace_batch,
    trace_branches,
    trace_edges,
    trace_manifolds,
)
from pipeline.model.errors import InputError
from pipeline.model.params import RoadmapParams
from pipeline.model.robots import PlanarThreeR, require_planar_3r
from pipeline.model.task import Task
from pipeline.progress import Progress, silent
from pipeline.roadmap import combinatorics as roadmap
from pipeline.roadmap import homotopy
from pipeline.roadmap.holes import LimitedStructure, analyse_limits, require_a_path
from pipeline.roadmap.structure import (
    Subtask,
    TaskStructure,
    analyse,
    check_reachable,
    sheets,
    singular_configuration,
)

STEP1 = "Step 1 (the solution-space structure that Steps 2-5 build on)"


@dataclass
class SubtaskLabels:
    """How a sub-task's local names map to physical objects.

    ``a_solution`` is the connection-path solution (0/1) named A (B is the other);
    ``end_perm`` maps local end names (a, b) to physical end-layer indices.  At a double
    crossing end, ``start_lobes`` / ``end_lobes`` give each of the four edge nodes its lobe
    (0 = local a, 1 = b; :class:`~pipeline.roadmap.combinatorics.SubtaskSpec`).
    """

    a_solution: int = 0
    end_perm: tuple[int, int] = (0, 1)
    probe_events: list[homotopy.CrossingEvent] = field(default_factory=list)
    start_lobes: tuple[int, int, int, int] | None = None
    end_lobes: tuple[int, int, int, int] | None = None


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
    limited: LimitedStructure | None = None  # the holes joint limits cut (None: no limits)

    def layer_nodes(self, layer: int) -> list[SelfMotionPath]:
        return _layer_paths(self.nodes, layer)


def _layer_paths(nodes: dict[tuple[int, int], SelfMotionPath], layer: int
                 ) -> list[SelfMotionPath]:
    """The self-motion paths of one layer, by physical index."""
    out = []
    while (layer, len(out)) in nodes:
        out.append(nodes[(layer, len(out))])
    return out


REACH_MARGIN = 1e-3  # how far inside the reach a task end must stay for its self-motion


def regular_manifolds(robot: PlanarThreeR, x: np.ndarray, expected: int, *,
                      step: float, tol: float, t: float | None = None) -> list[SelfMotionPath]:
    """All self-motion manifolds at a regular task point, by tracing from analytic seeds.

    Seeds cover the analytic parametrisation (φ3 grid, both elbows); each traced manifold claims
    the seeds it passes, and an unclaimed seed starts the next one.  A point within
    ``REACH_MARGIN`` of the workspace's boundary has a self-motion too small for the seeds
    (0.01 rad across at 4e-5 inside the reach): an InputError says so.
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
        r, (inner, outer) = float(np.hypot(*x)), robot.reach
        edge = min(outer - r, r - inner if inner > 0 else np.inf)
        if edge < REACH_MARGIN:
            when = "" if t is None else f" at t={t:g}"
            raise InputError("path.waypoints",
                             f"the path{when} is {edge:.2g} from the workspace boundary "
                             f"(reach {inner:g} to {outer:g}), where the self-motion is too "
                             f"small to trace: keep it at least {REACH_MARGIN:g} inside")
        raise RuntimeError(f"traced {len(found)} self-motion manifolds at x={x.tolist()}, "
                           f"but the W-sheet has {expected}")
    return found


def nearest_node(robot: PlanarThreeR, candidates: list[SelfMotionPath], q: np.ndarray) -> int:
    """Index of the self-motion path (mod 2π) nearest to configuration q."""
    d = [nearest_on(robot, c, q)[1] for c in candidates]
    return int(np.argmin(d))


def _branch_midpoint(b: SelfMotionPath) -> np.ndarray:
    return b.at(0.5 * b.length)


def task_structure(task: Task, params: RoadmapParams) -> TaskStructure:
    """:func:`~pipeline.roadmap.structure.analyse` of the task's (wrist) path; a pose task's
    errors name its wrist path and first three links, not the tool path the user wrote."""
    names = _error_names(task)
    try:
        return analyse(task.path, np.asarray(task.robot.links, float),
                       endpoint_tol=params.endpoint_tol, tangency_tol=params.tangency_tol,
                       **names)
    except InputError as exc:
        if exc.field != "robot.links":
            raise
        message = exc.message
        if task.boundary.kind == "fixed" and "e.g. links [" in message:
            message += (" (then give boundary.start and boundary.end for those links: the "
                        "fixed angles must meet the path's ends with them)")
        if task.pose is None:
            raise InputError("robot.links", message) from None
        raise InputError("robot.links", _pose_links_advice(message, task)) from None


def check_reach(task: Task, params: RoadmapParams) -> None:
    """Only the reach part of :func:`task_structure`: the (wrist) path inside the annulus the
    first three links reach.  For a method that needs no sheet structure (the grid DP), so a
    degenerate arm that Step 1 refuses can still be solved by it."""
    all_sheets = sheets(np.asarray(task.robot.links, float))
    check_reachable(task.path, all_sheets[0].r_lo, all_sheets[-1].r_hi,
                    margin=params.tangency_tol, **_error_names(task))


def _error_names(task: Task) -> dict[str, str]:
    """How errors name the path and the arm: a pose task's wrist path and first three links."""
    return {} if task.pose is None else {
        "subject": f"the wrist path (the tool path moved {task.pose.tool:g} back along "
                   "path.orientation)", "arm": "the first three links'"}


def _pose_links_advice(message: str, task: Task) -> str:
    """A 3R message about the wrist's links, for the 4R arm the user wrote: a suggested
    link list gains the tool link, and a URDF arm is told where its links come from."""
    tool = f"{task.pose.tool:g}"
    text = re.sub(r"links \[([^\]]*)\]", lambda m: f"links [{m.group(1)}, {tool}]", message)
    if text.startswith("these links "):
        text = "the first three links " + text[len("these links "):]
    else:
        text = "the first three links: " + text
    robot = task.source.get("robot")
    if isinstance(robot, dict) and "urdf" in robot:
        text += (" (the lengths come from the URDF's joint origins: change them there, or "
                 "replace robot.urdf by robot.links with those 4 lengths)")
    return text


def characterize(task: Task, params: RoadmapParams, progress: Progress | None = None
                 ) -> SolutionSpace:
    """Run Step 1 on a task."""
    say = progress or silent
    robot, path = require_planar_3r(task.robot, STEP1), task.path
    st = task_structure(task, params)
    if task.limits is not None:
        say("joint limits: the holes they cut")
    limited = analyse_limits(robot.links, task.limits, path)  # first: it may refuse the task
    if limited is not None:
        b = task.boundary
        require_a_path(limited, b.kind, None if b.start is None else np.array(b.start),
                       None if b.end is None else np.array(b.end))
    subs = st.subtasks
    K = len(subs)
    layer_times = [subs[0].t0] + [s.t1 for s in subs]
    say(f"{len([c for c in st.crossings if c.direction])} crossings, {K} sub-tasks: "
        "tracing bb-node self-motions")

    # -- bb-node self-motions: all bifurcation branches in one batch ---------------------------
    nodes: dict[tuple[int, int], SelfMotionPath] = {}
    coreg_layers, xs, q_s = [], [], []
    double_pairs: dict[int, dict[str, dict[str, tuple[tuple[int, int], ...]]]] = {}
    for layer in range(K + 1):
        t = layer_times[layer]
        x = path.x(t)
        crossing = subs[0].start if layer == 0 else subs[layer - 1].end
        if crossing is None:
            w = subs[0].w if layer == 0 else subs[-1].w
            for i, p in enumerate(regular_manifolds(robot, x, w, step=params.step,
                                                    tol=params.newton_tol, t=float(t))):
                p.t = float(t)
                nodes[(layer, i)] = p
        elif crossing.double:
            theta = float(np.arctan2(x[1], x[0]))
            q_a, q_b = (singular_configuration(st.coregular[k], theta)
                        for k in (crossing.coregular, crossing.partner))
            edges = trace_edges(robot, x, q_a, q_b, step=params.step,
                                first_step=params.singular_step, tol=params.newton_tol)
            for i, p in enumerate(edges):
                p.t = float(t)
                nodes[(layer, i)] = p
            double_pairs[layer] = double_crossing_pairs(robot, x, q_a, q_b, edges)
        else:
            coreg_layers.append(layer)
            xs.append(x)
            q_s.append(singular_configuration(st.coregular[crossing.coregular],
                                              float(np.arctan2(x[1], x[0]))))
    if coreg_layers:
        pairs = trace_branches(robot, np.array(xs), np.array(q_s), step=params.step,
                               first_step=params.singular_step, tol=params.newton_tol)
        for layer, pair in zip(coreg_layers, pairs, strict=True):
            for i, p in enumerate(pair):
                p.t = float(layer_times[layer])
                nodes[(layer, i)] = p

    # -- connection paths --------------------------------------------------------------------
    say("connection paths")
    connections = {
        s.index: homotopy.connection_paths(robot, s.constraint, path.x, s.t0, s.t1,
                                           params.connection_samples)
        for s in subs if s.kind == "C"
    }

    # -- physical labelling by probe paths -----------------------------------------------------
    say("labelling sub-task roadmaps")
    lobes = _default_lobes(st, double_pairs)
    _order_regular_endpoints(robot, task, subs, nodes, K, lobes)
    labels = _label_subtasks(robot, task, subs, nodes, params, lobes)
    specs = [roadmap.SubtaskSpec(s.kind, s.w, end_perm=labels[s.index].end_perm,
                                 start_lobes=labels[s.index].start_lobes,
                                 end_lobes=labels[s.index].end_lobes) for s in subs]
    periodic = task.boundary.kind == "periodic"
    G = roadmap.build_bb_roadmap(specs, periodic=periodic)
    n_classes = roadmap.count_routes(G, periodic=periodic)
    return SolutionSpace(st, nodes, layer_times, connections, labels, specs, G, n_classes,
                         limited)


PROBE_STEPS = 600


def _probes(robot: PlanarThreeR, task: Task, q0: list[np.ndarray], t0: list[float],
            t1: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """Instantaneous resolutions (q̇_N = 0) of several probe paths in one batch."""
    res = resolve(robot, task.path, np.array(q0), np.array(t0), np.array(t1),
                  steps=PROBE_STEPS, singular_threshold=0.0)
    return res.t, res.q


Lobes = dict[tuple[int, str], tuple[int, int, int, int]]
"""(sub-task index, "start" or "end") -> the lobe (0/1) of each edge at a double end."""


def _default_lobes(st: TaskStructure, double_pairs: dict[int, dict]) -> Lobes:
    """Each double end's two lobes (``docs/double-bifurcation-design.md`` §2): an edge and the
    edge the self-motions on the sub-task's side join it to at the vertex that is not the
    anchor.  The lobe holding edge 0 is numbered 0; C sub-tasks renumber their end lobes by
    measurement (:func:`_label_subtasks`), as a single crossing's ``end_perm``."""
    out: Lobes = {}
    for s in st.subtasks:
        for end, c, anchor, layer in (("start", s.start, s.start_anchor, s.index),
                                      ("end", s.end, s.end_anchor, s.index + 1)):
            if c is None or not c.double:
                continue
            side = "outer" if abs(st.sheets[s.sheet].r_lo - c.radius) < 1e-9 else "inner"
            pairs = double_pairs[layer][side]["b" if anchor == c.coregular else "a"]
            first = next(p for p in pairs if 0 in p)
            out[(s.index, end)] = tuple(0 if e in first else 1 for e in range(4))
    return out


def _end_nodes(nodes: dict[tuple[int, int], SelfMotionPath], layer: int, lobes: tuple | None
               ) -> tuple[list[SelfMotionPath], Callable[[int], int]]:
    """A layer's nodes and the map from a node to its local end (identity at a single
    crossing or a regular layer; the node's lobe at a double crossing)."""
    return _layer_paths(nodes, layer), (lambda k: k) if lobes is None else lobes.__getitem__


def _order_regular_endpoints(robot: PlanarThreeR, task: Task, subs: tuple[Subtask, ...],
                             nodes: dict[tuple[int, int], SelfMotionPath], K: int,
                             lobes: Lobes) -> None:
    """Number regular endpoint manifolds after the node they connect to (w = 2 only).

    S2: start manifold k reaches branch (or lobe) k.  T2: branch (or lobe) k reaches end
    manifold k.  F2: start manifold k reaches end manifold k.
    """
    for s in (subs[0], subs[-1]):
        if s.w != 2 or s.kind == "C" or (s.kind == "F" and s is subs[-1] and K > 1):
            continue
        if s.kind in ("S", "F"):
            starts = [nodes[(0, i)].q[0] for i in range(2)]
        else:
            start_lobes = lobes.get((s.index, "start"))
            first = [0, 1] if start_lobes is None else [start_lobes.index(k) for k in (0, 1)]
            starts = [_branch_midpoint(nodes[(s.index, i)]) for i in first]
        ends, local = _end_nodes(nodes, s.index + 1, lobes.get((s.index, "end")))
        _, q = _probes(robot, task, starts, [s.t0] * 2, [s.t1] * 2)
        reach = [local(nearest_node(robot, ends, q[i, -1])) for i in range(2)]
        if sorted(reach) != [0, 1]:
            raise RuntimeError(f"sub-task {s.index}: both probes reach the same bb-node")
        if s.kind == "S":
            first, second = nodes[(0, reach.index(0))], nodes[(0, reach.index(1))]
            nodes[(0, 0)], nodes[(0, 1)] = first, second
        else:
            nodes[(K, 0)], nodes[(K, 1)] = ends[reach[0]], ends[reach[1]]


def _label_subtasks(robot: PlanarThreeR, task: Task, subs: tuple[Subtask, ...],
                    nodes: dict[tuple[int, int], SelfMotionPath], params: RoadmapParams,
                    lobes: Lobes) -> dict[int, SubtaskLabels]:
    """Measure the A/B naming and the end permutation of every C sub-task.

    A probe starts in the middle of start branch 0 (local S_a).  At mid-sub-task the
    self-motion through the probe point is traced in the +n̂ direction: for C2 the connection
    solution on that manifold is A (it lies on cylinder a); for C1 the first solution met
    bounds the probe's strip on the + side, which is A when the probe has crossed an even
    number of connection paths so far (it is still in strip a) and B otherwise.  The end
    branch the probe reaches is T_a after an even number of crossings, T_b after an odd one.
    At a double crossing the probe starts on edge 0 (in start lobe a) and the lobe of the
    edge it reaches plays the end branch's part.
    """
    labels = {s.index: SubtaskLabels(start_lobes=lobes.get((s.index, "start")),
                                     end_lobes=lobes.get((s.index, "end"))) for s in subs}
    cs = [s for s in subs if s.kind == "C"]
    if not cs:
        return labels
    t, q = _probes(robot, task, [_branch_midpoint(nodes[(s.index, 0)]) for s in cs],
                   [s.t0 for s in cs], [s.t1 for s in cs])
    i_mid = PROBE_STEPS // 2
    x_mid = task.path.x(t[:, i_mid])
    q_mid = q[:, i_mid]
    loops = trace_batch(robot, x_mid, q_mid, robot.null_vector(q_mid), step=params.step,
                        close=True, tol=params.newton_tol)
    for j, s in enumerate(cs):
        events = homotopy.find_crossings(robot, s.constraint, t[j], q[j])
        end_lobes = lobes.get((s.index, "end"))
        ends, local = _end_nodes(nodes, s.index + 1, end_lobes)
        arrival = local(nearest_node(robot, ends, q[j, -1]))
        loop = loops[j][1]
        if s.w == 2:
            sols = [homotopy.connection_configurations(robot, s.constraint, x_mid[j][None], k)[0]
                    for k in (0, 1)]
            d = [torus_distance(robot, loop, sol).min() for sol in sols]
            if min(d) > 2 * params.step or max(d) < 2 * params.step:
                raise RuntimeError(f"sub-task {s.index}: connection paths do not separate the "
                                   "two cylinders")
            labels[s.index] = _measured(labels[s.index], int(np.argmin(d)), arrival, events)
            continue
        parity_mid = sum(1 for e in events if e.t <= t[j, i_mid]) % 2
        g = homotopy.constraint_value(robot, s.constraint, loop)
        al = homotopy.constraint_alignment(robot, s.constraint, loop)
        hits = np.flatnonzero((np.sign(g[:-1]) != np.sign(g[1:])) & (al[:-1] > 0) & (al[1:] > 0))
        if hits.size == 0:
            raise RuntimeError(f"sub-task {s.index}: self-motion misses both connection paths")
        first = 0 if homotopy.triangle_orientation(robot, s.constraint, loop[hits[0]]) > 0 else 1
        a_solution = first if parity_mid == 0 else 1 - first
        t_a = arrival if len(events) % 2 == 0 else 1 - arrival
        labels[s.index] = _measured(labels[s.index], a_solution, t_a, events)
    return labels


def _measured(default: SubtaskLabels, a_solution: int, t_a: int,
              events: list[homotopy.CrossingEvent]) -> SubtaskLabels:
    """A C sub-task's labels once measured: the A solution, and T_a the end branch (single
    crossing) or lobe (double: the end lobes renumbered so T_a is lobe 0) ``t_a``."""
    if default.end_lobes is None:
        return SubtaskLabels(a_solution, (t_a, 1 - t_a), events, default.start_lobes)
    end_lobes = tuple(v if t_a == 0 else 1 - v for v in default.end_lobes)
    return SubtaskLabels(a_solution, (0, 1), events, default.start_lobes, end_lobes)
