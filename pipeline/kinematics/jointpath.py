"""Sampled joint paths (t, q, q̇): cubic Hermite interpolation, exact cost, task error.

A path from the planner comes with its velocity at every sample, so the natural continuous
path is the cubic Hermite interpolant.  Its cost G = ∫ ½ q̇ᵀ W q̇ dt has a quartic integrand on
each interval, integrated exactly by 3-point Gauss–Legendre quadrature.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from pipeline.model.pose import Drift, gauss_points
from pipeline.model.robots import Manipulator
from pipeline.model.task import TaskPath

_GL_X, _GL_W = np.polynomial.legendre.leggauss(3)


def hermite(t: np.ndarray, q: np.ndarray, qdot: np.ndarray) -> CubicHermiteSpline:
    return CubicHermiteSpline(t, q, qdot, axis=0)


def cost(t: np.ndarray, q: np.ndarray, qdot: np.ndarray, W: np.ndarray,
         drift: Drift | None = None) -> float:
    """Exact G of the Hermite interpolant of (t, q, q̇)."""
    return piecewise_cost(hermite(t, q, qdot).derivative(), t, W, drift)


def piecewise_cost(velocity, t: np.ndarray, W: np.ndarray, drift: Drift | None = None
                   ) -> float:
    """∫ ½ q̇ᵀ W q̇ dt over [t_0, t_-1] of a piecewise-quadratic velocity (the derivative of a
    cubic spline with breakpoints t), exact by 3-point Gauss–Legendre on every interval.

    With a varying 4R orientation (``drift``) the integrand gains φ̇ gᵀ q̇ + ½ w₄₄ φ̇²
    (:class:`~pipeline.model.pose.Drift`); the intervals are then cut at the orientation
    spline's knots too, which keeps the quadrature exact."""
    if drift is not None:
        x, w = gauss_points(float(t[0]), float(t[-1]), np.union1d(t, drift.breaks))
        v = velocity(x)
        rate = 0.5 * np.einsum("ni,ij,nj->n", v, W, v) + drift.rate(x, v)
        return float(np.sum(w * rate))
    a, b = t[:-1], t[1:]
    mid, half = 0.5 * (a + b), 0.5 * (b - a)
    total = 0.0
    for x, w in zip(_GL_X, _GL_W, strict=True):
        v = velocity(mid + half * x)
        total += float(np.sum(w * half * 0.5 * np.einsum("ni,ij,nj->n", v, W, v)))
    return total


def cost_rate(t: np.ndarray, v: np.ndarray, W: np.ndarray, drift: Drift | None = None
              ) -> np.ndarray:
    """The integrand of G at times ``t`` for velocities ``v`` (n, 3)."""
    rate = 0.5 * np.einsum("ni,ij,nj->n", v, W, v)
    return rate if drift is None else rate + drift.rate(t, v)


def chord_costs(t: np.ndarray, q: np.ndarray, W: np.ndarray, drift: Drift | None = None
                ) -> np.ndarray:
    """Σ-able lower bounds on G over each [t_k, t_{k+1}] of any path through q_k (Jensen):
    ½ ‖Δq‖²_W / Δt, or with a varying orientation ½ ‖Δq − Δφ·d‖²_W / Δt + ½ c ∫ φ̇²."""
    t = np.asarray(t, dtype=float)
    dq = np.diff(np.asarray(q, dtype=float), axis=0)
    if drift is not None:
        dq = dq - np.diff(drift.shift(t), axis=0)
    out = 0.5 * np.einsum("ni,ij,nj->n", dq, W, dq) / np.diff(t)
    if drift is not None:
        out = out + np.array([drift.floor(a, b) for a, b in zip(t[:-1], t[1:], strict=True)])
    return out


def task_error(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray,
               qdot: np.ndarray, factor: int = 10) -> float:
    """Largest |x(t) − f(q(t))| of the Hermite interpolant on a mesh ``factor``× denser."""
    tt = np.linspace(t[0], t[-1], factor * (len(t) - 1) + 1)
    qq = hermite(t, q, qdot)(tt)
    return float(np.linalg.norm(robot.fk(qq) - path.x(tt), axis=-1).max())


def concatenate(pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Join consecutive (t, q, q̇) pieces that share their end/start samples."""
    ts, qs, vs = [pieces[0][0]], [pieces[0][1]], [pieces[0][2]]
    for t, q, v in pieces[1:]:
        ts.append(t[1:])
        qs.append(q[1:])
        vs.append(v[1:])
    return np.concatenate(ts), np.concatenate(qs), np.concatenate(vs)


def densify(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray, qdot: np.ndarray,
            *, tol: float = 1e-10, max_rounds: int = 12, max_growth: int = 16
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Insert samples until the Hermite interpolant holds the task to ``tol`` between samples.

    An interval whose interpolant strays more than ``tol`` from x(t) at its quarter points gets
    a new sample at its midpoint: the interpolant there projected onto the task (Newton), with
    the velocity of eq. (2) — the task part J†ẋ exactly, the self-motion part taken from the
    interpolant.  Samples of the input are kept unchanged.

    Insertion stops once the path has ``max_growth`` times its samples: a path that still
    misses the task then (one through a singular configuration, where J† blows up) is left as
    it is, and the caller's task-error check rejects it, instead of doubling towards millions
    of samples.
    """
    from pipeline.kinematics.selfmotion import newton_project

    check = np.arange(len(t) - 1)  # intervals to check this round
    cap = max_growth * len(t)
    for _ in range(max_rounds):
        sp = hermite(t, q, qdot)
        a, b = t[check], t[check + 1]
        worst = np.zeros(len(check))
        for f in (0.25, 0.5, 0.75):
            tt = a + f * (b - a)
            worst = np.maximum(worst, np.linalg.norm(robot.fk(sp(tt)) - path.x(tt), axis=-1))
        bad = check[worst > tol]
        if bad.size == 0 or len(t) + bad.size > cap:
            break
        tm = 0.5 * (t[bad] + t[bad + 1])
        qm, _ = newton_project(robot, path.x(tm), sp(tm))
        J = robot.jacobian(qm)
        Jp = robot.pinv_of(J)
        vm = sp.derivative()(tm)  # self-motion part from the interpolant, task part exact:
        vm = vm + np.einsum("nij,nj->ni", Jp, path.xdot(tm) - np.einsum("nij,nj->ni", J, vm))
        t = np.insert(t, bad + 1, tm)
        q = np.insert(q, bad + 1, qm, axis=0)
        qdot = np.insert(qdot, bad + 1, vm, axis=0)
        # the halves of each split interval are the ones to check next
        new_left = bad + np.arange(len(bad))
        check = np.sort(np.concatenate([new_left, new_left + 1]))
    return t, q, qdot
