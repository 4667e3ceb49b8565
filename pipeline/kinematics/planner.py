"""Instantaneous RIK resolution (eq. 2) along the task path.

q̇ = J†ẋ + (I − J†J) q̇_N with the weighted pseudoinverse of eq. (3), integrated by a fixed-step
classical Runge–Kutta scheme whose every step is followed by a Newton projection back onto
f(q) = x(t): the task is held to the Newton tolerance at every sample, whatever the step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.kinematics import kernels
from pipeline.kinematics.selfmotion import newton_project
from pipeline.model.robots import Manipulator
from pipeline.model.task import TaskPath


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


def qdot(robot: Manipulator, path: TaskPath, q: np.ndarray, t: np.ndarray,
         preferred: np.ndarray | None = None, sign: np.ndarray | float = 1.0) -> np.ndarray:
    """Eq. (2) for rows of q at times t; ``sign`` = −1 integrates backwards in time."""
    xd = np.asarray(sign)[..., None] * path.xdot(t)
    arm = kernels.arm_arrays(robot)
    if arm is not None and np.ndim(q) == 2:  # the same formula, compiled (kernels)
        pref = np.zeros_like(q) if preferred is None else preferred
        return kernels.resolved_rates(arm[0], arm[2], np.ascontiguousarray(q, dtype=float),
                                        np.ascontiguousarray(np.broadcast_to(xd, (len(q), 2))),
                                        np.ascontiguousarray(pref, dtype=float))
    J = robot.jacobian(q)
    Jp = robot.pinv_of(J)
    v = np.einsum("...ij,...j->...i", Jp, xd)
    if preferred is not None:
        # (I − J†J) q̇_N = q̇_N − J†(J q̇_N)
        Jv = np.einsum("...ij,...j->...i", J, preferred)
        v = v + preferred - np.einsum("...ij,...j->...i", Jp, Jv)
    return v


def resolve(
    robot: Manipulator,
    path: TaskPath,
    q0: np.ndarray,
    t0: np.ndarray | float,
    t1: np.ndarray | float,
    *,
    steps: int = 400,
    preferred: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    singular_threshold: float = 1e-6,
    tol: float = 1e-12,
    grading: float = 1.0,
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
    ts = t0[:, None] + (t1 - t0)[:, None] * _graded(steps, grading)[None, :]
    q = np.empty((N, steps + 1, robot.dof))
    q[:, 0], err = newton_project(robot, path.x(t0), q0, tol=tol)
    err_max = err.copy()

    def f(t: np.ndarray, y: np.ndarray) -> np.ndarray:
        pref = None if preferred is None else preferred(t, y)
        return qdot(robot, path, y, t, pref)

    for k in range(steps):
        h = ts[:, k + 1] - ts[:, k]
        hh = h[:, None]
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


def _on_task(robot: Manipulator, q: np.ndarray, v: np.ndarray, xdot: np.ndarray) -> np.ndarray:
    """v corrected by J†(ẋ − J v): the nearest velocity (W-norm) with J v = ẋ."""
    J = robot.jacobian(q)
    r = xdot - np.einsum("...ij,...j->...i", J, v)
    return v + np.einsum("...ij,...j->...i", robot.pinv(q), r)


def _graded(steps: int, power: float) -> np.ndarray:
    """Grid on [0, 1] with spacing growing like u^(power−1) from 0, uniform for power = 1."""
    u = np.linspace(0.0, 1.0, steps + 1)
    return 1.0 - (1.0 - u) ** power if power == 1.0 else _blend(u, power)


def _blend(u: np.ndarray, power: float) -> np.ndarray:
    # u^p near 0 blended into the identity so the last steps stay short near the meeting point
    g = u**power
    return g + (u - g) * u


def scaling(u: np.ndarray) -> np.ndarray:
    """s(τ) of eq. (9): the clamped cubic 3u² − 2u³, from 0 to 1 with zero slope at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@dataclass
class Plan:
    """Bi-directionally planned joint paths (eq. 11), one row per planned pair.

    ``t`` (N, 2M+1) and ``q``/``qdot`` (N, 2M+1, n) are the joined path: the forward half on
    [t_A, t_m], the backward half reversed on [t_m, t_B].  ``gap_q`` and ``gap_qdot`` measure
    how well the halves met at t_m; ``status`` is ``"ok"``, ``"singular"`` or ``"no-meet"``
    with a readable ``reason``.
    """

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    gap_q: np.ndarray
    gap_qdot: np.ndarray
    task_error: np.ndarray
    status: list[str]
    reason: list[str]



def bidirectional(
    robot: Manipulator,
    path: TaskPath,
    q_A: np.ndarray,
    t_A: np.ndarray | float,
    q_B: np.ndarray,
    t_B: np.ndarray | float,
    *,
    steps: int = 200,
    meet_tol: float = 1e-3,
    velocity_tol: float = 1e-3,
    singular_threshold: float = 1e-5,
    tol: float = 1e-12,
    grading: float = 2.0,
) -> Plan:
    """Eqs. (9)–(11) for N pairs at once: join q_A[i] at t_A[i] to q_B[i] at t_B[i].

    The forward path grows from q_A, the backward path from q_B, each by eq. (2) with the
    preferred motion q̇_N = (q_b − q_a)/((t_B − t_A) − 2τ) (eq. 10) pulling them together with
    weight s(τ).  Both halves take ``steps`` RK4 steps of equal length in τ ∈ [0, (t_B − t_A)/2],
    each followed by a Newton projection onto the task.  At τ = (t_B − t_A)/2 the gap and the
    remaining time both vanish; there the last finite value of q̇_N is used (its limit: the
    gap closes linearly).  That leaves a residual gap of O(h³) (3e-7 with 200 steps on the
    paper arm), which is closed exactly by shifting the halves with weight s(τ) and projecting
    back onto the task; ``gap_q``/``gap_qdot`` report the raw meeting gap before that.  A row
    whose halves end farther apart than ``meet_tol`` (W-norm) or whose velocities differ by
    more than ``velocity_tol``, or that meets a singularity, gets a failed status and reason.
    """
    q_A = np.atleast_2d(np.asarray(q_A, dtype=float))
    q_B = np.atleast_2d(np.asarray(q_B, dtype=float))
    N, n = q_A.shape
    t_A = np.broadcast_to(np.asarray(t_A, dtype=float), (N,)).copy()
    t_B = np.broadcast_to(np.asarray(t_B, dtype=float), (N,)).copy()
    T = t_B - t_A
    if np.any(T <= 0):
        raise ValueError("bidirectional planning needs t_B > t_A for every row")
    half = T / 2
    # Graded grid in τ: both halves start at sub-task ends, typically at coregular crossings
    # where the path turns fastest, so steps grow from there towards the meeting point.
    tau = _graded(steps, grading)[None, :] * half[:, None]  # (N, M+1)
    qa = np.empty((N, steps + 1, n))
    qb = np.empty((N, steps + 1, n))
    va = np.empty((N, steps + 1, n))
    vb = np.empty((N, steps + 1, n))
    qa[:, 0], ea = newton_project(robot, path.x(t_A), q_A, tol=tol)
    qb[:, 0], eb = newton_project(robot, path.x(t_B), q_B, tol=tol)
    err = np.maximum(ea, eb)
    alive = np.ones(N, dtype=bool)
    reason = [""] * N
    status = ["ok"] * N
    last_pref = np.zeros((N, n))

    def rhs(tau_k: np.ndarray, ya: np.ndarray, yb: np.ndarray, rows: np.ndarray):
        D = T[rows] - 2.0 * tau_k
        finite = D > 1e-9 * T[rows]
        pref = last_pref[rows].copy()
        pref[finite] = (yb - ya)[finite] / D[finite, None]
        last_pref[rows] = pref
        s = scaling(tau_k / half[rows])[:, None]
        da = qdot(robot, path, ya, t_A[rows] + tau_k, s * pref)
        db = qdot(robot, path, yb, t_B[rows] - tau_k, -s * pref, sign=-1.0)
        return da, db

    for k in range(steps):
        rows = np.flatnonzero(alive)
        if rows.size == 0:
            break
        tk = tau[rows, k]
        hk = tau[rows, k + 1] - tk
        hh = hk[:, None]
        ya, yb = qa[rows, k], qb[rows, k]
        a1, b1 = rhs(tk, ya, yb, rows)
        va[rows, k], vb[rows, k] = a1, b1
        a2, b2 = rhs(tk + hk / 2, ya + hh / 2 * a1, yb + hh / 2 * b1, rows)
        a3, b3 = rhs(tk + hk / 2, ya + hh / 2 * a2, yb + hh / 2 * b2, rows)
        a4, b4 = rhs(tk + hk, ya + hh * a3, yb + hh * b3, rows)
        na = ya + hh / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        nb = yb + hh / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        qa[rows, k + 1], e1 = newton_project(robot, path.x(t_A[rows] + tau[rows, k + 1]), na,
                                             tol=tol)
        qb[rows, k + 1], e2 = newton_project(robot, path.x(t_B[rows] - tau[rows, k + 1]), nb,
                                             tol=tol)
        err[rows] = np.maximum(err[rows], np.maximum(e1, e2))
        sig = np.minimum(robot.manipulability(qa[rows, k + 1]),
                         robot.manipulability(qb[rows, k + 1]))
        bad = (sig < singular_threshold) | ~np.isfinite(sig)
        for j in np.flatnonzero(bad):
            i = rows[j]
            alive[i] = False
            status[i] = "singular"
            reason[i] = (f"kinematic singularity near t={t_A[i] + tau[i, k + 1]:.5f} "
                         f"(σ_min = {sig[j]:.2e} < {singular_threshold:g})")
    # velocities at the meeting point (the end of both halves)
    rows = np.flatnonzero(alive)
    if rows.size:
        a_end, b_end = rhs(tau[rows, -1], qa[rows, -1], qb[rows, -1], rows)
        va[rows, -1], vb[rows, -1] = a_end, b_end
    gap_q = robot.w_norm(qb[:, -1] - qa[:, -1])
    gap_v = robot.w_norm(va[:, -1] + vb[:, -1])  # backward half's forward-time velocity is −v_b
    speed = np.maximum(1.0, 0.5 * (robot.w_norm(va[:, -1]) + robot.w_norm(vb[:, -1])))
    for i in np.flatnonzero(alive):
        if not gap_q[i] <= meet_tol:
            status[i] = "no-meet"
            reason[i] = (f"halves end {gap_q[i]:.2e} apart (tolerance {meet_tol:g}): no path "
                         "of this kind joins the two configurations")
        elif not gap_v[i] <= velocity_tol * speed[i]:
            status[i] = "no-meet"
            reason[i] = (f"velocities differ by {gap_v[i]:.2e} at the meeting point "
                         f"(tolerance {velocity_tol:g} × speed {speed[i]:.3g})")
    # Close the small residual gap of met halves exactly: shift each half by half the gap with
    # the weight s(τ) (zero with zero slope at the ends, one at the meeting point), project
    # back onto the task, and correct the velocities by the shift's rate, projected so that
    # J q̇ = ẋ holds exactly.  The end configurations and end velocities are untouched.
    ok = np.flatnonzero([st == "ok" for st in status])
    if ok.size:
        g = 0.5 * (qb[ok, -1] - qa[ok, -1])
        u = tau[ok] / half[ok, None]
        w = scaling(u)[..., None]
        dw = (6.0 * u * (1.0 - u) / half[ok, None])[..., None]  # ds/dτ
        ta = t_A[ok, None] + tau[ok]
        tb = t_B[ok, None] - tau[ok]
        qa[ok], e1 = newton_project(robot, path.x(ta), qa[ok] + w * g[:, None, :], tol=tol)
        qb[ok], e2 = newton_project(robot, path.x(tb), qb[ok] - w * g[:, None, :], tol=tol)
        va[ok] = _on_task(robot, qa[ok], va[ok] + dw * g[:, None, :], path.xdot(ta))
        vb[ok] = _on_task(robot, qb[ok], vb[ok] - dw * g[:, None, :], -path.xdot(tb))
        err[ok] = np.maximum(err[ok], np.maximum(e1.max(axis=1), e2.max(axis=1)))
    # Join (eq. 11): forward half, then the backward half reversed; one meeting sample.
    t_join = np.concatenate([t_A[:, None] + tau, (t_B[:, None] - tau)[:, ::-1][:, 1:]], axis=1)
    q_mid = 0.5 * (qa[:, -1] + qb[:, -1])
    q_join = np.concatenate([qa[:, :-1], q_mid[:, None], qb[:, ::-1][:, 1:]], axis=1)
    v_mid = 0.5 * (va[:, -1] - vb[:, -1])
    v_join = np.concatenate([va[:, :-1], v_mid[:, None], -vb[:, ::-1][:, 1:]], axis=1)
    return Plan(t_join, q_join, v_join, gap_q, gap_v, err, status, reason)
