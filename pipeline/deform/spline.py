"""Path deformation on self-motion parameters (Section 6, eqs. 12–14).

The joint path is a cubic spline through k node configurations at fixed times t_i (eq. 12).
Node i may only move along the self-motion path through it, so its configuration is q_i(u_i)
with u_i its arc-length offset on that path: the task holds exactly at every node, and the
optimisation has one variable per node with simple bounds (eq. 13).

* The spline is linear in the node values, Q ↦ q(t) = Σ_i B_i(t) Q_i, so the cost
  G = ∫ ½ q̇ᵀ W q̇ dt = ½ Σ_ab M_ab Q_aᵀ W Q_b with M_ab = ∫ B_a' B_b' dt, computed once per
  node set *exactly* (3-point Gauss–Legendre on every interval integrates the quartic
  integrand exactly).  The gradient is ∂G/∂u_i = (M Q W)_i · dq_i/du_i.
* Self-motion paths of regular nodes are traced both ways from the node (Section 4.4), up to
  ``span`` of arc length; a node at a coregular instant moves on its bifurcation branch, at
  most half way to the branch's end (the bifurcation point) per round, so the path can come
  arbitrarily close to the singularity but never cross it: no jump to another class.
* Periodic boundary (``bc="periodic"``): the last node is an image of the first,
  Q_last = Q_first + c with c ∈ 2πℤⁿ fixed per problem (the class decides it), and the end
  slopes agree.  The spline is q(t) = p(t) + c·s(t), s = (t − t0)/(t1 − t0), with p the
  periodic spline through P_i = Q_i − c·s_i; since ∫ ṗ = 0, G(Q) = G_per(P) + ½ cᵀWc/(t1 − t0)
  and the derivatives in Q are those in P.  c = 0 is the plain periodic spline.
* Bounded projected Newton with the exact Hessian (scipy's L-BFGS-B as an option).  After
  each round the task error of eq. (14) is checked on a mesh 20× denser than the nodes and
  nodes are added where it is largest, before anything else; when the optimum touches a
  bound, the self-motion paths are rebuilt around the new nodes and the optimisation goes
  on.
* Joint limits (``limits``, default None: none): each node's bounds are clipped to the
  stretch of its self-motion inside the limits (:func:`pipeline.deform.limits.inside_bounds`),
  and once the rest has converged the spline is checked against them between nodes
  (exactly, :func:`~pipeline.deform.limits.spline_violation`): nodes are added where it
  strays past a limit by more than ``limit_tol``, and the optimisation goes on.
* Discretisation (``cost_tol`` > 0): graded refinement by an a-posteriori estimate — each
  interval's change of cost when a node is added in its middle (:func:`doubling_estimate`)
  — halving the worst intervals (boundary layers next to near-singular ends) until the
  estimated doubling change is below ``estimate_tol`` × ``cost_tol``; then the check: all
  nodes doubled and optimised again, the cost must move by less than ``cost_tol``.

No I/O; every function takes arrays and returns a small result object.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.linalg import cho_solve
from scipy.optimize import minimize

from pipeline.deform.limits import inside_bounds, spline_violation
from pipeline.kinematics import kernels
from pipeline.kinematics.selfmotion import (
    TWO_PI,
    SelfMotionPath,
    nearest_on,
    newton_project,
    trace_fixed,
)
from pipeline.model.limits import LIMIT_TOL, JointLimits
from pipeline.model.params import DeformSettings
from pipeline.model.pose import Drift, gauss_points
from pipeline.model.robots import Manipulator
from pipeline.model.task import TaskPath

_GL_X, _GL_W = np.polynomial.legendre.leggauss(3)


@dataclass(frozen=True)
class DeformParams(DeformSettings):
    """Numerical settings of one deformation: the task's (:class:`DeformSettings`, from
    ``params.deform``) and internal ones no task file sets."""

    frame_tol: float = 1e-10  # Newton tolerance of the node self-motions (final nodes: 1e-12)
    max_nodes: int = 600  # refinement stops here (the result is then not converged)
    stall_tol: float = 1e-8  # relative cost decrease per round below which a bound-limited
    # optimisation has converged (to an optimum on the boundary of its class)
    max_doublings: int = 2  # doubling checks (each after graded refinement)
    fine_trace_samples: int = 12  # with cost_tol > 0: least trace samples each way of a node
    estimate_tol: float = 0.25  # graded refinement goes on while the estimated doubling
    # change exceeds this fraction of cost_tol
    max_iter: int = 500
    bound_margin: float = 1e-6  # |u − bound| below this counts as touching the bound
    limit_tol: float = LIMIT_TOL  # [rad] how far a joint limit may be exceeded (with limits)


@dataclass
class DeformResult:
    """A deformed (locally optimal) path and the evidence for it."""

    t: np.ndarray  # node times (k,)
    q: np.ndarray  # node configurations (k, n), on the task to Newton tolerance
    cost: float  # G of the spline through the nodes (exact)
    task_error: float  # eq. (14) on the dense mesh
    max_point_error: float  # max |x − f(q)| on the same mesh
    residual: float  # largest |∂G/∂u_i| over nodes strictly inside their bounds
    rounds: int
    iterations: int
    cost_history: list[float] = field(default_factory=list)  # start cost, then per round
    refinements: int = 0
    converged: bool = True
    message: str = ""
    bc: str = "free"
    on_boundary: bool = False  # converged with a node pressing on its bound (class boundary)
    cost_change: float = np.nan  # relative change of G when the nodes were last doubled
    shift: np.ndarray | None = None  # periodic: q_last − q_first ∈ 2πℤⁿ (zeros otherwise)
    limit_violation: float = 0.0  # [rad] the spline's largest excursion past a joint limit

    def spline(self) -> CubicSpline:
        return node_spline(self.t, self.q, self.bc, self.shift)


def periodic_shift(q: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The 2π shift c = q_last − q_first of periodic nodes (rounded to 2πℤⁿ).

    Raises ValueError when the last node is not within ``tol`` of an image of the first: such
    nodes do not describe a periodic path."""
    q = np.asarray(q, dtype=float)
    c = TWO_PI * np.round((q[-1] - q[0]) / TWO_PI)
    gap = float(np.abs(q[-1] - q[0] - c).max())
    if gap > tol:
        raise ValueError(f"periodic nodes must end on a 2π image of the first node; the last "
                         f"node is {gap:.3g} rad away from the nearest one")
    return c


def _ramp(t: np.ndarray, tt: np.ndarray | float) -> np.ndarray:
    """s(tt) = (tt − t0)/(t1 − t0): the share of the 2π shift a periodic path has made."""
    return (np.asarray(tt, dtype=float) - t[0]) / (t[-1] - t[0])


def node_spline(t: np.ndarray, q: np.ndarray, bc: str = "free",
                shift: np.ndarray | None = None) -> CubicSpline:
    """The cubic spline through the nodes (not-a-knot ends; periodic for periodic BCs).

    Periodic: q(t) = p(t) + c·s(t) with p periodic through Q_i − c·s_i (see the module
    docstring); ``shift`` c defaults to :func:`periodic_shift` of the nodes.  With c ≠ 0 the
    spline extrapolates polynomially (it is no longer periodic in q)."""
    if bc != "periodic":
        return CubicSpline(t, q, axis=0, bc_type=_bc_type(len(t), bc))
    c = periodic_shift(q) if shift is None else np.asarray(shift, dtype=float)
    s = _ramp(t, t)
    P = np.asarray(q, dtype=float) - c * s[:, None]
    P[-1] = P[0]
    sp = CubicSpline(t, P, axis=0, bc_type="periodic")
    if np.any(c != 0):
        sp.c[2] += c / (t[-1] - t[0])  # the linear term c·s(t) on every interval
        sp.c[3] += c * s[:-1, None]
        sp.extrapolate = True
    return sp


def _bc_type(k: int, bc: str) -> str:
    if bc == "periodic":
        return "periodic"
    return "not-a-knot" if k >= 4 else "natural"


class SplineCost:
    """Exact spline cost and its gradient for fixed node times (the matrix M of the docstring)."""

    def __init__(self, t: np.ndarray, W: np.ndarray, bc: str = "free",
                 shift: np.ndarray | None = None, drift: Drift | None = None) -> None:
        k = len(t)
        self.t, self.W, self.bc, self.drift = t, W, bc, drift
        # periodic 2π shift c (Q_last = Q_first + c); zero for free and fixed ends
        self.shift = np.zeros(len(W)) if shift is None else np.asarray(shift, dtype=float)
        self._shifted = bc == "periodic" and bool(np.any(self.shift != 0))
        basis = np.eye(k)
        if bc == "periodic":
            basis = np.vstack([np.eye(k - 1), np.eye(k - 1)[:1]])  # Q_last = Q_first
        sp = CubicSpline(t, basis, axis=0, bc_type=_bc_type(k, bc))
        a, b = t[:-1], t[1:]
        mid, half = 0.5 * (a + b), 0.5 * (b - a)
        gp = (mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()
        w = (half[:, None] * _GL_W[None, :]).ravel()
        D = sp.derivative()(gp)  # (3(k−1), k or k−1)
        self.M = D.T @ (w[:, None] * D)
        self._basis = sp
        self._meshes: dict[int, _Mesh] = {}  # see :meth:`mesh`
        # M over all k nodes (periodic: the duplicated last node carries no weight of its own)
        self.M_full = self.M if bc != "periodic" else np.pad(self.M, ((0, 1), (0, 1)))
        # a varying 4R orientation: G gains the linear term ∫ φ̇ gᵀ q̇ = Σ L_i·Q_i and a
        # constant (pipeline.model.pose.Drift), exact on the nodes' and the orientation's knots
        self.L, self._constant = None, 0.0
        if drift is not None:
            x, wq = gauss_points(float(t[0]), float(t[-1]), np.union1d(t, drift.breaks))
            self.L = np.outer(sp.derivative()(x).T @ (wq * drift.phidot(x)), drift.g)
            self._constant = drift.constant(float(t[0]), float(t[-1]))
            if self._shifted:  # the ramp's slope c/(t1 − t0) meets φ̇ too
                turn = float(drift.phi(t[-1]) - drift.phi(t[0]))
                self._constant += float(drift.g @ self.shift) * turn / (t[-1] - t[0])

    def free(self, Q: np.ndarray) -> np.ndarray:
        """Node values the basis acts on (periodic: drop the duplicated last node, and
        take off the 2π shift's ramp, P_i = Q_i − c·s_i)."""
        if self.bc != "periodic":
            return Q
        if self._shifted:
            return (Q - self.shift * _ramp(self.t, self.t)[:, None])[:-1]
        return Q[:-1]

    def value_and_grad(self, Q: np.ndarray) -> tuple[float, np.ndarray]:
        """G and ∂G/∂Q (k, n) for node values Q (periodic with shift c: G_per(P) + the
        constant ½ cᵀWc/(t1 − t0); the derivatives are those in P)."""
        # M (and L) annihilate constants, so the form is evaluated on F − F₀: on a short
        # stretch (a sub-task of 10⁻⁵ between two close crossings, node spacing 10⁻⁷) M is
        # ~10⁷ and angles ~3 rad made G's rounding ~10⁻⁴, larger than G itself
        F = self.free(Q)
        F = F - F[0]
        MF = self.M @ F @ self.W
        G = 0.5 * float(np.sum(F * MF))
        if self._shifted:
            G += 0.5 * float(self.shift @ self.W @ self.shift) / (self.t[-1] - self.t[0])
        if self.L is not None:
            G += float(np.sum(F * self.L)) + self._constant
            MF = MF + self.L
        if self.bc == "periodic":
            MF = np.vstack([MF, np.zeros((1, MF.shape[1]))])
        return G, MF

    def values(self, Q: np.ndarray, tt: np.ndarray) -> np.ndarray:
        """The spline at times tt."""
        out = self._basis(tt) @ self.free(Q)
        if self._shifted:
            out = out + _ramp(self.t, tt)[..., None] * self.shift
        return out

    def mesh_values(self, Q: np.ndarray, mesh: _Mesh) -> np.ndarray:
        """:meth:`values` on a :meth:`mesh`: the spline's own coefficients (the basis'
        applied to the nodes), evaluated by Horner's rule — O(k²) + O(mesh), where the
        basis at every mesh point is O(k × mesh)."""
        C = np.tensordot(self._basis.c, self.free(Q), axes=([2], [0]))  # (4, k − 1, n)
        C = C[:, mesh.which]
        dx = mesh.dx[:, None]
        out = ((C[0] * dx + C[1]) * dx + C[2]) * dx + C[3]
        if self._shifted:
            out = out + _ramp(self.t, mesh.tt)[..., None] * self.shift
        return out

    def mesh(self, factor: int, path: TaskPath) -> _Mesh:
        """The task-error mesh ``factor``× denser than the nodes, with the task path on it:
        the same for every round on these node times, so built once."""
        hit = self._meshes.get(factor)
        if hit is None or hit.path is not path:
            t = self.t
            m = factor * (len(t) - 1)
            tt = np.linspace(t[0], t[-1], m + 1)
            w = np.full(m + 1, (t[-1] - t[0]) / m)
            w[[0, -1]] *= 0.5
            which = np.clip(np.searchsorted(t, tt, side="right") - 1, 0, len(t) - 2)
            hit = self._meshes[factor] = _Mesh(path, tt, path.x(tt), w, which, tt - t[which])
        return hit


@dataclass(frozen=True)
class _Mesh:
    """:meth:`SplineCost.mesh`: times, task points, trapezoid weights, the interval of every
    mesh point and its offset in it."""

    path: TaskPath
    tt: np.ndarray
    x: np.ndarray
    w: np.ndarray
    which: np.ndarray
    dx: np.ndarray


@dataclass
class _Frame:
    """Self-motions of all nodes as Hermite data on per-node grids u (k, S), for vectorised
    evaluation: u is the signed arc length from the node's current configuration."""

    u: np.ndarray  # (k, S) increasing
    q: np.ndarray  # (k, S, n)
    d: np.ndarray  # (k, S, n) dq/du
    lo: np.ndarray  # (k,) bounds on u
    hi: np.ndarray

    def eval(self, u: np.ndarray, curvature: bool = False):
        """Node configurations q_i(u_i) and tangents dq_i/du_i (and d²q_i/du_i²); compiled
        (:func:`pipeline.kinematics.kernels.frame_eval`, the formulas of :meth:`eval_numpy`)."""
        q, dq, ddq = kernels.frame_eval(self.u, self.q, self.d,
                                        np.ascontiguousarray(u, dtype=float), curvature)
        return (q, dq, ddq) if curvature else (q, dq)

    def eval_numpy(self, u: np.ndarray, curvature: bool = False):
        """:meth:`eval` in numpy (the kernel's reference in its test)."""
        k, S = self.u.shape
        r = np.arange(k)
        # grids are nearly uniform: guess the cell from the mean spacing, then fix it up
        h_mean = (self.u[:, -1] - self.u[:, 0]) / (S - 1)
        j = np.clip(((u - self.u[:, 0]) / h_mean).astype(int), 0, S - 2)
        for _ in range(2):
            j = np.where(self.u[r, j] > u, np.maximum(j - 1, 0), j)
            j = np.where(self.u[r, j + 1] < u, np.minimum(j + 1, S - 2), j)
        u0, u1 = self.u[r, j], self.u[r, j + 1]
        h = (u1 - u0)[:, None]
        s = ((u - u0) / (u1 - u0))[:, None]
        p0, p1 = self.q[r, j], self.q[r, j + 1]
        m0, m1 = h * self.d[r, j], h * self.d[r, j + 1]
        s2, s3 = s * s, s * s * s
        q = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (
            s3 - s2) * m1
        dq = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1
              + (3 * s2 - 2 * s) * m1) / h
        if not curvature:
            return q, dq
        ddq = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (6 - 12 * s) * p1
               + (6 * s - 2) * m1) / (h * h)
        return q, dq, ddq


def shifted_cholesky(H: np.ndarray, hint: float = 0.0) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of ``H + τI`` for the first τ of 0 (or ``hint``/10, the last
    shift needed), then ×10 steps from 1e-8·max|diag|, that succeeds (Nocedal & Wright,
    Alg. 3.3), and τ.  Steps of ×10 from the last shift, not ×2 from the smallest, keep
    the failed factorisations per Newton step at one or two: they were 3/4 of a dense
    deformation's time (20–30 failures a step on an indefinite Hessian)."""
    scale = max(float(np.abs(np.diag(H)).max()), 1e-12)
    shift = hint / 10 if hint > 1e-8 * scale else 0.0
    eye = np.eye(len(H))
    while True:
        try:
            return np.linalg.cholesky(H + shift * eye if shift else H), shift
        except np.linalg.LinAlgError:
            shift = max(10 * shift, 1e-8 * scale)


def projected_newton(fgh, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, gtol: float,
                     max_iter: int = 200) -> tuple[np.ndarray, int, str]:
    """Minimise a smooth function on a box by projected Newton steps (Bertsekas 1982).

    ``fgh(x)`` returns value, gradient and Hessian.  Variables at a bound whose gradient
    pushes outwards are held; the others take a Newton step (the Hessian shifted until
    Cholesky succeeds where it is not positive definite: :func:`shifted_cholesky`),
    followed by an Armijo line search along the projected path.  Stops when the projected
    gradient is below ``gtol``.
    """
    x = np.clip(x0, lo, hi)
    f, g, H = fgh(x)
    message = "iteration limit"
    shift = 0.0
    for it in range(1, max_iter + 1):
        at_lo, at_hi = x <= lo + 1e-12, x >= hi - 1e-12
        held = (at_lo & (g > 0)) | (at_hi & (g < 0))
        free = ~held
        if not np.any(free) or np.abs(g[free]).max() <= gtol:
            return x, it - 1, "projected gradient below tolerance"
        Hf = H[np.ix_(free, free)]
        if not (np.all(np.isfinite(Hf)) and np.all(np.isfinite(g))):
            return x, it - 1, "non-finite derivatives"
        L, shift = shifted_cholesky(Hf, shift)
        d = np.zeros_like(x)
        d[free] = -cho_solve((L, True), g[free])  # two triangular solves, not two LUs
        alpha = 1.0
        while True:
            step = x + alpha * d
            xn = np.clip(step, lo, hi)
            fn, gn, Hn = fgh(xn)
            slope = float(g @ (xn - x))
            if fn <= f + 1e-4 * slope:
                flat = False
                break
            # once an unclipped step's first-order decrease is below the rounding of the cost,
            # shorter steps (whose decrease shrinks with them) cannot show a decrease either
            flat = alpha < 1e-12 or (-slope <= 1e-15 * abs(f) and bool(np.all(xn == step)))
            if flat:
                break
            alpha *= 0.5
        if alpha < 1e-12 or flat or f - fn <= 1e-16 * max(abs(f), 1.0):
            message = "no further decrease (at the precision of the cost)"
            if fn <= f:
                x, f, g, H = xn, fn, gn, Hn
            return x, it, message
        x, f, g, H = xn, fn, gn, Hn
    return x, max_iter, message


@dataclass
class NodeBranch:
    """A node constrained to a bifurcation branch (a coregular instant)."""

    path: SelfMotionPath  # the branch, ψ ∈ [0, L]; both ends are the singularity


@dataclass
class Problem:
    """One path to deform: nodes (t, q), branch constraints and boundary condition."""

    t: np.ndarray
    q: np.ndarray
    branches: dict[int, NodeBranch] = field(default_factory=dict)
    bc: str = "free"
    shift: np.ndarray | None = None  # periodic: q_last − q_first (default: from the nodes)
    limits: JointLimits | None = None  # joint limits the path must keep (None: deform_many's)


def chained_problem(node_sets: Sequence[tuple[np.ndarray, np.ndarray]],
                    ends: Sequence[SelfMotionPath | None], bc: str = "free",
                    shift: np.ndarray | None = None) -> Problem:
    """The deformation problem of a path over consecutive sub-tasks (eq. 12).

    ``node_sets`` holds each sub-task's nodes (t, q), e.g. from :func:`initial_nodes`; each
    set after the first starts on the previous one's last node (the coregular instant between
    them), which is dropped.  ``ends`` (one more than the sets) holds the bifurcation branch
    each sub-task boundary's node is constrained to: ``ends[0]`` at the first node,
    ``ends[i]`` between sets i − 1 and i, ``ends[-1]`` at the last node; None for none (a
    regular instant, or an end left free)."""
    if len(ends) != len(node_sets) + 1:
        raise ValueError(f"need {len(node_sets) + 1} ends for {len(node_sets)} node sets, "
                         f"got {len(ends)}")
    ts, qs, branches = [], [], {}
    n = 0
    for i, (tk, qk) in enumerate(node_sets):
        if i > 0:
            tk, qk = tk[1:], qk[1:]
        if ends[i] is not None:
            branches[n - 1 if i > 0 else 0] = NodeBranch(ends[i])
        ts.append(tk)
        qs.append(qk)
        n += len(tk)
    if ends[-1] is not None:
        branches[n - 1] = NodeBranch(ends[-1])
    return Problem(np.concatenate(ts), np.concatenate(qs), branches, bc, shift)


def _build_frames(robot: Manipulator, path: TaskPath, states: list[_State],
                  p: DeformParams) -> list[_Frame]:
    """Self-motion of every node of every problem around its current configuration.

    All regular nodes of all problems are traced both ways in one batch; nodes at coregular
    instants use their bifurcation branch from Step 1.
    """
    def samples(span: float) -> int:
        # samples each way: trace_step apart, or (discretisation check on) at least
        # fine_trace_samples: near-singular self-motions turn sharply, and when the nodes
        # only move a little, a finer Hermite self-motion keeps the optimum on the task
        side = int(np.ceil((span + 2 * p.trace_step) / p.trace_step - 1e-9))
        return 2 * max(side, p.fine_trace_samples if p.cost_tol > 0 else 0) + 1

    frames, rows = [], []  # rows: (state index, node index)
    for si, st in enumerate(states):
        k, n = st.Q.shape
        S = samples(st.span)
        reach = st.span + 2 * p.trace_step
        u = np.tile(np.linspace(-reach, reach, S), (k, 1))
        frames.append(_Frame(u, np.repeat(st.Q[:, None, :], S, axis=1),
                             np.zeros((k, S, n)), np.zeros(k), np.zeros(k)))
        rows.extend((si, i) for i in range(k) if st.movable[i] and i not in st.branches)
    # Rows are traced in groups of equal reach (a problem's span shrinks once its regular
    # nodes stop moving far), each group in one batch of S samples per row.
    for reach_key in sorted({states[si].span for si, _ in rows}):
        group = [(si, i) for si, i in rows if states[si].span == reach_key]
        reach = reach_key + 2 * p.trace_step
        step = reach / ((samples(reach_key) - 1) // 2)
        q0 = np.array([states[si].Q[i] for si, i in group])
        x0 = np.array([states[si].x[i] for si, i in group])
        n0 = robot.null_vector(q0)
        m = len(group)
        ps, qs, ts = trace_fixed(robot, np.concatenate([x0, x0]), np.concatenate([q0, q0]),
                                 np.concatenate([n0, -n0]), step=step, length=reach,
                                 tol=p.frame_tol)
        for r, (si, i) in enumerate(group):
            fr = frames[si]
            fr.u[i] = np.concatenate([-ps[r + m, ::-1], ps[r, 1:]])
            fr.q[i] = np.concatenate([qs[r + m, ::-1], qs[r, 1:]])
            fr.d[i] = np.concatenate([-ts[r + m, ::-1], ts[r, 1:]])  # tangents along +u
            fr.lo[i], fr.hi[i] = -reach_key, reach_key
    for st, fr in zip(states, frames, strict=True):
        for i, br in st.branches.items():
            if not st.movable[i]:
                continue
            L = br.path.length
            psi_c, _ = nearest_on(robot, br.path, st.Q[i])
            # at most half way to either end of the branch (the bifurcation point) in a round,
            # then 3/4, 7/8, … of the way while the node keeps pressing towards that end, and
            # never closer to it than branch_margin of the branch's length
            gap = p.branch_margin * L
            f_lo = 1.0 - 0.5 ** (1 + st.press.get((i, -1), 0))
            f_hi = 1.0 - 0.5 ** (1 + st.press.get((i, 1), 0))
            fr.lo[i] = -min(st.span, max(0.0, f_lo * (psi_c - gap)))
            fr.hi[i] = min(st.span, max(0.0, f_hi * (L - gap - psi_c)))
            s = np.linspace(max(0.0, psi_c + fr.lo[i] - p.trace_step),
                            min(L, psi_c + fr.hi[i] + p.trace_step), fr.u.shape[1])
            shift = st.Q[i] - br.path.at(psi_c)  # keep the node's 2π image
            fr.u[i] = s - psi_c
            fr.q[i] = br.path.at(s) + shift
            fr.d[i] = br.path.derivative(s)
    for st, fr in zip(states, frames, strict=True):
        if st.limits is not None:
            fr.lo, fr.hi = inside_bounds(st.limits, st.t, fr.u, fr.q, st.Q, fr.lo, fr.hi,
                                         lambda u, fr=fr: fr.eval(u)[0], st.movable)
    return frames


def task_error(robot: Manipulator, path: TaskPath, cost: SplineCost, Q: np.ndarray,
               factor: int) -> tuple[float, float, np.ndarray]:
    """Eq. (14) on a mesh ``factor``× denser than the nodes; also the largest pointwise error
    and each interval's share of the integral (to decide where nodes are missing)."""
    err, worst, per_interval, _ = _task_errors(robot, path, cost, Q, factor)
    return err, worst, per_interval


def _task_errors(robot: Manipulator, path: TaskPath, cost: SplineCost, Q: np.ndarray,
                 factor: int) -> tuple[float, float, np.ndarray, np.ndarray]:
    """:func:`task_error` and each interval's largest pointwise error."""
    t = cost.t
    mesh = cost.mesh(factor, path)
    w, which = mesh.w, mesh.which
    e2 = np.sum((mesh.x - robot.fk(cost.mesh_values(Q, mesh))) ** 2, axis=1)
    per_interval = np.bincount(which, weights=w * e2, minlength=len(t) - 1)
    point = np.zeros(len(t) - 1)
    np.maximum.at(point, which, e2)
    return float(np.sum(w * e2)), float(np.sqrt(e2.max())), per_interval, np.sqrt(point)


def _largest_first(chosen: np.ndarray, size: np.ndarray) -> np.ndarray:
    """The indices where ``chosen`` holds, largest ``size`` first (the node limit may leave
    room for only the first)."""
    need = np.flatnonzero(chosen)
    return need[np.argsort(-size[need], kind="stable")]


def _share_intervals(per_interval: np.ndarray) -> np.ndarray:
    """The intervals carrying at least a quarter of the worst interval's share of eq. (14),
    largest share first (where nodes are missing)."""
    return _largest_first(per_interval >= 0.25 * per_interval.max(), per_interval)


@dataclass
class _Res:
    x: np.ndarray
    nit: int
    message: str


@dataclass
class _State:
    """A problem while it is being deformed."""

    t: np.ndarray
    Q: np.ndarray
    branches: dict[int, NodeBranch]
    bc: str
    # periodic: Q_last = Q_first + shift (zeros otherwise)
    shift: np.ndarray = field(default_factory=lambda: np.zeros(3))
    drift: Drift | None = None  # a varying 4R orientation's cost terms (the task path's)
    limits: JointLimits | None = None  # joint limits the path keeps (None: none)
    history: list[float] = field(default_factory=list)
    rounds: int = 0
    iterations: int = 0
    refinements: int = 0
    residual: float = np.inf
    message: str = ""
    done: bool = False
    converged: bool = False
    node_limit: bool = False
    limit: bool = False  # optimum on the class boundary (see _optimise)
    last_gain: float = np.inf
    press: dict = field(default_factory=dict)  # (branch node, side) -> rounds pressed in a row
    doublings: int = 0
    g_before_doubling: float | None = None
    cost_change: float = np.nan  # relative cost change of the last doubling
    cost_cache: tuple | None = None  # (node-time key, SplineCost) of :func:`_cost`

    @property
    def x(self) -> np.ndarray:
        return self._x

    def reset(self, path: TaskPath) -> None:
        self._x = path.x(self.t)

    span: float = 2.0

    @property
    def movable(self) -> np.ndarray:
        m = np.ones(len(self.t), dtype=bool)
        if self.bc == "fixed":
            m[[0, -1]] = False
        if self.bc == "periodic":
            m[-1] = False
        return m


def deform(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray, *,
           branches: dict[int, NodeBranch] | None = None, bc: str = "free",
           params: DeformParams | None = None, shift: np.ndarray | None = None,
           limits: JointLimits | None = None) -> DeformResult:
    """Deform the path through nodes (t, q) into a locally optimal one (Section 6).

    ``branches`` maps node indices at coregular instants to the bifurcation branch the node
    must stay on.  ``bc``: ``free`` (end nodes move on their self-motions), ``fixed`` (end
    nodes stay), ``periodic`` (last node = first node + ``shift`` ∈ 2πℤⁿ, equal end slopes;
    the first node moves, the last follows it; ``shift`` defaults to the nodes' own).
    ``limits``: joint limits the deformed path keeps (see the module docstring).
    """
    return deform_many(robot, path, [Problem(t, q, dict(branches or {}), bc, shift, limits)],
                       params)[0]


def deform_many(robot: Manipulator, path: TaskPath, problems: list[Problem],
                params: DeformParams | None = None,
                limits: JointLimits | None = None) -> list[DeformResult]:
    """:func:`deform` for many paths at once: their self-motions are traced in one batch per
    round (the expensive part), each optimisation runs on its own.  ``limits`` holds for every
    problem that has none of its own (``Problem.limits``)."""
    p = params or DeformParams()
    states = []
    for pr in problems:
        t = np.asarray(pr.t, dtype=float)
        Q, _ = newton_project(robot, path.x(t), np.asarray(pr.q, dtype=float))
        shift = np.zeros(Q.shape[1])
        if pr.bc == "periodic":
            shift = periodic_shift(Q) if pr.shift is None else np.asarray(pr.shift, float)
            Q[-1] = Q[0] + shift
        st = _State(t, Q, dict(pr.branches), pr.bc, shift, drift=path.drift,
                    limits=pr.limits if pr.limits is not None else limits)
        st.span = p.span
        st.reset(path)
        # the initial spline must already hold the task to the tolerance
        for _ in range(p.max_rounds):
            cost = _cost(robot, st)
            err, _, per = task_error(robot, path, cost, st.Q, p.mesh_factor)
            if err <= p.task_tol or st.node_limit:
                break
            _refine(robot, path, st, cost, _share_intervals(per), p)
        st.history = [_cost(robot, st).value_and_grad(st.Q)[0]]
        states.append(st)
    while True:
        active = [st for st in states if not st.done]
        if not active:
            break
        frames = _build_frames(robot, path, active, p)
        for st, fr in zip(active, frames, strict=True):
            _optimise(robot, path, st, fr, p)
    out = []
    for st in states:
        cost = _cost(robot, st)
        err, worst, _ = task_error(robot, path, cost, st.Q, p.mesh_factor)
        out.append(DeformResult(st.t, st.Q, cost.value_and_grad(st.Q)[0], err, worst,
                                st.residual, st.rounds, st.iterations, st.history,
                                st.refinements, st.converged, st.message, st.bc, st.limit,
                                st.cost_change, st.shift, _excursion(st, p)))
    return out


def _violations(st: _State, p: DeformParams) -> tuple[np.ndarray, np.ndarray]:
    """A limited state's excursions past its limits: per interval and per node."""
    sp = node_spline(st.t, st.Q, st.bc, st.shift)
    return spline_violation(st.limits, sp, st.t, st.Q, p.mesh_factor)


def _excursion(st: _State, p: DeformParams) -> float:
    """The largest excursion of a state's spline past its limits (0 without limits)."""
    if st.limits is None:
        return 0.0
    between, at_nodes = _violations(st, p)
    return float(max(between.max(initial=0.0), at_nodes.max(initial=0.0)))


def _cost(robot: Manipulator, st: _State) -> SplineCost:
    """The exact cost of a state's current nodes (its times, boundary condition and shift).

    Kept on the state until the node times change: a round asks for it several times, and
    building M (a spline basis evaluated at every Gauss point) was a tenth of Step 3."""
    key = (st.t.tobytes(), st.bc, st.shift.tobytes())
    if st.cost_cache is None or st.cost_cache[0] != key:
        st.cost_cache = (key, SplineCost(st.t, robot.W, st.bc, st.shift, st.drift))
    return st.cost_cache[1]


def _refine(robot: Manipulator, path: TaskPath, st: _State, cost: SplineCost,
            need: np.ndarray, p: DeformParams) -> None:
    """Add a node in the middle of the intervals ``need`` (those first go in when the node
    limit leaves no room for all), on the task (the spline there, projected)."""
    room = p.max_nodes - len(st.t)
    if room <= 0:
        st.node_limit = True
        return
    _split(robot, path, st, cost, np.sort(need[:room]))


def _split(robot: Manipulator, path: TaskPath, st: _State, cost: SplineCost,
           intervals: np.ndarray) -> None:
    """Insert a node in the middle of each of the given (sorted) intervals, on the task."""
    tm = 0.5 * (st.t[intervals] + st.t[intervals + 1])
    qm, _ = newton_project(robot, path.x(tm), cost.values(st.Q, tm))
    st.branches = {i + int(np.sum(intervals < i)): b for i, b in st.branches.items()}
    st.press = {(i + int(np.sum(intervals < i)), side): n for (i, side), n in st.press.items()}
    st.t = np.insert(st.t, intervals + 1, tm)
    st.Q = np.insert(st.Q, intervals + 1, qm, axis=0)
    st.reset(path)
    st.refinements += 1
    st.history.append(_cost(robot, st).value_and_grad(st.Q)[0])


def _optimise(robot: Manipulator, path: TaskPath, st: _State, frame: _Frame,
              p: DeformParams) -> None:
    """One round: the NLP solver (``p.solver``: projected Newton or L-BFGS-B) on the current
    self-motions, then decide what comes next."""
    cost = _cost(robot, st)
    var = np.flatnonzero(st.movable)
    periodic = st.bc == "periodic"

    def fun(uv: np.ndarray) -> tuple[float, np.ndarray]:
        u = np.zeros(len(frame.lo))
        u[var] = uv
        Qu, T = frame.eval(u)
        if periodic:
            Qu[-1] = Qu[0] + st.shift
        G, dQ = cost.value_and_grad(Qu)
        return G, np.einsum("ij,ij->i", dQ, T)[var]

    def fgh(uv: np.ndarray):
        """Value, gradient and exact Hessian in u:
        ∂²G/∂u_a∂u_b = M_ab T_aᵀ W T_b + δ_ab (M Q W)_a · d²q_a/du_a²."""
        u = np.zeros(len(frame.lo))
        u[var] = uv
        Qu, T, C = frame.eval(u, curvature=True)
        if periodic:
            Qu[-1], T[-1], C[-1] = Qu[0] + st.shift, 0.0, 0.0
        G, dQ = cost.value_and_grad(Qu)
        Mfull = cost.M_full
        H = Mfull * (T @ robot.W @ T.T)
        H[np.diag_indices_from(H)] += np.einsum("ij,ij->i", dQ, C)
        g = np.einsum("ij,ij->i", dQ, T)
        return G, g[var], H[np.ix_(var, var)]

    if p.solver == "newton":
        x_opt, nit, msg = projected_newton(fgh, np.zeros(len(var)), frame.lo[var],
                                           frame.hi[var], gtol=p.gtol, max_iter=p.max_iter)
        res = _Res(x_opt, nit, msg)
    else:
        res = minimize(fun, np.zeros(len(var)), jac=True, method="L-BFGS-B",
                       bounds=list(zip(frame.lo[var], frame.hi[var], strict=True)),
                       options={"maxiter": p.max_iter, "gtol": p.gtol, "ftol": 1e-16,
                                "maxcor": 20})
    st.iterations += int(res.nit)
    st.rounds += 1
    st.message = str(res.message)
    u = np.zeros(len(st.t))
    u[var] = res.x
    Qn, _ = frame.eval(u)
    if periodic:
        Qn[-1] = Qn[0] + st.shift
    st.Q, _ = newton_project(robot, st.x, Qn)
    if periodic:
        st.Q[-1] = st.Q[0] + st.shift  # exactly the image (projection rounds differently)
    st.history.append(cost.value_and_grad(st.Q)[0])
    st.last_gain = st.history[-2] - st.history[-1]  # this round's decrease (same nodes)
    low = res.x <= frame.lo[var] + p.bound_margin
    high = res.x >= frame.hi[var] - p.bound_margin
    at_bound = low | high
    regular = np.array([i not in st.branches for i in var])
    if np.any(at_bound):
        st.span = p.span
    elif np.any(regular):
        # nodes moved little: the next round's self-motions need not reach as far
        # (quantised to span / 2^j so that few trace batches of equal reach remain)
        moved = float(np.abs(res.x[regular]).max())
        level = np.clip(np.floor(np.log2(p.span / max(4 * moved, 1e-300))), 0, 3)
        st.span = float(p.span / 2**level)
    for j, i in enumerate(var):
        if i in st.branches:
            for side, hit in ((-1, low[j]), (1, high[j])):
                st.press[(i, side)] = st.press.get((i, side), 0) + 1 if hit else 0
    g = fun(res.x)[1]
    st.residual = float(np.abs(g[~at_bound]).max()) if np.any(~at_bound) else 0.0
    # First the discretisation: a spline that strays from the task lets the optimiser cut
    # corners (and, across a hole of the solution surface, even change class), so nodes are
    # added wherever eq. (14) is exceeded before anything else.
    err, worst, per, point = _task_errors(robot, path, cost, st.Q, p.mesh_factor)
    if err > p.task_tol and st.rounds < p.max_rounds and not st.node_limit:
        _refine(robot, path, st, cost, _share_intervals(per), p)
        if not st.node_limit:
            return
    stalled = st.last_gain <= p.stall_tol * abs(st.history[-1])
    if np.any(at_bound) and st.rounds < p.max_rounds and not stalled:
        return  # rebuild the self-motions around the new nodes and go on
    if np.any(at_bound) and stalled:
        # The optimum of this class lies on its boundary (typically a node pressing towards a
        # bifurcation point, which it may approach but never reach): the cost has stopped
        # moving, so this is the class's infimum to within stall_tol.
        st.limit = True
    st.converged = (not np.any(at_bound) or st.limit) and err <= p.task_tol
    if st.node_limit and err > p.task_tol:
        st.message = f"node limit {p.max_nodes} reached with eq. (14) = {err:.2e}"
    # Discretisation (cost_tol > 0).  Graded refinement first: every interval's share of the
    # cost change that doubling would cause is estimated (doubling_estimate) and the largest
    # shares are halved until the estimated total is below estimate_tol × cost_tol.  Then the
    # check: all nodes doubled, optimised again, accepted when G moves by less than cost_tol
    # (relative); otherwise graded again from the doubled nodes, at most max_doublings
    # checks.  The last check's (finer) result is returned.
    G = st.history[-1]
    if st.g_before_doubling is not None:  # this round optimised a doubled node set
        st.cost_change = abs(G - st.g_before_doubling) / max(abs(G), 1e-300)
        st.g_before_doubling = None
    passed = bool(st.cost_change <= p.cost_tol)  # False while unchecked (NaN)
    if st.converged and p.cost_tol > 0 and st.rounds < p.max_rounds and not passed:
        est = doubling_estimate(robot, path, st.t, st.Q, st.bc, st.shift)
        room = max(0, (p.max_nodes + 1) // 2 - len(st.t))  # the check must still fit
        marked = _mark(est, p.estimate_tol * p.cost_tol * abs(G))[:room]
        if marked.size:
            _split(robot, path, st, cost, np.sort(marked))
            return
        if st.doublings < p.max_doublings and 2 * len(st.t) - 1 <= p.max_nodes:
            st.g_before_doubling = G
            st.doublings += 1
            _split(robot, path, st, cost, np.arange(len(st.t) - 1))
            return
    # Last, the task pointwise: eq. (14) is an integral, and at its 1e-9 a short stretch
    # between two nodes may still stray by ~1e-6.  Checked only once all else has settled
    # (early rounds stray more, and nodes added for them would stay), then optimised again.
    if st.converged and worst > p.point_tol and st.rounds < p.max_rounds:
        _refine(robot, path, st, cost, _largest_first(point > p.point_tol, point), p)
        if not st.node_limit:
            return
        st.converged = False
        st.message = (f"node limit {p.max_nodes} reached with a task error of {worst:.2e} "
                      f"(point_tol {p.point_tol:g})")
    if st.converged and st.limits is not None and not _keep_inside(robot, path, st, cost, p):
        return
    st.done = True


def _keep_inside(robot: Manipulator, path: TaskPath, st: _State, cost: SplineCost,
                 p: DeformParams) -> bool:
    """With limits, after all else has converged: whether the spline stays inside them (to
    ``limit_tol``).  If not, and rounds are left, prepare another round — a node outside
    (projection rounding) is pulled back in when its self-motion is rebuilt; where the spline
    swings out between nodes a node is added — and return False; out of rounds or nodes,
    mark the state not converged and return True."""
    between, at_nodes = _violations(st, p)
    worst = float(max(between.max(initial=0.0), at_nodes.max(initial=0.0)))
    if worst <= p.limit_tol:
        return True
    if st.rounds < p.max_rounds:
        if at_nodes.max() > p.limit_tol:
            st.span = p.span
            return False
        _refine(robot, path, st, cost, _largest_first(between > p.limit_tol, between), p)
        if not st.node_limit:
            return False
    st.converged = False
    st.message = (f"a joint limit is exceeded by {worst:.2e} rad (limit_tol {p.limit_tol:g}) "
                  f"with {len(st.t)} nodes after {st.rounds} rounds")
    return True


def interval_costs(t: np.ndarray, Q: np.ndarray, W: np.ndarray, bc: str = "free",
                   shift: np.ndarray | None = None, drift: Drift | None = None) -> np.ndarray:
    """Each interval's share of G for the spline through the nodes (exact, 3-point Gauss)."""
    v = node_spline(t, Q, bc, shift).derivative()
    if drift is not None:  # cut at the orientation's knots as well, then summed per interval
        x, w = gauss_points(float(t[0]), float(t[-1]), np.union1d(t, drift.breaks))
        vx = v(x)
        rate = 0.5 * np.einsum("ni,ij,nj->n", vx, W, vx) + drift.rate(x, vx)
        k = np.clip(np.searchsorted(t, x, side="right") - 1, 0, len(t) - 2)
        return np.bincount(k, weights=w * rate, minlength=len(t) - 1)
    mid, half = 0.5 * (t[1:] + t[:-1]), 0.5 * np.diff(t)
    d = v((mid[:, None] + half[:, None] * _GL_X[None, :]).ravel()).reshape(len(mid), 3, -1)
    return 0.5 * np.einsum("kgi,ij,kgj,g->k", d, W, d, _GL_W) * half


def doubling_estimate(robot: Manipulator, path: TaskPath, t: np.ndarray, Q: np.ndarray,
                      bc: str = "free", shift: np.ndarray | None = None) -> np.ndarray:
    """A posteriori error of G per interval: how much its share of G changes when a node is
    added in its middle (the spline there projected onto the task, the other nodes fixed).
    The sum estimates the cost change of doubling all nodes; near-singular stretches, where
    the spline gains most by leaving the task between nodes, stand out."""
    tm = 0.5 * (t[1:] + t[:-1])
    qm, _ = newton_project(robot, path.x(tm), node_spline(t, Q, bc, shift)(tm))
    t2 = np.empty(2 * len(t) - 1)
    t2[0::2], t2[1::2] = t, tm
    Q2 = np.empty((len(t2), Q.shape[1]))
    Q2[0::2], Q2[1::2] = Q, qm
    fine = interval_costs(t2, Q2, robot.W, bc, shift, path.drift)
    return fine[0::2] + fine[1::2] - interval_costs(t, Q, robot.W, bc, shift, path.drift)


def _mark(est: np.ndarray, budget: float) -> np.ndarray:
    """Intervals to halve, largest |estimate| first: the fewest whose removal leaves at most
    half the budget (none when the whole estimate is within it)."""
    a = np.abs(est)
    if a.sum() <= budget:
        return np.zeros(0, dtype=int)
    order = np.argsort(-a, kind="stable")
    rest = a.sum() - np.cumsum(a[order])
    n = int(np.argmax(rest <= 0.5 * budget)) + 1 if np.any(rest <= 0.5 * budget) else len(a)
    return order[:n]


def initial_nodes(t_path: np.ndarray, q_path: np.ndarray, qdot_path: np.ndarray,
                  W: np.ndarray, t0: float, t1: float, *, density: float, min_nodes: int,
                  max_step: float, max_nodes: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (12): node times on [t0, t1] and the initial path's configurations there.

    Nodes are equidistributed in the monitor s(t) = ∫ sqrt(1 + (‖q̇‖_W / v)²) dt, with v the
    path's mean speed: evenly spaced in time where the path moves steadily, denser where it
    moves fast (near bifurcation points initial paths can turn very quickly).  Their number
    is the largest of ``min_nodes``, density × duration and W-arc length / ``max_step``.
    """
    from pipeline.kinematics.jointpath import hermite

    sp = hermite(t_path, q_path, qdot_path)
    tt = np.linspace(t0, t1, 2001)
    speed = np.sqrt(np.einsum("ni,ij,nj->n", sp.derivative()(tt), W, sp.derivative()(tt)))
    dt = np.diff(tt)
    arc = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * dt))
    v = max(arc / (t1 - t0), 1e-12)
    mon = np.sqrt(1.0 + (speed / v) ** 2)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (mon[1:] + mon[:-1]) * dt)])
    k = max(min_nodes, int(np.ceil(density * (t1 - t0))) + 1, int(np.ceil(arc / max_step)) + 1)
    k = min(k, max_nodes)
    ts = np.interp(np.linspace(0.0, s[-1], k), s, tt)
    ts[0], ts[-1] = t0, t1
    return ts, sp(ts)
