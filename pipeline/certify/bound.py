"""A certified lower bound on the global optimum (``bb certify``).

Planar 3R only: the cover comes from :mod:`pipeline.certify.cells`; :func:`certify` checks the
robot with :func:`~pipeline.model.robots.require_planar_3r`.

For any joint path and times t_0 < … < t_T, Cauchy–Schwarz on each interval gives
``G ≥ Σ_k ½ ‖q(t_{k+1}) − q(t_k)‖²_W / Δt_k``.  Every q(t_k) lies in some cell of a cover of
the self-motion set of x(t_k) (:mod:`pipeline.certify.cells`: a chord thickened by ε), so dynamic
programming over cells with free start and end bounds G from below for *every* path, in any
homotopy class.  Fixed ends are exact point cells; closed paths (periodic) are bounded per
group of start cells (:func:`periodic_program`).  :func:`cheapest_path` follows the cells of
least bound: a seed for deformations, not a bound.  Each cell carries an affine bound
``m + g·λ`` of the cost to come (and to go) along its chord, which keeps the slack second
order in the cell size (:func:`relax`).

Joint differences are taken to the 2π image nearest the cells' centres and, where a far-image
bound allows a cheap jump, its 26 neighbours; images beyond are ≥ 3π − 2e away in a
coordinate, which the first time grid makes too expensive (:func:`_check_images`).

Levels refine the bound: each splits the surviving cells (space), or — once the gap is down
to what the time grid itself gives away (the best path's chord deficit) — bisects time
intervals and splits the cells (time).  A cell survives when its cost-to-come plus
cost-to-go bound is at most the best known cost U: every path cheaper than U passes through
surviving cells only, so later levels refine only those — the *tube*.  Cells inherit their
parent's floors, so no level ends below the one before; each level's ``min(DP, U)`` is a
valid bound and the certificate is the largest.

With joint limits, cells wholly outside them leave every layer (:mod:`pipeline.certify.limited`):
a path within the limits has its grid configurations in the cells kept, so the bound holds for
every such path, and the tube (survivors of kept cells) holds no cell outside the limits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from itertools import chain

import numpy as np
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from pipeline.certify.cells import (
    BOX,
    TWO_PI,
    Cells,
    absolute_metric,
    absolute_to_joint,
    cover,
    joint_to_absolute,
    point_cells,
    refine_to,
    split,
)
from pipeline.certify.limited import LimitCut
from pipeline.kinematics.jointpath import chord_costs
from pipeline.kinematics.selfmotion import newton_project
from pipeline.model.errors import InputError
from pipeline.model.limits import JointLimits
from pipeline.model.params import CertifyParams
from pipeline.model.robots import Manipulator, require_planar_3r
from pipeline.progress import Progress, silent

DIST_SAFETY = 1e-10  # subtracted from every computed distance (W-norm) against rounding


@dataclass
class Metric:
    """The cost metric in absolute angles: ``‖v‖_W = ‖R v‖``; √λ_min for far images; and a
    neighbour-search embedding ``z = K φ`` (periodic with box ``box``) with
    ``‖Δz‖ ≤ ‖Δφ‖_W`` for the nearest image, so a z-ball search never misses a close pair."""

    W_phi: np.ndarray
    R: np.ndarray
    sqrt_lmin: float
    K: np.ndarray
    box: np.ndarray
    # a varying 4R orientation (pipeline.model.pose.Drift): chords are measured between
    # q − φ(t)·d, so every layer's cells are seen shifted by that (absolute angles)
    drift: object | None = None

    def offset(self, t: float | None) -> np.ndarray | None:
        """The shift of the layer at time ``t`` (absolute angles), None without drift."""
        if self.drift is None or t is None:
            return None
        return joint_to_absolute(self.drift.shift(float(t)))

    @staticmethod
    def of(W: np.ndarray, drift=None) -> Metric:
        W = np.asarray(W, float)
        Wp = absolute_metric(W)
        lmin = float(np.sqrt(np.linalg.eigvalsh(Wp)[0]))
        if np.allclose(W, np.diag(np.diag(W)), rtol=0, atol=0):
            # z = √w_i · q_i: Euclidean z-distance is the W-norm of Δq exactly, and 2π images
            # of q are those of φ (q = M φ is unimodular)
            M = np.array([[1.0, 0, 0], [-1.0, 1, 0], [0, -1.0, 1]])
            w = np.sqrt(np.diag(W))
            K, box = w[:, None] * M, TWO_PI * w
        else:
            K, box = lmin * np.eye(3), np.full(3, TWO_PI * lmin)
        return Metric(Wp, np.linalg.cholesky(Wp).T, lmin, K, box, drift)

    def embed(self, phi: np.ndarray) -> np.ndarray:
        return np.mod(phi @ self.K.T, self.box)


def _norm(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.sqrt(((v @ R.T) ** 2).sum(-1))


def segment_distance(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
                     ) -> np.ndarray:
    """Euclidean distance between segments [p1, q1] and [p2, q2], row by row (Ericson's
    closest-point algorithm, vectorised)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    tiny = 1e-300
    denom = a * e - b * b
    s = np.where(denom > 1e-14 * np.maximum(a * e, tiny),
                 np.clip((b * f - c * e) / np.maximum(denom, tiny), 0.0, 1.0), 0.0)
    t = np.where(e > tiny, (b * s + f) / np.maximum(e, tiny), 0.0)
    s = np.where(t < 0, np.clip(-c / np.maximum(a, tiny), 0.0, 1.0),
                 np.where(t > 1, np.clip((b - c) / np.maximum(a, tiny), 0.0, 1.0), s))
    s = np.where(a > tiny, s, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.sqrt((((p1 + d1 * s[:, None]) - (p2 + d2 * t[:, None])) ** 2).sum(-1))


@dataclass
class Prepared:
    """Per-cell quantities the transition bounds need (absolute angles and R-transformed)."""

    cells: Cells
    centre: np.ndarray
    p: np.ndarray  # R·start
    q: np.ndarray  # R·end
    radius: np.ndarray  # ball radius around the centre: half chord + eps
    extent: np.ndarray  # largest coordinate extent about the centre (for far images)

    @staticmethod
    def of(cells: Cells, metric: Metric, t: float | None = None) -> Prepared:
        """The cells of the layer at time ``t`` (which a varying orientation shifts)."""
        half = 0.5 * (cells.end - cells.start)
        centre, start, end = cells.centre, cells.start, cells.end
        off = metric.offset(t)
        if off is not None:
            centre, start, end = centre - off, start - off, end - off
        return Prepared(cells, centre, start @ metric.R.T, end @ metric.R.T,
                        _norm(metric.R, half) + cells.eps,
                        np.abs(half).max(-1) + cells.eps / metric.sqrt_lmin)


IMAGE_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                          if (i, j, k) != (0, 0, 0)], dtype=float)


def relax(src: Prepared, m: np.ndarray, g: np.ndarray, dst: Prepared, dt: float,
          metric: Metric, upper: float, *, src_rest: np.ndarray | None = None,
          dst_rest: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray]:
    """One DP step with affine cost bounds on cells.

    A bound ``V(y) ≥ min(m + g·λ, upper)`` holds for every point y of a source cell and every
    λ ∈ [−1, 1] whose chord point ``centre + λ·half`` is within ε of y.  The step returns the
    same kind of bound (m', g') for the destination cells after one transition of length dt:

    - per source a and destination b, with ``v = w + μ u_b − λ u_a`` (R-space),
      ``½(‖v‖ − ε)₊² ≥ ½‖v‖² − ε V_max``, so ``F_a(μ) = min_λ m + gλ + ½‖v‖²/dt − εV_max/dt``
      is a convex lower bound of the transition; its tangent at μ = 0 (closed form: the inner
      minimiser is a clipped ratio, the slope follows from the envelope theorem) is affine;
    - the minimum over sources of these tangents is concave, so its chord through μ = ±1 —
      the new (m', g') — lies below it.
    Transitions whose bound cannot be below ``upper`` are skipped (they only matter above it),
    counting ``src_rest``/``dst_rest``: lower bounds of the rest of a path through a source or
    destination cell (the other direction's bound), if known.  Every 2π image whose coarse
    bound is below ``upper`` is taken, not just the nearest.
    """
    nb = len(dst.cells)
    lo = np.full(nb, np.inf)  # L(−1)
    hi = np.full(nb, np.inf)  # L(+1)
    floor = m - np.abs(g)
    # for skipping only: a real path's partial costs are ≥ 0 whatever the bounds say
    src_rest = np.zeros(floor.size) if src_rest is None else np.maximum(src_rest, 0.0)
    dst_rest = np.zeros(nb) if dst_rest is None else np.maximum(dst_rest, 0.0)
    floor = np.maximum(floor, 0.0)
    live = np.isfinite(floor) & (floor + src_rest < upper)
    if not live.any() or nb == 0:
        return _chord(lo, hi)
    ai, bi = _candidate_pairs(src, dst, live, floor, dst_rest, dt, upper, metric)
    _pair_tangents(ai, bi, src.centre, 0.5 * (src.p + src.q), 0.5 * (src.q - src.p),
                   src.cells.eps, src.extent, m, g, floor, dst.centre, 0.5 * (dst.p + dst.q),
                   0.5 * (dst.q - dst.p), dst.cells.eps, dst.extent, dst_rest, metric.R,
                   metric.sqrt_lmin, dt, upper, IMAGE_OFFSETS, lo, hi)
    return _chord(lo, hi)


@njit(cache=True)
def _pair_tangents(ai, bi, c_a, o_a, u_a, eps_a, ext_a, m, g, floor, c_b, o_b, u_b, eps_b,
                   ext_b, rest_b, R, sqrt_lmin, dt, upper, offsets, lo, hi):  # pragma: no cover
    """The pair loop of :func:`relax` (compiled): for every candidate pair, the nearest 2π
    image (and, if the far-image bound allows, its 26 neighbours) whose ball bound stays below
    ``upper``, folded into L(±1) of the destination.  ``c`` φ-centres, ``o`` R-space centres,
    ``u`` R-space half chords."""
    w = np.empty(3)
    for p in range(ai.size):
        a, b = ai[p], bi[p]
        for i in range(3):
            w[i] = o_b[b, i] - o_a[a, i]
        shift = np.empty(3)
        for i in range(3):
            shift[i] = TWO_PI * np.round((c_b[b, i] - c_a[a, i]) / TWO_PI)
        for i in range(3):
            s = 0.0
            for j in range(3):
                s += R[i, j] * shift[j]
            w[i] -= s
        eps = eps_a[a] + eps_b[b]
        base = floor[a] + rest_b[b]
        _fold(a, b, w, eps, base, u_a, u_b, m, g, dt, upper, lo, hi)
        far = sqrt_lmin * max(0.0, np.pi - ext_a[a] - ext_b[b])
        if base + 0.5 * max(far - eps, 0.0) ** 2 / dt < upper:
            w2 = np.empty(3)
            for k in range(offsets.shape[0]):
                for i in range(3):
                    s = 0.0
                    for j in range(3):
                        s += R[i, j] * TWO_PI * offsets[k, j]
                    w2[i] = w[i] - s
                _fold(a, b, w2, eps, base, u_a, u_b, m, g, dt, upper, lo, hi)


@njit(cache=True, inline="always")
def _fold(a, b, w, eps, base, u_a, u_b, m, g, dt, upper, lo, hi):  # pragma: no cover
    """One transition a → b with R-space centre offset w: skip it if its ball bound reaches
    ``upper``, else fold its tangent at μ = 0 into L(±1) of b (see :func:`relax`)."""
    wn = np.sqrt(w[0] ** 2 + w[1] ** 2 + w[2] ** 2)
    la = np.sqrt(u_a[a, 0] ** 2 + u_a[a, 1] ** 2 + u_a[a, 2] ** 2)
    lb = np.sqrt(u_b[b, 0] ** 2 + u_b[b, 1] ** 2 + u_b[b, 2] ** 2)
    gap = wn - la - lb - eps - DIST_SAFETY
    if base + 0.5 * max(gap, 0.0) ** 2 / dt >= upper:
        return
    wu = w[0] * u_a[a, 0] + w[1] * u_a[a, 1] + w[2] * u_a[a, 2]
    lam = (wu - dt * g[a]) / max(la * la, 1e-300)
    lam = min(1.0, max(-1.0, lam))
    r0 = w[0] - lam * u_a[a, 0]
    r1 = w[1] - lam * u_a[a, 1]
    r2 = w[2] - lam * u_a[a, 2]
    vmax = wn + la + lb + DIST_SAFETY
    f0 = m[a] + g[a] * lam + (0.5 * (r0 * r0 + r1 * r1 + r2 * r2)
                              - (eps + DIST_SAFETY) * vmax) / dt
    f1 = (r0 * u_b[b, 0] + r1 * u_b[b, 1] + r2 * u_b[b, 2]) / dt
    if f0 - f1 < lo[b]:
        lo[b] = f0 - f1
    if f0 + f1 < hi[b]:
        hi[b] = f0 + f1


def _candidate_pairs(src: Prepared, dst: Prepared, live: np.ndarray, floor: np.ndarray,
                     rest: np.ndarray, dt: float, upper: float, metric: Metric,
                     buckets: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (a, b) whose centres are close enough for ``floor_a + ½ d²/dt + rest_b`` to stay
    below ``upper``: a periodic k-d tree search in the embedding z (‖Δz‖ ≤ the W-distance of
    the nearest image), with a radius per source and per bucket of destinations (sorted by
    ``rest``).  A superset of the pairs :func:`relax` can use."""
    srcs = np.flatnonzero(live)
    dsts = np.flatnonzero(np.isfinite(rest) & (rest < upper))
    if srcs.size == 0 or dsts.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    za = metric.embed(src.centre[srcs])
    pad = float(src.radius[srcs].max() + dst.radius[dsts].max()) + 1e-9
    dsts = dsts[np.argsort(rest[dsts], kind="stable")]
    out_a, out_b = [], []
    for part in np.array_split(dsts, min(buckets, dsts.size)):
        room = upper - floor[srcs] - rest[part[0]]
        ok = room > 0
        if not ok.any():
            continue
        radius = np.sqrt(2 * dt * np.where(ok, room, 0.0)) + pad
        tree = cKDTree(metric.embed(dst.centre[part]), boxsize=metric.box)
        found = tree.query_ball_point(za[ok], radius[ok], return_sorted=False)
        sizes = np.fromiter(map(len, found), dtype=np.int64, count=len(found))
        total = int(sizes.sum())
        if total == 0:
            continue
        out_a.append(np.repeat(srcs[ok], sizes))
        out_b.append(part[np.fromiter(chain.from_iterable(found), dtype=np.int64,
                                      count=total)])
    if not out_a:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_a), np.concatenate(out_b)


def _chord(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(m, g) of the affine function through L(−1) = lo and L(+1) = hi (inf stays inf)."""
    fin = np.isfinite(lo) & np.isfinite(hi)
    lo, hi = np.where(fin, lo, 0.0), np.where(fin, hi, 0.0)
    m = np.where(fin, 0.5 * (lo + hi), np.inf)
    g = np.where(fin, 0.5 * (hi - lo), 0.0)
    return m, g


Bound = tuple[np.ndarray, np.ndarray]  # (m, g): a cost bound m + g·λ along each cell's chord


@dataclass
class Layer:
    """The cells at one time of the grid, with affine cost-to-come and cost-to-go bounds
    ``m + g·λ`` along each cell's chord (λ ∈ [−1, 1]).

    ``pinned``: the layer is a fixed end's point cell, kept as it is by every refinement.
    ``floor``: a lower bound of any admissible path through each cell that the dynamic
    program knows besides come + go (periodic: the minimum over start groups of each group's
    come + go; at the two ends, the closed-path bound).  ``seed_go``: the cost-to-go bound
    :func:`cheapest_path` follows, when not ``go`` (periodic: the best group's)."""

    t: float
    x: np.ndarray
    cells: Prepared
    come: Bound | None = None
    go: Bound | None = None
    pinned: bool = False
    floor: np.ndarray | None = None
    seed_go: Bound | None = None

    def through(self) -> np.ndarray:
        """Lower bound of the cost of any path through each cell: min over λ of come + go,
        or the inherited floors' sum or ``floor`` if larger."""
        (mc, gc), (mg, gg) = self.come, self.go
        out = np.maximum(mc + mg - np.abs(gc + gg), self.cells.cells.hint.sum(axis=1))
        return out if self.floor is None else np.maximum(out, self.floor)

    def come_floor(self) -> np.ndarray:
        """Lower bound of the cost to come to any point of each cell."""
        return np.maximum(_floor(self.come), self.cells.cells.hint[:, 0])


@dataclass
class LevelReport:
    level: int
    kind: str  # "initial", "space" or "time"
    steps: int
    cells: int
    eps_target: float
    raw_bound: float  # min over the DP (≥ upper means: nothing cheaper than upper exists)
    lower_bound: float  # min(raw, upper)
    certified: float  # max of lower_bound over levels so far
    elapsed_s: float
    survivors: int = 0  # cells a path cheaper than the best known one may pass
    limit_removed: int = 0  # cells the joint limits removed while this level's were built


@dataclass
class Certificate:
    best_cost: float
    lower_bound: float
    gap: float
    levels: list[LevelReport]
    layers: list[Layer]  # the final tube
    stop_reason: str
    elapsed_s: float
    tube_components: np.ndarray | None = None  # per time, connected pieces of the tube
    best_inside: np.ndarray | None = None  # per time, the best path lies in the tube
    tube_radius: np.ndarray | None = None  # per time, farthest tube point from the best path
    boundary: str = "free"  # free, fixed or periodic: the paths the bound holds for
    fixed_ends: tuple[np.ndarray, np.ndarray] | None = None  # fixed: joint start and end
    limited: bool = False  # the bound holds for paths within the task's joint limits
    limit_removed: int = 0  # cells wholly outside the limits removed, over all levels

    @property
    def tube_contains_only_best(self) -> bool | None:
        if self.tube_components is None or self.best_inside is None:
            return None
        return bool(np.all(self.tube_components == 1) and np.all(self.best_inside))


def _beyond_neighbours(metric: Metric, ext: float, eps: float) -> float:
    """Least W-distance to a 2π image beyond the nearest one's 26 neighbours, for cells whose
    coordinates extend ``ext`` about their centres (thickness ``eps``): ≥ 3π − 2·ext in one
    coordinate."""
    return metric.sqrt_lmin * (3 * np.pi - 2 * ext) - 2 * eps


def _check_images(layers: list[Layer], metric: Metric, upper: float,
                  params: CertifyParams) -> None:
    """:func:`relax` takes the nearest 2π image and its 26 neighbours; any image beyond is
    ≥ 3π − 2e away in a coordinate.  Make sure that alone costs more than ``upper``; an
    :class:`~pipeline.model.errors.InputError` naming the parameter to raise otherwise."""
    ext = max(float(L.cells.extent.max(initial=0.0)) for L in layers)
    eps = max(float(L.cells.cells.eps.max(initial=0.0)) for L in layers)
    dt = float(np.diff([L.t for L in layers]).max())
    far = _beyond_neighbours(metric, ext, eps)
    if far <= 0 or 0.5 * far**2 / dt <= upper:
        steps = len(layers) - 1
        field = "max_steps" if steps >= params.max_steps else "steps"
        raise InputError(f"params.certify.{field}",
                         f"{steps} time steps are too coarse for the best known cost "
                         f"{upper:.6g} (one step to a far 2π image could cost less): raise "
                         f"it (now {getattr(params, field)})")


def _first_steps(metric: Metric, upper: float, params: CertifyParams) -> int:
    """``params.steps``, doubled while a jump to a far 2π image (≥ 3π − 2 rad in a
    coordinate, for cells up to 1 rad long) could cost less than ``upper`` in one step."""
    steps = params.steps
    far = _beyond_neighbours(metric, 1.0, 0.0)
    while np.isfinite(upper) and 0.5 * far**2 * steps <= upper and steps < params.max_steps:
        steps *= 2
    return steps


def _forward(layers: list[Layer], metric: Metric, upper: float, first: Bound,
             rest: list[np.ndarray]) -> list[Bound]:
    """Cost-to-come bounds of every layer from ``first`` at the first one (``rest``: per
    layer, lower bounds of the cost to go, for skipping transitions only)."""
    out = [first]
    for k in range(len(layers) - 1):
        out.append(relax(layers[k].cells, *out[k], layers[k + 1].cells,
                         layers[k + 1].t - layers[k].t, metric, upper, src_rest=rest[k],
                         dst_rest=rest[k + 1]))
    return out


def _backward(layers: list[Layer], metric: Metric, upper: float, last: Bound,
              rest: list[np.ndarray]) -> list[Bound]:
    """Cost-to-go bounds of every layer from ``last`` at the last one (``rest``: per layer,
    lower bounds of the cost to come, for skipping transitions only)."""
    out = [last]
    for k in range(len(layers) - 2, -1, -1):
        out.append(relax(layers[k + 1].cells, *out[-1], layers[k].cells,
                         layers[k + 1].t - layers[k].t, metric, upper, src_rest=rest[k + 1],
                         dst_rest=rest[k]))
    return out[::-1]


def _start(mask: np.ndarray) -> Bound:
    """The bound 0 on the cells of ``mask``, +inf (no admissible path) elsewhere."""
    return np.where(mask, 0.0, np.inf), np.zeros(mask.size)


def dynamic_program(layers: list[Layer], metric: Metric, upper: float) -> float:
    """Fill come/go of every layer (free start and end); return the raw bound.

    A fixed end is the same program: its layer is one point cell (:func:`point_cells`).

    Each cell's ``hint`` holds cost-to-come and cost-to-go floors inherited from its parent
    cell (a coarser level's valid bounds on a superset; 0 at first, as costs are ≥ 0).  At
    the last time a bound weaker than its hint is replaced by the hint, so a level's bound
    (the minimum there) never ends below the one it refines.  Both passes skip transitions
    that the other direction's bounds show cannot stay below ``upper``."""
    come = _forward(layers, metric, upper, _start(np.ones(len(layers[0].cells.cells), bool)),
                    [L.cells.cells.hint[:, 1] for L in layers])
    come[-1] = _at_least(come[-1], layers[-1].cells.cells.hint[:, 0])
    for L, c in zip(layers, come, strict=True):
        L.come = c
    go = _backward(layers, metric, upper, _start(np.ones(len(layers[-1].cells.cells), bool)),
                   [L.come_floor() for L in layers])
    for L, g in zip(layers, go, strict=True):
        L.go = g
    return float(_floor(layers[-1].come).min(initial=np.inf))


def periodic_program(layers: list[Layer], metric: Metric, upper: float, max_groups: int,
                     momentum: np.ndarray | None = None) -> float:
    """Fill come/go of every layer for closed paths, q(1) ≡ q(0) (mod 2π); return the bound.

    The first and last layers hold the same cells (x(1) = x(0)), each cell a set of
    configurations taken modulo 2π, so a closed path whose q(0) lies in cell a (at chord
    position λ) has q(1) in the same cell a, at the same λ.  Split the possible start cells
    into groups G (:func:`_start_groups`); per group, run the dynamic program from
    come = s on G (+inf elsewhere) to go = −s on G, for an affine s(a, λ) ≥ 0 of each
    cell's chord.  The bounds hold for the path's own representation (a, λ) of q(0) and
    q(1), so for a closed path through a ∈ G, at λ:

        come_1(a, λ) ≤ s(a, λ) + G(path)    and    go_0(a, λ) ≤ −s(a, λ) + G(path),

    and G(path) ≥ min_λ (come_1 − s), ≥ min_λ (s + go_0): the larger of the two, over all
    start cells, bounds every closed path from below, whatever s is.  With s = 0 a path may
    end anywhere in its start's group, which loses about |p|·diam(G) (p the momentum along
    the self-motion); s = p·(φ − φ_ref), a linear potential that the closed path's end
    and start terms cancel, removes that first-order loss: ``momentum`` (W_φ φ̇(0) of the
    best closed path, when known).  Sums come + go along a path are exact in s too, so
    each group's come + go bounds its closed paths through every cell.

    Stored per layer: come/go bounds valid for every closed path (chords of the minimum over
    groups; come less the largest s; at the two ends the own group only, come = 0 at the
    first and go = 0 at the last), and ``floor`` — the minimum over groups of each group's
    come + go (at the ends: the closed-path bound itself).  The free program runs first:
    its bounds hold for closed paths as well, prune the group passes and leave out start
    cells no closed path cheaper than ``upper`` can use.  Forward passes prune against
    ``upper`` + max s (their come carries s ≥ 0); go carries −s ≤ 0, a lower bound as is."""
    dynamic_program(layers, metric, upper)
    first, last = layers[0], layers[-1]
    n = len(first.cells.cells)
    closed = np.maximum.reduce([first.through(), last.through(), first.cells.cells.hint[:, 1],
                                last.cells.cells.hint[:, 0]])
    free_go = [np.maximum(_floor(L.go), L.cells.cells.hint[:, 1]) for L in layers]
    sizes = [len(L.cells.cells) for L in layers]
    lo_c, hi_c, lo_g, hi_g, thr = ([np.full(s, np.inf) for s in sizes] for _ in range(5))
    own_closed = np.full(n, -np.inf)
    best, seed = np.inf, None
    for idx in _start_groups(first.cells, np.flatnonzero(closed <= upper), max_groups):
        own = np.zeros(n, bool)
        own[idx] = True
        (m0, g0), span = _potential(first.cells, idx, momentum)
        start = (np.where(own, m0, np.inf), np.where(own, g0, 0.0))
        come = _forward(layers, metric, upper + span, start, free_go)
        go = _backward(layers, metric, upper, (np.where(own, -m0, np.inf), -start[1]),
                       [np.maximum(_floor(c) - span, L.cells.cells.hint[:, 0])
                        for c, L in zip(come, layers, strict=True)])
        for k, ((mc, gc), (mg, gg)) in enumerate(zip(come, go, strict=True)):
            keep = own if k in (0, len(layers) - 1) else slice(None)  # ends: own group only
            if k == 0:  # the cost to come to the first layer is 0
                lo_c[0][own] = hi_c[0][own] = 0.0
            else:  # come carries the start's s ≤ span
                lo_c[k][keep] = np.minimum(lo_c[k][keep], (mc - gc - span)[keep])
                hi_c[k][keep] = np.minimum(hi_c[k][keep], (mc + gc - span)[keep])
            if k == len(layers) - 1:  # the cost to go from the last layer is 0
                lo_g[k][own] = hi_g[k][own] = 0.0
            else:  # go carries −s ≤ 0 of the end: a lower bound as it is
                lo_g[k][keep] = np.minimum(lo_g[k][keep], (mg - gg)[keep])
                hi_g[k][keep] = np.minimum(hi_g[k][keep], (mg + gg)[keep])
            thr[k] = np.minimum(thr[k], mc + mg - np.abs(gc + gg))
        # through the first layer: s + go; through the last: come − s
        via = np.maximum(_floor((m0 + go[0][0], g0 + go[0][1]))[idx],
                         _floor((come[-1][0] - m0, come[-1][1] - g0))[idx])
        own_closed[idx] = via
        if via.min() < best:
            best = float(via.min())
            seed = [(m0 + go[0][0], g0 + go[0][1])] + go[1:]
    closed = np.maximum(closed, own_closed)
    for k, L in enumerate(layers):
        L.come, L.go, L.floor = _chord(lo_c[k], hi_c[k]), _chord(lo_g[k], hi_g[k]), thr[k]
        L.seed_go = None if seed is None else seed[k]
    first.floor = last.floor = closed
    return float(closed.min(initial=np.inf))


def _potential(prep: Prepared, idx: np.ndarray, momentum: np.ndarray | None
               ) -> tuple[Bound, float]:
    """s(a, λ) = p·(φ − φ_ref) along the chords of the group ``idx`` (its cells moved to the
    2π image nearest its first cell), shifted to be ≥ 0 on the group; and its largest value.
    p = 0 (no momentum known): s = 0."""
    n = len(prep.cells)
    if momentum is None or idx.size == 0:
        return (np.zeros(n), np.zeros(n)), 0.0
    c = prep.centre[idx]
    ref = c[0]
    c = c - TWO_PI * np.round((c - ref) / TWO_PI)
    m = np.zeros(n)
    g = np.zeros(n)
    m[idx] = (c - ref) @ momentum
    g[idx] = (0.5 * (prep.cells.end[idx] - prep.cells.start[idx])) @ momentum
    m[idx] -= float((m[idx] - np.abs(g[idx])).min())
    return (m, g), float((m[idx] + np.abs(g[idx])).max())


def _start_groups(prep: Prepared, idx: np.ndarray, max_groups: int) -> list[np.ndarray]:
    """The cells ``idx`` in at most ``max_groups`` groups of neighbours on the self-motion.

    Cells sorted by parametrisation, branch and parameter form pieces of adjacent cells
    (boxes: one piece); neighbouring pieces are merged down to half of ``max_groups``, and
    each piece is cut into chunks of at most equal length (chord + 2ε, W-norm) so that the
    count fits.  Any grouping gives a valid bound; small groups give a tight one."""
    if idx.size == 0:
        return []
    c = prep.cells
    order = idx[np.lexsort((c.a2[idx], c.a[idx], c.sigma[idx], c.j[idx]))]
    j, s, a, b = c.j[order], c.sigma[order], c.a[order], c.b[order]
    new = np.ones(order.size, bool)
    new[1:] = (j[1:] != j[:-1]) | (s[1:] != s[:-1]) | ((j[1:] != BOX) & (a[1:] > b[:-1] + 1e-12))
    piece = np.cumsum(new) - 1
    pieces = int(piece[-1]) + 1
    half = max(1, max_groups // 2)
    if pieces > half:
        piece = piece * half // pieces
        pieces = half
    length = np.sqrt(((prep.q[order] - prep.p[order]) ** 2).sum(-1)) + 2 * c.eps[order]
    before = np.cumsum(length) - length
    piece_start = before[np.searchsorted(piece, piece, side="left")]
    chunk = max(float(length.sum()) / max(max_groups - pieces, 1), 1e-300)
    label = piece * (order.size + 1) + np.floor((before - piece_start) / chunk).astype(np.int64)
    _, first_at = np.unique(label, return_index=True)
    return np.split(order, np.sort(first_at)[1:])


def _at_least(bound: tuple[np.ndarray, np.ndarray], hint: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """The affine bound, or the constant hint where that is larger than its minimum."""
    m, g = bound
    weak = m - np.abs(g) < hint
    return np.where(weak, hint, m), np.where(weak, 0.0, g)


def _floor(bound: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """min over the chord of an affine bound m + g·λ."""
    m, g = bound
    return m - np.abs(g)


def _survivors(layer: Layer, upper: float) -> Cells:
    """Cells some path cheaper than ``upper`` may pass, with their come/go floors as hints."""
    keep = np.flatnonzero(layer.through() <= upper)
    cells = layer.cells.cells.take(keep)
    cells.hint = np.maximum(cells.hint, np.stack([_floor(layer.come)[keep],
                                                  _floor(layer.go)[keep]], axis=1))
    return cells


def _closed_survivors(first: Layer, upper: float) -> Cells:
    """A periodic task's first-layer cells some closed path cheaper than ``upper`` may start
    in, with that closed-path bound (``floor``) as their cost-to-go floor (come: 0)."""
    keep = np.flatnonzero(first.floor <= upper)
    cells = first.cells.cells.take(keep)
    cells.hint = np.stack([np.zeros(keep.size),
                           np.maximum(cells.hint[:, 1], first.floor[keep])], axis=1)
    return cells


def _new_time_cells(links, metric, x, t, before: Layer, after: Layer, upper: float,
                    params: CertifyParams, eps_target: float,
                    cut: LimitCut | None = None) -> Cells:
    """Cells at a new time between two layers: from a coarse cover, keep those a path cheaper
    than ``upper`` can pass (come of ``before`` + transition, transition + go of ``after``),
    split them, and repeat until ``eps_target``.  Their hints: these come and go floors.
    ``cut``: joint limits, whose wholly outside cells leave every cover and split."""
    eps = params.eps_initial
    cells = _cut(cut, cover(links, metric.W_phi, x, width=params.width, eps_target=eps,
                            s_box=params.s_box), t)
    _require_cells(cells, cut, t)
    while True:
        prep = Prepared.of(cells, metric, t)
        go = relax(after.cells, *after.go, prep, after.t - t, metric, upper,
                   src_rest=_floor(after.come))
        come = relax(before.cells, *before.come, prep, t - before.t, metric, upper,
                     src_rest=_floor(before.go), dst_rest=_floor(go))
        (mi, gi), (mo, go_) = come, go
        keep = np.flatnonzero(mi + mo - np.abs(gi + go_) <= upper)
        cells = cells.take(keep)
        cells.hint = np.stack([_floor(come)[keep], _floor(go)[keep]], axis=1)
        if eps <= eps_target or len(cells) == 0:
            return cells
        eps = max(eps_target, eps / 4)
        cells = _cut(cut, refine_to(links, metric.W_phi, x, split(cells), eps_target=eps), t)


class ChordDeficit:
    """How much the best path's own cost exceeds its chord sum on a time grid:
    ``∫½q̇ᵀWq̇ − Σ ½ΔqᵀWΔq/Δt`` per interval.  No bound on a grid can exceed the chord sum of
    the best path's samples, so this is the least the grid gives away."""

    def __init__(self, best_q: Callable[[np.ndarray], np.ndarray], W: np.ndarray,
                 n_fine: int) -> None:
        self.best_q, self.W = best_q, np.asarray(W, float)
        self.fine = np.linspace(0.0, 1.0, n_fine + 1)
        dq = np.diff(best_q(self.fine), axis=0)
        rate = 0.5 * np.einsum("ni,ij,nj->n", dq, self.W, dq) * n_fine
        self.cum = np.concatenate([[0.0], np.cumsum(rate)])

    def __call__(self, t: np.ndarray) -> np.ndarray:
        chord = chord_costs(t, self.best_q(t), self.W)
        return np.maximum(np.diff(np.interp(t, self.fine, self.cum)) - chord, 0.0)


def target_grid(deficit: ChordDeficit | None, upper: float, params: CertifyParams
                ) -> np.ndarray | None:
    """Times the grid should reach: from ``params.steps`` uniform intervals, bisect those where
    the best path's chord deficit is largest until its total is below ``params.gap·upper/4``."""
    if deficit is None:
        return None
    t = np.linspace(0.0, 1.0, params.steps + 1)
    while len(t) - 1 < params.max_steps:
        d = deficit(t)
        if d.sum() <= params.gap * upper / 4:
            break
        worst = _largest_half(d)
        t = np.sort(np.concatenate([t, 0.5 * (t[worst] + t[worst + 1])]))
    return t


def _largest_half(weight: np.ndarray) -> np.ndarray:
    """Indices of the largest entries of ``weight`` that make up half its total."""
    order = np.argsort(-weight, kind="stable")
    share = np.cumsum(weight[order])
    return order[:int(np.searchsorted(share, 0.5 * share[-1])) + 1]


def _bisection_gain(layers: list[Layer], metric: Metric, robot: Manipulator, path
                    ) -> np.ndarray:
    """Per interval: what bisecting it adds to the chord cost of the level's cheapest cell
    path (:func:`_cell_points`), its midpoint the chord's middle pulled onto the task.

    A stalled bound with a small chord deficit of the best path is held down by paths
    that are cheap on the grid only (they cut across between its times, e.g. from one
    branch to another round a cluster of crossings); the cheapest cell path is one, and
    where it cuts across, its projected midpoint lies far off its chord."""
    t = np.array([L.t for L in layers])
    q = absolute_to_joint(_cell_points(layers, metric))
    tm = 0.5 * (t[:-1] + t[1:])
    qm, _ = newton_project(robot, path.x(tm), 0.5 * (q[:-1] + q[1:]))
    if metric.drift is not None:  # the chords a varying orientation's bound measures
        q, qm = q - metric.drift.shift(t), qm - metric.drift.shift(tm)
    W = np.asarray(robot.W, float)

    def chord(a: np.ndarray, b: np.ndarray, dt: np.ndarray) -> np.ndarray:
        d = b - a
        return 0.5 * np.einsum("ni,ij,nj->n", d, W, d) / dt

    dt = np.diff(t)
    gain = chord(q[:-1], qm, dt / 2) + chord(qm, q[1:], dt / 2) - chord(q[:-1], q[1:], dt)
    return np.where(np.isfinite(gain), np.maximum(gain, 0.0), 0.0)


def _worst_midpoints(t: np.ndarray, weight: np.ndarray) -> list[np.ndarray]:
    """The midpoints of the intervals of largest ``weight`` that make up half its total
    (:func:`_largest_half`) and of their neighbours, one list per interval of ``t``.  A
    path that cuts across where two manifolds pass close can do so in any interval round
    there: bisecting one only moved the cut next door, a level at a time."""
    worst = {int(k) + d for k in _largest_half(weight) for d in (-1, 0, 1)} \
        & set(range(len(weight)))
    return [np.array([0.5 * (a + b)]) if k in worst else np.zeros(0)
            for k, (a, b) in enumerate(zip(t[:-1], t[1:], strict=True))]


def _new_times(t: np.ndarray, target: np.ndarray | None) -> list[np.ndarray]:
    """Times to add inside each interval of ``t``: its midpoint where the target grid is
    finer there (every interval, once the grid is as fine as the target everywhere) — at
    most doubling the steps, so cells keep pace with the shorter steps."""
    mids = [np.array([0.5 * (a + b)]) for a, b in zip(t[:-1], t[1:], strict=True)]
    if target is not None:
        finer = [bool(np.any((target > a + 1e-12) & (target < b - 1e-12)))
                 for a, b in zip(t[:-1], t[1:], strict=True)]
        if any(finer):
            return [m if f else np.zeros(0) for m, f in zip(mids, finer, strict=True)]
    return mids


END_TOL = 1e-9  # how far a fixed end may be from the task's end point, and x(1) from x(0)


def boundary_ends(boundary, robot, path) -> tuple[str, tuple[np.ndarray, np.ndarray] | None]:
    """The boundary's kind and, for ``fixed``, its joint start and end configurations —
    checked: 3 finite joint angles each on the task's end points; periodic: a closed task."""
    kind = "free" if boundary is None else boundary.kind
    if kind == "free":
        return kind, None
    if kind == "periodic":
        gap = float(np.linalg.norm(path.x(1.0) - path.x(0.0)))
        if gap > END_TOL:
            raise InputError("boundary", f"periodic needs a closed task path, but x(1) is "
                             f"{gap:.3g} away from x(0)")
        return kind, None
    if kind != "fixed":
        raise InputError("boundary", f"must be free, fixed or periodic, got {kind!r}")
    ends = []
    for key, t in (("start", 0.0), ("end", 1.0)):
        q = getattr(boundary, key)
        q = None if q is None else np.asarray(q, float)
        if q is None or q.shape != (3,) or not np.all(np.isfinite(q)):
            raise InputError(f"boundary.{key}", "fixed needs 3 finite joint angles [rad]")
        err = float(np.linalg.norm(robot.fk(q) - path.x(t)))
        if err > END_TOL:
            raise InputError(f"boundary.{key}", f"configuration is {err:.3g} away from the "
                             "task path's end point; it must satisfy f(q) = x")
        ends.append(q)
    return kind, (ends[0], ends[1])


def _momentum(best_q: Callable[[np.ndarray], np.ndarray], metric: Metric,
              h: float = 1e-6) -> np.ndarray:
    """W_φ φ̇ of a closed path at t = 0 (= t = 1), by one-sided differences at both ends."""
    q = best_q(np.array([0.0, h, 1.0 - h, 1.0]))
    dq = 0.5 * ((q[1] - q[0]) + (q[3] - q[2])) / h
    return metric.W_phi @ joint_to_absolute(dq)


def _cut(cut: LimitCut | None, cells: Cells, t: float) -> Cells:
    """The cells that may hold a configuration within the joint limits (all without)."""
    return cells if cut is None else cut.keep(cells, t)


def _require_cells(cells: Cells, cut: LimitCut | None, t: float) -> None:
    """A whole cover that the limits emptied proves that no configuration at time ``t``
    is within them: an :class:`~pipeline.model.errors.InputError` on ``robot.limits``."""
    if cut is not None and len(cells) == 0:
        raise InputError("robot.limits", f"no configuration on the task at t = {t:.6g} lies "
                         "within the joint limits (every cell of the self-motion cover is "
                         "wholly outside them): no joint path meets the task; widen them")


def _initial_layers(links: np.ndarray, metric: Metric, path, times: np.ndarray,
                    params: CertifyParams, kind: str,
                    ends: tuple[np.ndarray, np.ndarray] | None,
                    cut: LimitCut | None = None) -> list[Layer]:
    """The first level's layers: a cover per time; fixed ends are one point cell each, and a
    periodic task's last layer is a copy of the first (same task point, same cells).
    ``cut``: joint limits, whose wholly outside cells leave each cover."""
    layers = []
    for k, tk in enumerate(times):
        x = path.x(tk)
        if kind == "fixed" and k in (0, len(times) - 1):
            q = ends[0] if k == 0 else ends[1]
            layers.append(Layer(tk, x, Prepared.of(point_cells(joint_to_absolute(q)), metric,
                                                   tk), pinned=True))
        elif kind == "periodic" and k == len(times) - 1:
            layers.append(Layer(tk, layers[0].x, Prepared.of(_mirror(layers[0].cells.cells),
                                                             metric, tk)))
        else:
            cells = _cut(cut, cover(links, metric.W_phi, x, width=params.width,
                                    eps_target=params.eps_initial, s_box=params.s_box), tk)
            _require_cells(cells, cut, tk)
            layers.append(Layer(tk, x, Prepared.of(cells, metric, tk)))
    return layers


def _mirror(cells: Cells) -> Cells:
    """The same cells with come and go floors swapped: a periodic task's first layer seen
    as its last (the floor of a closed path through a cell is the same at both ends)."""
    out = cells.take(np.arange(len(cells)))
    out.hint = out.hint[:, ::-1].copy()
    return out


def _program(layers: list[Layer], metric: Metric, upper: float, kind: str,
             params: CertifyParams, momentum: np.ndarray | None) -> float:
    """The level's dynamic program for the boundary (fixed ends are point-cell layers)."""
    if kind == "periodic":
        return periodic_program(layers, metric, upper, params.groups, momentum)
    return dynamic_program(layers, metric, upper)


def _next_cells(links, metric: Metric, layers: list[Layer], upper: float, kind: str,
                eps_target: float, divide: bool = True,
                cut: LimitCut | None = None) -> list[Cells]:
    """Every layer's survivors, split (unless not ``divide``) and refined to ``eps_target``;
    point cells stay as they are, and a periodic task's last layer stays the copy of its
    first.  ``cut``: joint limits, whose wholly outside children are removed."""
    out = []
    for k, L in enumerate(layers):
        if kind == "periodic" and k == len(layers) - 1:
            out.append(_mirror(out[0]))
            continue
        s = _closed_survivors(L, upper) if kind == "periodic" and k == 0 else \
            _survivors(L, upper)
        out.append(s if L.pinned or not divide else _cut(cut, refine_to(
            links, metric.W_phi, L.x, split(s), eps_target=eps_target), L.t))
    return out


def _stalled(reports: list[LevelReport], upper: float, params: CertifyParams) -> bool:
    """The last space level closed less than ``params.stall_gain`` of the gap before it
    while the gap is still above ``params.stall_gap``: a bound converging to a value well
    below the best cost, the mark of a cheaper basin (worth a repair) rather than of slack."""
    if len(reports) < 3 or reports[-1].kind != "space" or not np.isfinite(upper) \
            or reports[-2].certified <= 0:
        return False  # the first levels only start the bound off
    before, now = reports[-2].certified, reports[-1].certified
    gap = (upper - now) / upper
    return bool(gap > params.stall_gap and now - before < params.stall_gain * (upper - before))


CERTIFY = "bb certify (certified cells of the closed-form self-motions)"


def certify(robot: Manipulator, path, upper: float, params: CertifyParams, *,
            best_q: Callable[[np.ndarray], np.ndarray] | None = None,
            progress: Progress | None = None, boundary=None,
            stop_on_stall: bool = False, limits: JointLimits | None = None) -> Certificate:
    """Certified lower bound on ``min G`` over all joint paths of the task.

    ``upper`` is the best known cost (a path achieving it exists); cells that no path cheaper
    than it can visit are pruned.  ``best_q(t)`` (joint angles of that path, vectorised over
    t) tells where the time grid needs to be fine and gives the tube verdict.  Stops at
    ``params.gap``, ``params.max_levels``, ``params.cell_budget`` (cells summed over levels:
    the same on any machine) or the wall-clock safety net ``params.time_budget_s``.

    ``boundary`` (a task's :class:`~pipeline.model.task.Boundary`, or None: free) restricts the
    paths: ``fixed`` — q(0) ≡ start and q(1) ≡ end (mod 2π per joint), the first and last
    layers are one exact point cell each; ``periodic`` — q(1) ≡ q(0) on a closed task path
    (:func:`periodic_program`; the velocity condition is dropped, which only lowers the
    bound).  ``upper`` must then be the cost of a path meeting the boundary.

    ``limits`` (the task's :class:`~pipeline.model.limits.JointLimits`, or None) restricts the
    paths to those within the joint limits: cells wholly outside them leave every layer
    (:mod:`pipeline.certify.limited`), so the bound holds for every limited path.  Each
    level's ``min(DP, upper)`` stays a bound over them even if ``upper`` is the cost of a
    path outside the limits (a pruned cell only holds paths dearer than ``upper``).
    """
    robot = require_planar_3r(robot, CERTIFY)
    bc, ends = boundary_ends(boundary, robot, path)
    start = time.perf_counter()
    links = np.asarray(robot.links, float)
    drift = getattr(path, "drift", None)
    metric = Metric.of(robot.W, drift)
    say = progress or silent
    cut = None if limits is None else LimitCut(limits, metric.W_phi)
    # A varying 4R orientation: every path pays ½ c ∫ φ̇² besides its shifted chords
    # (pipeline.model.pose.Drift).  The program runs on the chords alone, against the best
    # cost less that floor; reported bounds add it back.
    best_cost = upper
    floor = drift.floor(0.0, 1.0) if drift is not None else 0.0
    upper = best_cost - floor
    best_p = best_q
    if drift is not None and best_q is not None:
        def best_p(t: np.ndarray) -> np.ndarray:  # the best path as the chords see it
            return best_q(t) - drift.shift(t)
    deficit = (ChordDeficit(best_p, robot.W, 8 * params.max_steps)
               if best_q is not None and np.isfinite(upper) else None)
    target = target_grid(deficit, best_cost, params)
    momentum = _momentum(best_p, metric) if bc == "periodic" and best_q is not None else None

    eps_target = params.eps_initial
    layers = _initial_layers(links, metric, path,
                             np.linspace(0.0, 1.0, _first_steps(metric, upper, params) + 1),
                             params, bc, ends, cut)
    removed = 0  # the cut's count when the last level's cells were done
    reports: list[LevelReport] = []
    certified = -np.inf
    gains = None  # the last level's bisection gains, when a stall chose its times
    kind = "initial"
    stop = "max_levels"
    for level in range(params.max_levels):
        _check_images(layers, metric, upper, params)
        raw = _program(layers, metric, upper, bc, params, momentum)
        bound = min(raw, upper)
        improvement = bound - certified
        certified = max(certified, bound)
        ncells = sum(len(L.cells.cells) for L in layers)
        alive = sum(int(np.count_nonzero(L.through() <= upper)) for L in layers)
        now_removed = 0 if cut is None else cut.removed
        reports.append(LevelReport(level, kind, len(layers) - 1, ncells, eps_target,
                                   raw + floor, bound + floor, certified + floor,
                                   time.perf_counter() - start, alive, now_removed - removed))
        removed = now_removed
        gap = _gap(best_cost, certified + floor)
        say(f"levels (at most {params.max_levels}; the last: {kind}, {len(layers) - 1} steps, "
            f"{ncells:,} cells, gap {100 * gap:.3f} %)", done=level + 1,
            total=params.max_levels)  # the gap is duration-free; the bound is not
        if gap <= params.gap:
            stop = "gap"
            break
        if level + 1 >= params.max_levels:
            break
        if stop_on_stall and _stalled(reports, best_cost, params):
            stop = "stalled"
            break
        # the last level's cost, counted (its cells) and timed (its refinement and dynamic
        # program): the next one is predicted to cost growth × that
        if sum(r.cells for r in reports) + params.growth * ncells > params.cell_budget:
            stop = "cell_budget"
            break
        level_s = reports[-1].elapsed_s - (reports[-2].elapsed_s if len(reports) > 1 else 0.0)
        if time.perf_counter() - start + params.growth * level_s > params.time_budget_s:
            stop = "time_budget"
            break
        # refine the time grid once the gap is down to what the grid itself gives away
        # (the best path's chord deficit); without a best path, once splitting cells stalls
        t = np.array([L.t for L in layers])
        cut_before, gains = gains is not None, None
        if deficit is not None:
            spatial = upper - certified > params.time_factor * deficit(t).sum()
            gained = improvement >= params.space_gain * (upper - certified + improvement)
            # after a stalled space level, and again after such a time level that paid
            if spatial and certified > 0 and (kind == "space" and not gained
                                              or cut_before and gained):
                # splitting cells has stalled, yet the best path's own chord deficit is
                # small: the grid is too coarse for the paths the bound still allows
                # (cheap on the grid, dear between its times): bisect where they cut across
                gains = _bisection_gain(layers, metric, robot, path)
                spatial = not np.any(gains > 0)
        else:
            spatial = (kind != "space" or certified <= 0 or improvement
                       >= params.space_gain * (upper - certified + improvement))
        spatial = spatial or len(layers) - 1 >= params.max_steps
        kind = "space" if spatial else "time"
        divide = spatial or gains is None  # a time level of a stall keeps the cells
        if divide:
            eps_target /= 4
        add = ([np.zeros(0)] * (len(t) - 1) if spatial else _new_times(t, target)
               if gains is None else _worst_midpoints(t, gains))
        new = []
        try:
            cells_of = _next_cells(links, metric, layers, upper, bc, eps_target, divide, cut)
            for k, (L, cells) in enumerate(zip(layers, cells_of, strict=True)):
                new.append(Layer(L.t, L.x, Prepared.of(cells, metric, L.t), pinned=L.pinned))
                for tm in add[k] if k < len(add) else ():
                    xm = path.x(tm)
                    mid = _new_time_cells(links, metric, xm, float(tm), L, layers[k + 1],
                                          upper, params, eps_target, cut)
                    new.append(Layer(float(tm), xm, Prepared.of(mid, metric, float(tm))))
        except MemoryError as exc:  # the next level would not fit: the last one's bound holds
            say(f"stopped: {exc}")
            stop = "cell_limit"
            break
        layers = new
    cert = Certificate(best_cost, certified + floor, _gap(best_cost, certified + floor),
                       reports, layers, stop, time.perf_counter() - start, boundary=bc,
                       fixed_ends=ends, limited=cut is not None,
                       limit_removed=removed)
    if best_q is not None and np.isfinite(upper):
        _tube_verdict(cert, robot, path, metric, best_q)
    return cert


def _gap(best_cost: float, certified: float) -> float:
    """(U − L)/U, infinite without a finite positive best cost."""
    return (best_cost - certified) / best_cost if np.isfinite(best_cost) and best_cost > 0 \
        else np.inf


def _point_in(prep: Prepared, phi: np.ndarray, metric: Metric) -> tuple[bool, float]:
    """Whether φ lies in some cell of ``prep`` (capsule test), and the tube's radius about φ."""
    if len(prep.cells) == 0:
        return False, 0.0
    shift = TWO_PI * np.round((prep.centre - phi[None, :]) / TWO_PI)
    y = (phi[None, :] + shift) @ metric.R.T
    d = segment_distance(y, y, prep.p, prep.q)
    inside = bool(np.any(d <= prep.cells.eps + 1e-9))
    far = np.maximum(np.sqrt(((prep.p - y) ** 2).sum(-1)), np.sqrt(((prep.q - y) ** 2).sum(-1)))
    return inside, float((far + prep.cells.eps).max())


def tube_components(prep: Prepared, metric: Metric, tol: float = 1e-9) -> int:
    """Connected pieces of the union of the cells' enclosures (touching counts).

    Candidate pairs come from a k-d tree on the periodic embedding ``z = K φ`` (``‖Δz‖ ≤
    ‖Δφ‖_W`` for the nearest image, so two balls that touch are within the sum of the two
    largest radii in z), instead of all pairs of a layer's cells.  Each candidate is then
    checked exactly, nearest image per coordinate."""
    n = len(prep.cells)
    if n <= 1:
        return n
    z = metric.embed(prep.centre)
    # One large cell (a box round a singular configuration) must not set the search radius
    # of all: with reach = 2·max radius, on-circle seed 13 of the campaign asked for 3.6·10⁸
    # candidate pairs (8 GiB) in a layer of 27,000 cells.  Cells up to the 99th percentile
    # radius search each other with twice that; the larger ones each search all cells with
    # their own radius plus the largest.  Either way a touching pair is a candidate.
    small_r = float(np.quantile(prep.radius, 0.99))
    small = np.flatnonzero(prep.radius <= small_r)
    tree = cKDTree(z[small], boxsize=metric.box)
    pairs = small[tree.query_pairs(2.0 * small_r + tol, output_type="ndarray")]
    parts_a, parts_b = [pairs[:, 0]], [pairs[:, 1]]
    big = np.flatnonzero(prep.radius > small_r)
    if big.size:
        full = cKDTree(z, boxsize=metric.box)
        top = float(prep.radius.max())
        for i, found in zip(big, full.query_ball_point(z[big], prep.radius[big] + top + tol),
                            strict=True):
            other = np.asarray(found, dtype=np.int64)
            other = other[(other != i) & ~((prep.radius[other] > small_r) & (other < i))]
            parts_a.append(np.full(other.size, i, dtype=np.int64))
            parts_b.append(other)
    a, b = np.concatenate(parts_a), np.concatenate(parts_b)
    keep_a, keep_b = [], []
    for lo in range(0, a.size, 1 << 20):  # the exact tests in slices of a million pairs
        sa, sb = a[lo:lo + (1 << 20)], b[lo:lo + (1 << 20)]
        delta = prep.centre[sb] - prep.centre[sa]
        k = np.round(delta / TWO_PI)
        delta -= TWO_PI * k
        near = (np.sqrt(((delta @ metric.R.T) ** 2).sum(-1)) - prep.radius[sa]
                - prep.radius[sb] <= tol)
        sa, sb, k = sa[near], sb[near], k[near]
        image = (-TWO_PI * k) @ metric.R.T  # cell b moved to its image nearest cell a
        d = segment_distance(prep.p[sa], prep.q[sa], prep.p[sb] + image, prep.q[sb] + image)
        touch = d <= prep.cells.eps[sa] + prep.cells.eps[sb] + tol
        keep_a.append(sa[touch])
        keep_b.append(sb[touch])
    a, b = np.concatenate(keep_a), np.concatenate(keep_b)
    graph = coo_matrix((np.ones(a.size), (a, b)), shape=(n, n))
    return int(connected_components(graph, directed=False)[0])


def path_in_tube(cert: Certificate, robot, path, q_of_t: Callable[[np.ndarray], np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per grid time: whether a joint path ``q_of_t`` lies in the tube (its samples pulled
    onto the self-motion first: a spline path is on task only to its tolerance), and the
    tube's farthest point from it.  Every path cheaper than the certificate's best cost must
    be inside at every time."""
    ts = np.array([L.t for L in cert.layers])
    q, _ = newton_project(robot, path.x(ts), q_of_t(ts), tol=1e-13)
    metric = Metric.of(robot.W, getattr(path, "drift", None))
    inside, radius = [], []
    for L, phi in zip(cert.layers, joint_to_absolute(q), strict=True):
        off = metric.offset(L.t)  # the layer's cells are seen shifted (a varying orientation)
        ok, rad = _point_in(L.cells, phi if off is None else phi - off, metric)
        inside.append(ok)
        radius.append(rad)
    return np.array(inside), np.array(radius)


def _tube_verdict(cert: Certificate, robot, path, metric: Metric,
                  best_q: Callable[[np.ndarray], np.ndarray]) -> None:
    """Per time: the tube's connected pieces, whether it holds the best path, its radius."""
    cert.best_inside, cert.tube_radius = path_in_tube(cert, robot, path, best_q)
    cert.tube_components = np.array([tube_components(L.cells, metric) for L in cert.layers])


def chord_cost(t: np.ndarray, q: np.ndarray, W: np.ndarray, drift=None) -> float:
    """Σ ½ Δqᵀ W Δq / Δt of joint samples q (K+1, n) at times t: the discrete cost (a lower
    bound of the cost of any path through these samples, by Cauchy–Schwarz; with a varying
    4R orientation, :func:`~pipeline.kinematics.jointpath.chord_costs`' shifted chords)."""
    return float(np.sum(chord_costs(np.asarray(t, float), q, np.asarray(W, float), drift)))


def cheapest_path(cert: Certificate, robot, path) -> tuple[np.ndarray, np.ndarray]:
    """A joint path along the certificate's cells of least bound: a heuristic seed for new
    deformations where the gap is large — not a bound, and not an optimum.

    At the first grid time: the chord point of least come + go (fixed: the start itself);
    at each next time: the chord point that minimises the exact transition ½‖Δφ‖²_W/Δt from
    the previous point (nearest 2π image) plus that cell's cost-to-go bound (periodic: the
    best start group's, so the path heads back to where it started).  The points are then
    Newton-projected onto the task, unwrapped (consecutive q differ by the nearest 2π
    image) and the ends set to the boundary: fixed, q_0 = start and q_K the image of end
    nearest the path; periodic, q_K the image of q_0 nearest the path (a multiple of 2π
    per joint may remain: the path may wind).  Returns the final grid's times t (K+1,) and
    q (K+1, 3); :func:`chord_cost` gives its discrete cost."""
    metric = Metric.of(robot.W, getattr(path, "drift", None))
    layers = cert.layers
    t = np.array([L.t for L in layers])
    phi = _cell_points(layers, metric)
    q, _ = newton_project(robot, path.x(t), absolute_to_joint(phi))
    shift = np.concatenate([[np.zeros(3)], np.round((q[:-1] - q[1:]) / TWO_PI)])
    q = q + TWO_PI * np.cumsum(shift, axis=0)
    if cert.boundary == "fixed":
        start, end = cert.fixed_ends
        q = q + TWO_PI * np.round((start - q[0]) / TWO_PI)
        q[0] = start
        q[-1] = end + TWO_PI * np.round((q[-1] - end) / TWO_PI)
    elif cert.boundary == "periodic":
        q[-1] = q[0] + TWO_PI * np.round((q[-1] - q[0]) / TWO_PI)
    return t, q


def _cell_points(layers: list[Layer], metric: Metric) -> np.ndarray:
    """The chord points (absolute angles, unwrapped) :func:`cheapest_path` follows: chosen
    by the chords the bound measures (a varying orientation shifts each layer; the points
    returned are the cells' own)."""
    off = np.array([np.zeros(3) if metric.drift is None else metric.offset(L.t)
                    for L in layers])
    phi = np.empty((len(layers), 3))
    phi[0] = _first_point(layers[0]) - off[0]
    for k in range(len(layers) - 1):
        phi[k + 1] = _next_point(phi[k], layers[k + 1], layers[k + 1].t - layers[k].t, metric,
                                 off[k + 1])
    return phi + off


def _seed_go(layer: Layer) -> Bound:
    """The cost-to-go bound :func:`cheapest_path` follows (zero where none is finite)."""
    go = layer.seed_go if layer.seed_go is not None else layer.go
    if go is None or not np.isfinite(go[0]).any():
        n = len(layer.cells.cells)
        return np.zeros(n), np.zeros(n)
    return go


def _first_point(layer: Layer) -> np.ndarray:
    """The chord point of the first layer with the least come + go."""
    (mc, gc), (mg, gg) = layer.come, _seed_go(layer)
    m, g = mc + mg, gc + gg
    m = np.where(np.isfinite(m), m, np.inf)
    if not np.isfinite(m).any():
        m = np.zeros(m.size)
    a = int(np.argmin(m - np.abs(g)))
    lam = -np.sign(g[a])
    c = layer.cells.cells
    return 0.5 * (c.start[a] + c.end[a]) + lam * 0.5 * (c.end[a] - c.start[a])


def _next_point(phi: np.ndarray, layer: Layer, dt: float, metric: Metric,
                offset: np.ndarray | None = None) -> np.ndarray:
    """The chord point of ``layer`` minimising ½‖Δφ‖²_W/dt from φ (nearest 2π image of each
    cell) plus the cell's cost-to-go bound, as an unwrapped continuation of φ (the layer's
    cells seen shifted by ``offset``, as φ is)."""
    m, g = _seed_go(layer)
    c = layer.cells.cells
    half = 0.5 * (c.end - c.start)
    centre = c.centre if offset is None else c.centre - offset
    d = centre - TWO_PI * np.round((centre - phi) / TWO_PI) - phi
    w, u = d @ metric.R.T, half @ metric.R.T
    uu = (u * u).sum(-1)
    mu = np.clip(-((w * u).sum(-1) + dt * g) / np.maximum(uu, 1e-300), -1.0, 1.0)
    r = w + mu[:, None] * u
    val = 0.5 * (r * r).sum(-1) / dt + np.where(np.isfinite(m), m + g * mu, np.inf)
    b = int(np.argmin(val))
    return phi + d[b] + mu[b] * half[b]
