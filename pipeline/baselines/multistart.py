"""The multi-start method of Section 7.3: a reference solver to compare bb with.

Multi-start: N configurations equally spaced (in arc length) along the start self-motion
manifold(s); from each, instantaneous resolution with q̇_N = 0 over the whole task (eq. 2);
each path deformed into a locally optimal one (free ends, nodes at the coregular instants held
on the bifurcation branch the path crosses there, exactly as in Step 5); duplicates merged.
It finds the optima whose basins the instantaneous paths happen to start in — the paper's
point is that the global one is often not among them.

Boundary conditions: ``fixed`` has one start, boundary.start itself (the instantaneous
resolution from a given configuration is unique, so more starts would repeat it); its
resolved path's end is pinned to boundary.end (:mod:`pipeline.kinematics.boundary`, the shortest way
along the end self-motion) and the path deformed with fixed ends.  ``periodic`` keeps the
equally spaced starts; each path's end is pinned to the nearest image of its start and the
path deformed periodic.

Joint limits (``task.limits``): the starts are equally spaced over the stretches of the start
manifolds inside the limits; an instantaneous path (or its pinned ends) that leaves them is
rejected (status ``outside-limits``: the planner of eq. 2 knows no limits), and the others
are deformed with each node's self-motion bounds clipped to the limits
(:mod:`pipeline.deform.limits`); a deformed path still past a limit on a dense mesh is
rejected too.

No I/O here.

The multi-start's kinematics are generic (:class:`~pipeline.model.robots.Manipulator`); it
classifies its optima on Step 1's solution space, so it runs where Step 1 does.  The grid DP
is in :mod:`pipeline.baselines.grid_dp`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.deform.limits import spline_violation
from pipeline.deform.segments import same_path
from pipeline.deform.spline import DeformParams, Problem, chained_problem, initial_nodes
from pipeline.kinematics import jointpath
from pipeline.kinematics.boundary import Unpinnable, blend_windows, pin_fixed, pin_periodic
from pipeline.kinematics.planner import qdot, resolve
from pipeline.kinematics.selfmotion import SelfMotionPath, newton_project
from pipeline.model.errors import InputError
from pipeline.model.limits import JointLimits
from pipeline.model.params import OptimizeParams
from pipeline.model.task import Task
from pipeline.progress import Progress, silent
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.roadmap.classify import classify, locate
from pipeline.search.optimize import Deformed, deform_and_measure
from pipeline.store.executors import Executor, SerialExecutor


@dataclass
class Start:
    """One start of the multi-start method and what became of it."""

    index: int
    q0: np.ndarray
    initial_cost: float = np.nan
    initial_class: tuple[int, ...] = ()
    # ok | not-on-a-bb-node (the path crossed a layer away from its nodes) | cannot-meet-boundary
    # (its end self-motion set does not hold the fixed end, or its start's image) |
    # outside-limits (the instantaneous path, its pinned ends or its deformation leave the
    # joint limits)
    status: str = "ok"
    reason: str = ""
    result: Deformed | None = None


@dataclass
class Optimum:
    """A distinct local optimum and the starts that reached it."""

    result: Deformed
    starts: list[int] = field(default_factory=list)

    @property
    def cost(self) -> float:
        return self.result.cost

    @property
    def route(self) -> tuple[int, ...]:
        return tuple(self.result.measured)


@dataclass
class MultiStartResult:
    starts: list[Start]
    optima: list[Optimum]  # cheapest first
    note: str = ""  # how the boundary condition shaped the starts

    @property
    def best(self) -> Optimum | None:
        return self.optima[0] if self.optima else None

    @property
    def rejected_for_limits(self) -> int:
        """Starts whose path left the joint limits (status ``outside-limits``)."""
        return sum(s.status == OUTSIDE for s in self.starts)


OUTSIDE = "outside-limits"


def pinned_start_problem(task: Task, space: SolutionSpace, pr: Problem) -> Problem:
    """A multi-start path's problem with its ends pinned to the task's boundary condition
    (the shortest way along its end self-motion set; free ends: unchanged).  Raises
    :class:`~pipeline.kinematics.boundary.Unpinnable` when the path's end set cannot meet it."""
    kind = task.boundary.kind
    if kind == "free":
        return pr
    robot, path = task.robot, task.path
    K = len(space.structure.subtasks)
    sets = []
    for layer, q in ((0, pr.q[0]), (K, pr.q[-1])):
        node, _, dist = locate(robot, space, layer, q, 1e-5)
        if node < 0:
            raise Unpinnable(f"the path's end is {dist:.1e} from the nearest bb-node of layer "
                             f"{layer}")
        sets.append(space.nodes[(layer, node)])
    w0, w1 = blend_windows(space.structure.subtasks)
    if kind == "fixed":
        pinned = pin_fixed(robot, path, pr.t, pr.q, sets[0], sets[1],
                           np.array(task.boundary.start), np.array(task.boundary.end), w0, w1,
                           both_ways=False)[0]
    else:
        pinned = pin_periodic(robot, path, pr.t, pr.q, sets[1], w1, both_ways=False)[0]
    return Problem(pinned.t, pinned.q, pr.branches, kind, pinned.shift)


def start_configurations(space: SolutionSpace, n: int,
                         limits: JointLimits | None = None) -> np.ndarray:
    """n configurations equally spaced in arc length over the start self-motion manifolds
    (at (j + ½)·L/n of their total length L: never on the end of a bifurcation branch).

    With ``limits``: over the stretches of the manifolds inside them (the same starts when
    the limits leave the manifolds whole)."""
    manifolds = space.layer_nodes(0)
    if limits is not None:
        arcs = [_inside_arc(m, limits, space.layer_times[0]) for m in manifolds]
        if not all(inside.all() for _, inside in arcs):
            return _inside_starts(manifolds, arcs, n)
    lengths = np.array([m.length for m in manifolds])
    edges = np.concatenate([[0.0], np.cumsum(lengths)])
    s = (np.arange(n) + 0.5) * edges[-1] / n
    which = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(manifolds) - 1)
    out = np.empty((n, 3))
    for m, node in enumerate(manifolds):
        rows = which == m
        if np.any(rows):
            out[rows] = node.at(s[rows] - edges[m])
    return out


def _inside_arc(node: SelfMotionPath, limits: JointLimits, t: float,
                step: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Arc-length samples of a start manifold about ``step`` apart and which are inside."""
    s = np.linspace(0.0, node.length, max(257, int(np.ceil(node.length / step)) + 1))
    return s, np.asarray(limits.inside(node.at(s), t))


def _inside_starts(manifolds: list[SelfMotionPath],
                   arcs: list[tuple[np.ndarray, np.ndarray]], n: int) -> np.ndarray:
    """n configurations equally spaced in arc length over the parts of the manifolds inside
    the limits (cells between two inside samples); an InputError when there are none."""
    cells = [(s[:-1][ok[:-1] & ok[1:]], np.diff(s)[ok[:-1] & ok[1:]]) for s, ok in arcs]
    start = np.concatenate([c[0] for c in cells])
    width = np.concatenate([c[1] for c in cells])
    owner = np.concatenate([np.full(len(c[0]), i) for i, c in enumerate(cells)])
    if width.sum() <= 0:
        raise InputError("robot.limits", "no configuration of the start self-motion manifolds "
                         "(t=0) lies inside the limits: widen them")
    edges = np.concatenate([[0.0], np.cumsum(width)])
    target = (np.arange(n) + 0.5) * edges[-1] / n
    c = np.clip(np.searchsorted(edges, target, side="right") - 1, 0, len(width) - 1)
    psi = start[c] + (target - edges[c])
    return np.array([manifolds[owner[i]].at(psi[i]) for i in range(n)])


def _leaves_limits(st: Start, limits: JointLimits | None, what: str, t: np.ndarray,
                   q: np.ndarray, tol: float) -> bool:
    """Whether samples (t, q) of a start's path go past the limits by more than ``tol``; if
    so the start is marked outside-limits, with where and by how much."""
    if limits is None:
        return False
    size, i, joint = limits.worst(q, t)
    if size <= tol:
        return False
    st.status = OUTSIDE
    st.reason = f"{what} leaves {limits.text(joint)} at t={t[i]:.4g} (by {size:.3g} rad)"
    return True


@dataclass
class _StartWork:
    task: Task
    space: SolutionSpace
    deform: DeformParams
    params: OptimizeParams
    starts: list[tuple[int, np.ndarray]]
    steps: int


def _run_starts(w: _StartWork) -> list[Start]:
    """Resolve, discretise, deform and measure a chunk of starts."""
    task, space, robot = w.task, w.space, w.task.robot
    limits = task.limits
    subs = space.structure.subtasks
    K = len(subs)
    q0 = np.array([q for _, q in w.starts])
    res = resolve(robot, task.path, q0, 0.0, 1.0, steps=w.steps, singular_threshold=0.0,
                  grading=2.0)
    out, items = [], []
    for n, (i, q_start) in enumerate(w.starts):
        t, q = res.t[n], res.q[n]
        v = qdot(robot, task.path, q, t)
        st = Start(i, q_start, jointpath.cost(t, q, v, robot.W, task.path.drift))
        sp = jointpath.hermite(t, q, v)
        classes = []
        for k in range(K):  # samples of the sub-task, its exact end instants included
            a, b = space.layer_times[k], space.layer_times[k + 1]
            tk = np.concatenate([[a], t[(t > a) & (t < b)], [b]])
            qk, _ = newton_project(robot, task.path.x(tk), sp(tk))  # fast near bifurcations
            c = classify(robot, space, k, tk, qk, node_tol=1e-5)
            classes.append(-1 if c.edge is None else c.edge)
        st.initial_class = tuple(classes)
        if _leaves_limits(st, limits, "the instantaneous path", t, q, w.deform.limit_tol):
            out.append(st)
            continue
        sets, ends = [], [None]
        for k, s in enumerate(subs):
            tk, qk = initial_nodes(t, q, v, robot.W, s.t0, s.t1,
                                   density=w.params.nodes_per_unit_time,
                                   min_nodes=w.params.min_nodes, max_step=w.params.max_node_step)
            # the first node of a later sub-task is the previous one's last (dropped by
            # chained_problem): project the ends of what remains
            ends_of = [1, -1] if k > 0 else [0, -1]
            qk[ends_of], _ = newton_project(robot, task.path.x(tk[ends_of]), qk[ends_of])
            sets.append((tk, qk))
            if k + 1 < K:
                node, _, dist = locate(robot, space, k + 1, qk[-1], 1e-5)
                if node < 0:
                    st.reason = f"{dist:.1e} from the nearest bb-node of layer {k + 1}"
                    st.status = "not-on-a-bb-node"
                    break
                ends.append(space.nodes[(k + 1, node)])
        out.append(st)
        if st.status != "ok":
            continue
        pr = chained_problem(sets, ends + [None], task.boundary.kind)
        try:
            pr = pinned_start_problem(task, space, pr)
        except Unpinnable as exc:
            st.status, st.reason = "cannot-meet-boundary", str(exc)
            continue
        if _leaves_limits(st, limits, "the path pinned to the boundary condition", pr.t, pr.q,
                          w.deform.limit_tol):
            continue
        pr = replace(pr, limits=limits)
        items.append((("start", i), pr, st.initial_cost, list(range(K))))
    deformed = deform_and_measure(task, space, items, w.deform) if items else []
    by_key = {d.key: d for d in deformed}
    for st in out:
        st.result = by_key.get(("start", st.index))
        if limits is not None and st.result is not None:
            _check_deformed(limits, st, w.deform)
    return out


def _check_deformed(limits: JointLimits, st: Start, p: DeformParams) -> None:
    """Reject a start whose deformed path goes past the limits on the mesh of eq. (14) or at
    the extremes of a limited joint between nodes (:func:`spline_violation`)."""
    d = st.result
    between, at_nodes = spline_violation(limits, d.spline(), d.t, d.q, p.mesh_factor)
    size = float(max(between.max(initial=0.0), at_nodes.max(initial=0.0)))
    if size > p.limit_tol:
        st.status = OUTSIDE
        st.reason = f"the deformed path exceeds the limits by {size:.3g} rad"


def multistart(task: Task, space: SolutionSpace, n: int, deform: DeformParams,
               params: OptimizeParams, *, steps: int = 2000, chunk: int = 8,
               same_cost: float = 1e-3, same_path_tol: float = 1e-2,
               executor: Executor | None = None,
               progress: Progress | None = None) -> MultiStartResult:
    """Section 7.3's multi-start method with ``n`` starts (work in fixed chunks, so the result
    does not depend on the executor).

    Optima are compared as deformed (without the node-doubling polish, which would cost as
    much again): results of one class within ``same_cost`` (relative) and ``same_path_tol``
    (rad) of each other are one optimum — the tolerances of Step 3's first merge.

    Fixed ends: one start, boundary.start (``n`` is ignored; see the module docstring).
    Joint limits (``task.limits``): starts inside them, paths that leave them rejected
    (:attr:`MultiStartResult.rejected_for_limits`), deformations bounded by them.
    """
    say = progress or silent
    executor = executor or SerialExecutor()
    note = ""
    if task.boundary.kind == "fixed":
        q0 = np.array([task.boundary.start], dtype=float)
        note = (f"boundary fixed: one start, boundary.start ({n} requested): the resolution "
                "from a given configuration is unique, more starts would repeat it")
    else:
        q0 = start_configurations(space, n, task.limits)
        if task.boundary.kind == "periodic":
            note = ("boundary periodic: each path's end pinned to the nearest image of its "
                    "start, deformed periodic")
    coarse = replace(deform, cost_tol=0.0,
                     max_nodes=max(deform.max_nodes, 200 * len(space.structure.subtasks)))
    works = [_StartWork(task, space, coarse, params, [(i, q0[i]) for i in range(a, min(a + chunk,
                                                                                  len(q0)))],
                        steps) for a in range(0, len(q0), chunk)]

    def done(k: int, total: int) -> None:
        say("multi-start: starts resolved and deformed", done=min(k * chunk, len(q0)),
            total=len(q0))

    starts = [s for part in executor.map(_run_starts, works, on_done=done) for s in part]
    optima: list[Optimum] = []
    for st in sorted(starts, key=lambda s: (np.inf if s.result is None else s.result.cost,
                                             s.index)):
        d = st.result
        if (d is None or st.status == OUTSIDE or d.task_error > deform.task_tol
                or -1 in d.measured):
            continue
        for o in optima:
            if (o.route == tuple(d.measured)
                    and abs(o.cost - d.cost) <= same_cost * max(abs(o.cost), 1e-300)
                    and same_path(o.result, d, same_path_tol)):
                o.starts.append(st.index)
                break
        else:
            optima.append(Optimum(d, [st.index]))
    optima.sort(key=lambda o: (o.cost, o.route))
    return MultiStartResult(starts, optima, note)
