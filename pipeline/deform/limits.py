"""Joint limits in the path deformation: bounds on each node's self-motion parameter and the
spline's largest excursion past a limit.

A node moves only along its self-motion, u ↦ q_i(u), with simple bounds lo_i ≤ u ≤ hi_i
(eq. 13).  Joint limits (:class:`~pipeline.model.limits.JointLimits`) clip those bounds to
the stretch of the self-motion around the node that lies inside the limits
(:func:`inside_bounds`); a node outside them gets the nearest such stretch, so the
optimiser's first step pulls it in.  Inside nodes do not make an inside spline: between two
nodes the spline can swing past a bound, so :func:`spline_violation` finds the spline's
largest violation per interval exactly — at the extremes of every limited row, a cubic
between knots, and on a dense mesh — for the caller to add nodes there.

Pure arithmetic; no I/O.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.interpolate import PPoly

from pipeline.model.limits import JointLimits


def inside_bounds(limits: JointLimits, t: np.ndarray, u: np.ndarray, q: np.ndarray,
                  Q: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  at: Callable[[np.ndarray], np.ndarray], movable: np.ndarray,
                  iterations: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (k,) on the nodes' self-motion parameters within [lo, hi] and inside the limits.

    ``u`` (k, S) are increasing samples of each node's self-motion, ``q`` (k, S, n) its
    configurations there, ``Q`` (k, n) the nodes (at u = 0), ``t`` (k,) their times and
    ``at(u)`` the self-motions' configurations (k, n) at parameters u (k,).  A node inside
    the limits keeps the connected stretch around u = 0 that is inside; a node outside gets
    the stretch of the nearest inside sample (none within [lo, hi]: it stays where it is).
    Each end is found by bisection on ``at`` between the last sample inside and the first
    outside, so the bound itself is inside.  Nodes not ``movable`` keep their bounds."""
    k, S = u.shape
    r = np.arange(k)
    ins = np.asarray(limits.inside(q, t[:, None]))
    node_in = np.asarray(limits.inside(Q, t))
    dist = np.where(ins, np.abs(u), np.inf)
    near = np.argmin(dist, axis=1)
    reachable = node_in | np.isfinite(dist[r, near])
    anchor = np.where(node_in, 0.0, u[r, near])
    idx = np.arange(S)
    below = np.where(~ins & (u < anchor[:, None]), idx, -1).max(axis=1)
    above = np.where(~ins & (u > anchor[:, None]), idx, S).min(axis=1)
    lo_cross = _bisect(limits, t, at, u[r, np.maximum(below, 0)],
                       np.minimum(u[r, np.clip(below + 1, 0, S - 1)], anchor), iterations)
    hi_cross = _bisect(limits, t, at, u[r, np.minimum(above, S - 1)],
                       np.maximum(u[r, np.clip(above - 1, 0, S - 1)], anchor), iterations)
    new_lo = np.maximum(lo, np.where(below >= 0, lo_cross, -np.inf))
    new_hi = np.minimum(hi, np.where(above < S, hi_cross, np.inf))
    stuck = ~reachable | (new_lo > new_hi)
    new_lo = np.where(stuck, 0.0, new_lo)
    new_hi = np.where(stuck, 0.0, new_hi)
    return np.where(movable, new_lo, lo), np.where(movable, new_hi, hi)


def _bisect(limits: JointLimits, t: np.ndarray, at: Callable[[np.ndarray], np.ndarray],
            outside: np.ndarray, inside: np.ndarray, iterations: int) -> np.ndarray:
    """Per node, the boundary of the limits between parameters ``outside`` and ``inside``
    (k,), from the inside: a parameter whose configuration ``at`` is inside."""
    a, b = outside.astype(float), inside.astype(float)
    for _ in range(iterations):
        m = 0.5 * (a + b)
        ok = np.asarray(limits.inside(at(m), t))
        a, b = np.where(ok, a, m), np.where(ok, m, b)
    return b


def spline_violation(limits: JointLimits, sp: PPoly, t: np.ndarray, Q: np.ndarray,
                     factor: int) -> tuple[np.ndarray, np.ndarray]:
    """How far the spline ``sp`` through nodes (t, Q) goes past the limits: the largest
    violation on each interval between nodes (k − 1,) and at each node (k,), 0 where inside.

    Each limited row is a piecewise cubic of t (plus φ(t) for a 4R arm's last joint with a
    varying orientation, itself a cubic spline), so a small violation peaks at a root of its
    derivative: those roots, the node times and a mesh ``factor``× denser than the nodes are
    checked (the mesh catches a row that swings across a whole gap)."""
    cand = [np.linspace(t[0], t[-1], factor * (len(t) - 1) + 1), t]
    for k in range(limits.count):
        cand.append(_row_extremes(limits, sp, k, t[0], t[-1]))
    tc = np.concatenate(cand)
    over = _violation(limits, sp(tc), tc)
    which = np.clip(np.searchsorted(t, tc, side="right") - 1, 0, len(t) - 2)
    between = np.zeros(len(t) - 1)
    np.maximum.at(between, which, over)
    return between, _violation(limits, Q, t)


def _violation(limits: JointLimits, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """max(0, −slack): how far configurations (N, n) at times (N,) are past a limit."""
    slack = limits.slack(q, t)
    return np.where(slack < 0, -slack, 0.0)


def _row_extremes(limits: JointLimits, sp: PPoly, k: int, t0: float, t1: float) -> np.ndarray:
    """Times in [t0, t1] where row k's value a_k·q(t) + b_k(t) along ``sp`` is stationary."""
    row = sp.c @ limits.rows[k].astype(float)  # (4, pieces): a_k·q(t) is a cubic spline too
    pp = PPoly(row, sp.x, extrapolate=False)
    phi = limits.phi
    if limits.shifted is not None and limits.shifted[k] and isinstance(phi, PPoly):
        x = np.union1d(sp.x, phi.x[(phi.x > t0) & (phi.x < t1)])
        pp = PPoly(_coefficients(pp, x) + _coefficients(phi, x), x, extrapolate=False)
    roots = pp.derivative().roots(discontinuity=False, extrapolate=False)
    return roots[(roots >= t0) & (roots <= t1)]


def _coefficients(pp: PPoly, x: np.ndarray) -> np.ndarray:
    """A cubic PPoly's coefficients (4, len(x) − 1) on finer breakpoints ``x`` (Taylor at
    each piece's left end: exact for pieces that are cubics on each new piece)."""
    left = x[:-1]
    return np.stack([pp(left, 3) / 6, pp(left, 2) / 2, pp(left, 1), pp(left)])
