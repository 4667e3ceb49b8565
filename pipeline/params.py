"""Per-stage parameters with documented defaults (the ``params:`` section of a task file).

Each stage has a frozen dataclass; a task file may override any field.  Unknown stages or
keys are input errors, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

from .errors import InputError


@dataclass(frozen=True)
class RoadmapParams:
    """Step 1: structure, self-motion paths and connection paths."""

    step: float = 0.005
    """Arc-length step Δψ_d of the self-motion tracer (eq. 7), in W-norm radians."""
    newton_tol: float = 1e-12
    """Task error the Newton–Raphson correction drives each traced sample below."""
    singular_step: float = 2e-3
    """First step off a singular configuration along a feasible direction (Section 4.4)."""
    connection_samples: int = 401
    """Samples over t of each singularity connection path."""
    endpoint_tol: float = 1e-9
    """A task endpoint closer than this (radius) to a coregular circle lies on it."""
    tangency_tol: float = 1e-6
    """A local extremum of |x(t)| closer than this to a coregular radius is a tangency."""


@dataclass(frozen=True)
class PlanParams:
    """Step 2: the bi-directional planner and the configuration roadmap."""

    samples_per_node: int = 3
    """Configurations sampled along every bb-node self-motion (at least 3)."""
    bound_margin: float = 0.01
    """Fraction of a bifurcation branch's length between its ends and the outer samples."""
    steps: int = 200
    """RK4 steps of each half of a bi-directional plan."""
    meet_tol: float = 1e-3
    """Largest raw meeting gap (W-norm) of the two halves; above it the plan fails (halves
    that cannot meet end O(1) apart; met halves end O(h³) apart and are joined exactly)."""
    velocity_tol: float = 1e-3
    """Largest velocity mismatch of the halves at the meeting point, relative to the speed."""
    singular_threshold: float = 1e-5
    """σ_min(J W^{-1/2}) below which a planned path is reported singular."""
    guides: int = 12
    """Guide times per C sub-task for steering paths into a class (Section 5.3, systematic)."""
    guide_steps: int = 50
    """RK4 steps of each half of a bi-directional piece between two guide configurations."""
    guide_step: float = 0.02
    """Arc-length step of the self-motion loops traced at the guide times."""
    batch: int = 96
    """Attempts planned together in one vectorised batch (one work item for the executor)."""
    task_tol: float = 1e-9
    """Task error allowed anywhere along a path (its Hermite interpolant); samples are added
    where it would be exceeded."""


@dataclass(frozen=True)
class DeformStageParams:
    """Step 3: path deformation on self-motion parameters (Section 6)."""

    nodes_per_unit_time: float = 60.0
    """Initial node density of eq. (12); nodes are added where eq. (14) needs them."""
    min_nodes: int = 12
    """Fewest nodes of a sub-task segment."""
    max_node_step: float = 0.2
    """Largest W-arc length of the initial path between two initial nodes."""
    span: float = 2.0
    """Largest arc-length excursion of a node per round, each way (W-norm)."""
    trace_step: float = 0.04
    """Arc-length step of the self-motions traced through the nodes."""
    task_tol: float = 1e-9
    """Eq. (14): ∫ |x − f(q)|² dt allowed for a deformed path."""
    mesh_factor: int = 20
    """Density of the eq. (14) mesh relative to the nodes (at least 20)."""
    max_rounds: int = 30
    """Rebuilds (a node at its bound) plus refinements (eq. 14 exceeded) per deformation."""
    gtol: float = 1e-9
    """Projected-gradient tolerance of the NLP solver."""
    branch_margin: float = 1e-3
    """Closest approach of a node to a bifurcation point, as a fraction of its branch."""
    cost_tol: float = 1e-6
    """Each distinct optimum is refined where an a-posteriori estimate says its cost is not
    resolved (graded nodes), then re-optimised with its nodes doubled: the cost must change
    by less than this (relative), the result is insensitive to the discretisation."""
    solver: str = "newton"
    """NLP solver: newton (projected Newton with the exact Hessian) or lbfgsb (scipy)."""
    same_cost: float = 1e-6
    """Two optima of one class are one when their costs agree to this (relative) ..."""
    same_path: float = 1e-3
    """... and their joint paths stay this close (rad, max over the sub-task)."""
    batch: int = 64
    """Deformations run together (self-motions traced in one batch; one executor item)."""


@dataclass(frozen=True)
class RefineParams:
    """Step 4: joining the segments of every other sub-task into complete paths."""

    parity: str = "auto"
    """Which sub-tasks keep their Step 3 segments: even, odd, or auto (the parity whose
    joins need fewer planned paths)."""
    direct: bool = True
    """Also try the paper's direct bi-directional plan between two segments (besides the
    class-guided plans), and keep whichever is cheaper."""
    velocity_tol: float = 0.1
    """Largest velocity gap at a joint, relative to the speed there, before it is reported
    (segments whose free end presses on a bifurcation point's margin are not exactly
    transversal, so their end velocity differs from the planner's q̇_N = 0)."""


@dataclass(frozen=True)
class OptimizeParams:
    """Step 5: bounds, ordered search and complete-path deformation."""

    batch: int = 16
    """Classes deformed per round of the ordered search; the upper bound is updated between
    rounds.  Fixed (not tied to the number of workers) so results never depend on them."""
    item_size: int = 4
    """Deformations per work item (traced together in one batch; one executor task)."""
    block_levels: int = 3
    """Tighter lower bounds: free-boundary optima of blocks of 2, 4, … (2^levels) consecutive
    sub-tasks, each block computed only where it can still matter; 0 = the paper's sub-task
    bounds alone."""
    block_starts: int = 2
    """Initial paths per block class (the bound is the least optimum found; 1 = one start):
    the refined network's first, then chains of Step 3's other optima or other neighbour
    classes (``optimize.block_alternatives``).  Further starts only for block classes whose
    first optimum raised their bound and may thereby have pruned a route within UB."""
    ranking: int = 20
    """Locally optimal complete paths listed in the ranking."""
    polish: int = 3
    """The best this-many complete optima are re-deformed with doubled nodes (the search uses
    the undoubled optimum, whose cost is already a valid upper bound: it is a real path)."""
    count_limit: int = 2_000_000
    """Enumerate at most this many classes when counting the promising ones."""
    nodes_per_unit_time: float = 60.0
    """Node density of a complete path's initial discretisation (eq. 12)."""
    min_nodes: int = 8
    """Fewest nodes per sub-task of a complete path."""
    max_node_step: float = 0.2
    """Largest W-arc length between two initial nodes of a complete path."""
    samples: int = 2001
    """Dense samples of the best path stored in optimal.h5 (t, q, q̇, x, cost rate)."""


@dataclass(frozen=True)
class CertifyParams:
    """``bb certify``: the certified lower bound (cells × time grid dynamic programming)."""

    gap: float = 0.005
    """Stop once (best − bound) / best is at most this."""
    time_budget_s: float = 60.0
    """Do not start a level that is predicted to end after this many seconds (one budget for
    the whole of ``bb certify``, repair rounds included)."""
    max_levels: int = 14
    """Refinement levels at most (the result for a given number of levels is deterministic)."""
    repair_rounds: int = 4
    """While the gap is above ``gap``: how many times at most the certificate's cheapest cell
    path is deformed, and the task certified again if that found a cheaper path (0: never)."""
    stall_gap: float = 0.02
    """With repair rounds left, a certificate stops early ("stalled") when its gap is above
    this and its last space level closed less than ``stall_gain`` of the gap: the bound is
    converging below the best cost, so a cheaper path is likely; repair comes first."""
    stall_gain: float = 0.25
    """See ``stall_gap``."""
    steps: int = 32
    """Time steps of the first level's grid (uniform in t)."""
    max_steps: int = 4096
    """Time steps at most; beyond, only cells are refined."""
    width: float = 0.2
    """Widest cell of the first level, in its self-motion parameter (rad)."""
    eps_initial: float = 2e-3
    """Capsule thickness ε (W-norm) of the first level's cells; each space level divides it
    by 4 (cells half as wide), each time level by 2."""
    s_box: float = 0.05
    """Where the task point is this close to a coregular value (coverage threshold μ below
    it), the cover adds boxes |sin q2|, |sin q3| ≤ s_box around the singular configurations
    instead of parametrising ever closer to the folds."""
    time_factor: float = 2.0
    """The time grid is refined once the gap is below this many times the best path's chord
    deficit on it (what the grid itself gives away); cells are split otherwise."""
    space_gain: float = 0.25
    """Without a best path: a space level is followed by another while it closed at least
    this fraction of the gap; otherwise the next level refines the time grid."""
    growth: float = 2.5
    """Predicted time of the next level relative to the last, for the time budget."""
    groups: int = 16
    """Periodic boundary: per level, a closed path's possible start cells are split into at
    most this many groups of neighbours, one dynamic program each (more groups: a tighter
    bound for proportionally more time)."""


STAGE_PARAMS: dict[str, type] = {"roadmap": RoadmapParams, "plan": PlanParams,
                                 "deform": DeformStageParams, "refine": RefineParams,
                                 "optimize": OptimizeParams, "certify": CertifyParams}


def _coerce(stage: str, cls: type, values: Any) -> Any:
    if values is None:
        return cls()
    if not isinstance(values, dict):
        raise InputError(f"params.{stage}", f"must be a mapping of parameter names, got {values!r}")
    known = {f.name: f for f in fields(cls)}
    out = {}
    for key, value in values.items():
        if key not in known:
            raise InputError(
                f"params.{stage}.{key}",
                f"unknown parameter; known ones are: {', '.join(sorted(known))}",
            )
        default = known[key].default
        kind = type(default)
        if kind is bool:
            ok = isinstance(value, bool)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind is float:
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            value = float(value) if ok else value
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise InputError(f"params.{stage}.{key}", f"must be {kind.__name__}, got {value!r}")
        if key == "solver" and value not in ("newton", "lbfgsb"):
            raise InputError(f"params.{stage}.{key}", f"must be newton or lbfgsb, got {value!r}")
        if key == "parity" and value not in ("auto", "even", "odd"):
            raise InputError(f"params.{stage}.{key}", f"must be auto, even or odd, got {value!r}")
        if key == "mesh_factor" and value < 20:
            raise InputError(f"params.{stage}.{key}", f"must be at least 20, got {value!r}")
        if key == "samples_per_node" and value < 3:
            raise InputError(f"params.{stage}.{key}", f"must be at least 3, got {value!r}")
        if isinstance(value, int | float) and not isinstance(value, bool) and value <= 0 and (
                key != "block_levels" or value < 0):
            raise InputError(f"params.{stage}.{key}", f"must be positive, got {value!r}")
        out[key] = value
    return cls(**out)


def parse_params(raw: Any) -> dict[str, Any]:
    """Parse the ``params:`` mapping into one dataclass instance per stage."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise InputError("params", f"must be a mapping of stage names, got {raw!r}")
    for stage in raw:
        if stage not in STAGE_PARAMS:
            raise InputError(
                f"params.{stage}", f"unknown stage; known ones are: {', '.join(STAGE_PARAMS)}"
            )
    return {stage: _coerce(stage, cls, raw.get(stage)) for stage, cls in STAGE_PARAMS.items()}


def params_dict(p: Any) -> dict[str, Any]:
    """A stage's parameters as a plain dict (for hashing and for the artifact)."""
    return dataclasses.asdict(p)
