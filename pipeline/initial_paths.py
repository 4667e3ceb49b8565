"""Step 2 (Section 3.2): the initial path network (configuration roadmap).

Every bb-node self-motion is sampled (``samples_per_node`` configurations, evenly spaced, the
outer two of a bifurcation branch very close to its bounds).  For every sub-task, every pair
of a start sample and an end sample of connected bb-nodes is joined by the bi-directional
planner (Section 5) in several ways:

* *direct*: straight to the end configuration (nearest 2π image), and, with ``lifts``, to
  the images one self-motion wrap further either way;
* *via* a class whose label crosses connection paths (Section 5.3): through a pair of
  intermediate configurations just before and just after the connection path, on its − and
  + side for a + crossing, so the direction of the crossing is fixed.

Each planned path is then *measured* (:mod:`pipeline.classify`) and filed under the class it
actually belongs to — whatever it was planned for; mismatches are counted, paths that belong
to no class are dropped and counted.  No I/O here: :mod:`pipeline.stages` stores the result.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import jointpath
from .characterize import SolutionSpace
from .classify import SegmentClass, classify
from .executors import Executor, SerialExecutor, chunks
from .homotopy import connection_configurations
from .params import PlanParams
from .planner import bidirectional
from .robots import PlanarArm
from .selfmotion import newton_project, trace_batch, wrap
from .task import Task, TaskPath

Progress = Callable[[str], None]


@dataclass
class Attempt:
    """One planned joint path: the waypoints it must pass, and what it was planned for."""

    subtask: int
    start_node: int
    start_sample: int
    end_node: int
    end_sample: int
    kind: str  # "direct", "lift+1", "lift-1" or "via <label>"
    planned_edge: int | None
    waypoints: list[tuple[float, np.ndarray]]


@dataclass
class InitialPath:
    """A planned path with its measurements."""

    attempt: Attempt
    status: str  # ok | singular | no-meet | unclassified
    reason: str
    t: np.ndarray | None = None
    q: np.ndarray | None = None
    qdot: np.ndarray | None = None
    cost: float = np.nan
    task_error: float = np.nan
    gap_q: float = np.nan
    gap_qdot: float = np.nan
    measured: SegmentClass | None = None

    @property
    def valid(self) -> bool:
        return self.status == "ok"

    @property
    def edge(self) -> int | None:
        return self.measured.edge if self.measured else None


@dataclass
class Network:
    """Step 2's output: node samples and every attempted path."""

    samples: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]  # node -> (psi, q)
    paths: list[InitialPath]
    coverage: dict[int, tuple[int, int]] = field(default_factory=dict)  # k -> (covered, total)
    uncovered: list[dict] = field(default_factory=list)

    def valid_paths(self, k: int | None = None, edge: int | None = None) -> list[InitialPath]:
        return [p for p in self.paths if p.valid and (k is None or p.attempt.subtask == k)
                and (edge is None or p.edge == edge)]


def sample_nodes(space: SolutionSpace, n: int, margin: float
                 ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """n configurations per bb-node: evenly spaced, near the bounds of a branch."""
    out = {}
    for key, node in space.nodes.items():
        L = node.length
        if node.closed:
            psi = L * np.arange(n) / n
        else:
            psi = L * (margin + (1 - 2 * margin) * np.linspace(0.0, 1.0, n))
        out[key] = (psi, node.at(psi))
    return out


def _offset_points(robot: PlanarArm, x: np.ndarray, q: np.ndarray, side: np.ndarray,
                   length: float) -> np.ndarray:
    """Points at arc length ``length`` from q along the self-motion, towards side·n̂."""
    q, _ = newton_project(robot, x, q)
    dirs = robot.null_vector(q) * side[:, None]
    traced = trace_batch(robot, x, q, dirs, step=min(0.01, length / 4), max_length=length)
    return np.array([tr[1][-1] for tr in traced])


def _crossing_steps(label: str) -> list[tuple[str, int]]:
    """('A', +1), ('B', −1), … from an edge label like 'S_a,A+,B+,T_a'."""
    out = []
    for part in label.split(",")[1:-1]:
        out.append((part[0], 1 if part[1] == "+" else -1))
    return out


def build_attempts(task: Task, space: SolutionSpace,
                   samples: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                   params: PlanParams) -> list[Attempt]:
    """Every attempt of Step 2, in a deterministic order."""
    robot, path = task.robot, task.path
    attempts: list[Attempt] = []
    via_requests = []  # (attempt index, crossing index, solution, sign, t_minus, t_plus)
    for s in space.structure.subtasks:
        k = s.index
        edges = sorted(space.graph.out_edges([n for n in space.graph if n[0] == k],
                                             keys=True, data=True), key=lambda e: e[2])
        pairs = sorted({(u[1], v[1]) for u, v, _, _ in edges})
        for u, v in pairs:
            q_start_all = samples[(k, u)][1]
            q_end_all = samples[(k + 1, v)][1]
            if k == 0 and task.boundary.kind == "fixed":
                q_start_all = np.array([task.boundary.start])
            if k == len(space.structure.subtasks) - 1 and task.boundary.kind == "fixed":
                q_end_all = np.array([task.boundary.end])
            shift = space.nodes[(k + 1, v)].shift
            for i, qa in enumerate(q_start_all):
                for j, qb in enumerate(q_end_all):
                    qb0 = qa + wrap(qb - qa)
                    lifts = [("direct", qb0)]
                    if params.lifts and np.any(shift != 0):
                        lifts += [("lift+1", qb0 + shift), ("lift-1", qb0 - shift)]
                    for kind, target in lifts:
                        attempts.append(Attempt(k, u, i, v, j, kind, None,
                                                [(s.t0, qa), (s.t1, target)]))
                    for _, ev, key, data in edges:
                        if ev[1] != v or _ != (k, u) or not _crossing_steps(data["label"]):
                            continue
                        steps = _crossing_steps(data["label"])
                        idx = len(attempts)
                        attempts.append(Attempt(k, u, i, v, j, f"via {data['label']}", key[1],
                                                [(s.t0, qa)]))
                        for c, (name, sign) in enumerate(steps):
                            frac = (c + 1) / (len(steps) + 1)
                            tc = s.t0 + frac * (s.t1 - s.t0)
                            half = 0.5 * params.crossing_window * (s.t1 - s.t0)
                            a_sol = space.labels[k].a_solution
                            sol = a_sol if name == "A" else 1 - a_sol
                            via_requests.append((idx, sol, sign, tc - half, tc + half, qb))
    # Intermediate configurations, computed in one batch: for a crossing of sign σ, the point
    # before lies on the −σ side of the connection path, the point after on the +σ side.
    if via_requests:
        xs, qs, sides, ts = [], [], [], []
        for idx, sol, sign, tm, tp, _ in via_requests:
            k = attempts[idx].subtask
            c = space.structure.subtasks[k].constraint
            for tt, side in ((tm, -sign), (tp, sign)):
                x = path.x(tt)
                xs.append(x)
                qs.append(connection_configurations(robot, c, x[None], sol)[0])
                sides.append(side)
                ts.append(tt)
        pts = _offset_points(robot, np.array(xs), np.array(qs), np.array(sides, float),
                             params.crossing_offset)
        for r, (idx, _, _, tm, tp, _qb) in enumerate(via_requests):
            wp = attempts[idx].waypoints
            for tt, p in ((tm, pts[2 * r]), (tp, pts[2 * r + 1])):
                prev = wp[-1][1]
                wp.append((tt, prev + wrap(p - prev)))
        for idx in sorted({r[0] for r in via_requests}):
            a = attempts[idx]
            s = space.structure.subtasks[a.subtask]
            prev = a.waypoints[-1][1]
            qb = [r[5] for r in via_requests if r[0] == idx][0]
            a.waypoints.append((s.t1, prev + wrap(qb - prev)))
    return attempts


@dataclass
class _Pieces:
    """Work item for a worker: independent bi-directional plans."""

    robot: PlanarArm
    path: TaskPath
    q_a: np.ndarray
    t_a: np.ndarray
    q_b: np.ndarray
    t_b: np.ndarray
    params: PlanParams


def _plan_pieces(w: _Pieces):
    p = w.params
    plan = bidirectional(w.robot, w.path, w.q_a, w.t_a, w.q_b, w.t_b, steps=p.steps,
                         meet_tol=p.meet_tol, velocity_tol=p.velocity_tol,
                         singular_threshold=p.singular_threshold)
    return plan


def plan_network(task: Task, space: SolutionSpace, params: PlanParams, *,
                 executor: Executor | None = None, progress: Progress | None = None) -> Network:
    """Run Step 2 on a characterised task."""
    say = progress or (lambda _m: None)
    executor = executor or SerialExecutor()
    robot, path = task.robot, task.path
    samples = sample_nodes(space, params.samples_per_node, params.bound_margin)
    attempts = build_attempts(task, space, samples, params)
    # Every piece between consecutive waypoints is an independent plan: batch them all.
    index = []
    qa, ta, qb, tb = [], [], [], []
    for n, a in enumerate(attempts):
        for (t0, q0), (t1, q1) in zip(a.waypoints[:-1], a.waypoints[1:], strict=True):
            index.append(n)
            qa.append(q0)
            ta.append(t0)
            qb.append(q1)
            tb.append(t1)
    qa, ta, qb, tb = map(np.array, (qa, ta, qb, tb))
    say(f"planning {len(attempts)} paths ({len(index)} bi-directional pieces)")
    parts = chunks(range(len(index)), max(1, executor.workers) * 4)
    items = [_Pieces(robot, path, qa[c], ta[c], qb[c], tb[c], params) for c in parts]
    plans = executor.map(_plan_pieces, items)
    flat = []
    for plan in plans:
        for r in range(len(plan.status)):
            flat.append((plan.t[r], plan.q[r], plan.qdot[r], plan.gap_q[r], plan.gap_qdot[r],
                         plan.status[r], plan.reason[r]))
    say("measuring homotopy classes")
    out: list[InitialPath] = []
    cursor = 0
    for n, a in enumerate(attempts):
        pieces = []
        while cursor < len(index) and index[cursor] == n:
            pieces.append(flat[cursor])
            cursor += 1
        bad = [pc for pc in pieces if pc[5] != "ok"]
        gap_q = max(pc[3] for pc in pieces)
        gap_v = max(pc[4] for pc in pieces)
        if bad:
            out.append(InitialPath(a, bad[0][5], bad[0][6], gap_q=gap_q, gap_qdot=gap_v))
            continue
        t, q, v = jointpath.concatenate([(pc[0], pc[1], pc[2]) for pc in pieces])
        t, q, v = jointpath.densify(robot, path, t, q, v, tol=0.1 * params.task_tol)
        err = jointpath.task_error(robot, path, t, q, v)
        measured = classify(robot, space, a.subtask, t, q)
        status, reason = "ok", ""
        if measured.edge is None:
            status, reason = "unclassified", measured.label
        out.append(InitialPath(a, status, reason, t, q, v, jointpath.cost(t, q, v, robot.W),
                               err, gap_q, gap_v, measured))
    net = Network(samples, out)
    _coverage(space, net)
    return net


def _coverage(space: SolutionSpace, net: Network) -> None:
    for s in space.structure.subtasks:
        k = s.index
        edges = [(key, d) for _, _, key, d in space.graph.edges(keys=True, data=True)
                 if d["subtask"] == k]
        covered = 0
        for key, d in edges:
            if net.valid_paths(k, key[1]):
                covered += 1
                continue
            tried = [p for p in net.paths if p.attempt.subtask == k
                     and p.attempt.planned_edge == key[1]]
            reasons = sorted({p.reason or f"measured as {p.measured.label}" for p in tried})
            net.uncovered.append({"subtask": k, "edge": key[1], "label": d["label"],
                                  "reason": "; ".join(reasons[:3]) or "no attempt reached it"})
        net.coverage[k] = (covered, len(edges))
