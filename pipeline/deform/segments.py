"""Step 3 (Section 3.3): deform every initial sub-task path into a locally optimal segment.

Every valid initial path of Step 2 is discretised (eq. 12: nodes at the sub-task ends, which
are coregular instants on bifurcation branches or regular task endpoints, and evenly spaced
between) and deformed with free boundary conditions (:mod:`pipeline.deform.spline`).  Each result is
measured again: it must still be in the class of its initial path.  Results of one class
that reach the same optimum (cost within ``same_cost`` relative and paths within
``same_path`` rad of each other) are one segment.  The cheapest segment of a class is its
sub-task homotopy optimal path; its cost is the lower-bound ingredient of Step 5.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from pipeline.deform.spline import (
    DeformParams,
    DeformResult,
    Problem,
    chained_problem,
    deform_many,
    initial_nodes,
    node_spline,
)
from pipeline.model.params import DeformSettings, DeformStageParams
from pipeline.model.robots import Manipulator, PlanarThreeR
from pipeline.model.task import Task
from pipeline.progress import Progress, silent
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.roadmap.classify import classify
from pipeline.store.executors import Executor, SerialExecutor


@dataclass(frozen=True)
class PathRecord:
    """A valid initial sub-task path (Step 2's output, as Step 3 needs it)."""

    subtask: int
    edge: int
    start_node: int
    end_node: int
    cost: float
    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray


@dataclass
class Segment:
    """A distinct locally optimal segment of one sub-task class."""

    subtask: int
    edge: int
    label: str
    start_node: int
    end_node: int
    result: DeformResult
    sources: list[int] = field(default_factory=list)  # initial paths that converged here
    initial_costs: list[float] = field(default_factory=list)
    transversality: float = 0.0  # max over free ends of |q̇ᵀ W n̂| / ‖q̇‖_W

    @property
    def cost(self) -> float:
        return self.result.cost


@dataclass
class SegmentSet:
    """Step 3's output."""

    segments: list[Segment]
    best: dict[tuple[int, int], float]  # (sub-task, edge) -> homotopy optimal cost (or inf)
    deformed: int
    jumped: list[dict]  # results that left their class (never expected; reported if seen)
    unconverged: int


def segment_problem(space: SolutionSpace, rec: PathRecord, W: np.ndarray, density: float,
                    min_nodes: int, max_step: float) -> Problem:
    """The initial path ``rec`` as a deformation problem (eq. 12), free ends, each end at a
    coregular instant constrained to its bifurcation branch."""
    s = space.structure.subtasks[rec.subtask]
    ts, qs = initial_nodes(rec.t, rec.q, rec.qdot, W, s.t0, s.t1, density=density,
                           min_nodes=min_nodes, max_step=max_step)
    return chained_problem([(ts, qs)], _branch_ends(space, rec), "free")


def _branch_ends(space: SolutionSpace, rec: PathRecord) -> list:
    """The bifurcation branches of the sub-task's ends (None at a regular end)."""
    s = space.structure.subtasks[rec.subtask]
    return [space.nodes[(s.index, rec.start_node)] if s.start is not None else None,
            space.nodes[(s.index + 1, rec.end_node)] if s.end is not None else None]


def deform_params(sp: DeformStageParams) -> DeformParams:
    """The stage's parameters as the settings of one deformation (the fields they share,
    :class:`~pipeline.model.params.DeformSettings`; the rest keep their defaults)."""
    return DeformParams(**{f.name: getattr(sp, f.name) for f in fields(DeformSettings)})


@dataclass
class _Batch:
    task: Task
    space: SolutionSpace
    records: list[PathRecord]
    params: DeformParams
    density: float
    min_nodes: int
    max_step: float


def _deform_batch(b: _Batch) -> list[DeformResult]:
    W = b.task.robot.W
    problems = [segment_problem(b.space, rec, W, b.density, b.min_nodes, b.max_step)
                for rec in b.records]
    return deform_many(b.task.robot, b.task.path, problems, b.params)


def transversality(robot: Manipulator, res: DeformResult, ends: list[int], drift=None
                   ) -> float:
    """|q̇ᵀ W n̂| / ‖q̇‖_W at the given free end nodes (0 when the end is W-orthogonal to its
    self-motion: the transversality condition of free boundaries; with a varying 4R
    orientation the condition is on q̇ − φ̇·d, the velocity the cost measures)."""
    sp = res.spline().derivative()
    worst = 0.0
    for i in ends:
        v = sp(res.t[i])
        if drift is not None:
            v = v - drift.phidot(res.t[i]) * drift.d
        n = robot.null_vector(res.q[i])
        worst = max(worst, abs(float(v @ robot.W @ n)) / max(float(robot.w_norm(v)), 1e-300))
    return worst


def same_path(a: DeformResult, b: DeformResult, tol: float, samples: int = 101) -> bool:
    """Whether two deformed paths are one (max joint distance below tol, up to a 2π image)."""
    tt = np.linspace(max(a.t[0], b.t[0]), min(a.t[-1], b.t[-1]), samples)
    qa, qb = a.spline()(tt), node_spline(b.t, b.q, b.bc)(tt)
    shift = 2 * np.pi * np.round((qa[0] - qb[0]) / (2 * np.pi))
    return float(np.abs(qa - qb - shift).max()) < tol


def deform_segments(task: Task, space: SolutionSpace, records: list[PathRecord],
                    sp: DeformStageParams, *, executor: Executor | None = None,
                    progress: Progress | None = None) -> SegmentSet:
    """Run Step 3 on the valid initial paths of Step 2.

    Two passes: every initial path is deformed (nodes as eq. 12, refined until eq. 14 holds);
    results of one class that ended on the same path are merged; then each distinct optimum
    is polished — nodes added where the estimated discretisation error of the cost is largest,
    then all doubled, until the doubling moves the cost by less than ``cost_tol`` — and merged
    again with the strict criteria (cost within
    ``same_cost`` relative, paths within ``same_path``).
    """
    say = progress or silent
    executor = executor or SerialExecutor()
    robot = task.robot
    coarse = replace(deform_params(sp), cost_tol=0.0)
    batch = sp.batch
    items = [_Batch(task, space, records[i:i + batch], coarse, sp.nodes_per_unit_time,
                    sp.min_nodes, sp.max_node_step) for i in range(0, len(records), batch)]

    def done(n: int, total: int) -> None:
        say(f"deforming {len(records)} initial paths (batches)", done=n, total=total)

    say(f"deforming {len(records)} initial paths")
    results = [r for part in executor.map(_deform_batch, items, on_done=done) for r in part]
    say("checking classes and merging duplicates")
    jumped: list[dict] = []
    groups: list[tuple[PathRecord, DeformResult, list[int]]] = []
    for n, (rec, res) in enumerate(zip(records, results, strict=True)):
        m = _measure(robot, space, rec.subtask, res)
        if m.edge != rec.edge:
            jumped.append({"initial_path": n, "subtask": rec.subtask, "edge": rec.edge,
                           "measured": m.label, "stage": "deform"})
            continue
        for g in groups:
            if ((g[0].subtask, g[0].edge) == (rec.subtask, rec.edge)
                    and abs(g[1].cost - res.cost) <= 1e-3 * abs(res.cost)
                    and same_path(g[1], res, 10 * sp.same_path)):
                g[2].append(n)
                break
        else:
            groups.append((rec, res, [n]))
    say(f"polishing {len(groups)} distinct optima (node doubling)")
    fine = deform_params(sp)
    polish = [_Polish(task, space, [(g[0], g[1]) for g in groups[i:i + batch]], fine)
              for i in range(0, len(groups), batch)]
    polished = [r for part in executor.map(_polish_batch, polish) for r in part]
    segments: list[Segment] = []
    unconverged = 0
    for (rec, _, members), res in zip(groups, polished, strict=True):
        m = _measure(robot, space, rec.subtask, res)
        if m.edge != rec.edge:
            jumped.append({"initial_path": members[0], "subtask": rec.subtask,
                           "edge": rec.edge, "measured": m.label, "stage": "polish"})
            continue
        unconverged += 0 if res.converged else 1
        # both ends are free (on a branch or on a regular endpoint manifold)
        trans = transversality(robot, res, [0, len(res.t) - 1], task.path.drift)
        for seg in segments:
            if (seg.subtask == rec.subtask and seg.edge == rec.edge
                    and abs(seg.cost - res.cost) <= sp.same_cost * max(abs(seg.cost), 1e-300)
                    and same_path(seg.result, res, sp.same_path)):
                seg.sources.extend(members)
                seg.initial_costs.extend(records[i].cost for i in members)
                if res.cost < seg.cost:
                    seg.result = res
                break
        else:
            segments.append(Segment(rec.subtask, rec.edge, m.label, m.start_node, m.end_node,
                                    res, list(members), [records[i].cost for i in members],
                                    trans))
    best: dict[tuple[int, int], float] = {}
    for _, _, key, _d in space.graph.edges(keys=True, data=True):
        best[key] = min((sg.cost for sg in segments if (sg.subtask, sg.edge) == key),
                        default=np.inf)
    segments.sort(key=lambda sg: (sg.subtask, sg.edge, sg.cost))
    return SegmentSet(segments, best, len(records), jumped, unconverged)


def _measure(robot: PlanarThreeR, space: SolutionSpace, k: int, res: DeformResult):
    tt = np.linspace(res.t[0], res.t[-1], 20 * len(res.t))
    return classify(robot, space, k, tt, res.spline()(tt), node_tol=1e-5)


@dataclass
class _Polish:
    task: Task
    space: SolutionSpace
    items: list[tuple[PathRecord, DeformResult]]
    params: DeformParams


def _polish_batch(b: _Polish) -> list[DeformResult]:
    problems = [chained_problem([(res.t, res.q)], _branch_ends(b.space, rec), "free")
                for rec, res in b.items]
    return deform_many(b.task.robot, b.task.path, problems, b.params)
