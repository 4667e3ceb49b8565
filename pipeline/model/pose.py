"""A planar 4R arm tracking a pose (position and a constant orientation), seen as its 3R wrist.

With the end-effector orientation φ = q₁ + q₂ + q₃ + q₄ held constant, the last joint is
determined by the first three, q₄ = φ − (q₁ + q₂ + q₃), and the wrist (joint 4) must follow
w(t) = x(t) − l₄ (cos φ, sin φ).  So the 4R pose task *is* the 3R position task of the wrist,
exactly: the same joint paths q₁..₃(t), the same cost, since q̇₄ = −(q̇₁ + q̇₂ + q̇₃) makes
½ q̇ᵀ W₄ q̇ = ½ q̇₃ᵀ (Aᵀ W₄ A) q̇₃ with A = [I₃; −1 −1 −1]
(:func:`~pipeline.model.robots.wrist_reduction`).  The whole algorithm runs on the wrist task;
this module maps its joint paths back to the robot's four joints for export and figures.

Pure functions and frozen data; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.model.robots import PlanarArm, wrist_reduction


@dataclass(frozen=True, eq=False)
class PoseReduction:
    """The 4R arm and the constant orientation that turn its pose task into a wrist task.

    ``arm`` is the robot itself (four links, its 4×4 weights); ``orientation`` is φ in
    radians (the direction of the last link, wrist to tool point)."""

    arm: PlanarArm
    orientation: float

    @property
    def tool(self) -> float:
        """l₄: the distance from the wrist (joint 4) to the end effector."""
        return float(self.arm.links[3])

    def wrist_offset(self) -> np.ndarray:
        """l₄ (cos φ, sin φ): end effector minus wrist."""
        return self.tool * np.array([np.cos(self.orientation), np.sin(self.orientation)])

    def wrist_points(self, x: np.ndarray) -> np.ndarray:
        """The wrist points w = x − l₄ (cos φ, sin φ) of end-effector points ``x``."""
        return np.asarray(x, dtype=float) - self.wrist_offset()

    def wrist_arm(self) -> PlanarArm:
        """The 3R arm the algorithm plans for: links l₁..l₃, weights Aᵀ W₄ A."""
        return PlanarArm(self.arm.links[:3], wrist_reduction(self.arm.W),
                         name=f"{self.arm.name} (wrist)")

    def joints(self, q: np.ndarray) -> np.ndarray:
        """The robot's four joint angles of wrist configurations ``q`` (…, 3)."""
        q = np.asarray(q, dtype=float)
        q4 = self.orientation - q.sum(axis=-1, keepdims=True)
        return np.concatenate([q, q4], axis=-1)

    def joint_rates(self, qdot: np.ndarray) -> np.ndarray:
        """The four joint velocities (or accelerations) of wrist ones: q̇₄ = −Σ q̇ᵢ."""
        qdot = np.asarray(qdot, dtype=float)
        return np.concatenate([qdot, -qdot.sum(axis=-1, keepdims=True)], axis=-1)

    def canonical(self) -> dict:
        """Plain data for the task's hash and the artifacts' record."""
        return {"links": self.arm.links.tolist(), "W": self.arm.W.tolist(),
                "orientation": float(self.orientation)}
