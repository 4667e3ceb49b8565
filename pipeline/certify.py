"""A certified lower bound on the global optimum (``bb certify``).

For any joint path and times t_0 < … < t_T, Cauchy–Schwarz on each interval gives
``G ≥ Σ_k ½ ‖q(t_{k+1}) − q(t_k)‖²_W / Δt_k``.  Every q(t_k) lies in some cell of a cover of
the self-motion set of x(t_k) (:mod:`pipeline.cells`: a chord thickened by ε), so dynamic
programming over cells with free start and end bounds G from below for *every* path, in any
homotopy class.  Each cell carries an affine bound ``m + g·λ`` of the cost to come (and to
go) along its chord, which keeps the slack second order in the cell size (:func:`relax`).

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

from .cells import TWO_PI, Cells, absolute_metric, cover, joint_to_absolute, refine_to, split
from .params import CertifyParams
from .selfmotion import newton_project

Progress = Callable[[str], None]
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

    @staticmethod
    def of(W: np.ndarray) -> Metric:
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
        return Metric(Wp, np.linalg.cholesky(Wp).T, lmin, K, box)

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
    def of(cells: Cells, metric: Metric) -> Prepared:
        half = 0.5 * (cells.end - cells.start)
        centre = cells.centre
        return Prepared(cells, centre, cells.start @ metric.R.T, cells.end @ metric.R.T,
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


@dataclass
class Layer:
    """The cells at one time of the grid, with affine cost-to-come and cost-to-go bounds
    ``m + g·λ`` along each cell's chord (λ ∈ [−1, 1])."""

    t: float
    x: np.ndarray
    cells: Prepared
    come: tuple[np.ndarray, np.ndarray] | None = None
    go: tuple[np.ndarray, np.ndarray] | None = None

    def through(self) -> np.ndarray:
        """Lower bound of the cost of any path through each cell: min over λ of come + go,
        or the inherited floors' sum if larger."""
        (mc, gc), (mg, gg) = self.come, self.go
        return np.maximum(mc + mg - np.abs(gc + gg), self.cells.cells.hint.sum(axis=1))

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


def _check_images(layers: list[Layer], metric: Metric, upper: float) -> None:
    """:func:`relax` takes the nearest 2π image and its 26 neighbours; any image beyond is
    ≥ 3π − 2e away in a coordinate.  Make sure that alone costs more than ``upper``."""
    ext = max(float(L.cells.extent.max(initial=0.0)) for L in layers)
    eps = max(float(L.cells.cells.eps.max(initial=0.0)) for L in layers)
    dt = float(np.diff([L.t for L in layers]).max())
    far = _beyond_neighbours(metric, ext, eps)
    if far <= 0 or 0.5 * far**2 / dt <= upper:
        raise ValueError(f"time steps too coarse for the best known cost {upper:.6g}: "
                         "raise params.certify.steps")


def _first_steps(metric: Metric, upper: float, params: CertifyParams) -> int:
    """``params.steps``, doubled while a jump to a far 2π image (≥ 3π − 2 rad in a
    coordinate, for cells up to 1 rad long) could cost less than ``upper`` in one step."""
    steps = params.steps
    far = _beyond_neighbours(metric, 1.0, 0.0)
    while np.isfinite(upper) and 0.5 * far**2 * steps <= upper and steps < params.max_steps:
        steps *= 2
    return steps


def dynamic_program(layers: list[Layer], metric: Metric, upper: float) -> float:
    """Fill come/go of every layer (free start and end); return the raw bound.

    Each cell's ``hint`` holds cost-to-come and cost-to-go floors inherited from its parent
    cell (a coarser level's valid bounds on a superset; 0 at first, as costs are ≥ 0).  At
    the last time a bound weaker than its hint is replaced by the hint, so a level's bound
    (the minimum there) never ends below the one it refines.  Both passes skip transitions
    that the other direction's bounds show cannot stay below ``upper``."""
    n0 = len(layers[0].cells.cells)
    layers[0].come = (np.zeros(n0), np.zeros(n0))
    for k in range(len(layers) - 1):
        dt = layers[k + 1].t - layers[k].t
        layers[k + 1].come = relax(layers[k].cells, *layers[k].come, layers[k + 1].cells, dt,
                                   metric, upper, src_rest=layers[k].cells.cells.hint[:, 1],
                                   dst_rest=layers[k + 1].cells.cells.hint[:, 1])
    layers[-1].come = _at_least(layers[-1].come, layers[-1].cells.cells.hint[:, 0])
    last = layers[-1].cells.cells
    layers[-1].go = (np.zeros(len(last)), np.zeros(len(last)))
    for k in range(len(layers) - 2, -1, -1):
        dt = layers[k + 1].t - layers[k].t
        layers[k].go = relax(layers[k + 1].cells, *layers[k + 1].go, layers[k].cells, dt,
                             metric, upper, src_rest=layers[k + 1].come_floor(),
                             dst_rest=layers[k].come_floor())
    return float(_floor(layers[-1].come).min(initial=np.inf))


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


def _new_time_cells(links, metric, x, t, before: Layer, after: Layer, upper: float,
                    params: CertifyParams, eps_target: float) -> Cells:
    """Cells at a new time between two layers: from a coarse cover, keep those a path cheaper
    than ``upper`` can pass (come of ``before`` + transition, transition + go of ``after``),
    split them, and repeat until ``eps_target``.  Their hints: these come and go floors."""
    eps = params.eps_initial
    cells = cover(links, metric.W_phi, x, width=params.width, eps_target=eps,
                  s_box=params.s_box)
    while True:
        prep = Prepared.of(cells, metric)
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
        cells = refine_to(links, metric.W_phi, x, split(cells), eps_target=eps)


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
        d = np.diff(self.best_q(t), axis=0)
        chord = 0.5 * np.einsum("ni,ij,nj->n", d, self.W, d) / np.diff(t)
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
        order = np.argsort(-d, kind="stable")
        share = np.cumsum(d[order])
        worst = order[:int(np.searchsorted(share, 0.5 * share[-1])) + 1]
        t = np.sort(np.concatenate([t, 0.5 * (t[worst] + t[worst + 1])]))
    return t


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


def certify(robot, path, upper: float, params: CertifyParams, *,
            best_q: Callable[[np.ndarray], np.ndarray] | None = None,
            progress: Progress | None = None) -> Certificate:
    """Certified lower bound on ``min G`` over all joint paths of the task.

    ``upper`` is the best known cost (a path achieving it exists); cells that no path cheaper
    than it can visit are pruned.  ``best_q(t)`` (joint angles of that path, vectorised over
    t) tells where the time grid needs to be fine and gives the tube verdict.  Stops at
    ``params.gap``, ``params.time_budget_s`` or ``params.max_levels``.
    """
    if len(robot.links) != 3:
        raise ValueError("certify covers the self-motions of planar 3R arms only")
    start = time.perf_counter()
    links = np.asarray(robot.links, float)
    metric = Metric.of(robot.W)
    say = progress or (lambda _m: None)
    deficit = (ChordDeficit(best_q, robot.W, 8 * params.max_steps)
               if best_q is not None and np.isfinite(upper) else None)
    target = target_grid(deficit, upper, params)

    eps_target = params.eps_initial
    layers = [Layer(tk, path.x(tk), Prepared.of(
        cover(links, metric.W_phi, path.x(tk), width=params.width, eps_target=eps_target,
              s_box=params.s_box), metric))
        for tk in np.linspace(0.0, 1.0, _first_steps(metric, upper, params) + 1)]
    reports: list[LevelReport] = []
    certified = -np.inf
    kind = "initial"
    stop = "max_levels"
    for level in range(params.max_levels):
        _check_images(layers, metric, upper)
        raw = dynamic_program(layers, metric, upper)
        bound = min(raw, upper)
        improvement = bound - certified
        certified = max(certified, bound)
        ncells = sum(len(L.cells.cells) for L in layers)
        alive = sum(int(np.count_nonzero(L.through() <= upper)) for L in layers)
        reports.append(LevelReport(level, kind, len(layers) - 1, ncells, eps_target, raw,
                                   bound, certified, time.perf_counter() - start, alive))
        gap = (upper - certified) / upper if np.isfinite(upper) and upper > 0 else np.inf
        say(f"level {level} ({kind}): {len(layers) - 1} steps, {ncells:,} cells, "
            f"bound {certified:.8g}, gap {100 * gap:.3f} %")
        if gap <= params.gap:
            stop = "gap"
            break
        if level + 1 >= params.max_levels:
            break
        # the last level's cost: its refinement and its dynamic program
        level_s = reports[-1].elapsed_s - (reports[-2].elapsed_s if len(reports) > 1 else 0.0)
        if time.perf_counter() - start + params.growth * level_s > params.time_budget_s:
            stop = "time_budget"
            break
        # refine the time grid once the gap is down to what the grid itself gives away
        # (the best path's chord deficit); without a best path, once splitting cells stalls
        t = np.array([L.t for L in layers])
        if deficit is not None:
            spatial = upper - certified > params.time_factor * deficit(t).sum()
        else:
            spatial = (kind != "space" or certified <= 0 or improvement
                       >= params.space_gain * (upper - certified + improvement))
        spatial = spatial or len(layers) - 1 >= params.max_steps
        kind = "space" if spatial else "time"
        eps_target /= 4
        survivors = [_survivors(L, upper) for L in layers]
        add = [np.zeros(0)] * (len(t) - 1) if spatial else _new_times(t, target)
        new = []
        for k, (L, s) in enumerate(zip(layers, survivors, strict=True)):
            cells = refine_to(links, metric.W_phi, L.x, split(s), eps_target=eps_target)
            new.append(Layer(L.t, L.x, Prepared.of(cells, metric)))
            for tm in add[k] if k < len(add) else ():
                xm = path.x(tm)
                mid = _new_time_cells(links, metric, xm, float(tm), L, layers[k + 1], upper,
                                      params, eps_target)
                new.append(Layer(float(tm), xm, Prepared.of(mid, metric)))
        layers = new
    gap = (upper - certified) / upper if np.isfinite(upper) and upper > 0 else np.inf
    cert = Certificate(upper, certified, gap, reports, layers, stop,
                       time.perf_counter() - start)
    if best_q is not None and np.isfinite(upper):
        _tube_verdict(cert, robot, path, metric, best_q)
    return cert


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
    """Connected pieces of the union of the cells' enclosures (touching counts)."""
    n = len(prep.cells)
    if n <= 1:
        return n
    rows, cols = [], []
    step = max(1, 1_000_000 // n)
    for i0 in range(0, n, step):
        ia = np.arange(i0, min(n, i0 + step))
        delta = prep.centre[None, :, :] - prep.centre[ia, None, :]
        k = np.round(delta / TWO_PI)
        delta -= TWO_PI * k
        ball = np.sqrt(((delta @ metric.R.T) ** 2).sum(-1)) - prep.radius[ia, None] \
            - prep.radius[None, :]
        ai, bi = np.nonzero(ball <= tol)
        shift = (-TWO_PI * k[ai, bi]) @ metric.R.T
        a_idx = ia[ai]
        d = segment_distance(prep.p[a_idx], prep.q[a_idx], prep.p[bi] - shift,
                             prep.q[bi] - shift)
        touch = d <= prep.cells.eps[a_idx] + prep.cells.eps[bi] + tol
        rows.append(a_idx[touch])
        cols.append(bi[touch])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    return int(connected_components(graph, directed=False)[0])


def path_in_tube(cert: Certificate, robot, path, q_of_t: Callable[[np.ndarray], np.ndarray]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per grid time: whether a joint path ``q_of_t`` lies in the tube (its samples pulled
    onto the self-motion first: a spline path is on task only to its tolerance), and the
    tube's farthest point from it.  Every path cheaper than the certificate's best cost must
    be inside at every time."""
    ts = np.array([L.t for L in cert.layers])
    q, _ = newton_project(robot, path.x(ts), q_of_t(ts), tol=1e-13)
    metric = Metric.of(robot.W)
    inside, radius = [], []
    for L, phi in zip(cert.layers, joint_to_absolute(q), strict=True):
        ok, rad = _point_in(L.cells, phi, metric)
        inside.append(ok)
        radius.append(rad)
    return np.array(inside), np.array(radius)


def _tube_verdict(cert: Certificate, robot, path, metric: Metric,
                  best_q: Callable[[np.ndarray], np.ndarray]) -> None:
    """Per time: the tube's connected pieces, whether it holds the best path, its radius."""
    cert.best_inside, cert.tube_radius = path_in_tube(cert, robot, path, best_q)
    cert.tube_components = np.array([tube_components(L.cells, metric) for L in cert.layers])
