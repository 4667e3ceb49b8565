"""Step 2 (Section 3.2): the initial path network (configuration roadmap).

Every bb-node self-motion is sampled (``samples_per_node`` configurations, evenly spaced, the
outer two of a bifurcation branch very close to its bounds).  For every sub-task, every pair
of a start sample and an end sample of connected bb-nodes is joined by the bi-directional
planner (Section 5) in two ways:

* *direct*: one bi-directional plan straight to the end configuration (nearest 2π image) —
  the paper's planner as it stands;
* *guided* (C sub-tasks, once per class): the path leaves the start sample and reaches the end
  sample by instantaneous resolution (q̇_N = 0, the free-boundary motion) over the first and
  last of ``guides`` + 1 intervals, and in between passes guide configurations placed at
  linearly interpolated positions of the unrolled strip coordinate u (:mod:`pipeline.plan.strips`),
  whose integer part changes by the class's signed crossings.  Consecutive guides are close,
  so every bi-directional piece is short and meets; this is the intermediate point of
  Section 5.3, made systematic.

Each path is then *measured* (:mod:`pipeline.roadmap.classify`) and filed under the class it
actually
belongs to, whatever it was planned for; mismatches are counted, and paths that belong to no
class are kept as ``unclassified`` (never as an edge).  No I/O here.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass, field

import numpy as np

from pipeline.kinematics import jointpath
from pipeline.kinematics.planner import bidirectional, qdot, resolve
from pipeline.kinematics.selfmotion import newton_project, wrap
from pipeline.model.params import PlanParams
from pipeline.model.robots import Manipulator, PlanarThreeR
from pipeline.model.task import Task
from pipeline.plan.strips import StripFrame, build_frames
from pipeline.progress import Progress, silent
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.roadmap.classify import SegmentClass, classify
from pipeline.roadmap.homotopy import find_crossings
from pipeline.store.executors import Executor, SerialExecutor


@dataclass
class Attempt:
    """One planned joint path: its waypoints, and what it was planned for.

    ``head``/``tail`` are (t, q, q̇) pieces from instantaneous resolution that open and close a
    guided path; the waypoints between them are joined by bi-directional plans.
    """

    subtask: int
    start_node: int
    start_sample: int
    end_node: int
    end_sample: int
    kind: str  # "direct" or "guided <label>"
    planned_edge: int | None
    waypoints: list[tuple[float, np.ndarray]]
    head: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    tail: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    failure: str = ""


@dataclass
class InitialPath:
    """A planned path with its measurements."""

    attempt: Attempt
    status: str  # ok | singular | no-meet | unclassified | unplanned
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
    """n configurations per bb-node: evenly spaced, the outer two near a branch's bounds."""
    out = {}
    for key, node in space.nodes.items():
        L = node.length
        if node.closed:
            psi = L * np.arange(n) / n
        else:
            psi = L * (margin + (1 - 2 * margin) * np.linspace(0.0, 1.0, n))
        out[key] = (psi, node.at(psi))
    return out


def crossing_change(label: str) -> int:
    """Net change of ⌊u⌋ along a class: the sum of the signs of its crossings."""
    return sum(1 if part[1] == "+" else -1 for part in label.split(",")[1:-1])


def _endpoint_samples(space: SolutionSpace, samples, k: int, u: int, v: int):
    """Configurations to plan sub-task k from (bb-node u) and to (v); empty where a node has
    none (Step 4 joins only from kept segments' ends).

    Fixed ends are not planned from: Step 3 deforms with free ends anyway, and Step 5 pins
    a complete path's end nodes to the given configurations along their self-motion sets
    (:mod:`pipeline.kinematics.boundary`).  Planning from the one given configuration made a
    single attempt per class, and when that one failed to meet, no class was covered."""
    none = np.zeros((0, 3))
    q_start = samples[(k, u)][1] if (k, u) in samples else none
    q_end = samples[(k + 1, v)][1] if (k + 1, v) in samples else none
    return q_start, q_end


def _carried(task: Task, s, q_start: np.ndarray, params: PlanParams) -> np.ndarray | None:
    """Where instantaneous resolution carries each start sample by the sub-task's end, for a
    sub-task between regular instants (kind F); None otherwise.

    A joint path's end is an image q_b + 2πk of an end sample, and the nearest image to the
    start is not always the right one: on a path that goes round the base, q₁ gains 2π, and
    a plan pulled towards the nearest image fights the task's own motion and never meets
    (a circle without crossings planned 0 of 9).  The image nearest to where the task's own
    motion leads is the other candidate."""
    if s.kind != "F" or len(q_start) == 0:
        return None
    res = resolve(task.robot, task.path, q_start, np.full(len(q_start), s.t0),
                  np.full(len(q_start), s.t1), steps=params.steps, singular_threshold=0.0,
                  grading=1.0)
    return res.q[:, -1]


def build_attempts(task: Task, space: SolutionSpace,
                   samples: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]],
                   params: PlanParams, subtasks: Collection[int] | None = None
                   ) -> list[Attempt]:
    """Every attempt of Step 2, in a deterministic order (direct ones, then guided ones).

    ``samples`` maps each bb-node (layer, index) to the configurations paths start or end at;
    ``subtasks`` restricts the planning to some sub-tasks (Step 4 plans every other one,
    between the ends of locally optimal segments).
    """
    robot, path = task.robot, task.path
    subs = space.structure.subtasks
    attempts: list[Attempt] = []
    guided: list[Attempt] = []
    for s in subs:
        k = s.index
        if subtasks is not None and k not in subtasks:
            continue
        edges = sorted(((u, v, key, d) for u, v, key, d in space.graph.edges(keys=True, data=True)
                        if d["subtask"] == k), key=lambda e: e[2])
        for u, v in sorted({(e[0][1], e[1][1]) for e in edges}):
            q_start, q_end = _endpoint_samples(space, samples, k, u, v)
            carried = _carried(task, s, q_start, params)
            for i, qa in enumerate(q_start):
                for j, qb in enumerate(q_end):
                    near = qa + wrap(qb - qa)
                    attempts.append(Attempt(k, u, i, v, j, "direct", None,
                                            [(s.t0, qa), (s.t1, near)]))
                    if carried is not None:  # the image the task's own motion leads to
                        lifted = carried[i] + wrap(qb - carried[i])
                        if np.abs(lifted - near).max() > np.pi:
                            attempts.append(Attempt(k, u, i, v, j, "direct", None,
                                                    [(s.t0, qa), (s.t1, lifted)]))
        if s.kind != "C":
            continue
        for eu, ev, key, d in edges:
            q_start, q_end = _endpoint_samples(space, samples, k, eu[1], ev[1])
            for i, qa in enumerate(q_start):
                for j, qb in enumerate(q_end):
                    guided.append(Attempt(k, eu[1], i, ev[1], j, f"guided {d['label']}",
                                          key[1], [(s.t0, qa), (s.t1, qb)]))
    if guided:
        frames = build_frames(robot, path, [s for s in subs if s.kind == "C" and (
                                  subtasks is None or s.index in subtasks)],
                              {k: lab.a_solution for k, lab in space.labels.items()},
                              params.guides, params.guide_step)
        _guide(task, space, frames, guided, params)
    return attempts + guided


def _net(robot: PlanarThreeR, c, piece: tuple[np.ndarray, np.ndarray, np.ndarray]) -> int:
    """Net signed connection-path crossings of a (t, q, q̇) piece."""
    return sum(e.sign for e in find_crossings(robot, c, piece[0], piece[1]))


def _local_end(space: SolutionSpace, k: int, layer_side: str, node: int) -> int:
    """A node's local end name (0 = a, 1 = b) in sub-task k: its lobe at a double crossing
    (the labels' lobe maps), else by the start (identity) or end permutation."""
    lab = space.labels[k]
    lobes = lab.start_lobes if layer_side == "start" else lab.end_lobes
    if lobes is not None:
        return lobes[node]
    if layer_side == "start":
        return node  # local S_a is physical start node 0
    return 0 if lab.end_perm[0] == node else 1


def _cylinder(space: SolutionSpace, k: int, layer_side: str, node: int) -> int:
    """Which strip-frame loop a node's paths run on: C1 has one; on C2, local a is cylinder 0."""
    if space.structure.subtasks[k].w == 1:
        return 0
    return _local_end(space, k, layer_side, node)


def _guide(task: Task, space: SolutionSpace, frames: dict[int, StripFrame],
           attempts: list[Attempt], params: PlanParams) -> None:
    """Heads, tails and guide waypoints of guided attempts (in place)."""
    robot, path = task.robot, task.path
    # Heads and tails: instantaneous resolution from each sample to the first / last guide time.
    heads: dict[tuple, tuple] = {}
    tails: dict[tuple, tuple] = {}
    for a in attempts:
        fr = frames[a.subtask]
        heads.setdefault((a.subtask, a.start_node, a.start_sample),
                         (a.waypoints[0][1], a.waypoints[0][0], fr.times[0]))
        tails.setdefault((a.subtask, a.end_node, a.end_sample),
                         (a.waypoints[1][1], a.waypoints[1][0], fr.times[-1]))
    pieces = {}
    for table in (heads, tails):
        keys = list(table)
        q0 = np.array([table[key][0] for key in keys])
        t0 = np.array([table[key][1] for key in keys])
        t1 = np.array([table[key][2] for key in keys])
        res = resolve(robot, path, q0, t0, t1, steps=params.steps, singular_threshold=0.0,
                      grading=2.0)
        for n, key in enumerate(keys):
            t, q = res.t[n], res.q[n]
            v = qdot(robot, path, q, t)
            if t[0] > t[-1]:  # a tail: resolved backwards, stored in forward time
                t, q, v = t[::-1], q[::-1], v[::-1]
            pieces[(table is tails, key)] = (t, q, v)
    for a in attempts:
        k = a.subtask
        fr = frames[k]
        head = pieces[(False, (k, a.start_node, a.start_sample))]
        tail = pieces[(True, (k, a.end_node, a.end_sample))]
        c0 = _cylinder(space, k, "start", a.start_node)
        c1 = _cylinder(space, k, "end", a.end_node)
        if c0 != c1:
            a.failure = "start and end lie on different cylinders"
            continue
        # u of the path's ends, counting any connection path the head or tail already crosses:
        # the start lobe is strip 0 (local a) or 1 (local b, C1 only), by the labelling.
        c = space.structure.subtasks[k].constraint
        u0 = fr.to_u(robot, 0, c0, head[1][-1])
        u1 = fr.to_u(robot, len(fr.times) - 1, c1, tail[1][0])
        start_strip = _local_end(space, k, "start", a.start_node) if fr.w == 1 else 0
        end_strip = int(np.floor(u1)) + _net(robot, c, tail)
        head_strip = start_strip + _net(robot, c, head)
        u0 += head_strip - int(np.floor(u0))
        need = start_strip + crossing_change(a.kind.split(" ", 1)[1])
        if fr.w == 1 and (need - end_strip) % 2:
            a.failure = (f"the end sample lies in strip {end_strip % 2}, the class ends in "
                         f"strip {need % 2}: inconsistent sub-task labels")
            continue
        u_target = u1 + (need - end_strip)
        wp = [(float(fr.times[0]), head[1][-1])]
        for i in range(1, len(fr.times) - 1):
            frac = (fr.times[i] - fr.times[0]) / (fr.times[-1] - fr.times[0])
            q = fr.to_q(i, c0, u0 + frac * (u_target - u0))
            wp.append((float(fr.times[i]), q))
        wp.append((float(fr.times[-1]), tail[1][0]))
        xs = path.x(np.array([w[0] for w in wp]))
        qs, _ = newton_project(robot, xs, np.array([w[1] for w in wp]))
        chained = [qs[0]]
        for q in qs[1:]:
            chained.append(chained[-1] + wrap(q - chained[-1]))
        # The tail keeps its own shape; shift it onto the image the chain arrived at.
        shift = chained[-1] - tail[1][0]
        a.head = head
        a.tail = (tail[0], tail[1] + shift, tail[2])
        a.waypoints = [(w[0], q) for w, q in zip(wp, chained, strict=True)]


@dataclass
class _Work:
    """Work item for a worker: whole attempts, planned and measured there."""

    task: Task
    space: SolutionSpace
    params: PlanParams
    attempts: list[Attempt]


def _piece_steps(robot: Manipulator, a: Attempt, q0: np.ndarray, q1: np.ndarray,
                 params: PlanParams) -> int:
    """RK4 steps of one bi-directional piece: long self-motion excursions need finer steps to
    meet accurately — up to 8× for the short guided pieces, 2× for direct attempts (which
    mostly fail when their ends are far apart anyway)."""
    base = params.steps if a.head is None else params.guide_steps
    far = robot.w_norm(q1 - q0) / 0.4
    cap = 3 if a.head is not None else 1
    return base * int(2 ** np.clip(np.ceil(np.log2(max(far, 1.0))), 0, cap))


def _plan_and_measure(w: _Work) -> list[InitialPath]:
    """Plan every piece of the given attempts (batched by step count), then assemble them."""
    robot, path, p = w.task.robot, w.task.path, w.params
    rows = []  # (attempt, piece, t0, q0, t1, q1, steps)
    for n, a in enumerate(w.attempts):
        if a.failure:
            continue
        for m, ((t0, q0), (t1, q1)) in enumerate(zip(a.waypoints[:-1], a.waypoints[1:],
                                                     strict=True)):
            rows.append((n, m, t0, q0, t1, q1, _piece_steps(robot, a, q0, q1, p)))
    planned: dict[tuple[int, int], tuple] = {}
    for st in sorted({r[6] for r in rows}):
        group = [r for r in rows if r[6] == st]
        plan = bidirectional(robot, path, np.array([r[3] for r in group]),
                             np.array([r[2] for r in group]), np.array([r[5] for r in group]),
                             np.array([r[4] for r in group]), steps=st, meet_tol=p.meet_tol,
                             velocity_tol=p.velocity_tol,
                             singular_threshold=p.singular_threshold)
        for j, r in enumerate(group):
            planned[(r[0], r[1])] = (plan.t[j], plan.q[j], plan.qdot[j], plan.gap_q[j],
                                     plan.gap_qdot[j], plan.status[j], plan.reason[j])
    out = []
    for n, a in enumerate(w.attempts):
        pieces = [planned[(n, m)] for m in range(len(a.waypoints) - 1)] if not a.failure else []
        out.append(_assemble(w.task, w.space, p, a, pieces))
    return out


def plan_attempts(task: Task, space: SolutionSpace, params: PlanParams, attempts: list[Attempt],
                  executor: Executor, *,
                  on_done: Callable[[int, int], None] | None = None) -> list[InitialPath]:
    """Plan and measure ``attempts`` on ``executor`` in batches of ``params.batch``, in order.

    Fixed-size batches whatever the executor: numpy's vectorised kernels may round the last
    bit differently with the batch layout, so the same batches everywhere keep every
    executor's results bit-for-bit identical."""
    size = params.batch
    items = [_Work(task, space, params, attempts[i:i + size])
             for i in range(0, len(attempts), size)]
    return [p for part in executor.map(_plan_and_measure, items, on_done=on_done)
            for p in part]


def plan_network(task: Task, space: SolutionSpace, params: PlanParams, *,
                 executor: Executor | None = None, progress: Progress | None = None) -> Network:
    """Run Step 2 on a characterised task.

    Attempts go to the executor in fixed-size batches, planned and measured there; the
    result does not depend on the executor or the number of workers.
    """
    say = progress or silent
    executor = executor or SerialExecutor()
    samples = sample_nodes(space, params.samples_per_node, params.bound_margin)
    say("placing guide configurations")
    attempts = build_attempts(task, space, samples, params)
    say(f"planning and measuring {len(attempts)} paths")

    def done(n: int, total: int) -> None:
        say(f"planning and measuring {len(attempts)} paths (batches)", done=n, total=total)

    out = plan_attempts(task, space, params, attempts, executor, on_done=done)
    net = Network(samples, out)
    _coverage(space, net)
    return net


def _assemble(task: Task, space: SolutionSpace, params: PlanParams, a: Attempt,
              pieces: list) -> InitialPath:
    """Join an attempt's pieces, measure the path and decide its status."""
    robot, path = task.robot, task.path
    if a.failure:
        return InitialPath(a, "unplanned", a.failure)
    gap_q = max(pc[3] for pc in pieces)
    gap_v = max(pc[4] for pc in pieces)
    bad = [pc for pc in pieces if pc[5] != "ok"]
    if bad:
        return InitialPath(a, bad[0][5], bad[0][6], gap_q=gap_q, gap_qdot=gap_v)
    parts = [(pc[0], pc[1], pc[2]) for pc in pieces]
    if a.head is not None:
        parts = [a.head, *parts, a.tail]
    t, q, v = jointpath.concatenate(parts)
    t, q, v = jointpath.densify(robot, path, t, q, v, tol=0.1 * params.task_tol)
    err = jointpath.task_error(robot, path, t, q, v)
    measured = classify(robot, space, a.subtask, t, q)
    status, reason = "ok", ""
    if measured.edge is None:
        status, reason = "unclassified", measured.label
    elif err > params.task_tol:
        status, reason = "inaccurate", f"task error {err:.2e} above {params.task_tol:g}"
    return InitialPath(a, status, reason, t, q, v,
                       jointpath.cost(t, q, v, robot.W, path.drift), err, gap_q, gap_v,
                       measured)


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
