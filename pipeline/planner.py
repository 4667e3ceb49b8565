"""Instantaneous RIK resolution (eq. 2) along the task path.

q̇ = J†ẋ + (I − J†J) q̇_N with the weighted pseudoinverse of eq. (3), integrated by a fixed-step
classical Runge–Kutta scheme whose every step is followed by a Newton projection back onto
f(q) = x(t): the task is held to the Newton tolerance at every sample, whatever the step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .robots import PlanarArm
from .selfmotion import newton_project
from .task import TaskPath


class SingularityError(RuntimeError):
    """Raised when the resolution runs into a kinematic singularity."""

    def __init__(self, t: float, sigma: float) -> None:
        self.t = t
        self.sigma = sigma
        super().__init__(f"kinematic singularity at t={t:.6f} (σ_min(J W^-1/2) = {sigma:.2e})")


@dataclass
class Resolution:
    """Joint paths from instantaneous resolution: samples t (N, k+1), q (N, k+1, n)."""

    t: np.ndarray
    q: np.ndarray
    task_error: np.ndarray  # (N,) largest |x(t) − f(q)| over each path's samples


def qdot(robot: PlanarArm, path: TaskPath, q: np.ndarray, t: np.ndarray,
         preferred: np.ndarray | None = None, sign: np.ndarray | float = 1.0) -> np.ndarray:
    """Eq. (2) for rows of q at times t; ``sign`` = −1 integrates backwards in time."""
    Jp = robot.pinv(q)
    xd = np.asarray(sign)[..., None] * path.xdot(t)
    v = np.einsum("...ij,...j->...i", Jp, xd)
    if preferred is not None:
        J = robot.jacobian(q)
        P = np.eye(robot.dof) - Jp @ J
        v = v + np.einsum("...ij,...j->...i", P, preferred)
    return v


def resolve(
    robot: PlanarArm,
    path: TaskPath,
    q0: np.ndarray,
    t0: np.ndarray | float,
    t1: np.ndarray | float,
    *,
    steps: int = 400,
    preferred: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    singular_threshold: float = 1e-6,
    tol: float = 1e-12,
) -> Resolution:
    """Integrate eq. (2) for N paths at once, row i from q0[i] at t0[i] to t1[i].

    Either direction of time works.  ``preferred(t, q)`` gives q̇_N for all rows (default zero:
    the weighted minimum-norm motion).  Every RK4 step is followed by a Newton projection onto
    f(q) = x(t).  Raises :class:`SingularityError` when σ_min(J W^{-1/2}) of any row drops below
    ``singular_threshold`` at a sample after the start.
    """
    q0 = np.atleast_2d(np.asarray(q0, dtype=float))
    N = q0.shape[0]
    t0 = np.broadcast_to(np.asarray(t0, dtype=float), (N,))
    t1 = np.broadcast_to(np.asarray(t1, dtype=float), (N,))
    ts = t0[:, None] + (t1 - t0)[:, None] * np.linspace(0.0, 1.0, steps + 1)[None, :]
    h = (t1 - t0) / steps
    q = np.empty((N, steps + 1, robot.dof))
    q[:, 0], err = newton_project(robot, path.x(t0), q0, tol=tol)
    err_max = err.copy()

    def f(t: np.ndarray, y: np.ndarray) -> np.ndarray:
        pref = None if preferred is None else preferred(t, y)
        return qdot(robot, path, y, t, pref)

    hh = h[:, None]
    for k in range(steps):
        t, y = ts[:, k], q[:, k]
        k1 = f(t, y)
        k2 = f(t + h / 2, y + hh / 2 * k1)
        k3 = f(t + h / 2, y + hh / 2 * k2)
        k4 = f(t + h, y + hh * k3)
        y_new = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q[:, k + 1], err = newton_project(robot, path.x(ts[:, k + 1]), y_new, tol=tol)
        err_max = np.maximum(err_max, err)
        sigma = robot.manipulability(q[:, k + 1])
        if np.any(sigma < singular_threshold):
            i = int(np.argmin(sigma))
            raise SingularityError(float(ts[i, k + 1]), float(sigma[i]))
    return Resolution(ts, q, err_max)
