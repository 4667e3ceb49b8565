"""Solution-space structure of a planar 3R arm on a task path (Sections 3.1, 4 and 7.1).

With its end effector held at distance r from the base, a planar 3R arm is a four-bar linkage
with sides (r, l1, l2, l3).  Everything structural follows from that:

* Singular configurations have all links collinear; off the workspace boundary they sit at the
  *coregular radii* |l1 ± l2 ± l3| (the paper arm: 1/5, 1/3, 7/15).
* Between consecutive coregular radii lies a W-sheet.  Grashof's rule gives its number of
  self-motion manifolds: two (the linkage's two circuits) when s + l < p + q for the shortest
  s, longest l and other two sides p, q; one otherwise.  Equality s + l = p + q is exactly a
  coregular radius, so the count alternates as the path crosses them.
* A sub-task between two coregular crossings needs a *singularity connection path*: merge two
  adjacent sides of the quadrilateral (base, joint 2, joint 3, end effector) into one straight
  side, so the linkage becomes a rigid triangle with two mirror solutions.  The rule that works
  for any link lengths: the two sides must have the same relative orientation (parallel or
  folded) in the singular configurations of every coregular circle bounding the W-sheet (so
  the path reaches the singularity at both ends of any sub-task in the sheet), and the triangle
  must be non-degenerate for every radius inside the sheet.  For the paper arm this reproduces the
  constraints of Section 7.2: q3 = π on (1/3, 7/15), q2 = π on (1/5, 1/3), and base, joint 2
  and end effector collinear outside 7/15 and inside 1/5.

Planar 3R only: the functions take the link lengths (l1, l2, l3) of a
:class:`~pipeline.model.robots.PlanarThreeR`, checked at Step 1's door
(:func:`~pipeline.model.robots.require_planar_3r`).  Pure functions of numbers and arrays; no I/O.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from pipeline.model.errors import InputError
from pipeline.model.task import TaskPath

# Quadrilateral vertices, in order: base (0), joint 2 (1), joint 3 (2), end effector (3).
# Side i runs from vertex i to vertex i+1 (side 3 closes back to the base):
#   side 0 = link 1, side 1 = link 2, side 2 = link 3, side 3 = −x (end effector to base).
VERTEX_NAMES = ("base", "joint 2", "joint 3", "end effector")
# Merging vertex v makes its incoming side (v − 1) and outgoing side (v) collinear.
VERTEX_SIDES = {0: (3, 0), 1: (0, 1), 2: (1, 2), 3: (2, 3)}
# Every reduced mechanism: the four vertex merges, then the two pairs of opposite sides held
# parallel (4: link 1 ∥ link 3, 5: link 2 ∥ the end effector–base line).  Either way the two
# sides add up to one side of length |L_a ± L_b| and the linkage is a rigid triangle.
CONSTRAINT_SIDES = {**VERTEX_SIDES, 4: (0, 2), 5: (1, 3)}


@dataclass(frozen=True)
class CoregularValue:
    """A coregular radius and the link directions (±1 along x̂) of its singular configuration."""

    radius: float
    signs: tuple[int, int, int]

    @property
    def side_signs(self) -> tuple[int, int, int, int]:
        """Directions of the four quadrilateral sides (links, then −x) along x̂."""
        return (*self.signs, -1)

    def describe(self) -> str:
        terms = "".join(("+" if s > 0 else "−") + f"l{i + 1}" for i, s in enumerate(self.signs))
        return f"|{terms.lstrip('+')}|"


@dataclass(frozen=True)
class Sheet:
    """A W-sheet: radii strictly between two critical or coregular radii."""

    index: int
    r_lo: float
    r_hi: float
    manifolds: int


@dataclass(frozen=True)
class Crossing:
    """Where the task path crosses (or starts/ends on) a coregular circle."""

    t: float
    coregular: int  # index into the coregular list
    radius: float
    direction: int  # +1 outwards, −1 inwards, 0 for an endpoint lying on the circle
    partner: int = -1  # a double crossing's second coincident value (−1: a single one)

    @property
    def double(self) -> bool:
        """Whether two coregular values coincide here (two singular configurations)."""
        return self.partner >= 0


@dataclass(frozen=True)
class ConnectionConstraint:
    """Reduced mechanism of a connection path: two sides of the quadrilateral kept parallel.

    ``vertex`` 0–3: the two sides around that vertex (collinear there); 4: link 1 and link 3;
    5: link 2 and the end effector–base line (:data:`CONSTRAINT_SIDES`).  ``orientation`` is +1
    when the two sides point the same way (e.g. q2 = 0) and −1 when opposite (q2 = π).
    """

    vertex: int
    orientation: int

    def describe(self) -> str:
        v = self.vertex
        if v == 4:
            return f"link 1 ∥ link 3 ({'same' if self.orientation > 0 else 'opposite'} direction)"
        if v == 5:
            where = "towards" if self.orientation > 0 else "away from"
            return f"link 2 ∥ the base–end-effector line (pointing {where} the base)"
        if v in (1, 2):
            return f"q{v + 1} = {'0' if self.orientation > 0 else 'π'}"
        other = "joint 2" if v == 0 else "joint 3"
        middle = "base" if v == 0 else "end effector"
        order = "between" if self.orientation > 0 else "beside"
        return f"{other}, base and end effector collinear ({middle} {order})"


@dataclass(frozen=True)
class Subtask:
    """A piece of the task between consecutive bb-node instants."""

    index: int
    t0: float
    t1: float
    kind: str  # 'S', 'C', 'T' or 'F'
    sheet: int
    w: int
    start: Crossing | None  # coregular crossing at t0 (None for a regular task start)
    end: Crossing | None
    constraint: ConnectionConstraint | None  # for kind 'C' only
    # at a double crossing end: the coregular value whose singular configuration the
    # connection paths end at on this sub-task's side (the anchor; −1 at a single end)
    start_anchor: int = -1
    end_anchor: int = -1

    @property
    def type_name(self) -> str:
        return f"{self.kind}{self.w}"


@dataclass(frozen=True)
class TaskStructure:
    """Step 1's geometric output: crossings, sheets and sub-tasks of one task path."""

    coregular: tuple[CoregularValue, ...]
    sheets: tuple[Sheet, ...]
    crossings: tuple[Crossing, ...]  # interior crossings plus endpoints on coregular circles
    subtasks: tuple[Subtask, ...]


# -- arm geometry ----------------------------------------------------------------------------


def coregular_values(links: np.ndarray, *, tol: float = 1e-9) -> tuple[CoregularValue, ...]:
    """Coregular radii |l1 ± l2 ± l3| strictly inside the workspace, sorted by radius: one value
    per singular configuration, so coinciding radii (l1 = l2 puts two at r = l3) appear twice.

    Such links are not refused here: a path that stays off a coinciding radius meets one
    bifurcation at a time, and :func:`analyse` refuses only a path that crosses or touches it
    (:func:`check_coincident`).  A coregular radius 0 (l1 = l2 + l3, …) is left out: the origin
    bounds the innermost sheet, and no path may pass through it anyway.
    """
    links = np.asarray(links, dtype=float)
    total = links.sum()
    inner = max(0.0, 2 * links.max() - total)
    found = []
    for s2 in (1, -1):
        for s3 in (1, -1):
            if s2 == 1 and s3 == 1:
                continue  # the fully stretched arm: outer boundary
            value = links[0] + s2 * links[1] + s3 * links[2]
            signs = np.sign(value) * np.array([1, s2, s3])
            r = abs(value)
            if r < tol:
                # l1 = l2 + l3 (or a permutation): the origin is reached only by a singular
                # configuration, like an inner boundary of radius 0; check_reachable keeps
                # every path off it, so it bounds the innermost sheet and is crossed by none
                continue
            if r <= inner + tol:
                continue  # inner workspace boundary: a critical value, not coregular
            found.append(CoregularValue(float(r), tuple(int(s) for s in signs)))
    found.sort(key=lambda c: c.radius)
    return tuple(found)


def coincident_radii(coregular: tuple[CoregularValue, ...], *, tol: float = 1e-9
                     ) -> tuple[float, ...]:
    """Radii shared by two or more coregular values (several bifurcations at one instant)."""
    r = [c.radius for c in coregular]
    return tuple(sorted({a for i, a in enumerate(r) for b in r[i + 1:] if abs(a - b) < tol}))


def coincident_groups(coregular: tuple[CoregularValue, ...], *, tol: float = 1e-9
                      ) -> list[tuple[int, ...]]:
    """Indices of the coregular values grouped by radius (sorted input): one group per
    distinct radius, two or three indices where values coincide."""
    groups: list[list[int]] = []
    for k, c in enumerate(coregular):
        if groups and abs(c.radius - coregular[groups[-1][0]].radius) < tol:
            groups[-1].append(k)
        else:
            groups.append([k])
    return [tuple(g) for g in groups]


def double_anchor(links: np.ndarray, coregular: tuple[CoregularValue, ...], k: int,
                  partner: int, *, outer: bool) -> int:
    """The anchor of a double crossing on one side: the coregular value (k or partner) whose
    singular configuration the connection paths of the sheet on that side end at.

    The convention (``docs/double-bifurcation-design.md`` §2) is the limit of a generic arm:
    lengthen the later of the two equal links by a little; the value whose radius then grows
    anchors the outer sheet, the other the inner one (for l1 = l2: |−l1+l2+l3| outside and
    l1−l2+l3 inside, the limit of [7, 7+ε, 4]).  It fixes which lifts count as classes, not
    how many, and the certificate does not depend on it.
    """
    lengths = np.asarray(links, dtype=float)
    equal = [(i, j) for i in range(3) for j in range(i + 1, 3)
             if abs(lengths[i] - lengths[j]) < 1e-9 * max(1.0, float(lengths.max()))]
    if len(equal) != 1:
        raise ValueError(f"a double crossing needs exactly one pair of equal links, "
                         f"got {lengths.tolist()}")
    grown = lengths.copy()
    grown[equal[0][1]] *= 1.0 + 1e-6
    radius = {i: abs(float(np.dot(coregular[i].signs, grown))) for i in (k, partner)}
    growing = max(radius, key=radius.__getitem__)
    other = partner if growing == k else k
    return growing if outer else other


def _generic_nearby(links: np.ndarray, tol: float, works: Callable[[np.ndarray], bool] | None = None
                    ) -> str:
    """A suggestion that works: the smallest change (0.5 % to 5 % of one link, then of two,
    the second by half as much)
    after which the coregular radii are distinct and every sheet has connection paths, and
    ``works(trial)`` holds (the caller's own check: its path planned by the trial arm)."""
    steps = [(i, sg) for i in range(3) for sg in (1.0, -1.0)]
    for changed in (1, 2):
        for rel in (0.005, 0.01, 0.02, 0.05):
            for combo in itertools.combinations(steps, changed):
                if len({i for i, _ in combo}) < changed:
                    continue
                trial = np.array(links, dtype=float)
                for n, (i, sg) in enumerate(combo):  # unequal changes: equal ones of equal
                    trial[i] *= 1.0 + sg * rel / (n + 1)  # links keep a radius where it was
                if not coincident_radii(coregular_values(trial, tol=tol), tol=tol) \
                        and _every_sheet_connects(trial) and (works is None or works(trial)):
                    shown = ", ".join(f"{v:.6g}" for v in trial)
                    return f"; a generic arm nearby works, e.g. links [{shown}]"
    return ""


def _every_sheet_connects(links: np.ndarray) -> bool:
    """Whether every W-sheet of the links has a reduced mechanism (a suggestion must run)."""
    found = coregular_values(links)
    for sheet in sheets(links):
        bounding = bounding_values(sheet, found)
        try:
            if bounding:
                connection_constraint(links, sheet, bounding)
        except InputError:
            return False
    return True


def grashof_manifolds(r: float, links: np.ndarray) -> int:
    """Number of self-motion manifolds at radius r: 2 for a Grashof four-bar, else 1."""
    sides = np.sort(np.concatenate([[r], np.asarray(links, float)]))
    return 2 if sides[0] + sides[3] < sides[1] + sides[2] else 1


def sheets(links: np.ndarray) -> tuple[Sheet, ...]:
    """The W-sheets of the workspace, from the inner to the outer boundary."""
    links = np.asarray(links, dtype=float)
    total = float(links.sum())
    inner = max(0.0, 2 * float(links.max()) - total)
    radii = [c.radius for c in coregular_values(links)]
    distinct = [r for i, r in enumerate(radii) if i == 0 or r - radii[i - 1] >= 1e-9]
    bounds = [inner] + distinct + [total]
    return tuple(
        Sheet(i, lo, hi, grashof_manifolds(0.5 * (lo + hi), links))
        for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:], strict=True))
    )


def sheet_of(radius: float, all_sheets: tuple[Sheet, ...]) -> Sheet:
    for sh in all_sheets:
        if sh.r_lo <= radius <= sh.r_hi:
            return sh
    raise ValueError(f"radius {radius} outside the workspace")


def singular_configuration(c: CoregularValue, theta: float | np.ndarray) -> np.ndarray:
    """Joint angles of the singular configuration at ``c`` with the end effector at angle θ."""
    theta = np.asarray(theta, dtype=float)
    phi = theta[..., None] + np.where(np.array(c.signs) > 0, 0.0, np.pi)
    q = np.diff(phi, axis=-1, prepend=0.0)
    return np.angle(np.exp(1j * q))


def connection_constraint(
    links: np.ndarray, sheet: Sheet, bounding: tuple[CoregularValue, ...]
) -> ConnectionConstraint:
    """The reduced mechanism whose two solutions are the connection paths of a W-sheet.

    ``bounding`` are the coregular values on the sheet's boundary (one or two): the two sides
    must keep one relative orientation in the singular configurations of all of them, so the
    same constraint serves every sub-task of the sheet, whichever circles it starts and ends on.
    Candidates are tried in the order base, joint 2, joint 3, end effector (the paper's choices
    come out of this order), then the opposite pairs (links 1 and 3, link 2 and the base line:
    e.g. links [7, 7.01, 4] on 4.01 < r < 10.01, where no vertex merge has one orientation at
    both circles); the first valid over the whole sheet wins.  Raises
    :class:`~pipeline.model.errors.InputError` (``robot.links``) when none is: bb cannot label the
    sheet's homotopy classes.
    """
    lengths = np.asarray(links, dtype=float)
    for vertex, (a, b) in CONSTRAINT_SIDES.items():
        orientations = {c.side_signs[a] * c.side_signs[b] for c in bounding}
        if len(orientations) != 1:
            continue
        (orientation,) = orientations
        if _triangle_valid(lengths, vertex, orientation, sheet, [c.radius for c in bounding]):
            return ConnectionConstraint(vertex, int(orientation))
    raise InputError(
        "robot.links", f"no reduced mechanism gives connection paths on the W-sheet "
        f"{sheet.r_lo:.4g} < r < {sheet.r_hi:.4g} for links {lengths.tolist()}: bb cannot label "
        "this sheet's homotopy classes; the path must stay out of it")


def bounding_values(sheet: Sheet, coregular: tuple[CoregularValue, ...], *,
                    tol: float = 1e-12) -> tuple[CoregularValue, ...]:
    """The coregular values on the boundary of a W-sheet (one or two)."""
    return tuple(c for c in coregular
                 if abs(c.radius - sheet.r_lo) < tol or abs(c.radius - sheet.r_hi) < tol)


def _triangle_sides(lengths: np.ndarray, vertex: int, orientation: int, r: np.ndarray):
    """Side lengths of the rigid triangle left after merging the sides at ``vertex``."""
    side = [lengths[0], lengths[1], lengths[2], r]
    a, b = CONSTRAINT_SIDES[vertex]
    merged = np.abs(side[a] + orientation * side[b])
    rest = [side[i] for i in range(4) if i not in (a, b)]
    return merged, rest[0], rest[1]


def _triangle_valid(lengths: np.ndarray, vertex: int, orientation: int, sheet: Sheet,
                    ends: list[float]) -> bool:
    """Whether the reduced mechanism is a proper triangle inside the sheet and still has a
    merged side at the coregular radii ``ends`` it must reach: a side that shrinks to nothing
    there (e.g. q3 = π with l3 = r at a double radius l1 = l2 = …) would let the connection
    path end anywhere on a circle of configurations rather than at the singular one."""
    r = np.linspace(sheet.r_lo, sheet.r_hi, 2001)[1:-1]
    m, p, q = _triangle_sides(lengths, vertex, orientation, r)
    p = np.broadcast_to(p, r.shape)
    q = np.broadcast_to(q, r.shape)
    if not np.all((m < p + q) & (p < m + q) & (q < m + p)):
        return False
    if ends:
        m_end = _triangle_sides(lengths, vertex, orientation, np.asarray(ends, float))[0]
        return bool(np.all(m_end > 1e-9 * float(lengths.sum())))
    return True


# -- the task path against the structure -------------------------------------------------------


def _radius_extrema(path: TaskPath) -> tuple[np.ndarray, np.ndarray]:
    """Times and radii of all local extrema of |x(t)| plus the endpoints, sorted in t
    (:meth:`~pipeline.model.task.TaskPath.radius_extrema`): brackets for every crossing."""
    t = path.radius_extrema()
    return t, path.radius(t)


def check_reachable(path: TaskPath, inner: float, outer: float, *, margin: float,
                    subject: str = "the path", arm: str = "the arm's") -> None:
    """Raise InputError when the path leaves the open workspace annulus (or touches it).

    ``subject`` and ``arm`` name what is checked: a pose task's wrist path and its first
    three links, whose reach is not the one the user's tool path and arm suggest."""
    t, r = _radius_extrema(path)
    i = int(np.argmax(r))
    if r[i] >= outer - margin:
        raise InputError("path.waypoints", f"{subject} leaves the reachable workspace at "
                         f"t={t[i]:.4f}: radius {r[i]:.6g} ≥ {arm} full reach {outer:.6g}; "
                         "move the waypoints closer to the base (a spline overshoots between "
                         "them) or use longer links")
    i = int(np.argmin(r))
    if inner > 0 and r[i] <= inner + margin:
        raise InputError("path.waypoints", f"{subject} leaves the reachable workspace at "
                         f"t={t[i]:.4f}: radius {r[i]:.6g} ≤ {arm} inner reach {inner:.6g}; "
                         "move the waypoints away from the base")
    if r[i] < 1e-6:
        raise InputError("path.waypoints", f"{subject} passes through the base at t={t[i]:.4f};"
                         " move it away from the origin")


def find_crossings(
    path: TaskPath, coregular: tuple[CoregularValue, ...], *, endpoint_tol: float,
    tangency_tol: float,
) -> tuple[Crossing, ...]:
    """Every instant the path meets a coregular circle, by bracketing between radius extrema.

    Coincident values (:func:`coincident_groups`) make one *double* crossing, with the second
    value as its ``partner``.  Endpoints lying on a circle (within ``endpoint_tol``) are
    returned with direction 0.  A tangential touch or a run along a circle raises InputError
    saying where.
    """
    t_ext, r_ext = _radius_extrema(path)
    out: list[Crossing] = []
    for group in coincident_groups(coregular):
        k, partner = group[0], (group[1] if len(group) > 1 else -1)
        d = coregular[k].radius
        on_start = abs(path.radius(0.0) - d) <= endpoint_tol
        on_end = abs(path.radius(1.0) - d) <= endpoint_tol
        interior = (t_ext > 0) & (t_ext < 1)
        near = interior & (np.abs(r_ext - d) <= tangency_tol)
        if np.any(near):
            i = int(np.flatnonzero(near)[0])
            raise InputError("path.waypoints", f"the path touches the coregular circle r={d:.6g} "
                             f"tangentially (or runs along it) near t={t_ext[i]:.4f} (radius "
                             f"{r_ext[i]:.9g}); the structure is degenerate there: move the path "
                             "across or away from the circle")
        if on_start:
            _check_leaves(path, d, 0.0, tangency_tol)
            out.append(Crossing(0.0, k, d, 0, partner))
        if on_end:
            _check_leaves(path, d, 1.0, tangency_tol)
            out.append(Crossing(1.0, k, d, 0, partner))
        for a, b in zip(t_ext[:-1], t_ext[1:], strict=True):
            lo = a + 1e-12 if (a == 0.0 and on_start) else a
            hi = b - 1e-12 if (b == 1.0 and on_end) else b
            fa, fb = path.radius(lo) - d, path.radius(hi) - d
            if fa == 0.0 or fb == 0.0 or fa * fb > 0:
                continue
            t = brentq(lambda s, d=d: path.radius(s) - d, lo, hi, xtol=1e-15, rtol=1e-15,
                       maxiter=200)
            out.append(Crossing(float(t), k, d, 1 if fb > 0 else -1, partner))
    out.sort(key=lambda c: c.t)
    for a, b in zip(out[:-1], out[1:], strict=True):
        if b.t - a.t < 1e-9:
            raise InputError("path.waypoints", f"two coregular crossings at t={a.t:.6f} coincide")
    return tuple(out)


def check_coincident(path: TaskPath, links: np.ndarray, coregular: tuple[CoregularValue, ...],
                     *, endpoint_tol: float, tangency_tol: float,
                     subject: str = "the path") -> None:
    """Refuse what bb cannot label where coregular values coincide: a path that meets a radius
    of three (equal links; three bifurcations at one instant), or that starts or ends on a
    radius of two (a double crossing is labelled only where the path crosses it; e.g. l1 = l2
    puts two at r = l3).  The message says where, and what works instead (checked to work)."""
    for group in coincident_groups(coregular):
        if len(group) < 2:
            continue
        d = coregular[group[0]].radius
        probe = (CoregularValue(d, (1, 1, 1)),)
        try:
            met = find_crossings(path, probe, endpoint_tol=endpoint_tol, tangency_tol=tangency_tol)
        except InputError as exc:  # a tangential touch: its message has the t
            if len(group) == 2:
                raise
            near = re.search(r"near t=([0-9.]+)", exc.message)
            met, where = (), f"touches it near t={near.group(1)}" if near else "touches it"
        else:
            ends = [c for c in met if c.direction == 0]
            if len(group) == 2:
                if ends:
                    raise InputError(
                        "path.waypoints", f"{subject} {'starts' if ends[0].t == 0 else 'ends'}"
                        f" on r = {d:.6g}, where these links put two coregular radii (a double "
                        "bifurcation, which bb labels only where a path crosses it); move that "
                        "end of the path off the circle")
                continue
            where = f"meets it at t={met[0].t:.4f}" if met else ""
        if where:

            def plans(trial: np.ndarray) -> bool:
                try:
                    analyse(path, trial, endpoint_tol=endpoint_tol, tangency_tol=tangency_tol)
                except InputError:
                    return False
                return True

            raise InputError(
                "robot.links", f"these links put three coregular radii at r = {d:.6g} (three "
                f"bifurcations at one instant, which bb does not label), and {subject} {where};"
                f" keep the path off r = {d:.6g}{_generic_nearby(links, 1e-9, plans)}")


def _value_at(links: np.ndarray, coregular: tuple[CoregularValue, ...], c: Crossing,
              sheet: Sheet) -> int:
    """The coregular value a sub-task in ``sheet`` reaches at crossing ``c``: the value itself,
    or at a double crossing the anchor on the sheet's side (:func:`double_anchor`)."""
    if not c.double:
        return c.coregular
    return double_anchor(links, coregular, c.coregular, c.partner,
                         outer=abs(sheet.r_lo - c.radius) < 1e-9)


def sheet_bounding(links: np.ndarray, sheet: Sheet, coregular: tuple[CoregularValue, ...]
                   ) -> tuple[CoregularValue, ...]:
    """The coregular values a connection path of the sheet must reach: those on its boundary,
    a coincident pair replaced by its anchor on this side (:func:`double_anchor`)."""
    out = []
    for group in coincident_groups(coregular):
        d = coregular[group[0]].radius
        if abs(d - sheet.r_lo) >= 1e-12 and abs(d - sheet.r_hi) >= 1e-12:
            continue
        if len(group) == 2:
            out.append(coregular[double_anchor(links, coregular, *group,
                                               outer=abs(d - sheet.r_lo) < 1e-12)])
        else:
            out.extend(coregular[k] for k in group)
    return tuple(out)


def _subtask_constraint(links: np.ndarray, sheet: Sheet, coregular: tuple[CoregularValue, ...],
                        c0: Crossing, c1: Crossing) -> ConnectionConstraint:
    """The sheet's reduced mechanism (one for all its sub-tasks, the paper's choice); failing
    that, one for the two values this sub-task reaches, which is all its connection paths must
    reach (a sheet bounded by a coinciding radius the path stays off, e.g.)."""
    try:
        return connection_constraint(links, sheet, sheet_bounding(links, sheet, coregular))
    except InputError:
        own = tuple(coregular[k] for k in sorted({_value_at(links, coregular, c0, sheet),
                                                 _value_at(links, coregular, c1, sheet)}))
        return connection_constraint(links, sheet, own)


def _check_leaves(path: TaskPath, d: float, t: float, tol: float) -> None:
    """A task endpoint on a coregular circle must leave it transversally."""
    x, v = path.x(t), path.xdot(t)
    radial = float(np.dot(x, v) / np.linalg.norm(x))
    if abs(radial) < tol * max(1.0, float(np.linalg.norm(v))):
        raise InputError("path.waypoints", f"the path starts or ends on the coregular circle "
                         f"r={d:.6g} at t={t:g} moving along it; it must leave it transversally")


def analyse(path: TaskPath, links: np.ndarray, *, endpoint_tol: float = 1e-9,
            tangency_tol: float = 1e-6, subject: str = "the path", arm: str = "the arm's"
            ) -> TaskStructure:
    """Crossings, W-sheets and sub-tasks of a task path (Step 1, first sub-step); ``subject``
    and ``arm`` name the path and arm in errors (see :func:`check_reachable`)."""
    links = np.asarray(links, dtype=float)
    coreg = coregular_values(links)
    all_sheets = sheets(links)
    inner, outer = all_sheets[0].r_lo, all_sheets[-1].r_hi
    check_reachable(path, inner, outer, margin=tangency_tol, subject=subject, arm=arm)
    check_coincident(path, links, coreg, endpoint_tol=endpoint_tol, tangency_tol=tangency_tol,
                     subject=subject)
    crossings = find_crossings(path, coreg, endpoint_tol=endpoint_tol, tangency_tol=tangency_tol)
    start_c = next((c for c in crossings if c.t == 0.0 and c.direction == 0), None)
    end_c = next((c for c in crossings if c.t == 1.0 and c.direction == 0), None)
    interior = [c for c in crossings if c.direction != 0]
    bounds: list[tuple[float, Crossing | None]] = [(0.0, start_c)]
    bounds += [(c.t, c) for c in interior]
    bounds.append((1.0, end_c))
    subtasks = []
    for k, ((t0, c0), (t1, c1)) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        sheet = sheet_of(float(path.radius(0.5 * (t0 + t1))), all_sheets)
        kind = {(False, True): "S", (True, True): "C", (True, False): "T", (False, False): "F"}[
            (c0 is not None, c1 is not None)]
        constraint = None
        if kind == "C":
            constraint = _subtask_constraint(links, sheet, coreg, c0, c1)
        anchors = [_value_at(links, coreg, c, sheet) if c is not None and c.double else -1
                   for c in (c0, c1)]
        subtasks.append(Subtask(k, t0, t1, kind, sheet.index, sheet.manifolds, c0, c1,
                                constraint, *anchors))
    return TaskStructure(coreg, all_sheets, crossings, tuple(subtasks))
