"""Manipulator models: kinematics and weights, no algorithm knowledge.

Shapes follow the spatialmath convention: configurations are ``(..., n)`` arrays, task points
``(..., task_dim)``; every function is vectorised over the leading axes.

The seam between robots and the algorithm has two levels:

* :class:`Manipulator` is all the *generic* parts use (self-motion tracing and Newton
  projection, the planner, joint paths, boundary pinning, Steps 2–5's deformations and
  searches, the multi-start): forward kinematics ``fk``, ``jacobian``, the weighted
  pseudoinverse (eq. 3), the W-unit null-space vector (eq. 7, one degree of redundancy), the
  singularity measure, the weight matrix ``W`` of the cost ``G = ∫ ½ q̇ᵀ W q̇ dt`` and its
  norm.  Nothing there assumes a diagonal ``W``, a planar arm or three joints.
* :class:`PlanarThreeR` adds the link lengths and joint positions that the *planar 3R only*
  parts rely on: Step 1's solution-space structure (four-bar / Grashof geometry, connection
  paths), the analytic self-motions, the certificate's cells and the grid DP.  Those parts
  enter through :func:`require_planar_3r`, which refuses any other robot with one line.

A planar 4R arm with a fixed-orientation task plugs in as a 3R wrist-position task with the
full weight matrix ``Aᵀ W₄ A`` (see :func:`wrist_reduction`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from pipeline.model.errors import InputError

PAPER_LINKS = (6 / 15, 5 / 15, 4 / 15)


@runtime_checkable
class Manipulator(Protocol):
    """What the generic parts of the algorithm need from a robot with one degree of redundancy.

    ``dof = task_dim + 1``.  Members and their users: ``fk``, ``pinv`` (Newton projection onto
    the task, task errors, Step 3's node projection), ``jacobian`` and ``pinv_of`` (eq. 2 in
    the planner, the velocity correction of joint paths), ``null_vector`` (self-motion
    tracing, the deformations' self-motion coordinates, boundary moves, strips),
    ``manipulability`` (the planner's singularity guard), ``W`` and ``w_norm`` (every cost and
    arc length), ``dof`` and ``task_dim`` (array shapes).
    """

    W: np.ndarray

    @property
    def dof(self) -> int: ...

    @property
    def task_dim(self) -> int: ...

    def fk(self, q: np.ndarray) -> np.ndarray: ...

    def jacobian(self, q: np.ndarray) -> np.ndarray: ...

    def pinv(self, q: np.ndarray) -> np.ndarray: ...

    def pinv_of(self, J: np.ndarray) -> np.ndarray: ...

    def null_vector(self, q: np.ndarray) -> np.ndarray: ...

    def manipulability(self, q: np.ndarray) -> np.ndarray: ...

    def w_norm(self, dq: np.ndarray) -> np.ndarray: ...


@runtime_checkable
class PlanarThreeR(Manipulator, Protocol):
    """A planar 3R arm tracking a position: what the planar-3R-only parts need besides.

    ``links`` (l1, l2, l3) fix the four-bar geometry of Step 1 and the closed-form
    self-motions of the certificate and the grid DP; ``absolute_angles`` and
    ``joint_positions`` give the links' directions and the quadrilateral (base, joint 2,
    joint 3, end effector) of the connection paths.  Check with :func:`require_planar_3r`.
    """

    links: np.ndarray

    def absolute_angles(self, q: np.ndarray) -> np.ndarray: ...

    def joint_positions(self, q: np.ndarray) -> np.ndarray: ...


def is_planar_3r(robot: object) -> bool:
    """Whether ``robot`` is a planar 3R arm tracking a 2-D position (:class:`PlanarThreeR`)."""
    return (isinstance(robot, PlanarThreeR) and robot.dof == 3 and robot.task_dim == 2
            and np.shape(robot.links) == (3,))


def require_planar_3r(robot: object, what: str) -> PlanarThreeR:
    """The door of the planar-3R-only parts: return ``robot`` or raise a one-line InputError.

    ``what`` names the part (e.g. "Step 1 (the solution-space structure)").
    """
    if is_planar_3r(robot):
        return robot  # type: ignore[return-value]
    if isinstance(robot, PlanarThreeR):
        got = f"this robot has {np.size(robot.links)} links"
    else:
        got = f"this robot ({type(robot).__name__}) gives no planar link lengths"
    raise InputError("robot", f"{what} works for planar 3R arms only (links [l1, l2, l3]); "
                     f"{got}")


def transmission_weights(links: np.ndarray) -> np.ndarray:
    """Section 7.1: ρ_i = total link length beyond joint i, W = diag(ρ²)."""
    links = np.asarray(links, dtype=float)
    rho = np.cumsum(links[::-1])[::-1]
    return np.diag(rho**2)


def check_weight_matrix(W: np.ndarray, n: int) -> np.ndarray:
    """Return ``W`` as a float (n, n) array or raise ValueError saying what is wrong."""
    W = np.asarray(W, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (n, n):
        raise ValueError(f"must be {n} diagonal entries or an {n}x{n} matrix, got shape {W.shape}")
    if not np.all(np.isfinite(W)):
        raise ValueError("must be finite (no NaN or infinity)")
    if not np.allclose(W, W.T, rtol=0, atol=1e-12 * max(1.0, np.abs(W).max())):
        raise ValueError("must be symmetric")
    if np.linalg.eigvalsh(W).min() <= 0:
        raise ValueError("must be positive definite")
    return 0.5 * (W + W.T)


def _sym_sqrt(W: np.ndarray, power: float) -> np.ndarray:
    vals, vecs = np.linalg.eigh(W)
    return (vecs * vals**power) @ vecs.T


def _jacobian3(links: np.ndarray, q: np.ndarray) -> np.ndarray:
    """:meth:`PlanarArm.jacobian` of a 3-link arm, written out: the same sums in the same
    order (bit for bit the general code's result), without its cumsum and stack overheads,
    which dominate on the small batches self-motion tracing works on."""
    p1 = q[..., 0]
    p2 = p1 + q[..., 1]
    p3 = p2 + q[..., 2]
    s3, c3 = links[2] * np.sin(p3), links[2] * np.cos(p3)
    s2, c2 = s3 + links[1] * np.sin(p2), c3 + links[1] * np.cos(p2)
    J = np.empty(q.shape[:-1] + (2, 3))
    J[..., 0, 0] = -(s2 + links[0] * np.sin(p1))
    J[..., 1, 0] = c2 + links[0] * np.cos(p1)
    J[..., 0, 1], J[..., 1, 1] = -s2, c2
    J[..., 0, 2], J[..., 1, 2] = -s3, c3
    return J


@dataclass(frozen=True, eq=False)
class PlanarArm:
    """Planar serial arm with revolute joints; relative joint angles ``q``.

    Parameters
    ----------
    links : sequence of float, shape (n,)
        Link lengths l_i (the paper's arm: 6/15, 5/15, 4/15).
    W : ndarray of shape (n, n) or (n,), optional
        Symmetric positive-definite weight matrix of the cost; a vector is its diagonal.
        Default: the transmission weights of Section 7.1, ``diag(ρ²)``.
    name : str
        A label for summaries.
    """

    links: np.ndarray
    W: np.ndarray = None  # type: ignore[assignment]
    name: str = "planar-arm"
    _W_inv: np.ndarray = field(init=False, repr=False)
    _W_inv_sqrt: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        links = np.asarray(self.links, dtype=float).reshape(-1)
        if links.size < 2 or np.any(links <= 0):
            raise ValueError("links must be at least two positive lengths")
        if self.W is None:
            W = transmission_weights(links)
        else:
            W = check_weight_matrix(self.W, links.size)
        object.__setattr__(self, "links", links)
        object.__setattr__(self, "W", W)
        object.__setattr__(self, "_W_inv", np.linalg.inv(W))
        object.__setattr__(self, "_W_inv_sqrt", _sym_sqrt(W, -0.5))

    # -- sizes -------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return int(self.links.size)

    @property
    def task_dim(self) -> int:
        return 2

    @property
    def reach(self) -> tuple[float, float]:
        """Inner and outer workspace radius (critical values)."""
        total = float(self.links.sum())
        return max(0.0, 2 * float(self.links.max()) - total), total

    # -- kinematics --------------------------------------------------------------------
    def absolute_angles(self, q: np.ndarray) -> np.ndarray:
        """Absolute link angles φ_i = q_1 + … + q_i, shape like ``q``."""
        return np.cumsum(np.asarray(q, dtype=float), axis=-1)

    def joint_positions(self, q: np.ndarray) -> np.ndarray:
        """Positions of joints 1..n and the end effector, shape ``(..., n + 1, 2)``."""
        phi = self.absolute_angles(q)
        steps = self.links[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=-1)  # (..., n, 2)
        zero = np.zeros(steps.shape[:-2] + (1, 2))
        return np.concatenate([zero, np.cumsum(steps, axis=-2)], axis=-2)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector position f(q), shape ``(..., 2)``."""
        phi = self.absolute_angles(q)
        return np.stack([np.cos(phi) @ self.links, np.sin(phi) @ self.links], axis=-1)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """J = ∂f/∂q, shape ``(..., 2, n)``; column i is the planar twist of joint i."""
        if self.links.size == 3:
            return _jacobian3(self.links, np.asarray(q, dtype=float))
        phi = self.absolute_angles(q)
        cx = self.links * np.cos(phi)
        sy = self.links * np.sin(phi)
        # d x / d q_i = -sum_{j>=i} l_j sin φ_j ; d y / d q_i = sum_{j>=i} l_j cos φ_j
        tail_s = np.cumsum(sy[..., ::-1], axis=-1)[..., ::-1]
        tail_c = np.cumsum(cx[..., ::-1], axis=-1)[..., ::-1]
        return np.stack([-tail_s, tail_c], axis=-2)

    def pinv(self, q: np.ndarray) -> np.ndarray:
        """Weighted pseudoinverse J† = W⁻¹Jᵀ(JW⁻¹Jᵀ)⁻¹ (eq. 3), shape ``(..., n, 2)``."""
        return self.pinv_of(self.jacobian(q))

    def pinv_of(self, J: np.ndarray) -> np.ndarray:
        """Eq. (3) for given Jacobians (the 2×2 inverse in closed form)."""
        WiJt = self._W_inv @ J.swapaxes(-1, -2)
        M = J @ WiJt
        a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
        det = a * d - b * c
        inv = np.stack([np.stack([d, -b], axis=-1), np.stack([-c, a], axis=-1)], axis=-2)
        return WiJt @ (inv / det[..., None, None])

    def null_vector(self, q: np.ndarray) -> np.ndarray:
        """W-unit null-space direction W^{-1/2} n̂ of eq. (7), shape ``(..., n)``.

        Only for one degree of redundancy (n = 3).  The orientation is global: the vector is
        the cross product of the Jacobian rows, normalised, so self-motions have a consistent
        positive direction everywhere away from singularities.
        """
        c = self.null_raw(q)
        norm = np.sqrt(np.einsum("...i,ij,...j->...", c, self.W, c))
        with np.errstate(invalid="ignore", divide="ignore"):  # NaN at a singularity, by design
            return c / norm[..., None]

    def null_raw(self, q: np.ndarray) -> np.ndarray:
        """Unnormalised null vector J₁ × J₂ (vanishes exactly at singularities)."""
        if self.dof != 3:
            raise ValueError("null_vector needs one degree of redundancy (a 3-link planar arm)")
        J = self.jacobian(q)
        a, b = J[..., 0, :], J[..., 1, :]
        out = np.empty(J.shape[:-2] + (3,))  # a × b, written out (np.cross: 4× the time)
        out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
        out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
        out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        return out

    def manipulability(self, q: np.ndarray) -> np.ndarray:
        """Smallest singular value of J W^{-1/2}: the singularity measure of the planner.

        σ_min² is the smaller eigenvalue of the 2×2 matrix J W⁻¹ Jᵀ (closed form).
        """
        J = self.jacobian(q)
        M = J @ self._W_inv @ J.swapaxes(-1, -2)
        a, b, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 1]
        half_tr = 0.5 * (a + d)
        disc = np.sqrt(np.maximum(half_tr**2 - (a * d - b * b), 0.0))
        return np.sqrt(np.maximum(half_tr - disc, 0.0))

    def w_norm(self, dq: np.ndarray) -> np.ndarray:
        """‖dq‖_W = sqrt(dqᵀ W dq) over the last axis."""
        return np.sqrt(np.einsum("...i,ij,...j->...", dq, self.W, dq))

    @property
    def W_inv(self) -> np.ndarray:
        return self._W_inv

    @property
    def W_inv_sqrt(self) -> np.ndarray:
        return self._W_inv_sqrt

    def describe(self) -> dict:
        return {"name": self.name, "links": self.links.tolist(), "W": self.W.tolist()}


def paper_arm() -> PlanarArm:
    """The 3R arm of Section 7.1: links 6/15, 5/15, 4/15, W = diag(ρ²), ρ = (1, 9/15, 4/15)."""
    return PlanarArm(np.array(PAPER_LINKS), name="paper-3r")


BUILTIN_ROBOTS = {"paper-3r": paper_arm}


def wrist_reduction(W4: np.ndarray) -> np.ndarray:
    """Weight matrix of a 4R arm with fixed end-effector orientation, seen as a 3R arm.

    With φ = q₁+q₂+q₃+q₄ held constant, q̇₄ = −(q̇₁+q̇₂+q̇₃), so q̇ = A q̇₃ with
    A = [I₃; −1 −1 −1] and the cost becomes q̇₃ᵀ (Aᵀ W₄ A) q̇₃: a full 3×3 matrix.  The wrist
    point x − l₄(cos φ, sin φ) is then a 3R position task.
    """
    W4 = check_weight_matrix(W4, 4)
    A = np.vstack([np.eye(3), -np.ones((1, 3))])
    return A.T @ W4 @ A

