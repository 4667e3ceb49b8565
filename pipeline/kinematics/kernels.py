"""Compiled kernels of the innermost loops of path deformation and planning.

Tracing node self-motions (:func:`pipeline.kinematics.selfmotion.trace_fixed`), Newton
projection onto the task (:func:`pipeline.kinematics.selfmotion.newton_project`), the resolved
rates of eq. (2) (:func:`pipeline.kinematics.planner.qdot`) and the nearest point of a traced
self-motion (:func:`pipeline.kinematics.selfmotion.nearest_on_many`) ran as numpy on small
arrays, one step at a time: most of Steps 3–5's time was the per-call overhead of those small
operations (issue #13's profile).  Here each row runs its own loop in compiled code, with the
same formulas as the numpy code (forward kinematics, the weighted pseudoinverse of eq. 3 with
its 2×2 inverse in closed form, the null vector J₁ × J₂ of eq. 7, cubic Hermite
interpolation); results agree with it to rounding (``tests/kinematics/test_kernels.py``).

The kinematic kernels know one robot: :class:`~pipeline.model.robots.PlanarArm` with three
links; :func:`arm_arrays` says whether a robot is one (anything else takes the numpy path).
The nearest-point kernel needs only the weight matrix.  No I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pipeline.model.robots import PlanarArm

TWO_PI = 2.0 * np.pi


def arm_arrays(robot: object) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(links, W, W⁻¹) of a 3-link :class:`~pipeline.model.robots.PlanarArm` (exactly that
    class: a subclass may change its kinematics), None for any other robot."""
    if type(robot) is not PlanarArm or robot.links.size != 3:
        return None
    return robot.links, robot.W, robot.W_inv


@njit(cache=True, error_model="numpy", inline="always")
def _fk(links, q0, q1, q2):  # pragma: no cover - compiled
    p1 = q0
    p2 = p1 + q1
    p3 = p2 + q2
    x = links[0] * np.cos(p1) + links[1] * np.cos(p2) + links[2] * np.cos(p3)
    y = links[0] * np.sin(p1) + links[1] * np.sin(p2) + links[2] * np.sin(p3)
    return x, y


@njit(cache=True, error_model="numpy", inline="always")
def _jac(links, q, J):  # pragma: no cover - compiled
    p1 = q[0]
    p2 = p1 + q[1]
    p3 = p2 + q[2]
    s3, c3 = links[2] * np.sin(p3), links[2] * np.cos(p3)
    s2, c2 = s3 + links[1] * np.sin(p2), c3 + links[1] * np.cos(p2)
    J[0, 0] = -(s2 + links[0] * np.sin(p1))
    J[1, 0] = c2 + links[0] * np.cos(p1)
    J[0, 1], J[1, 1] = -s2, c2
    J[0, 2], J[1, 2] = -s3, c3


@njit(cache=True, error_model="numpy")
def _project_row(links, Winv, x0, x1, q, tol, max_iter, J, WiJt):  # pragma: no cover
    """Newton on one row in place (the loop of ``newton_project``); its final task error."""
    fx, fy = _fk(links, q[0], q[1], q[2])
    r0, r1 = x0 - fx, x1 - fy
    err = np.sqrt(r0 * r0 + r1 * r1)
    for _ in range(max_iter):
        if not err > tol:  # NaN stops too, as in numpy
            break
        _jac(links, q, J)
        for i in range(3):
            for k in range(2):
                s = 0.0
                for j in range(3):
                    s += Winv[i, j] * J[k, j]
                WiJt[i, k] = s
        a = J[0, 0] * WiJt[0, 0] + J[0, 1] * WiJt[1, 0] + J[0, 2] * WiJt[2, 0]
        b = J[0, 0] * WiJt[0, 1] + J[0, 1] * WiJt[1, 1] + J[0, 2] * WiJt[2, 1]
        c = J[1, 0] * WiJt[0, 0] + J[1, 1] * WiJt[1, 0] + J[1, 2] * WiJt[2, 0]
        d = J[1, 0] * WiJt[0, 1] + J[1, 1] * WiJt[1, 1] + J[1, 2] * WiJt[2, 1]
        det = a * d - b * c
        i00, i01, i10, i11 = d / det, -b / det, -c / det, a / det
        y0 = i00 * r0 + i01 * r1
        y1 = i10 * r0 + i11 * r1
        for i in range(3):
            q[i] += WiJt[i, 0] * y0 + WiJt[i, 1] * y1
        fx, fy = _fk(links, q[0], q[1], q[2])
        r0, r1 = x0 - fx, x1 - fy
        err = np.sqrt(r0 * r0 + r1 * r1)
    return err


@njit(cache=True, error_model="numpy")
def project(links, Winv, x, q, tol, max_iter):  # pragma: no cover - compiled
    """``newton_project`` for rows q (N, 3) and targets x (N, 2): the projected rows (a new
    array) and their task errors."""
    out = q.copy()
    err = np.empty(q.shape[0])
    J = np.empty((2, 3))
    WiJt = np.empty((3, 2))
    for n in range(q.shape[0]):
        err[n] = _project_row(links, Winv, x[n, 0], x[n, 1], out[n], tol, max_iter, J, WiJt)
    return out, err


@njit(cache=True, error_model="numpy", inline="always")
def _null_aligned(links, W, q, ref, J, out):  # pragma: no cover - compiled
    """The W-unit null vector at q, signed to agree with ``ref`` in the W inner product."""
    _jac(links, q, J)
    out[0] = J[0, 1] * J[1, 2] - J[0, 2] * J[1, 1]
    out[1] = J[0, 2] * J[1, 0] - J[0, 0] * J[1, 2]
    out[2] = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]
    nn = 0.0
    dot = 0.0
    for i in range(3):
        for j in range(3):
            nn += out[i] * W[i, j] * out[j]
            dot += out[i] * W[i, j] * ref[j]
    norm = np.sqrt(nn)
    s = np.sign(dot)  # NaN stays NaN, as in numpy
    if s == 0:
        s = 1.0
    for i in range(3):
        out[i] = s * out[i] / norm


@njit(cache=True, error_model="numpy")
def trace(links, W, Winv, x, q0, direction, hs, tol, max_iter):  # pragma: no cover
    """The stepping loop of ``trace_fixed``: every row (x (N, 2), q0 and direction (N, 3))
    takes the steps ``hs`` (midpoint predictor along the aligned null vector, Newton
    corrector).  Returns arc lengths ψ (N, S), configurations and unit tangents along the
    direction of travel (N, S, 3)."""
    N, S = q0.shape[0], hs.size + 1
    qs = np.empty((N, S, 3))
    tang = np.empty((N, S, 3))
    ps = np.zeros((N, S))
    J = np.empty((2, 3))
    WiJt = np.empty((3, 2))
    n1 = np.empty(3)
    n2 = np.empty(3)
    prev = np.empty(3)
    mid = np.empty(3)
    qn = np.empty(3)
    for r in range(N):
        for i in range(3):
            qs[r, 0, i] = q0[r, i]
            prev[i] = direction[r, i]
        for j in range(hs.size):
            h = hs[j]
            q = qs[r, j]
            _null_aligned(links, W, q, prev, J, n1)
            for i in range(3):
                mid[i] = q[i] + 0.5 * h * n1[i]
            _null_aligned(links, W, mid, n1, J, n2)
            for i in range(3):
                qn[i] = q[i] + h * n2[i]
            _project_row(links, Winv, x[r, 0], x[r, 1], qn, tol, max_iter, J, WiJt)
            dd = 0.0
            for i in range(3):
                for k in range(3):
                    dd += (qn[i] - q[i]) * W[i, k] * (qn[k] - q[k])
            d = np.sqrt(dd)
            for i in range(3):
                prev[i] = (qn[i] - q[i]) / max(d, 1e-300)
                qs[r, j + 1, i] = qn[i]
            ps[r, j + 1] = ps[r, j] + d
        for j in range(S):  # unit tangents, signed along the travel (np.gradient's chords)
            lo, hi = max(j - 1, 0), min(j + 1, S - 1)
            for i in range(3):
                mid[i] = qs[r, hi, i] - qs[r, lo, i]
            _null_aligned(links, W, qs[r, j], mid, J, n1)
            for i in range(3):
                tang[r, j, i] = n1[i]
    return ps, qs, tang


@njit(cache=True, error_model="numpy")
def resolved_rates(links, Winv, q, xd, pref):  # pragma: no cover - compiled
    """Eq. (2), q̇ = J†ẋ + q̇_N − J†(J q̇_N), for rows q (N, 3), ẋ (N, 2) and q̇_N (N, 3)
    (zeros: the weighted minimum-norm motion)."""
    out = np.empty_like(q)
    J = np.empty((2, 3))
    WiJt = np.empty((3, 2))
    for n in range(q.shape[0]):
        _jac(links, q[n], J)
        for i in range(3):
            for k in range(2):
                s = 0.0
                for j in range(3):
                    s += Winv[i, j] * J[k, j]
                WiJt[i, k] = s
        a = J[0, 0] * WiJt[0, 0] + J[0, 1] * WiJt[1, 0] + J[0, 2] * WiJt[2, 0]
        b = J[0, 0] * WiJt[0, 1] + J[0, 1] * WiJt[1, 1] + J[0, 2] * WiJt[2, 1]
        c = J[1, 0] * WiJt[0, 0] + J[1, 1] * WiJt[1, 0] + J[1, 2] * WiJt[2, 0]
        d = J[1, 0] * WiJt[0, 1] + J[1, 1] * WiJt[1, 1] + J[1, 2] * WiJt[2, 1]
        det = a * d - b * c
        # the task-space rate left for J†: ẋ − J q̇_N
        r0 = xd[n, 0] - (J[0, 0] * pref[n, 0] + J[0, 1] * pref[n, 1] + J[0, 2] * pref[n, 2])
        r1 = xd[n, 1] - (J[1, 0] * pref[n, 0] + J[1, 1] * pref[n, 1] + J[1, 2] * pref[n, 2])
        y0 = (d * r0 - b * r1) / det
        y1 = (-c * r0 + a * r1) / det
        for i in range(3):
            out[n, i] = WiJt[i, 0] * y0 + WiJt[i, 1] * y1 + pref[n, i]
    return out


@njit(cache=True, error_model="numpy", inline="always")
def _wrap(a):  # pragma: no cover - compiled
    return np.pi - (np.pi - a) % TWO_PI


@njit(cache=True, error_model="numpy")
def _hermite(knots, q, d, x, out, dout):  # pragma: no cover - compiled
    """The cubic Hermite spline through (knots, q, d) and its derivative at x (scipy's
    interval rule: the last interval is closed)."""
    K = knots.size
    j = np.searchsorted(knots, x, side="right") - 1
    j = min(max(j, 0), K - 2)
    h = knots[j + 1] - knots[j]
    s = (x - knots[j]) / h
    s2, s3 = s * s, s * s * s
    for i in range(q.shape[1]):
        p0, p1, m0, m1 = q[j, i], q[j + 1, i], h * d[j, i], h * d[j + 1, i]
        out[i] = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0
                  + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1)
        dout[i] = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0
                   + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h


@njit(cache=True, error_model="numpy")
def nearest(knots, pq, pd, closed, shift, W, q, iterations):  # pragma: no cover - compiled
    """``nearest_on_many`` on a path sampled at arc lengths ``knots`` (K,) with configurations
    ``pq`` and unit tangents ``pd`` (K, n): per row of q (N, n), the nearest sample (W-distance
    mod 2π), then Newton steps on the squared distance within its two neighbouring intervals;
    the refined point where it is nearer.  Returns ψ (N,) and the distances (N,)."""
    N, n = q.shape
    K = knots.size
    L = knots[K - 1]
    psi_out = np.empty(N)
    dist_out = np.empty(N)
    at = np.empty(n)
    der = np.empty(n)
    off = np.empty(n)
    for r in range(N):
        best, bi = np.inf, 0
        for k in range(K):
            for i in range(n):
                off[i] = _wrap(pq[k, i] - q[r, i])
            dd = 0.0
            for i in range(n):
                for j in range(n):
                    dd += off[i] * W[i, j] * off[j]
            dk = np.sqrt(dd)
            if dk < best:  # the first of equal distances, as argmin
                best, bi = dk, k
        psi = knots[bi]
        lo, hi = knots[max(bi - 1, 0)], knots[min(bi + 1, K - 1)]
        for _ in range(iterations):
            _on_path(knots, pq, pd, closed, shift, L, psi, at, der)
            num = 0.0
            den = 0.0
            for i in range(n):
                off[i] = _wrap(at[i] - q[r, i])
            for i in range(n):
                for j in range(n):
                    num += off[i] * W[i, j] * der[j]
                    den += der[i] * W[i, j] * der[j]
            psi = min(max(psi - num / max(den, 1e-300), lo), hi)
        _on_path(knots, pq, pd, closed, shift, L, psi, at, der)
        for i in range(n):
            off[i] = _wrap(at[i] - q[r, i])
        dd = 0.0
        for i in range(n):
            for j in range(n):
                dd += off[i] * W[i, j] * off[j]
        d = np.sqrt(dd)
        if d < best:
            psi_out[r], dist_out[r] = psi, d
        else:
            psi_out[r], dist_out[r] = knots[bi], best
    return psi_out, dist_out


@njit(cache=True, error_model="numpy", inline="always")
def _on_path(knots, pq, pd, closed, shift, L, psi, at, der):  # pragma: no cover - compiled
    """q(ψ) and dq/dψ of a traced path as :class:`SelfMotionPath` evaluates them (a closed
    manifold continues with its 2π shift; ψ is clipped to [0, L] otherwise)."""
    if closed:
        turns = np.floor(psi / L)
        _hermite(knots, pq, pd, psi - turns * L, at, der)
        for i in range(at.size):
            at[i] += turns * shift[i]
        m = psi % L
        if m != psi - turns * L:  # derivative: ψ mod L (as SelfMotionPath.derivative)
            tmp = np.empty(at.size)
            _hermite(knots, pq, pd, min(max(m, 0.0), L), tmp, der)
    else:
        _hermite(knots, pq, pd, min(max(psi, 0.0), L), at, der)


@njit(cache=True, error_model="numpy")
def frame_eval(grid, q, d, u, curvature):  # pragma: no cover - compiled
    """``_Frame.eval`` of path deformation: node i's cubic Hermite self-motion on its grid
    ``grid[i]`` (k, S) with values q and slopes d (k, S, n), at u[i] — the cell guessed from
    the mean spacing and moved at most twice, as the numpy code does.  Returns q(u), dq/du and
    (with ``curvature``; zeros otherwise) d²q/du²."""
    k, S = grid.shape
    n = q.shape[2]
    out = np.empty((k, n))
    dout = np.empty((k, n))
    ddout = np.zeros((k, n))
    for i in range(k):
        h_mean = (grid[i, S - 1] - grid[i, 0]) / (S - 1)
        j = min(max(int((u[i] - grid[i, 0]) / h_mean), 0), S - 2)
        for _ in range(2):
            if grid[i, j] > u[i]:
                j = max(j - 1, 0)
            if grid[i, j + 1] < u[i]:
                j = min(j + 1, S - 2)
        u0, u1 = grid[i, j], grid[i, j + 1]
        h = u1 - u0
        s = (u[i] - u0) / (u1 - u0)
        s2, s3 = s * s, s * s * s
        for c in range(n):
            p0, p1 = q[i, j, c], q[i, j + 1, c]
            m0, m1 = h * d[i, j, c], h * d[i, j + 1, c]
            out[i, c] = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0
                         + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1)
            dout[i, c] = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0
                          + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
            if curvature:
                ddout[i, c] = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (6 - 12 * s) * p1
                               + (6 * s - 2) * m1) / (h * h)
    return out, dout, ddout
