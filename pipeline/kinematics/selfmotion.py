"""Self-motion paths (Section 4.4, eqs. 7–8): arc-length tracing with Newton correction.

A self-motion path is the set of configurations that hold the end effector at one task point.
It is traced by stepping along the W-unit null vector ``W^{-1/2} n̂`` (eq. 7) and pulling each
predicted sample back onto f(q) = x with Newton–Raphson on the weighted pseudoinverse; the arc
length of a step is its W-norm (eq. 8).  The samples become a cubic Hermite spline in arc
length ψ, whose derivatives are the exact null vectors at the samples.

Tracing is batched: many self-motions (different task points, start configurations or
directions) advance together, one vectorised step at a time, each stopping on its own
condition (closed loop, singular end point reached, or arc-length budget spent).

Joint angles live in the covering space (never wrapped): a manifold that closes only modulo
2π records its ``shift`` q(L) − q(0), a multiple of 2π per joint.

Generic (any :class:`~pipeline.model.robots.Manipulator`) except three planar-3R-only helpers
of Step 1, the certificate and the grid DP: :func:`singular_directions` and
:func:`trace_branches` (the second-order term of a planar arm's kinematics, a
:class:`~pipeline.model.robots.PlanarThreeR`) and :func:`analytic_configurations` (closed-form
inverse kinematics from the three link lengths).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from pipeline.kinematics import kernels
from pipeline.model.robots import Manipulator, PlanarThreeR

TWO_PI = 2.0 * np.pi


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles to (−π, π]."""
    return np.pi - np.mod(np.pi - a, TWO_PI)


def torus_distance(robot: Manipulator, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """W-norm distance between configurations modulo 2π in every joint."""
    return robot.w_norm(wrap(np.asarray(a) - np.asarray(b)))


def newton_project(robot: Manipulator, x: np.ndarray, q: np.ndarray, *, tol: float = 1e-12,
                   max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Pull configurations onto f(q) = x with weighted-minimum-norm Newton steps.

    Returns the projected configurations and their task errors |x − f(q)|.
    """
    q = np.array(q, dtype=float, copy=True)
    x = np.broadcast_to(x, q.shape[:-1] + (robot.task_dim,))
    arm = kernels.arm_arrays(robot)
    if arm is not None:  # the same loop, compiled (kernels)
        flat, err = kernels.project(arm[0], arm[2], np.ascontiguousarray(x.reshape(-1, 2)),
                                      np.ascontiguousarray(q.reshape(-1, 3)), float(tol),
                                      int(max_iter))
        return flat.reshape(q.shape), err.reshape(q.shape[:-1])
    err = np.linalg.norm(x - robot.fk(q), axis=-1)
    for _ in range(max_iter):
        active = err > tol
        if not np.any(active):
            break
        qa = q[active]
        r = x[active] - robot.fk(qa)
        q[active] = qa + np.einsum("nij,nj->ni", robot.pinv(qa), r)
        err[active] = np.linalg.norm(x[active] - robot.fk(q[active]), axis=-1)
    return q, err


@dataclass
class SelfMotionPath:
    """A traced self-motion path q(ψ) with its arc-length samples.

    ``kind`` is ``"manifold"`` for a closed self-motion manifold (q(L) = q(0) + shift) and
    ``"branch"`` for a bifurcation branch, an open path from a singular configuration back to
    it (possibly to a 2π image, recorded in ``shift``).
    """

    t: float
    x: np.ndarray
    psi: np.ndarray
    q: np.ndarray
    tangent: np.ndarray
    kind: str
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    max_error: float = 0.0
    _spline: CubicHermiteSpline | None = field(default=None, repr=False)
    _dspline: object | None = field(default=None, repr=False)  # its derivative, built once

    @property
    def length(self) -> float:
        return float(self.psi[-1])

    @property
    def closed(self) -> bool:
        return self.kind == "manifold"

    def spline(self) -> CubicHermiteSpline:
        if self._spline is None:
            self._spline = CubicHermiteSpline(self.psi, self.q, self.tangent, axis=0)
        return self._spline

    def at(self, psi: np.ndarray | float) -> np.ndarray:
        """q(ψ); a closed manifold extends periodically with its 2π shift."""
        psi = np.asarray(psi, dtype=float)
        if not self.closed:
            return self.spline()(np.clip(psi, 0.0, self.length))
        turns = np.floor(psi / self.length)
        return self.spline()(psi - turns * self.length) + turns[..., None] * self.shift

    def derivative(self, psi: np.ndarray | float) -> np.ndarray:
        """dq/dψ (W-unit up to interpolation error)."""
        psi = np.asarray(psi, dtype=float)
        if self.closed:
            psi = np.mod(psi, self.length)
        if self._dspline is None:
            self._dspline = self.spline().derivative()
        return self._dspline(np.clip(psi, 0.0, self.length))


def _null_aligned(robot: Manipulator, q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """W-unit null vectors at q, signed to agree (in the W inner product) with ``ref``."""
    n = robot.null_vector(q)
    s = np.sign(np.einsum("ni,ij,nj->n", n, robot.W, ref))
    s[s == 0] = 1.0
    return n * s[:, None]


def trace_batch(
    robot: Manipulator,
    x: np.ndarray,
    q0: np.ndarray,
    direction: np.ndarray,
    *,
    step: float,
    max_length: np.ndarray | float = np.inf,
    targets: np.ndarray | None = None,
    close: bool = False,
    tol: float = 1e-12,
    max_steps: int = 100_000,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """Trace N self-motions at once from ``q0`` (N, 3) along ``direction`` (N, 3).

    Each row stops when (a) ``close`` and it returns to its start modulo 2π, (b) it reaches its
    ``targets`` row modulo 2π (the singular end of a bifurcation branch), or (c) its arc length
    reaches ``max_length`` (the last step is shortened to land exactly on it).

    Returns per row ``(psi, q, tangent, max_task_error)`` with ψ from 0.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    q0 = np.atleast_2d(np.asarray(q0, dtype=float))
    N = q0.shape[0]
    x = np.broadcast_to(x, (N, 2))
    max_length = np.broadcast_to(np.asarray(max_length, dtype=float), (N,)).copy()
    prev_dir = np.atleast_2d(np.asarray(direction, dtype=float)).copy()
    q = q0.copy()
    psi = np.zeros(N)
    hist_q, hist_psi = [q0.copy()], [np.zeros(N)]  # one (N, n) array per step
    count = np.ones(N, dtype=int)  # regular samples kept per row
    final_q = np.full_like(q0, np.nan)  # goal reached (a 2π image of it), if any
    err_max = np.zeros(N)
    done = np.zeros(N, dtype=bool)
    for _ in range(max_steps):
        act = np.flatnonzero(~done)
        if act.size == 0:
            break
        # Arrival: the goal (start of a loop, or singular end of a branch) is within reach of
        # the current sample; it becomes the next sample, or replaces a current sample that
        # sits almost on top of it, so no chord exceeds 1.5 steps or shrinks below 0.3.
        if targets is not None or close:
            goal = q0[act] if close else targets[act]
            gap = torus_distance(robot, q[act], goal)
            arrive = (gap < 1.5 * step) & (psi[act] > 3 * step)
            if np.any(arrive):
                rows = act[arrive]
                final_q[rows] = goal[arrive] + TWO_PI * np.round(
                    (q[rows] - goal[arrive]) / TWO_PI)
                drop = (gap[arrive] < 0.3 * step) & (count[rows] > 2)
                count[rows[drop]] -= 1
                done[rows] = True
                act = act[~arrive]
                if act.size == 0:
                    continue
        qa, xa = q[act], x[act]
        h = np.minimum(step, max_length[act] - psi[act])
        n1 = _null_aligned(robot, qa, prev_dir[act])
        n2 = _null_aligned(robot, qa + 0.5 * h[:, None] * n1, n1)  # midpoint predictor
        q_new, err = newton_project(robot, xa, qa + h[:, None] * n2, tol=tol)
        dpsi = robot.w_norm(q_new - qa)
        err_max[act] = np.maximum(err_max[act], err)
        prev_dir[act] = (q_new - qa) / np.maximum(dpsi, 1e-300)[:, None]
        q[act] = q_new
        psi[act] += dpsi
        count[act] += 1
        hist_q.append(q.copy())
        hist_psi.append(psi.copy())
        done[act[h >= max_length[act] - (psi[act] - dpsi) - 1e-15]] = True
    all_q = np.stack(hist_q, axis=1)  # (N, steps + 1, n)
    all_psi = np.stack(hist_psi, axis=1)
    # a row's samples are its first count[i] entries (a finished row stops being updated, and
    # a dropped sample is the last one); then the goal, if it arrived at one
    results = []
    for i in range(N):
        qs = all_q[i, : count[i]]
        ps = all_psi[i, : count[i]]
        if not np.isnan(final_q[i, 0]):
            ps = np.append(ps, ps[-1] + robot.w_norm(final_q[i] - qs[-1]))
            qs = np.vstack([qs, final_q[i]])
        tang = robot.null_vector(qs) if robot.dof == 3 else np.zeros_like(qs)
        # Orient tangents along the direction of travel; at singular ends use the chord.
        chord = np.gradient(qs, axis=0)
        sgn = np.sign(np.einsum("ni,ij,nj->n", tang, robot.W, chord))
        bad = ~np.isfinite(tang).all(axis=1) | (sgn == 0)
        tang = tang * np.where(sgn == 0, 1.0, sgn)[:, None]
        if np.any(bad):
            tang[bad] = chord[bad] / np.maximum(robot.w_norm(chord[bad]), 1e-300)[:, None]
        results.append((ps, qs, tang, float(err_max[i])))
    return results


def trace_fixed(robot: Manipulator, x: np.ndarray, q0: np.ndarray, direction: np.ndarray, *,
                step: float, length: float, tol: float = 1e-12
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trace N self-motions for exactly ``length`` of arc length each, as rectangular arrays.

    Every row takes the same number of steps (the last one shortened), so the result is
    ψ (N, S), q (N, S, n) and unit tangents along the direction of travel (N, S, n): the
    fast path for the many short self-motions of path deformation.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    q = np.atleast_2d(np.asarray(q0, dtype=float)).copy()
    N = len(q)
    n_steps = int(np.ceil(length / step - 1e-9))
    hs = np.full(n_steps, step)
    hs[-1] = length - step * (n_steps - 1)
    prev = np.atleast_2d(np.asarray(direction, dtype=float)).copy()
    arm = kernels.arm_arrays(robot)
    if arm is not None:  # the same steps, compiled (kernels)
        return kernels.trace(*arm, np.ascontiguousarray(np.broadcast_to(x, (N, 2))),
                               np.ascontiguousarray(q), np.ascontiguousarray(prev), hs,
                               float(tol), 30)
    qs = np.empty((N, n_steps + 1, q.shape[1]))
    ps = np.zeros((N, n_steps + 1))
    qs[:, 0] = q
    for j, h in enumerate(hs):
        n1 = _null_aligned(robot, q, prev)
        n2 = _null_aligned(robot, q + 0.5 * h * n1, n1)
        q_new, _ = newton_project(robot, x, q + h * n2, tol=tol)
        d = robot.w_norm(q_new - q)
        prev = (q_new - q) / np.maximum(d, 1e-300)[:, None]
        q = q_new
        qs[:, j + 1] = q
        ps[:, j + 1] = ps[:, j] + d
    return ps, qs, _travel_tangents(robot, qs)


def _travel_tangents(robot: Manipulator, qs: np.ndarray) -> np.ndarray:
    """Unit null vectors along traced rows qs (N, S, n), signed along the direction of travel."""
    tang = robot.null_vector(qs)
    chord = np.gradient(qs, axis=1)
    sgn = np.sign(np.einsum("nsi,ij,nsj->ns", tang, robot.W, chord))
    tang *= np.where(sgn == 0, 1.0, sgn)[..., None]
    return tang


def singular_directions(robot: PlanarThreeR, q_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two tangent lines of the self-motion crossing at a singular configuration.

    At a kinematic singularity J has rank one; the self-motion through it is the zero set of the
    second-order term uᵀ f along the two-dimensional null space of J (u spans the left null
    space).  For a coregular (hyperbolic) point that quadratic form is indefinite, and its two
    null lines are the feasible directions of finite self-motion.  Returns two W-unit vectors
    d1, d2 (each up to sign); d1 is signed so its first non-negligible entry is positive.
    """
    q_s = np.asarray(q_s, dtype=float)
    # Null space of J in joint space: right singular vectors beyond rank one.
    B = np.linalg.svd(robot.jacobian(q_s))[2][1:].T  # (3, 2)
    M = B.T @ _second_order_form(robot, q_s) @ B
    a, b, c = M[0, 0], M[0, 1], M[1, 1]
    disc = b * b - a * c
    if disc <= 0:
        raise ValueError("singular configuration is not a hyperbolic (coregular) point")
    if abs(a) > abs(c):
        roots = [np.array([(-b + sgn * np.sqrt(disc)) / a, 1.0]) for sgn in (1, -1)]
    else:
        roots = [np.array([1.0, (-b + sgn * np.sqrt(disc)) / c]) for sgn in (1, -1)]
    dirs = []
    for r in roots:
        d = B @ r
        d = d / robot.w_norm(d)
        k = int(np.argmax(np.abs(d) > 1e-9))
        dirs.append(d if d[k] > 0 else -d)
    return dirs[0], dirs[1]


def trace_branches(
    robot: PlanarThreeR, x: np.ndarray, q_s: np.ndarray, *, step: float, first_step: float,
    tol: float = 1e-12,
) -> list[list[SelfMotionPath]]:
    """The two bifurcation branches of the coregular self-motion through each singular q_s.

    ``x`` (M, 2) and ``q_s`` (M, 3) are M coregular task points and their singular
    configurations, traced together.  Branch 0 leaves along +d1, branch 1 along −d1 (opposite
    rays of one tangent line always belong to different lobes of the figure eight); each is
    traced until it returns to the singularity, which is the first and last sample of both.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    q_s = np.atleast_2d(np.asarray(q_s, dtype=float))
    M = len(q_s)
    d1 = np.array([singular_directions(robot, q)[0] for q in q_s])
    dirs = np.concatenate([d1, -d1])  # rows: all branch 0, then all branch 1
    xs = np.concatenate([x, x])
    qs = np.concatenate([q_s, q_s])
    starts, _ = newton_project(robot, xs, qs + first_step * dirs, tol=tol)
    traced = trace_batch(robot, xs, starts, dirs, step=step, targets=qs, tol=tol)
    out: list[list[SelfMotionPath]] = [[None, None] for _ in range(M)]  # type: ignore[list-item]
    for row, (psi, q, tang, err) in enumerate(traced):
        m, which = row % M, row // M
        q = np.vstack([qs[row], q])
        first = robot.w_norm(q[1] - q[0])
        psi = np.concatenate([[0.0], psi + first])
        tang = np.vstack([(q[1] - q[0]) / first, tang])
        # The last sample is the singular point (an image of q_s): tangent from the chord.
        tang[-1] = (q[-1] - q[-2]) / robot.w_norm(q[-1] - q[-2])
        out[m][which] = SelfMotionPath(t=np.nan, x=x[m].copy(), psi=psi, q=q, tangent=tang,
                                       kind="branch", shift=q[-1] - qs[row], max_error=err)
    return out


def _second_order_form(robot: PlanarThreeR, q_s: np.ndarray, x: np.ndarray | None = None
                       ) -> np.ndarray:
    """The second-order term Q(v) = vᵀHv of u·f at a singular q_s, as a 3×3 matrix:
    u·f(q_s + v) ≈ u·f(q_s) + ½ Q(v) on null(J), u the left null vector of J; oriented away
    from the base when the task point ``x`` is given (Q > 0 is then where the self-motions
    of larger radii pass), as the SVD gives it otherwise."""
    u = np.linalg.svd(robot.jacobian(q_s))[0][:, -1]
    if x is not None and u @ x < 0:
        u = -u
    phi = robot.absolute_angles(q_s)
    e = np.stack([np.cos(phi), np.sin(phi)], axis=-1) * robot.links[:, None]  # (n, 2)
    tail = np.cumsum((e @ u)[::-1])[::-1]  # Σ_{k≥i} l_k uᵀ(cos φ_k, sin φ_k)
    n = robot.dof
    return -tail[np.maximum.outer(np.arange(n), np.arange(n))]


def rays(robot: PlanarThreeR, q_s: np.ndarray) -> np.ndarray:
    """The four rays of the self-motion crossing at a singular q_s: +d1, −d1, +d2, −d2
    (:func:`singular_directions`), shape (4, 3)."""
    d1, d2 = singular_directions(robot, q_s)
    return np.array([d1, -d1, d2, -d2])


def outer_pairs(robot: PlanarThreeR, q_s: np.ndarray, x: np.ndarray
                ) -> tuple[tuple[int, int], tuple[int, int]]:
    """Which rays (indices into :func:`rays`) the self-motions just outside the coregular
    radius join at q_s: the two that bound each sector where the radial second-order term
    is positive.  The other two pairs are joined just inside.  (At a single bifurcation this
    is the figure eight's two smoothings; at a double one it fixes the manifolds.)"""
    H = _second_order_form(robot, q_s, x)
    r = rays(robot, q_s)
    # ray 0 (+d1) with ray 2 (+d2) or ray 3 (−d2): whichever sector between them has Q > 0
    mid = r[0] + r[2]
    if mid @ H @ mid > 0:
        return (0, 2), (1, 3)
    return (0, 3), (1, 2)


def _other_pairing(pairs: tuple[tuple[int, int], tuple[int, int]]
                   ) -> tuple[tuple[int, int], tuple[int, int]]:
    """The pairing of four rays that joins neither opposite rays nor ``pairs``."""
    return ((0, 3), (1, 2)) if (0, 2) in pairs else ((0, 2), (1, 3))


def double_crossing_pairs(robot: PlanarThreeR, x: np.ndarray, q_a: np.ndarray,
                          q_b: np.ndarray, edges: list[SelfMotionPath]
                          ) -> dict[str, dict[str, tuple[tuple[int, int], ...]]]:
    """Which edges of :func:`trace_edges` the self-motions just inside and just outside a
    double coregular radius join at each vertex: ``out[side][vertex]`` with side "inner" or
    "outer" and vertex "a" or "b", pairs of edge indices.  Each vertex joins its rays by
    :func:`outer_pairs` on the outside and by the other pairing inside."""
    edge_of = {ray: i for i, ray in enumerate(arrival_rays(robot, edges, q_b))}
    out_a, out_b = outer_pairs(robot, q_a, x), outer_pairs(robot, q_b, x)

    def at_b(pairs):  # rays of q_b to the edges arriving along them
        return tuple(tuple(sorted(edge_of[r] for r in p)) for p in pairs)

    return {"inner": {"a": _other_pairing(out_a), "b": at_b(_other_pairing(out_b))},
            "outer": {"a": out_a, "b": at_b(out_b)}}


def double_crossing_cycles(robot: PlanarThreeR, x: np.ndarray, q_a: np.ndarray,
                           q_b: np.ndarray, edges: list[SelfMotionPath]
                           ) -> dict[str, list[tuple[int, ...]]]:
    """The self-motion manifolds just inside and just outside a double coregular radius, as
    cycles of the four edges of :func:`trace_edges` (:func:`double_crossing_pairs`)."""
    pairs = double_crossing_pairs(robot, x, q_a, q_b, edges)
    return {side: edge_cycles(p["a"], p["b"]) for side, p in pairs.items()}


def trace_edges(
    robot: PlanarThreeR, x: np.ndarray, q_a: np.ndarray, q_b: np.ndarray, *, step: float,
    first_step: float, tol: float = 1e-12,
) -> list[SelfMotionPath]:
    """The four edges of a *double* coregular self-motion (two coregular radii coincide,
    e.g. links l1 = l2): two singular configurations q_a and q_b on one task point x, joined
    by four regular arcs.  Edge i leaves q_a along ray i of :func:`rays` and is traced until
    it reaches q_b (a 2π image of it, kept in ``shift``).  Raises ValueError when a ray does
    not arrive at q_b (the self-motion is not such a double one)."""
    x = np.asarray(x, dtype=float)
    q_a, q_b = np.asarray(q_a, dtype=float), np.asarray(q_b, dtype=float)
    dirs = rays(robot, q_a)
    xs = np.broadcast_to(x, (4, 2))
    starts, _ = newton_project(robot, xs, q_a + first_step * dirs, tol=tol)
    traced = trace_batch(robot, xs, starts, dirs, step=step, targets=np.tile(q_b, (4, 1)),
                         tol=tol, max_length=200.0 * robot.w_norm(np.full(3, np.pi)))
    out = []
    for i, (psi, q, tang, err) in enumerate(traced):
        gap = float(torus_distance(robot, q[-1], q_b))
        if gap > 1e-9:
            raise ValueError(f"ray {i} of the singular configuration {np.round(q_a, 6)} "
                             f"does not reach {np.round(q_b, 6)} (stopped {gap:.3g} away)")
        q = np.vstack([q_a, q])
        first = robot.w_norm(q[1] - q[0])
        psi = np.concatenate([[0.0], psi + first])
        tang = np.vstack([(q[1] - q[0]) / first, tang])
        tang[-1] = (q[-1] - q[-2]) / robot.w_norm(q[-1] - q[-2])
        out.append(SelfMotionPath(t=np.nan, x=x.copy(), psi=psi, q=q, tangent=tang,
                                  kind="branch", shift=q[-1] - q_b, max_error=err))
    return out


def arrival_rays(robot: PlanarThreeR, edges: list[SelfMotionPath], q_b: np.ndarray
                 ) -> list[int]:
    """For each edge, the ray of q_b (:func:`rays`) it arrives along (its direction out of q_b
    when traced backwards): the ray nearest in angle."""
    r = rays(robot, q_b)
    out = []
    for e in edges:
        back = e.q[-max(2, len(e.q) // 50)] - e.q[-1]  # a little way back from q_b
        back = back / robot.w_norm(back)
        out.append(int(np.argmax(r @ robot.W @ back)))
    if sorted(out) != [0, 1, 2, 3]:
        raise ValueError(f"the four edges arrive along rays {out} of q_b, not all four")
    return out


def edge_cycles(pairs_a: tuple[tuple[int, int], ...], pairs_b: tuple[tuple[int, int], ...]
                ) -> list[tuple[int, ...]]:
    """The self-motion manifolds on one side of a double crossing as cycles of edges: edges
    joined at q_a by ``pairs_a`` and at q_b by ``pairs_b`` (edge indices); each cycle is
    sorted.  Two cycles of two edges, or one of all four."""
    partner_a = {i: j for p in pairs_a for i, j in (p, p[::-1])}
    partner_b = {i: j for p in pairs_b for i, j in (p, p[::-1])}
    left, cycles = set(range(4)), []
    while left:
        e = min(left)
        cycle, at_a = [], True
        while e in left:
            left.discard(e)
            cycle.append(e)
            e = partner_a[e] if at_a else partner_b[e]
            at_a = not at_a
        cycles.append(tuple(sorted(cycle)))
    return sorted(cycles)


def trace_manifolds(
    robot: Manipulator, x: np.ndarray, seeds: np.ndarray, *, step: float, tol: float = 1e-12,
) -> list[SelfMotionPath]:
    """Closed self-motion manifolds through the given seed configurations (one per seed)."""
    seeds, _ = newton_project(robot, x, np.atleast_2d(seeds), tol=tol)
    dirs = robot.null_vector(seeds)
    traced = trace_batch(robot, np.broadcast_to(x, (len(seeds), 2)), seeds, dirs, step=step,
                         close=True, tol=tol)
    out = []
    for seed, (psi, q, tang, err) in zip(seeds, traced, strict=True):
        shift = q[-1] - seed
        tang[-1] = tang[0]
        out.append(SelfMotionPath(t=np.nan, x=np.asarray(x, float), psi=psi, q=q, tangent=tang,
                                  kind="manifold", shift=shift, max_error=err))
    return out


def nearest_on(robot: Manipulator, path: SelfMotionPath, q: np.ndarray) -> tuple[float, float]:
    """Arc length ψ of the point of ``path`` closest to ``q`` (mod 2π) and that distance.

    The nearest sample is refined on the spline by Newton steps on the squared W-distance
    (the path has unit W-speed, so the step is the tangential component of the offset), so a
    point lying on the path is found at distance ~1e-10 rather than up to half a step.
    """
    psi, d = nearest_on_many(robot, path, np.asarray(q, dtype=float)[None])
    return float(psi[0]), float(d[0])


def nearest_on_many(robot: Manipulator, path: SelfMotionPath, q: np.ndarray,
                    iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_on` for many configurations at once, shape (N, 3) -> (N,), (N,)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 2:  # the same steps, compiled (kernels)
        return kernels.nearest(path.psi, np.ascontiguousarray(path.q, dtype=float),
                               np.ascontiguousarray(path.tangent, dtype=float), path.closed,
                               np.asarray(path.shift, dtype=float), robot.W,
                               np.ascontiguousarray(q), iterations)
    return _nearest_numpy(robot, path, q, iterations)


def _nearest_numpy(robot: Manipulator, path: SelfMotionPath, q: np.ndarray, iterations: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_on_many` in numpy: the compiled kernel's reference (its test)."""
    d = torus_distance(robot, path.q[None, :, :], q[:, None, :])  # (N, K)
    i = np.argmin(d, axis=1)
    psi = path.psi[i].copy()
    lo = path.psi[np.maximum(i - 1, 0)]
    hi = path.psi[np.minimum(i + 1, len(path.psi) - 1)]
    for _ in range(iterations):
        off = wrap(path.at(psi) - q)
        tang = path.derivative(psi)
        step = np.einsum("ni,ij,nj->n", off, robot.W, tang) / np.maximum(
            np.einsum("ni,ij,nj->n", tang, robot.W, tang), 1e-300)
        psi = np.clip(psi - step, lo, hi)
    dist = torus_distance(robot, path.at(psi), q)
    better = dist < d[np.arange(len(q)), i]
    return (np.where(better, psi, path.psi[i]),
            np.where(better, dist, d[np.arange(len(q)), i]))


# -- analytic parametrisation of the planar 3R arm --------------------------------------------


def analytic_configurations(links: np.ndarray, x: np.ndarray, phi3: np.ndarray) -> np.ndarray:
    """Closed-form self-motion: absolute angle φ3 of link 3 and the elbow branch of links 1–2.

    Returns an array (len(phi3), 2, 3): both elbow solutions (q2 ≥ 0, q2 ≤ 0), NaN where the
    wrist point x − l3(cos φ3, sin φ3) is out of reach of links 1 and 2.
    """
    l1, l2, l3 = np.asarray(links, dtype=float)
    phi3 = np.asarray(phi3, dtype=float)
    w = np.asarray(x, float)[None, :] - l3 * np.stack([np.cos(phi3), np.sin(phi3)], axis=-1)
    rho2 = (w**2).sum(-1)
    c2 = (rho2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    ok = np.abs(c2) <= 1.0
    c2 = np.clip(c2, -1.0, 1.0)
    out = np.full(phi3.shape + (2, 3), np.nan)
    for j, s in enumerate((1.0, -1.0)):
        q2 = s * np.arccos(c2)
        q1 = np.arctan2(w[:, 1], w[:, 0]) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
        q3 = phi3 - q1 - q2
        q = np.stack([q1, q2, q3], axis=-1)
        out[:, j] = np.where(ok[:, None], wrap(q), np.nan)
    return out


def numeric_manifolds(robot: Manipulator, x: np.ndarray, rng: np.random.Generator, *,
                      samples: int = 64, step: float = 0.01) -> list[SelfMotionPath]:
    """All self-motion manifolds at x found without any analytic knowledge (Section 3.1, way 3).

    Sample the joint space uniformly, pull each sample onto f(q) = x with Newton's method,
    trace a closed self-motion from an unclaimed solution, claim every solution it passes, and
    repeat until all are claimed.
    """
    q = rng.uniform(-np.pi, np.pi, size=(samples, robot.dof))
    q, err = newton_project(robot, x, q, tol=1e-12, max_iter=60)
    sols = wrap(q[err < 1e-10])
    found: list[SelfMotionPath] = []
    unclaimed = np.ones(len(sols), dtype=bool)
    while np.any(unclaimed):
        seed = sols[np.flatnonzero(unclaimed)[0]]
        m = trace_manifolds(robot, x, seed[None], step=step)[0]
        found.append(m)
        near = np.array([torus_distance(robot, m.q, s).min() < 2 * step for s in sols])
        unclaimed &= ~near
    return found
