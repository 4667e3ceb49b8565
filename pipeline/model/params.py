"""Per-stage parameters with documented defaults (the ``params:`` section of a task file).

Each stage has a frozen dataclass, the one source of truth for its parameters: the defaults,
the rules a value must satisfy (checked whenever an instance is built, so a task file, a
``dataclasses.replace`` made by a CLI option and a direct call are all validated alike), and
the meaning — the attribute docstrings, whose first paragraph is the README's parameter table
(:func:`markdown_table`; ``python -m benchmarks.params_table`` rewrites the README from it).
Unknown stages or keys are input errors, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import re
import textwrap
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from pipeline.model.errors import InputError
from pipeline.model.values import key_text, number_text, parse_number, shown

Rule = Callable[[Any], str | None]  # a value -> what is wrong with it (None: fine)


def _allows(text: str) -> Callable[[Rule], Rule]:
    """Attach the rule's range as the README and the error messages write it (``> 0``)."""
    def mark(rule: Rule) -> Rule:
        rule.allowed = text  # type: ignore[attr-defined]
        return rule
    return mark


@_allows("> 0")
def positive(v: Any) -> str | None:
    return None if v > 0 else "must be positive"


@_allows(">= 0")
def non_negative(v: Any) -> str | None:
    return None if v >= 0 else "must be zero or positive"


@functools.cache  # one rule per bound, so fields with the same bound share it
def at_least(n: float) -> Rule:
    @_allows(f">= {number_text(n)}")
    def rule(v: Any) -> str | None:
        return None if v >= n else f"must be at least {number_text(n)}"
    rule.floor = n  # type: ignore[attr-defined]
    return rule


@_allows("> 0 and < 1")
def fraction(v: Any) -> str | None:
    return None if 0 < v < 1 else "must lie strictly between 0 and 1"


def one_of(*choices: str) -> Rule:
    text = f"{', '.join(choices[:-1])} or {choices[-1]}"

    @_allows(text)
    def rule(v: Any) -> str | None:
        return None if v in choices else f"must be {text}"
    return rule


def param(default: Any, *rules: Rule, at_most: float | None = None) -> Any:
    """A parameter field: its default, the rules a value must satisfy and, for a number, the
    largest value allowed (every number has one: a size or a tolerance beyond any sensible
    value would only exhaust memory or time)."""
    return field(default=default, metadata={"rules": rules, "at_most": at_most})


def allowed(f: dataclasses.Field) -> str:
    """The values a parameter field allows, as the README and the error messages say it."""
    if type(f.default) is bool:
        return "true or false"
    rules = f.metadata.get("rules", ())
    if any(hasattr(rule, "floor") for rule in rules):  # "> 0 and >= 1e-4" says ">= 1e-4"
        rules = tuple(rule for rule in rules if rule is not positive)
    parts = [rule.allowed for rule in rules]  # type: ignore[attr-defined]
    if f.metadata.get("at_most") is not None:
        parts.append(f"<= {number_text(f.metadata['at_most'])}")
    if type(f.default) in (int, float):
        parts = parts or ["finite"]
    return " and ".join(parts) or "any"


def _typed(where: str, f: dataclasses.Field, value: Any) -> Any:
    """``value`` as the type of the field's default, or an InputError saying what is allowed.

    Numbers go through the one number parser, so ``1e-12`` (text to YAML) is a float; an
    int field takes whole numbers only (``1e9`` is 1000000000, ``10.5`` is refused); a float
    must be finite."""
    kind = type(f.default)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind in (int, float):
        try:
            number = parse_number(value)
        except ValueError:
            number = None
        if number is not None and not math.isfinite(number):
            raise InputError(where, f"must be finite ({allowed(f)}), got {shown(value)}")
        if kind is float:
            ok = number is not None
            value = number if ok else value
        else:
            ok = isinstance(value, int) and not isinstance(value, bool)
            if not ok and number is not None and number.is_integer():
                ok, value = True, int(number)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise InputError(where, f"must be {kind.__name__} ({allowed(f)}), got {shown(value)}")
    return value


@dataclass(frozen=True)
class StageParams:
    """Base of the per-stage parameter records: types and rules checked on construction."""

    STAGE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):
            where = f"params.{self.STAGE}.{f.name}"
            given = getattr(self, f.name)
            value = _typed(where, f, given)
            object.__setattr__(self, f.name, value)
            problems = [rule(value) for rule in f.metadata.get("rules", ())]
            top = f.metadata.get("at_most")
            if top is not None and value > top:
                problems.append(f"must be at most {number_text(top)}")
            problem = next((p for p in problems if p), None)
            if problem:
                shown_range = f" ({allowed(f)})" if type(f.default) in (int, float) else ""
                raise InputError(where, f"{problem}{shown_range}, got {shown(given)}")


@dataclass(frozen=True)
class RoadmapParams(StageParams):
    """Step 1: structure, self-motion paths and connection paths."""

    STAGE: ClassVar[str] = "roadmap"

    step: float = param(0.005, positive, at_least(1e-3), at_most=0.1)
    """Arc-length step Δψ_d of the self-motion tracer (eq. 7), W-norm."""
    newton_tol: float = param(1e-12, positive, at_least(1e-15), at_most=1e-6)
    """Task error of every traced sample after Newton–Raphson."""
    singular_step: float = param(2e-3, positive, at_least(1e-6), at_most=0.1)
    """First step off a singular configuration (along a feasible direction, Section 4.4)."""
    connection_samples: int = param(401, positive, at_most=100_000)
    """Samples over t of each connection path."""
    endpoint_tol: float = param(1e-9, positive, at_most=1e-3)
    """An endpoint this close to a coregular radius lies on it."""
    tangency_tol: float = param(1e-6, positive, at_most=1e-2)
    """A radius extremum this close to a coregular radius is a tangency (error)."""


@dataclass(frozen=True)
class PlanParams(StageParams):
    """Step 2: the bi-directional planner and the configuration roadmap."""

    STAGE: ClassVar[str] = "plan"

    samples_per_node: int = param(3, at_least(3), at_most=1000)
    """Configurations sampled along every bb-node self-motion (≥ 3)."""
    bound_margin: float = param(0.01, positive, at_most=0.4)
    """Fraction of a branch's length between its ends and the outer samples."""
    steps: int = param(200, positive, at_most=100_000)
    """RK4 steps per half of a direct bi-directional plan (×2 when the ends are far apart)."""
    meet_tol: float = param(1e-3, positive, at_most=1.0)
    """Largest raw meeting gap (W-norm); halves that cannot meet end O(1) apart.

    Met halves end O(h³) apart and are joined exactly."""
    velocity_tol: float = param(1e-3, positive, at_most=10.0)
    """Largest velocity mismatch at the meeting point, relative to the speed."""
    singular_threshold: float = param(1e-5, positive, at_most=0.1)
    """σ_min(J W^-1/2) below which a path is reported singular."""
    guides: int = param(12, positive, at_most=1000)
    """Guide times per C sub-task for steering paths into a class.

    Section 5.3's intermediate points, made systematic."""
    guide_steps: int = param(50, positive, at_most=10_000)
    """RK4 steps per half of a piece between guides (up to ×8 for long pieces)."""
    guide_step: float = param(0.02, positive, at_least(1e-4), at_most=1.0)
    """Arc-length step of the self-motion loops traced at guide times."""
    batch: int = param(96, positive, at_most=100_000)
    """Attempts planned together (one executor work item)."""
    task_tol: float = param(1e-9, positive, at_least(1e-14), at_most=1e-3)
    """Task error allowed anywhere along a path; samples are added where needed.

    Measured on the path's Hermite interpolant."""


@dataclass(frozen=True)
class DeformSettings(StageParams):
    """The settings of one deformation a task file may set (``params.deform``).

    Shared by the stage's record (:class:`DeformStageParams`) and the algorithm's
    (:class:`pipeline.deform.spline.DeformParams`, which adds internal settings), so each default
    is written once."""

    STAGE: ClassVar[str] = "deform"

    span: float = param(2.0, positive, at_most=100.0)
    """Largest excursion of a node along its self-motion per round (W-norm)."""
    trace_step: float = param(0.04, positive, at_least(1e-4), at_most=1.0)
    """Arc-length step of the node self-motions."""
    task_tol: float = param(1e-9, positive, at_least(1e-16), at_most=1e-2)
    """Eq. (14) tolerance ∫ ‖x − f(q)‖² dt; nodes are added until it holds."""
    point_tol: float = param(5e-7, positive, at_least(1e-12), at_most=1e-2)
    """Largest ‖x − f(q)‖ allowed anywhere on the eq. (14) mesh; nodes are added until it holds.

    Eq. (14) is an integral: alone it lets a short stretch of a path stray by ~1e-6 between
    two nodes."""
    mesh_factor: int = param(20, at_least(20), at_most=1000)
    """Eq. (14) mesh density relative to the nodes (≥ 20)."""
    max_rounds: int = param(30, positive, at_most=1000)
    """Rebuilds (a node at its bound) plus refinements (eq. 14 exceeded) per deformation."""
    gtol: float = param(1e-9, positive, at_least(1e-15), at_most=1e-2)
    """Projected-gradient tolerance of the NLP solver."""
    solver: str = param("newton", one_of("newton", "lbfgsb"))
    """`newton` (projected Newton, exact Hessian) or `lbfgsb` (scipy)."""
    branch_margin: float = param(1e-3, positive, at_most=0.25)
    """Closest approach to a bifurcation point (fraction of the branch)."""
    cost_tol: float = param(1e-6, non_negative, at_most=1.0)
    """Each distinct optimum is refined on graded nodes, then re-optimised with them doubled:
    its cost must move less than this (relative; 0: no such check).

    The graded refinement halves the intervals where an a-posteriori estimate says the cost
    is not resolved; the doubling check shows the result is insensitive to the
    discretisation."""


@dataclass(frozen=True)
class DeformStageParams(DeformSettings):
    """Step 3: path deformation on self-motion parameters (Section 6)."""

    nodes_per_unit_time: float = param(60.0, positive, at_most=10_000.0)
    """Initial node density of eq. (12)."""
    min_nodes: int = param(12, positive, at_most=10_000)
    """Fewest nodes of a segment."""
    max_node_step: float = param(0.2, positive, at_most=10.0)
    """Largest W-arc length of the initial path between initial nodes."""
    same_cost: float = param(1e-6, positive, at_most=1.0)
    """Two optima of a class are one when their costs agree this well (relative) …"""
    same_path: float = param(1e-3, positive, at_most=10.0)
    """… and their joint paths stay this close (rad, max over the sub-task)."""
    batch: int = param(64, positive, at_most=100_000)
    """Deformations per vectorised batch (one executor work item)."""


@dataclass(frozen=True)
class RefineParams(StageParams):
    """Step 4: joining the segments of every other sub-task into complete paths."""

    STAGE: ClassVar[str] = "refine"

    parity: str = param("auto", one_of("auto", "even", "odd"))
    """Which sub-tasks keep their segments: `even`, `odd`, or `auto` (fewer joins)."""
    direct: bool = True
    """Also try the paper's direct plan between two segments besides the guided ones.

    Whichever is cheaper is kept."""
    velocity_tol: float = param(0.1, positive, at_most=100.0)
    """Velocity gap at a joint (relative) above which it is reported.

    Segments whose free end presses on a bifurcation point's margin are not exactly
    transversal, so their end velocity differs from the planner's q̇_N = 0."""


@dataclass(frozen=True)
class OptimizeParams(StageParams):
    """Step 5: bounds, ordered search and complete-path deformation."""

    STAGE: ClassVar[str] = "optimize"

    batch: int = param(16, positive, at_most=10_000)
    """Largest search round (rounds grow 1, 2, 4, … up to this); UB is updated between
    rounds.

    Fixed (not tied to the number of workers) so results never depend on them."""
    item_size: int = param(4, positive, at_most=10_000)
    """Deformations per executor work item."""
    block_levels: int = param(3, non_negative, at_most=16)
    """Block bounds over 2, 4, 8 sub-tasks (up to 2^levels; 0: the paper's sub-task bounds
    only).

    Each block is computed only where it can still matter.  A level whose block graph would
    list more than 200,000 classes of one block is not built (16 sub-tasks at 24 crossings:
    10⁹ classes, more than 20 GB)."""
    block_starts: int = param(2, positive, at_most=100)
    """Initial paths per block class, the bound being the least optimum found (1: one
    start); further starts only where the first start's optimum raised the bound and may
    thereby have pruned a route within UB.

    The refined network's first, then chains of Step 3's other optima or other neighbour
    classes (``optimize.block_alternatives``)."""
    ranking: int = param(20, positive, at_most=10_000)
    """Complete optima listed."""
    polish: int = param(3, positive, at_most=1000)
    """The best this-many optima are re-deformed with doubled nodes.

    The search uses the undoubled optimum, whose cost is already a valid upper bound: it is
    a real path."""
    count_limit: int = param(2_000_000, positive, at_most=100_000_000)
    """Most classes enumerated when counting promising ones."""
    nodes_per_unit_time: float = param(60.0, positive, at_most=10_000.0)
    """Eq. (12) node density of complete and block paths."""
    min_nodes: int = param(8, positive, at_most=10_000)
    """Fewest nodes per sub-task of complete and block paths."""
    max_node_step: float = param(0.2, positive, at_most=10.0)
    """Largest W-arc length between two initial nodes of complete and block paths."""
    samples: int = param(2001, positive, at_most=1_000_000)
    """Dense samples of the best path in `optimal.h5`."""
    seed_steps: int = param(4, non_negative, at_most=1000)
    """Grid-DP time steps per sub-task (at least 26 in all) for a second first upper bound:
    the DP's path, deformed (0: none, the paper's first upper bound only).

    Any real path's cost bounds the optimum from above, so a cheaper one prunes more block
    and complete classes and never one that could be cheaper; the promising count keeps the
    paper's first upper bound."""
    seed_phi: int = param(360, at_least(8), at_most=100_000)
    """φ3 samples per elbow branch of that grid DP."""


@dataclass(frozen=True)
class CertifyParams(StageParams):
    """``bb certify``: the certified lower bound (cells × time grid dynamic programming)."""

    STAGE: ClassVar[str] = "certify"

    gap: float = param(0.005, fraction)
    """Stop once (best − bound)/best is at most this (`--gap`)."""
    cell_budget: int = param(1_000_000, positive, at_most=10**12)
    """Cells summed over all levels (`--cell-budget`): no level after the first starts whose
    cells are predicted (`growth` × the last level's) to take the sum beyond it; one budget
    for the whole of `bb certify`, repair rounds included.

    Counted, not timed: the certificate stops at the same level on any machine under any
    load, so its verdict does not depend on how busy the machine was."""
    time_budget_s: float = param(600.0, positive, at_most=1e9)
    """A wall-clock safety net (`--time-budget`): no level starts that is predicted to end
    later; one budget for the whole of `bb certify`, repair rounds included.

    A certificate stopped by it (stop reason `time_budget`) may differ on a busier machine;
    `cell_budget` and `max_levels` are the limits that do not.  Not part of the cache key: a
    certificate made under another budget is reused (`--force` makes a new one)."""
    max_levels: int = param(14, positive, at_most=40)
    """Refinement levels at most (`--max-levels`; a given number of levels gives the same
    result on any machine, a time budget may not)."""
    repair_rounds: int = param(4, non_negative, at_most=100)
    """While the gap is above `gap`: deform the certificate's cheapest cell path and certify
    again if it found a cheaper path, at most this many times (0: never)."""
    stall_gap: float = param(0.02, positive, at_most=1.0)
    """With repair rounds left, a certificate stops early ("stalled") when its gap is above
    this and its last space level closed less than `stall_gain` of the gap: repair comes
    first.

    The bound is then converging below the best cost, so a cheaper path is likely."""
    stall_gain: float = param(0.25, positive, at_most=1.0)
    """See `stall_gap`."""
    steps: int = param(32, positive, at_most=100_000)
    """Time steps of the first level (uniform in t)."""
    max_steps: int = param(4096, positive, at_most=1_000_000)
    """Most time steps; beyond, only cells are refined."""
    width: float = param(0.2, positive, at_most=6.3)
    """Widest first-level cell in its parameter [rad]."""
    eps_initial: float = param(2e-3, positive, at_most=1.0)
    """Capsule thickness ε (W-norm) of first-level cells; /4 per space level, /2 per time
    level."""
    s_box: float = param(0.05, positive, at_most=1.0)
    """Where μ(x) < s_box (the task point near a coregular value) the cover adds boxes
    |sin q2|, |sin q3| ≤ s_box around the singular configurations.

    Instead of parametrising ever closer to the folds."""
    time_factor: float = param(2.0, positive, at_most=1000.0)
    """Refine the time grid once the gap is below this many times the best path's chord
    deficit on it; split cells otherwise (but see `space_gain`)."""
    space_gain: float = param(0.25, positive, at_most=1.0)
    """A space level that closes less than this share of the gap has stalled: the next
    level bisects the intervals where the cheapest cell path cuts across between grid
    times, and repeats while that closes this share.  Without a best path: keep splitting
    while a level closes this much of the gap."""
    growth: float = param(2.5, positive, at_most=1000.0)
    """Predicted cost of the next level relative to the last, for the budget."""
    groups: int = param(16, positive, at_most=10_000)
    """Periodic boundary: start-cell groups per level, one dynamic program each.

    More groups: a tighter bound for proportionally more time."""


STAGE_PARAMS: dict[str, type[StageParams]] = {
    "roadmap": RoadmapParams, "plan": PlanParams, "deform": DeformStageParams,
    "refine": RefineParams, "optimize": OptimizeParams, "certify": CertifyParams}


@dataclass(frozen=True)
class TaskParams:
    """Every stage's parameters of a task (``task.params.deform.task_tol``)."""

    roadmap: RoadmapParams = field(default_factory=RoadmapParams)
    plan: PlanParams = field(default_factory=PlanParams)
    deform: DeformStageParams = field(default_factory=DeformStageParams)
    refine: RefineParams = field(default_factory=RefineParams)
    optimize: OptimizeParams = field(default_factory=OptimizeParams)
    certify: CertifyParams = field(default_factory=CertifyParams)

    def of(self, stage: str) -> StageParams:
        """The parameters of ``stage`` (one of :data:`STAGE_PARAMS`)."""
        return getattr(self, stage)


def _coerce(stage: str, cls: type[StageParams], values: Any) -> StageParams:
    if values is None:
        return cls()
    if not isinstance(values, dict):
        raise InputError(f"params.{stage}", "must be a mapping of parameter names, got "
                         f"{shown(values)}")
    known = {f.name for f in fields(cls)}
    for key in values:
        if key not in known:
            raise InputError(f"params.{stage}.{key_text(key)}",
                             f"unknown parameter; known ones are: {', '.join(sorted(known))}")
    return cls(**values)


def parse_params(raw: Any) -> TaskParams:
    """Parse the ``params:`` mapping into one record per stage."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise InputError("params", f"must be a mapping of stage names, got {shown(raw)}")
    for stage in raw:
        if stage not in STAGE_PARAMS:
            raise InputError(
                f"params.{key_text(stage)}",
                f"unknown stage; known ones are: {', '.join(STAGE_PARAMS)}"
            )
    return TaskParams(**{stage: _coerce(stage, cls, raw.get(stage))
                         for stage, cls in STAGE_PARAMS.items()})


def params_dict(p: Any) -> dict[str, Any]:
    """A stage's parameters as a plain dict (for hashing and for the artifact)."""
    return dataclasses.asdict(p)


# -- documentation ---------------------------------------------------------------------------


def attribute_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass and its bases (field name -> docstring)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for node, nxt in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def _default_text(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f"`{v}`"
    return re.sub(r"e([+-])0+(?=\d)", r"e\1", repr(v)).replace("e+", "e")  # 1e-09 -> 1e-9


def _allowed_text(f: dataclasses.Field) -> str:
    """:func:`allowed` for the table: ``> 0, ≤ 0.1`` (the choices of a string are in its
    meaning)."""
    if type(f.default) is str:
        return "see meaning"
    return allowed(f).replace(" and ", ", ").replace(">=", "≥").replace("<=", "≤")


def markdown_table(cls: type[StageParams]) -> str:
    """The README table of a stage's parameters: name, default, the values allowed, and the
    first paragraph of each attribute docstring (the rest is detail for the code's reader)."""
    docs = attribute_docs(cls)
    rows = ["| name | default | allowed | meaning |", "|---|---|---|---|"]
    for f in fields(cls):
        if f.name not in docs:
            raise ValueError(f"{cls.__name__}.{f.name} has no attribute docstring")
        meaning = " ".join(docs[f.name].split("\n\n")[0].split()).replace("|", r"\|")
        rows.append(f"| `{f.name}` | {_default_text(f.default)} | {_allowed_text(f)} "
                    f"| {meaning} |")
    return "\n".join(rows)
