"""A planar 4R arm tracking a pose (position and orientation), seen as its 3R wrist.

With the end-effector orientation φ = q₁ + q₂ + q₃ + q₄ held constant, the last joint is
determined by the first three, q₄ = φ − (q₁ + q₂ + q₃), and the wrist (joint 4) must follow
w(t) = x(t) − l₄ (cos φ, sin φ).  So the 4R pose task *is* the 3R position task of the wrist,
exactly: the same joint paths q₁..₃(t), the same cost, since q̇₄ = −(q̇₁ + q̇₂ + q̇₃) makes
½ q̇ᵀ W₄ q̇ = ½ q̇₃ᵀ (Aᵀ W₄ A) q̇₃ with A = [I₃; −1 −1 −1]
(:func:`~pipeline.model.robots.wrist_reduction`).  The whole algorithm runs on the wrist task;
this module maps its joint paths back to the robot's four joints for export and figures.

A *varying* orientation φ(t) (one angle per waypoint, splined like the position) keeps the
reduction exact but not the cost: q̇₄ = φ̇ − Σq̇ᵢ, so with q̇ = A q̇₃ + e₄ φ̇

    ½ q̇ᵀ W₄ q̇ = ½ q̇₃ᵀ W₃ q̇₃ + φ̇ gᵀ q̇₃ + ½ w₄₄ φ̇²,    W₃ = Aᵀ W₄ A,  g = Aᵀ W₄ e₄.

:class:`Drift` carries the two extra terms.  Completing the square gives the form the lower
bounds use, ½ (q̇₃ − φ̇ d)ᵀ W₃ (q̇₃ − φ̇ d) + ½ c φ̇² with d = −W₃⁻¹ g and c = w₄₄ − gᵀ W₃⁻¹ g
≥ 0: a chord bound over [t_k, t_{k+1}] is the usual one of Δq − Δφ·d, plus ½ c ∫ φ̇², the part
of the cost no joint path can avoid.  (Unit weights: d = ¼ (1, 1, 1), c = ¼.)

Pure functions and frozen data; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import CubicSpline

from pipeline.model.robots import PlanarArm, wrist_reduction

_GL_X, _GL_W = np.polynomial.legendre.leggauss(3)


def gauss_points(t0: float, t1: float, breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-point Gauss–Legendre nodes and weights on [t0, t1] cut at ``breaks``: exact for any
    piecewise polynomial of degree ≤ 5 whose pieces end at those breaks."""
    inner = breaks[(breaks > t0) & (breaks < t1)]
    edges = np.concatenate([[t0], inner, [t1]])
    a, b = edges[:-1], edges[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    return ((mid[:, None] + half[:, None] * _GL_X).ravel(),
            (half[:, None] * _GL_W).ravel())


@dataclass(frozen=True, eq=False)
class Drift:
    """The cost terms a varying orientation φ(t) adds to the wrist task's ½ q̇ᵀ W₃ q̇.

    ``phi`` is the orientation spline, ``g`` = Aᵀ W₄ e₄ and ``w44`` the robot's own weight on
    its last joint; ``W`` is the wrist's W₃.  See the module docstring for the algebra."""

    phi: CubicSpline
    g: np.ndarray
    w44: float
    W: np.ndarray

    @cached_property
    def d(self) -> np.ndarray:
        """The direction of the drift: the cost is ½ ‖q̇ − φ̇ d‖²_W₃ + ½ c φ̇²."""
        return -np.linalg.solve(self.W, self.g)

    @cached_property
    def c(self) -> float:
        """The weight of the unavoidable part ½ c φ̇² (≥ 0: a Schur complement of W₄)."""
        return float(self.w44 + self.g @ self.d)

    @property
    def breaks(self) -> np.ndarray:
        return self.phi.x

    def phidot(self, t: np.ndarray | float) -> np.ndarray:
        return self.phi(t, 1)

    def shift(self, t: np.ndarray | float) -> np.ndarray:
        """b(t) = φ(t)·d, shape (..., 3): the chord bounds measure q − b."""
        return np.asarray(self.phi(t))[..., None] * self.d

    def rate(self, t: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The extra cost rate φ̇ gᵀ v + ½ w₄₄ φ̇² at times ``t`` for wrist velocities ``v``."""
        w = self.phidot(t)
        return w * (v @ self.g) + 0.5 * self.w44 * w * w

    def _square(self, t0: float, t1: float, weight: float) -> float:
        x, w = gauss_points(t0, t1, self.breaks)
        return 0.5 * weight * float(np.sum(w * self.phidot(x) ** 2))

    def constant(self, t0: float, t1: float) -> float:
        """½ w₄₄ ∫ φ̇² over [t0, t1], exactly (φ̇² is a quartic between the spline's knots)."""
        return self._square(t0, t1, self.w44)

    def floor(self, t0: float, t1: float) -> float:
        """½ c ∫ φ̇² over [t0, t1]: what every joint path pays, whatever it does."""
        return self._square(t0, t1, self.c)

    def cross(self, t0: float, t1: float, velocity) -> float:
        """∫ φ̇ gᵀ q̇ over [t0, t1] for a velocity that is a piecewise quadratic with pieces
        ending at the task's knots or at knots of its own: pass those as
        ``velocity.x`` (a scipy PPoly's breakpoints)."""
        breaks = np.union1d(self.breaks, np.asarray(getattr(velocity, "x", [])))
        x, w = gauss_points(t0, t1, breaks)
        return float(np.sum(w * self.phidot(x) * (velocity(x) @ self.g)))


@dataclass(frozen=True, eq=False)
class PoseReduction:
    """The 4R arm and the orientation that turn its pose task into a wrist task.

    ``arm`` is the robot itself (four links, its 4×4 weights); ``orientation`` is φ in
    radians (the direction of the last link, wrist to tool point): one constant angle, or
    with ``turn`` the spline φ(t) of a varying orientation (``orientation`` is then φ(0))."""

    arm: PlanarArm
    orientation: float
    turn: CubicSpline | None = None

    @property
    def tool(self) -> float:
        """l₄: the distance from the wrist (joint 4) to the end effector."""
        return float(self.arm.links[3])

    @property
    def varying(self) -> bool:
        return self.turn is not None

    def phi(self, t: np.ndarray | float | None = None) -> np.ndarray | float:
        """φ at times ``t`` (the constant φ when it does not vary)."""
        if self.turn is None:
            return self.orientation if t is None else np.full(np.shape(t), self.orientation)
        if t is None:
            raise ValueError("a varying orientation needs the times")
        return self.turn(t)

    def wrist_offset(self, t: np.ndarray | float | None = None) -> np.ndarray:
        """l₄ (cos φ, sin φ): end effector minus wrist, shape (..., 2)."""
        phi = np.asarray(self.phi(t))
        return self.tool * np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    def wrist_points(self, x: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        """The wrist points w = x − l₄ (cos φ, sin φ) of end-effector points ``x``."""
        return np.asarray(x, dtype=float) - self.wrist_offset(t)

    def drift(self) -> Drift | None:
        """The cost terms of a varying orientation (None for a constant one)."""
        if self.turn is None:
            return None
        A = np.vstack([np.eye(3), -np.ones((1, 3))])
        W4 = np.asarray(self.arm.W, dtype=float)
        return Drift(self.turn, A.T @ W4[:, 3], float(W4[3, 3]), A.T @ W4 @ A)

    def wrist_arm(self) -> PlanarArm:
        """The 3R arm the algorithm plans for: links l₁..l₃, weights Aᵀ W₄ A."""
        return PlanarArm(self.arm.links[:3], wrist_reduction(self.arm.W),
                         name=f"{self.arm.name} (wrist)")

    def joints(self, q: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        """The robot's four joint angles of wrist configurations ``q`` (…, 3) at times ``t``
        (needed only when the orientation varies)."""
        q = np.asarray(q, dtype=float)
        q4 = np.asarray(self.phi(t))[..., None] - q.sum(axis=-1, keepdims=True)
        return np.concatenate([q, q4], axis=-1)

    def joint_rates(self, qdot: np.ndarray, t: np.ndarray | None = None,
                    order: int = 1) -> np.ndarray:
        """The four joint velocities (``order`` 1) or accelerations (2) of wrist ones:
        q₄⁽ᵏ⁾ = φ⁽ᵏ⁾ − Σ qᵢ⁽ᵏ⁾ (φ⁽ᵏ⁾ = 0 for a constant orientation)."""
        qdot = np.asarray(qdot, dtype=float)
        last = -qdot.sum(axis=-1, keepdims=True)
        if self.turn is not None:
            if t is None:
                raise ValueError("a varying orientation needs the times")
            last = last + np.asarray(self.turn(t, order))[..., None]
        return np.concatenate([qdot, last], axis=-1)

    def canonical(self) -> dict:
        """Plain data for the task's hash and the artifacts' record."""
        data = {"links": self.arm.links.tolist(), "W": self.arm.W.tolist(),
                "orientation": float(self.orientation)}
        if self.turn is not None:
            data["orientation"] = self.turn(self.turn.x).tolist()
        return data
