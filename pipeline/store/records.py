"""The stored layout of every stage's artifact, as typed records for :mod:`pipeline.store.codec`.

One record class per file (``RoadmapFile`` is ``roadmap.h5``, …) made of tables (one row per
item, variable-length paths as :class:`~pipeline.store.codec.Ragged` columns) and small records.
Units and meanings are in the ``units`` attributes the codec writes.  The conversions from and
to the algorithm's own objects are in :mod:`pipeline.store.stages` and
:mod:`pipeline.store.analysis`;
this module only says what is stored.  Changing a layout means bumping
``artifacts.SCHEMA_VERSIONS``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.search.optimize import Deformed
from pipeline.store import artifacts, codec
from pipeline.store.codec import Ragged, Table, col

Q = "joint angles [rad], covering space"


class Boundary(enum.Enum):
    """A path's boundary condition."""

    FREE = "free"
    FIXED = "fixed"
    PERIODIC = "periodic"


class JoinStatus(enum.Enum):
    OK = "ok"
    NO_PATH = "no-path"


# -- roadmap.h5 --------------------------------------------------------------------------------


@dataclass
class Structure:
    UNITS = "coregular radii [m]; crossings of the task path with them; W-sheets"
    coregular_radii: np.ndarray = col()
    crossing_t: np.ndarray = col()
    crossing_radius: np.ndarray = col()
    crossing_direction: np.ndarray = col("i")
    sheet_r_lo: np.ndarray = col()
    sheet_r_hi: np.ndarray = col()
    sheet_manifolds: np.ndarray = col("i")


@dataclass
class SubtaskTable(Table):
    UNITS = ("one row per sub-task; a_solution, end_perm: the measured A/B naming and ends; "
             "start_lobes, end_lobes: each edge's lobe at a double crossing end (−1: single)")
    t0: np.ndarray = col()
    t1: np.ndarray = col()
    type: list[str] = col()
    sheet: np.ndarray = col("i")
    constraint: list[str] = col()
    a_solution: np.ndarray = col("i")
    end_perm: np.ndarray = col("i", 2)
    start_lobes: np.ndarray = col("i", 2)
    end_lobes: np.ndarray = col("i", 2)


@dataclass
class NodeTable(Table):
    UNITS = "one row per bb-node self-motion: psi W-norm arc length, q " + Q
    layer: np.ndarray = col("i")
    index: np.ndarray = col("i")
    kind: list[str] = col()
    t: np.ndarray = col()
    x: np.ndarray = col("f", 2, "[m]")
    shift: np.ndarray = col("f", 2, "[rad]")
    max_error: np.ndarray = col()
    psi: Ragged = col()
    q: Ragged = col("f", 2, Q)
    tangent: Ragged = col("f", 2)


@dataclass
class ConnectionTable(Table):
    UNITS = "singularity connection paths: sub-task, solution (0/1), t, q [rad]"
    subtask: np.ndarray = col("i")
    solution: np.ndarray = col("i")
    t: Ragged = col()
    q: Ragged = col("f", 2, Q)


@dataclass
class EdgeTable(Table):
    UNITS = "bb-roadmap edges: u, v = (layer, node index); h_A, h_B signed crossing numbers"
    subtask: np.ndarray = col("i")
    number: np.ndarray = col("i")
    u: np.ndarray = col("i", 2)
    v: np.ndarray = col("i", 2)
    label: list[str] = col()
    h_A: np.ndarray = col("i")
    h_B: np.ndarray = col("i")
    homotopy_classes: str = ""  # decimal: may exceed 64 bits


@dataclass
class RoadmapFile:
    structure: Structure
    subtasks: SubtaskTable
    nodes: NodeTable
    connections: ConnectionTable
    bb_roadmap: EdgeTable


# -- network.h5 --------------------------------------------------------------------------------


@dataclass
class SampleTable(Table):
    UNITS = "configurations sampled on each bb-node (layer, index): psi, q [rad]"
    layer: np.ndarray = col("i")
    index: np.ndarray = col("i")
    psi: Ragged = col()
    q: Ragged = col("f", 2, Q)


@dataclass
class PathTable(Table):
    UNITS = ("every planned path; planned_edge, edge -1: none (label empty); t normalised, "
             "q [rad], qdot [rad per unit t] (empty rows: no path); cost G")
    subtask: np.ndarray = col("i")
    start_node: np.ndarray = col("i")
    start_sample: np.ndarray = col("i")
    end_node: np.ndarray = col("i")
    end_sample: np.ndarray = col("i")
    kind: list[str] = col()
    planned_edge: np.ndarray = col("i")
    edge: np.ndarray = col("i")
    label: list[str] = col()
    h_A: np.ndarray = col("i")
    h_B: np.ndarray = col("i")
    status: list[str] = col()
    reason: list[str] = col()
    cost: np.ndarray = col()
    task_error: np.ndarray = col()
    gap_q: np.ndarray = col()
    gap_qdot: np.ndarray = col()
    t: Ragged = col()
    q: Ragged = col("f", 2, Q)
    qdot: Ragged = col("f", 2)


@dataclass
class NetworkFile:
    samples: SampleTable
    paths: PathTable


# -- segments.h5 -------------------------------------------------------------------------------


@dataclass
class SegmentTable(Table):
    UNITS = ("distinct locally optimal segments: t node times, q node configurations [rad] "
             "of the not-a-knot cubic spline; cost G; sources: initial paths that ended here")
    subtask: np.ndarray = col("i")
    edge: np.ndarray = col("i")
    label: list[str] = col()
    start_node: np.ndarray = col("i")
    end_node: np.ndarray = col("i")
    cost: np.ndarray = col()
    task_error: np.ndarray = col()
    residual: np.ndarray = col()
    transversality: np.ndarray = col()
    on_boundary: np.ndarray = col("b")
    converged: np.ndarray = col("b")
    sources: np.ndarray = col("i")
    t: Ragged = col()
    q: Ragged = col("f", 2, Q)


@dataclass
class ClassTable(Table):
    UNITS = "best_cost: sub-task homotopy optimal cost (inf: no segment)"
    subtask: np.ndarray = col("i")
    edge: np.ndarray = col("i")
    best_cost: np.ndarray = col()


@dataclass
class SegmentsFile:
    segments: SegmentTable
    classes: ClassTable


# -- refined.h5 --------------------------------------------------------------------------------


@dataclass
class KeptTable(Table):
    UNITS = "the best segment of each kept class (its nodes are in segments.h5)"
    subtask: np.ndarray = col("i")
    edge: np.ndarray = col("i")
    cost: np.ndarray = col()


@dataclass
class JoinTable(Table):
    UNITS = ("a join of sub-task j runs from the end of the best segment of class prev_edge "
             "(sub-task j-1) to the start of the best segment of next_edge (sub-task j+1); "
             "-1: a free task endpoint; t, q [rad], qdot (empty rows: no path)")
    subtask: np.ndarray = col("i")
    prev_edge: np.ndarray = col("i")
    edge: np.ndarray = col("i")
    next_edge: np.ndarray = col("i")
    status: list[JoinStatus] = col()
    reason: list[str] = col()
    kind: list[str] = col()
    cost: np.ndarray = col()
    task_error: np.ndarray = col()
    gap_q: np.ndarray = col()
    gap_qdot: np.ndarray = col()
    t: Ragged = col()
    q: Ragged = col("f", 2, Q)
    qdot: Ragged = col("f", 2)


@dataclass
class Mapping:
    UNITS = ("complete class (e_0..e_K-1) -> refined route: kept k (k % 2 == parity): best "
             "segment of (k, e_k); joined j: the join (j, e_j-1, e_j, e_j+1); joins each "
             "parity needs, paths planned, the velocity gap reported above velocity_tol")
    parity: int
    joins_needed_even: int
    joins_needed_odd: int
    planned_paths: int
    velocity_tol: float


@dataclass
class RefinedFile:
    kept: KeptTable
    joins: JoinTable
    mapping: Mapping


# -- optimal.h5, its checkpoint, and the paths of multistart and certify -------------------


@dataclass
class DeformedTable(Table):
    UNITS = ("deformed paths; key = (kind, numbers…): class (e_0..), block (start, k, e_k..), "
             "polish (e_0..), start (i), repair (n); measured: edge per sub-task (-1: none); "
             "t, q: spline nodes [rad]")
    kind: list[str] = col()
    numbers: Ragged = col("i")
    cost: np.ndarray = col()
    initial_cost: np.ndarray = col()
    task_error: np.ndarray = col()
    residual: np.ndarray = col()
    converged: np.ndarray = col("b")
    measured: Ragged = col("i")
    bc: list[Boundary] = col()
    t: Ragged = col()
    q: Ragged = col("f", 2, Q)

    @classmethod
    def of_deformed(cls, items: list[Deformed]) -> DeformedTable:
        return cls.of([{"kind": d.key[0], "numbers": np.array(d.key[1:], dtype=np.int64),
                        "cost": d.cost, "initial_cost": d.initial_cost,
                        "task_error": d.task_error, "residual": d.residual,
                        "converged": d.converged,
                        "measured": np.array(d.measured, dtype=np.int64),
                        "bc": Boundary(d.bc), "t": d.t, "q": d.q} for d in items])

    def key(self, i: int) -> tuple:
        return (self.kind[i], *(int(e) for e in self.numbers[i]))

    def deformed(self) -> dict[tuple, Deformed]:
        """The paths by key, as Step 5 made them."""
        out = {}
        for i, r in enumerate(self.rows()):
            key = self.key(i)
            out[key] = Deformed(key, r["t"], r["q"], float(r["cost"]),
                                float(r["initial_cost"]), float(r["task_error"]),
                                float(r["residual"]), bool(r["converged"]),
                                tuple(int(e) for e in r["measured"]), r["bc"].value)
        return out


@dataclass
class BestPath:
    UNITS = ("t normalised; q [rad] (covering space); qdot [rad per unit t]; x [m]; "
             "cost_rate = ½ q̇ᵀ W q̇; spline_c: scipy PPoly coefficients (4, k-1, n) on "
             "breakpoints spline_x; class -1: a piece in no class of the roadmap (labels "
             "empty then)")
    cost: float
    task_error: float
    labels: list[str] = col()
    class_: np.ndarray = col("i")
    nodes_t: np.ndarray = col()
    nodes_q: np.ndarray = col("f", 2)
    spline_x: np.ndarray = col()
    spline_c: np.ndarray = col("f", 3)
    t: np.ndarray = col()
    q: np.ndarray = col("f", 2)
    qdot: np.ndarray = col("f", 2)
    x: np.ndarray = col("f", 2)
    cost_rate: np.ndarray = col()


@dataclass
class RankingTable(Table):
    UNITS = ("heuristic_exact: no undeformed class has a heuristic bound (a local optimum "
             "used as a lower bound) below this cost; a proof needs bb certify")
    cost: np.ndarray = col()
    class_: np.ndarray = col("i", 2)
    labels: list[str] = col()
    initial_cost: np.ndarray = col()
    heuristic_exact: np.ndarray = col("b")


@dataclass
class Search:
    UNITS = ("classes in the order the search took them (bound of the search, sub-task "
             "bound); upper_bounds after each round")
    stop_bound: float
    first_upper_bound: float
    lower_bound: np.ndarray = col()
    subtask_lower_bound: np.ndarray = col()
    class_: np.ndarray = col("i", 2)
    upper_bounds: np.ndarray = col()


@dataclass
class BlockBoundTable(Table):
    UNITS = ("block class (first sub-task, edge numbers…); cost: least free-boundary block "
             "optimum found (over the block class's starts)")
    block: Ragged = col("i")
    cost: np.ndarray = col()


@dataclass
class OptimalFile:
    ranking: RankingTable
    search: Search
    block_bounds: BlockBoundTable
    deformed: DeformedTable
    polished: DeformedTable
    best: BestPath | None = None


@dataclass
class CheckpointFile:
    deformed: DeformedTable


# -- multistart-N.h5, dp-TxN.h5 ----------------------------------------------------------------


@dataclass
class StartTable(Table):
    UNITS = "q0: start configurations [rad]; costs: G before / after deformation (nan: none)"
    q0: np.ndarray = col("f", 2)
    initial_cost: np.ndarray = col()
    initial_class: np.ndarray = col("i", 2)
    status: list[str] = col()
    cost: np.ndarray = col()


@dataclass
class OptimumTable(Table):
    UNITS = "distinct optima, cheapest first: starts that reached each; paths: the optima"
    starts: np.ndarray = col("i")
    labels: list[str] = col()
    paths: DeformedTable | None = None


@dataclass
class MultistartFile:
    starts: StartTable
    optima: OptimumTable


@dataclass
class GridPath:
    UNITS = "the best grid path; q [rad]"
    t: np.ndarray = col()
    q: np.ndarray = col("f", 2)


@dataclass
class DPFile:
    path: GridPath


# -- certificate.h5 ----------------------------------------------------------------------------


@dataclass
class LevelTable(Table):
    UNITS = ("per refinement level; certified = max of lower_bound so far; survivors = cells "
             "a path cheaper than the best may pass")
    level: np.ndarray = col("i")
    kind: list[str] = col()
    steps: np.ndarray = col("i")
    cells: np.ndarray = col("i")
    eps_target: np.ndarray = col()
    raw_bound: np.ndarray = col()
    lower_bound: np.ndarray = col()
    certified: np.ndarray = col()
    elapsed_s: np.ndarray = col()
    survivors: np.ndarray = col("i")


@dataclass
class Grid:
    UNITS = ("final time grid; per time: tube cells, connected pieces, whether the best path "
             "lies in the tube, farthest tube point from it (W-norm)")
    t: np.ndarray = col()
    cells: np.ndarray = col("i")
    components: np.ndarray | None = col("i")
    best_inside: np.ndarray | None = col("b")
    radius: np.ndarray | None = col()


@dataclass
class TubeTable(Table):
    UNITS = ("cells at grid time time_index: j 0-2 = parameter cell (absolute angle of link j "
             "in [a, b], branch sigma), j 3 = box q2 in [a, b], q3 in [a2, b2]; enclosure = "
             "segment start-end (absolute link angles, rad) thickened by eps (W-norm); cost "
             "to come/go >= m + g*lambda along the segment (lambda in [-1, 1])")
    time_index: np.ndarray = col("i")
    j: np.ndarray = col("i")
    sigma: np.ndarray = col("i")
    a: np.ndarray = col()
    b: np.ndarray = col()
    a2: np.ndarray = col()
    b2: np.ndarray = col()
    start: np.ndarray = col("f", 2)
    end: np.ndarray = col("f", 2)
    eps: np.ndarray = col()
    come_m: np.ndarray = col()
    come_g: np.ndarray = col()
    go_m: np.ndarray = col()
    go_g: np.ndarray = col()


@dataclass
class Cheapest:
    UNITS = ("the cheapest cell path (a seed for deformations, not a bound): final grid times "
             "t, joint angles q [rad] on the task, unwrapped; cost = sum of 1/2 dq^T W dq / dt")
    cost: float
    boundary: Boundary
    t: np.ndarray = col()
    q: np.ndarray = col("f", 2)


@dataclass
class RepairTable(Table):
    UNITS = ("one row per certificate: the best cost it pruned with (upper), its bound, gap, "
             "time; the cheapest cell path's discrete cost, its deformed cost and task error, "
             "whether it became the best path, why the loop stopped there (empty: it went on)")
    upper: np.ndarray = col()
    lower: np.ndarray = col()
    gap: np.ndarray = col()
    certify_s: np.ndarray = col()
    seed_cost: np.ndarray = col()
    deformed_cost: np.ndarray = col()
    task_error: np.ndarray = col()
    improved: np.ndarray = col("b")
    reason: list[str] = col()


@dataclass
class CertificateFile:
    levels: LevelTable
    grid: Grid
    tube: TubeTable
    cheapest: Cheapest
    repair: RepairTable
    best: BestPath | None = None


FILES: dict[str, type] = {"roadmap": RoadmapFile, "plan": NetworkFile, "deform": SegmentsFile,
                          "refine": RefinedFile, "optimize": OptimalFile,
                          "multistart": MultistartFile, "dp": DPFile,
                          "certify": CertificateFile, "quick": CertificateFile}


def load(run_dir: Path, stage: str, **name: Any) -> tuple[artifacts.ArtifactInfo, Any]:
    """A stage's artifact in a run directory: its metadata and its record, validated."""
    return artifacts.read_artifact(artifacts.stage_path(run_dir, stage, **name), FILES[stage],
                                   stage)


def load_file(path: Path, stage: str) -> tuple[artifacts.ArtifactInfo, Any]:
    """An artifact at a path (e.g. one of several multistart-N.h5) and its record."""
    return artifacts.read_artifact(path, FILES[stage], stage)


__all__ = ["FILES", "Boundary", "JoinStatus", "Ragged", "codec", "load", "load_file"]
