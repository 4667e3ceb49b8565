"""Certified cells of a planar 3R arm's self-motion set, for the lower bound of ``bb certify``.

Planar 3R only: the parametrisations are the closed-form 2R sub-problems of links (l1, l2, l3)
(:class:`~pipeline.model.robots.PlanarThreeR`; :func:`pipeline.certify.bound.certify` is the door).

Work in absolute link angles ``φ = (q1, q1+q2, q1+q2+q3)`` (a unimodular linear map of ``q``,
so 2π images of ``q`` are 2π images of ``φ``, and the cost metric is ``W_φ = Mᵀ W M`` with
``q = M φ``).  The self-motion set at a task point ``x`` is parametrised three ways: by the
absolute angle ``ψ = φ_j`` of link ``j`` (j = 0, 1, 2); the other two links (a, b) then solve a
2R problem ``l_a u(φ_a) + l_b u(φ_b) = x − l_j u(ψ)`` with relative angle
``δ_j = φ_b − φ_a = σ·acos(c_j)``, σ = ±1 the branch.

Along the self-motion, ``dφ_k/dψ_j = D_k / D_j`` with ``D_0 = l2 l3 sin(φ2−φ1)``,
``D_1 = −l1 l3 sin(φ2−φ0)``, ``D_2 = l1 l2 sin(φ1−φ0)`` (the null vector of the Jacobian in
absolute angles).  Parametrisation j folds where ``sin δ_j = 0``; it is used only where
``|sin δ_j| ≥ s``.  Every point of the set has ``max_j |sin δ_j| ≥ μ(x)`` (see
:func:`coverage_threshold`), so with ``s ≤ μ`` the three parametrisations together cover it.

A cell is ``(j, σ, [a, b])``.  Its enclosure is a *capsule*: the chord from ``φ(a)`` to
``φ(b)`` thickened by ``ε`` in the W-norm.  ``ε`` comes from an interval enclosure of
``dφ/dψ`` over the cell (exact range of ``|sin δ_j|`` from the exact range of the 2R distance,
interval sines of the other angle differences over a box that a first derivative bound proves
contains the cell), never from samples: a component whose derivative lies in ``[v_lo, v_hi]``
deviates from its chord by at most ``(b − a)·αβ/(α+β)`` with ``α, β`` the derivative's excess
below and above the chord's slope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * np.pi
PAIRS = ((1, 2), (0, 2), (0, 1))  # the links (a, b) solving the 2R problem of parameter j
KAPPA = (1.0, -1.0, 1.0)  # D_j = KAPPA[j] · l_a l_b · sin δ_j
SAFETY = 1e-12  # absolute inflation of every ε against rounding


def absolute_to_joint(phi: np.ndarray) -> np.ndarray:
    """φ (absolute link angles) -> q (relative joint angles), shape (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    return np.concatenate([phi[..., :1], np.diff(phi, axis=-1)], axis=-1)


def joint_to_absolute(q: np.ndarray) -> np.ndarray:
    return np.cumsum(np.asarray(q, dtype=float), axis=-1)


def absolute_metric(W: np.ndarray) -> np.ndarray:
    """``W_φ = Mᵀ W M`` so that ``½ q̇ᵀ W q̇ = ½ φ̇ᵀ W_φ φ̇``."""
    M = np.array([[1.0, 0, 0], [-1.0, 1, 0], [0, -1.0, 1]])
    return M.T @ np.asarray(W, float) @ M


def coverage_threshold(links: np.ndarray, x: np.ndarray) -> np.ndarray:
    """μ(x): every self-motion configuration at x has ``max_j |sin δ_j| ≥ μ``.

    If all three sines were below s < 1/√2, the cosines of q2, q3, q2+q3 would be within s² of
    signs ε2, ε3, ε2ε3, and ``|x|²`` within ``2(l1l2 + l2l3 + l1l3)s²`` of the coregular value
    ``(l1 + ε2 l2 + ε2ε3 l3)²``.  So ``μ² = min(½, e / (2Σ))`` with e the distance of ``|x|²``
    to the nearest coregular value squared.  Shape: x (..., 2) -> (...).
    """
    l1, l2, l3 = np.asarray(links, float)
    r2 = (np.asarray(x, float) ** 2).sum(-1)
    radii = np.array([l1 + l2 + l3, l1 + l2 - l3, l1 - l2 + l3, l1 - l2 - l3])
    e = np.abs(r2[..., None] - radii**2).min(-1)
    return np.sqrt(np.minimum(0.5, e / (2 * (l1 * l2 + l2 * l3 + l1 * l3))))


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [−π, π)."""
    return np.mod(a + np.pi, TWO_PI) - np.pi


def _cos_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range of cos over [lo, hi] (vectorised)."""
    c0, c1 = np.cos(lo), np.cos(hi)
    cmin, cmax = np.minimum(c0, c1), np.maximum(c0, c1)
    has_max = TWO_PI * np.ceil(lo / TWO_PI) <= hi
    has_min = np.pi + TWO_PI * np.ceil((lo - np.pi) / TWO_PI) <= hi
    return np.where(has_min, -1.0, cmin), np.where(has_max, 1.0, cmax)


def _sin_range(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact range of sin over [lo, hi]."""
    return _cos_range(lo - np.pi / 2, hi - np.pi / 2)


def _geometry(links, x, j):
    """Constants of parameter j at x: the 2R links, A, B, θx of d² = A − B cos(ψ − θx)."""
    links = np.asarray(links, float)
    a, b = PAIRS[j]
    la, lb, lj = links[a], links[b], links[j]
    x = np.asarray(x, float)
    A = x @ x + lj * lj
    B = 2 * lj * np.hypot(x[0], x[1])
    theta = np.arctan2(x[1], x[0])
    return la, lb, lj, A, B, theta


def domain_arcs(links: np.ndarray, x: np.ndarray, j: int, s: float) -> list[tuple[float, float]]:
    """The ψ_j intervals (a ≤ b, b − a ≤ 2π) where ``|sin δ_j| ≥ s`` on the self-motion at x."""
    la, lb, _, A, B, theta = _geometry(links, x, j)
    cs = np.sqrt(max(0.0, 1.0 - s * s))
    d2_lo = la * la + lb * lb - 2 * la * lb * cs
    d2_hi = la * la + lb * lb + 2 * la * lb * cs
    if B < 1e-14:  # x at the base (only when l_j reaches nothing else): d² = A for every ψ
        return [(theta - np.pi, theta + np.pi)] if d2_lo <= A <= d2_hi else []
    c_lo, c_hi = (A - d2_hi) / B, (A - d2_lo) / B  # cos(ψ − θx) ∈ [c_lo, c_hi]
    if c_lo > 1 or c_hi < -1:
        return []
    a_lo = float(np.arccos(min(1.0, c_hi)))  # |ψ − θx| ∈ [a_lo, a_hi]
    a_hi = float(np.arccos(max(-1.0, c_lo)))
    if a_lo <= 0.0 and a_hi >= np.pi:
        return [(theta - np.pi, theta + np.pi)]
    if a_lo <= 0.0:
        return [(theta - a_hi, theta + a_hi)]
    if a_hi >= np.pi:
        return [(theta + a_lo, theta + TWO_PI - a_lo)]
    return [(theta - a_hi, theta - a_lo), (theta + a_lo, theta + a_hi)]


def configurations(links: np.ndarray, x: np.ndarray, j: np.ndarray, sigma: np.ndarray,
                   psi: np.ndarray) -> np.ndarray:
    """Absolute angles φ (N, 3) of parameter values psi (N,) with parametrisation j (N,) and
    branch sigma (N,); NaN where out of reach."""
    links = np.asarray(links, float)
    j = np.asarray(j, int)
    sigma = np.asarray(sigma, float)
    psi = np.asarray(psi, float)
    x = np.asarray(x, float)
    out = np.full(psi.shape + (3,), np.nan)
    for jj, (a, b) in enumerate(PAIRS):
        m = j == jj
        if not np.any(m):
            continue
        la, lb, lj = links[a], links[b], links[jj]
        p = psi[m]
        r = x[None, :] - lj * np.stack([np.cos(p), np.sin(p)], axis=-1)
        c = ((r**2).sum(-1) - la * la - lb * lb) / (2 * la * lb)
        delta = sigma[m] * np.arccos(np.clip(c, -1.0, 1.0))
        phi_a = np.arctan2(r[:, 1], r[:, 0]) - np.arctan2(lb * np.sin(delta),
                                                          la + lb * np.cos(delta))
        phi = np.empty(p.shape + (3,))
        phi[:, jj] = p
        phi[:, a] = phi_a
        phi[:, b] = phi_a + delta
        phi[np.abs(c) > 1 + 1e-12] = np.nan
        out[m] = phi
    return out


@dataclass
class Cells:
    """Cells (one row each) with their capsule enclosures in absolute angles.

    ``start``/``end`` are the chord's ends φ(a), φ(b) (N, 3); ``eps`` the W-norm thickness;
    the cell lies in ``{start + λ (end − start) : λ ∈ [0, 1]} ⊕ B_W(eps)``.
    """

    j: np.ndarray  # 0, 1, 2: the parameter's link; BOX: a box around a singular configuration
    sigma: np.ndarray  # branch ±1 (boxes: 0)
    a: np.ndarray  # parameter interval (boxes: q2 interval)
    b: np.ndarray
    a2: np.ndarray  # boxes: q3 interval (parameter cells: 0)
    b2: np.ndarray
    start: np.ndarray
    end: np.ndarray
    eps: np.ndarray
    # the derivative enclosure of the cell, kept for tests (N, 3) each
    dlo: np.ndarray
    dhi: np.ndarray
    hint: np.ndarray  # (N, 2) a caller's lower bounds carried from parent to children (0)

    def __len__(self) -> int:
        return int(self.a.size)

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.start + self.end)

    def take(self, idx: np.ndarray) -> Cells:
        return Cells(*(getattr(self, f)[idx] for f in _FIELDS))

    @staticmethod
    def concat(parts: list[Cells]) -> Cells:
        if not parts:
            return empty_cells()
        return Cells(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


    @property
    def spec(self) -> Spec:
        return Spec(self.j, self.sigma, self.a, self.b, self.a2, self.b2, self.hint)


_FIELDS = ("j", "sigma", "a", "b", "a2", "b2", "start", "end", "eps", "dlo", "dhi", "hint")
_SPEC = ("j", "sigma", "a", "b", "a2", "b2", "hint")
BOX = 3
POINT = 4  # an exact configuration (a fixed end): a zero-length chord, never split


def point_cells(phi: np.ndarray) -> Cells:
    """Cells that are single configurations φ (N, 3): fixed start or end configurations.

    The chord has zero length and ε = ``SAFETY`` (rounding only): the cell holds exactly the
    given configuration (and, like every cell, its 2π images).  Nothing encloses or splits
    them (:func:`split` refuses), so they stay exact through every refinement."""
    phi = np.atleast_2d(np.asarray(phi, float))
    n = len(phi)
    z, z3 = np.zeros(n), np.zeros((n, 3))
    return Cells(np.full(n, POINT), z, z, z, z, z, phi.copy(), phi.copy(), np.full(n, SAFETY),
                 z3, z3.copy(), np.zeros((n, 2)))


@dataclass
class Spec:
    """Cells to enclose: (j, σ, [a, b]) parameter cells and (BOX, 0, q2 ∈ [a, b],
    q3 ∈ [a2, b2]) boxes."""

    j: np.ndarray
    sigma: np.ndarray
    a: np.ndarray
    b: np.ndarray
    a2: np.ndarray
    b2: np.ndarray
    hint: np.ndarray

    def take(self, idx: np.ndarray) -> Spec:
        return Spec(*(getattr(self, f)[idx] for f in _SPEC))

    def repeat(self, k: int) -> Spec:
        return Spec(*(np.repeat(getattr(self, f), k, axis=0) for f in _SPEC))

    @staticmethod
    def concat(parts: list[Spec]) -> Spec:
        return Spec(*(np.concatenate([getattr(p, f) for p in parts]) for f in _SPEC))


def empty_cells() -> Cells:
    z = np.zeros(0)
    z3 = np.zeros((0, 3))
    return Cells(np.zeros(0, int), z, z, z, z, z, z3, z3, z, z3, z3, np.zeros((0, 2)))


def _interval_div(nlo, nhi, dlo, dhi):
    """[nlo, nhi] / [dlo, dhi] for denominators of one sign (no zero inside)."""
    c = np.stack([nlo / dlo, nlo / dhi, nhi / dlo, nhi / dhi])
    return c.min(0), c.max(0)


def _derivative_enclosure(links, j, dj_lo, dj_hi, box_lo, box_hi):
    """Interval enclosure of dφ/dψ_j = D_k / D_j (N, 3) over a box of φ (N, 3), with D_j's
    exact range [dj_lo, dj_hi]."""
    l1, l2, l3 = links
    coef = np.array([l2 * l3, -l1 * l3, l1 * l2])
    diffs = {0: (2, 1), 1: (2, 0), 2: (1, 0)}  # D_k = coef_k sin(φ_u − φ_v)
    lo = np.empty(box_lo.shape)
    hi = np.empty(box_lo.shape)
    for k, (u, v) in diffs.items():
        slo, shi = _sin_range(box_lo[:, u] - box_hi[:, v], box_hi[:, u] - box_lo[:, v])
        own = j == k  # the parameter's own link: dφ_j/dψ_j = 1 exactly
        nlo, nhi = coef[k] * slo, coef[k] * shi
        nlo, nhi = np.minimum(nlo, nhi), np.maximum(nlo, nhi)
        dlo, dhi = _interval_div(nlo, nhi, dj_lo, dj_hi)
        lo[:, k] = np.where(own, 1.0, dlo)
        hi[:, k] = np.where(own, 1.0, dhi)
    return lo, hi


def _enclose_params(links: np.ndarray, W_phi: np.ndarray, x: np.ndarray, j: np.ndarray,
                    sigma: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[Cells, np.ndarray]:
    """Capsule enclosures of parameter cells (j, σ, [a, b]) at task point x.

    Returns the cells and a boolean mask of the rows that are valid (the 2R pair stays off
    its fold, ``sin δ_j ≠ 0``, over the whole interval); invalid rows must be split or
    dropped by the caller.
    """
    links = np.asarray(links, float)
    j = np.asarray(j, int)
    sigma = np.asarray(sigma, float)
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    n = a.size
    pair = np.asarray(PAIRS)[j]  # (n, 2): the 2R links of each cell's parametrisation
    la, lb, lj = links[pair[:, 0]], links[pair[:, 1]], links[j]
    x = np.asarray(x, float)
    A = x @ x + lj * lj
    B = 2 * lj * np.hypot(x[0], x[1])
    theta = np.arctan2(x[1], x[0])
    cmin, cmax = _cos_range(a - theta, b - theta)
    d2_lo, d2_hi = A - B * cmax, A - B * cmin
    c_lo = (d2_lo - la * la - lb * lb) / (2 * la * lb)
    c_hi = (d2_hi - la * la - lb * lb) / (2 * la * lb)
    valid = (c_lo >= -1.0) & (c_hi <= 1.0)
    c_lo, c_hi = np.clip(c_lo, -1, 1), np.clip(c_hi, -1, 1)
    s_min = np.sqrt(np.maximum(0.0, 1.0 - np.maximum(c_lo**2, c_hi**2)))
    s_max = np.where((c_lo <= 0) & (c_hi >= 0), 1.0,
                     np.sqrt(np.maximum(0.0, 1.0 - np.minimum(c_lo**2, c_hi**2))))
    valid &= s_min > 1e-9
    kappa = np.asarray(KAPPA)[j] if n else np.zeros(0)
    sgn = kappa * sigma
    dj_a = sgn * la * lb * np.where(valid, s_min, 1.0)
    dj_b = sgn * la * lb * s_max
    dj_lo, dj_hi = np.minimum(dj_a, dj_b), np.maximum(dj_a, dj_b)

    psi = np.concatenate([a, 0.5 * (a + b), b])
    rep = lambda v: np.concatenate([v, v, v])  # noqa: E731
    phi = configurations(links, x, rep(j), rep(sigma), psi).reshape(3, n, 3)
    p_a, p_m, p_b = phi
    valid &= np.all(np.isfinite(phi), axis=(0, 2))
    h = 0.5 * (b - a)

    # first derivative bound |D_k| ≤ |coef_k| -> a box that contains the cell
    coef = np.array([links[1] * links[2], links[0] * links[2], links[0] * links[1]])
    crude = coef[None, :] / np.minimum(np.abs(dj_lo), np.abs(dj_hi))[:, None]
    crude[np.arange(n), j] = 1.0
    # the continuous lift through φ(m): each coordinate moves less than π over a half cell,
    # so the nearest 2π image of φ(a), φ(b) relative to φ(m) is the lift (else split)
    valid &= np.all(h[:, None] * crude < np.pi, axis=1)
    p_a = p_m + _wrap(p_a - p_m)
    p_b = p_m + _wrap(p_b - p_m)
    box_lo = np.where(valid[:, None], p_m - h[:, None] * crude, 0.0)
    box_hi = np.where(valid[:, None], p_m + h[:, None] * crude, 0.0)
    for _ in range(2):  # enclosure over the box, then a tighter box from it, and again
        dlo, dhi = _derivative_enclosure(links, j, dj_lo, dj_hi, box_lo, box_hi)
        bound = np.maximum(np.abs(dlo), np.abs(dhi))
        box_lo = np.maximum(box_lo, p_m - h[:, None] * bound)
        box_hi = np.minimum(box_hi, p_m + h[:, None] * bound)
    dlo, dhi = _derivative_enclosure(links, j, dj_lo, dj_hi, box_lo, box_hi)

    width = (b - a)[:, None]
    slope = np.where(width > 0, (p_b - p_a) / np.where(width > 0, width, 1.0), 0.0)
    dlo, dhi = np.minimum(dlo, slope), np.maximum(dhi, slope)  # mean value theorem (rounding)
    alpha, beta = slope - dlo, dhi - slope
    tot = alpha + beta
    dev = np.where(tot > 0, width * alpha * beta / np.where(tot > 0, tot, 1.0), 0.0)
    eps = np.sqrt(np.einsum("ni,ij,nj->n", dev, np.abs(W_phi), dev))
    eps = eps * (1 + 1e-9) + SAFETY
    zero = np.zeros(n)
    cells = Cells(j, sigma, a, b, zero, zero, np.where(valid[:, None], p_a, 0.0),
                  np.where(valid[:, None], p_b, 0.0), np.where(valid, eps, np.inf), dlo, dhi,
                  np.zeros((n, 2)))
    return cells, valid


def _enclose_boxes(links: np.ndarray, W_phi: np.ndarray, x: np.ndarray, q2lo, q2hi, q3lo,
                   q3hi) -> tuple[Cells, np.ndarray, np.ndarray]:
    """Enclosures of the self-motion points with q2 ∈ [q2lo, q2hi], q3 ∈ [q3lo, q3hi].

    Interval arithmetic: ``|x|²`` must lie in the range of ``|v(q2, q3)|²`` (else the box is
    empty), and ``q1 = angle(x) − angle(v)`` with ``v = (l1 + l2 c2 + l3 c23, l2 s2 + l3 s23)``
    ranges over the corners' angles (atan2 is monotone in each coordinate on a rectangle off
    the axis it cuts).  The cell is the box's centre with ε the W-norm of its half-widths.
    Returns cells, ``ok`` and ``empty`` masks (neither: split the box).
    """
    l1, l2, l3 = np.asarray(links, float)
    n = q2lo.size
    c2 = _cos_range(q2lo, q2hi)
    c3 = _cos_range(q3lo, q3hi)
    c23 = _cos_range(q2lo + q3lo, q2hi + q3hi)
    s2 = _sin_range(q2lo, q2hi)
    s23 = _sin_range(q2lo + q3lo, q2hi + q3hi)
    base = l1 * l1 + l2 * l2 + l3 * l3
    r2lo = base + 2 * (l1 * l2 * c2[0] + l2 * l3 * c3[0] + l1 * l3 * c23[0])
    r2hi = base + 2 * (l1 * l2 * c2[1] + l2 * l3 * c3[1] + l1 * l3 * c23[1])
    x = np.asarray(x, float)
    r2 = float(x @ x)
    empty = (r2 < r2lo - 1e-12) | (r2 > r2hi + 1e-12)
    vx = (l1 + l2 * c2[0] + l3 * c23[0], l1 + l2 * c2[1] + l3 * c23[1])
    vy = (l2 * s2[0] + l3 * s23[0], l2 * s2[1] + l3 * s23[1])
    pos, neg = vx[0] > 0, vx[1] < 0
    ok = ~empty & (pos | neg)
    sx = np.where(neg, -1.0, 1.0)
    corners = np.stack([np.arctan2(sx * vy[i], sx * vx[k]) for i in (0, 1) for k in (0, 1)])
    ang_lo = corners.min(0) + np.where(neg, np.pi, 0.0)
    ang_hi = corners.max(0) + np.where(neg, np.pi, 0.0)
    theta = np.arctan2(x[1], x[0])
    lo = np.stack([theta - ang_hi, q2lo, q3lo], axis=-1)
    hi = np.stack([theta - ang_lo, q2hi, q3hi], axis=-1)
    centre_q = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    M_inv = np.tril(np.ones((3, 3)))  # φ = M⁻¹ q
    W_q = M_inv.T @ W_phi @ M_inv  # ‖Δq‖_W = ‖Δφ‖_{W_φ}
    eps = np.sqrt(np.einsum("ni,ij,nj->n", half, np.abs(W_q), half)) * (1 + 1e-9) + SAFETY
    centre = joint_to_absolute(centre_q)
    zero3 = np.zeros((n, 3))
    cells = Cells(np.full(n, BOX), np.zeros(n), q2lo, q2hi, q3lo, q3hi, centre, centre.copy(),
                  np.where(ok, eps, np.inf), zero3, zero3, np.zeros((n, 2)))
    return cells, ok, empty


def enclose(links: np.ndarray, W_phi: np.ndarray, x: np.ndarray, spec: Spec
            ) -> tuple[Cells, np.ndarray, np.ndarray]:
    """Enclosures of any cells; returns cells (in ``spec``'s order), ``ok`` and ``empty``."""
    box = spec.j == BOX
    out = empty_cells()
    ok = np.zeros(spec.a.size, bool)
    empty = np.zeros(spec.a.size, bool)
    parts, order = [], []
    if np.any(~box):
        i = np.flatnonzero(~box)
        c, v = _enclose_params(links, W_phi, x, spec.j[i], spec.sigma[i], spec.a[i], spec.b[i])
        parts.append(c)
        order.append(i)
        ok[i] = v
    if np.any(box):
        i = np.flatnonzero(box)
        c, v, e = _enclose_boxes(links, W_phi, x, spec.a[i], spec.b[i], spec.a2[i], spec.b2[i])
        parts.append(c)
        order.append(i)
        ok[i], empty[i] = v, e
    if parts:
        out = Cells.concat(parts).take(np.argsort(np.concatenate(order), kind="stable"))
        out.hint = spec.hint.copy()
    return out, ok, empty


def split(cells: Cells | Spec) -> Spec:
    """Children of every cell: parameter intervals halved, boxes quartered."""
    sp = cells.spec if isinstance(cells, Cells) else cells
    if np.any(sp.j == POINT):
        raise ValueError("point cells are exact configurations: they are never split")
    box = sp.j == BOX
    p = sp.take(np.flatnonzero(~box))
    mid = 0.5 * (p.a + p.b)
    kid = p.repeat(2)
    kid.a, kid.b = np.stack([p.a, mid], 1).reshape(-1), np.stack([mid, p.b], 1).reshape(-1)
    kids = [kid]
    bx = sp.take(np.flatnonzero(box))
    if bx.a.size:
        m2, m3 = 0.5 * (bx.a + bx.b), 0.5 * (bx.a2 + bx.b2)
        lo2 = np.stack([bx.a, bx.a, m2, m2], 1).reshape(-1)
        hi2 = np.stack([m2, m2, bx.b, bx.b], 1).reshape(-1)
        lo3 = np.stack([bx.a2, m3, bx.a2, m3], 1).reshape(-1)
        hi3 = np.stack([m3, bx.b2, m3, bx.b2], 1).reshape(-1)
        kid = bx.repeat(4)
        kid.a, kid.b, kid.a2, kid.b2 = lo2, hi2, lo3, hi3
        kids.append(kid)
    return Spec.concat(kids)


def cover(links: np.ndarray, W_phi: np.ndarray, x: np.ndarray, *, width: float,
          eps_target: float, s_cap: float = 0.5, s_box: float = 0.05,
          max_cells: int = 2_000_000) -> Cells:
    """Cells covering the whole self-motion set at x: parameter cells at most ``width`` wide
    where ``|sin δ_j| ≥ s``, and — when x is so close to a coregular value that
    ``μ(x) < s_box`` — boxes ``|sin q2|, |sin q3| ≤ s_box`` around the singular
    configurations; all split until ``eps ≤ eps_target``."""
    mu = float(coverage_threshold(links, x))
    s = min(mu, s_cap) * (1 - 1e-6) if mu >= s_box else s_box
    parts = []
    for j in range(3):
        for lo, hi in domain_arcs(links, x, j, s):
            k = max(1, int(np.ceil((hi - lo) / width)))
            e = lo + (hi - lo) * np.arange(k + 1) / k
            for sigma in (1.0, -1.0):
                z = np.zeros(k)
                parts.append(Spec(np.full(k, j), np.full(k, sigma), e[:-1], e[1:], z, z,
                                  np.zeros((k, 2))))
    if mu < s_box:
        a = float(np.arcsin(s_box)) * (1 + 1e-9)
        for c2 in (0.0, np.pi):
            for c3 in (0.0, np.pi):
                parts.append(Spec(np.array([BOX]), np.zeros(1), np.array([c2 - a]),
                                  np.array([c2 + a]), np.array([c3 - a]), np.array([c3 + a]),
                                  np.zeros((1, 2))))
    if not parts:
        return empty_cells()
    return refine_to(links, W_phi, x, Spec.concat(parts), eps_target=eps_target,
                     max_cells=max_cells)


def refine_to(links, W_phi, x, spec: Spec, *, eps_target: float, min_width: float = 1e-12,
              max_cells: int = 2_000_000) -> Cells:
    """Enclose the cells, splitting every one whose ε exceeds ``eps_target`` (or that cannot
    be enclosed yet) until it fits; empty boxes are dropped.  A cell that cannot be enclosed
    even at ``min_width`` would leave a hole in the cover, so that is an error."""
    done: list[Cells] = []
    total = 0
    while spec.a.size:
        cells, ok, empty = enclose(links, W_phi, x, spec)
        keep = ok & (cells.eps <= eps_target)
        narrow = (spec.b - spec.a) <= min_width
        if np.any(narrow & ~ok & ~empty):
            raise RuntimeError(f"self-motion cover at x = {x} cannot enclose a cell")
        keep |= ok & narrow
        done.append(cells.take(np.flatnonzero(keep)))
        total += int(keep.sum())
        again = ~keep & ~empty
        if total + 4 * int(again.sum()) > max_cells:
            raise MemoryError(f"more than {max_cells} cells needed at x = {x}")
        spec = split(spec.take(np.flatnonzero(again)))
    return Cells.concat(done)
