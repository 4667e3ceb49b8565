"""The grid DP: an independent reference solver that shares only the kinematics with bb.

Dynamic programming over a (time × self-motion) grid, Ferrentino–Chiacchio style.  Fixed ends
make the first and last layers single states; periodic takes the best closed grid path (start
and end on the same state, modulo 2π).  Planar 3R only (closed-form self-motions of links
(l1, l2, l3)): :func:`grid_dp` checks the robot with
:func:`~pipeline.model.robots.require_planar_3r`.  Its own module so that its cache key (the
import graph) leaves out Steps 2–5.  No I/O here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.model.robots import Manipulator, require_planar_3r
from pipeline.model.task import TaskPath
from pipeline.progress import Progress, silent


@dataclass
class GridDP:
    """Dynamic programming over a (time × self-motion) grid: an independent reference."""

    cost: float  # Σ ½ Δqᵀ W Δq / Δt of the best grid path (its discrete cost)
    t: np.ndarray  # (T+1,)
    q: np.ndarray  # (T+1, 3) the best grid path, unwrapped into the covering space
    states: int  # grid states per time step (2 elbow branches × φ3 samples)
    feasible: np.ndarray  # (T+1,) feasible states per time
    boundary: str = "free"  # free | fixed | periodic


GRID_DP = "bb dp (the grid DP's closed-form self-motions)"


def periodic_dp_work(steps: int, phi_samples: int) -> float:
    """Elementary operations of the periodic grid DP: every start state's own DP, (2N)³·T."""
    return float(2 * phi_samples) ** 3 * steps


def grid_dp(robot: Manipulator, path: TaskPath, *, steps: int, phi_samples: int, chunk: int = 256,
            start: np.ndarray | None = None, end: np.ndarray | None = None,
            periodic: bool = False, progress: Progress | None = None) -> GridDP:
    """Ferrentino–Chiacchio style DP: at each of ``steps`` + 1 times, the self-motion set
    sampled by the absolute angle φ3 of link 3 (``phi_samples`` values) and the elbow branch of
    links 1–2 (analytic inverse kinematics of the planar 3R arm); transition cost
    ½ Δqᵀ W Δq / Δt with joint differences to the nearest 2π image.

    Ends: free by default; ``start``/``end`` make the first/last layer that single state
    (fixed ends; they need not lie on the φ3 grid); ``periodic`` (a closed task path) takes
    the cheapest grid path that ends on the state it starts from (mod 2π): the minimum over
    start states of their own DP, (2N)³·T operations (:func:`periodic_dp_work`).

    It shares nothing with Steps 2–5 beyond the kinematics.  On a fixed grid a path moves in
    whole grid steps, so its cost depends on the ratio of time to angle resolution.

    A varying 4R orientation (``path.drift``): the states are measured as q − φ(t)·d, whose
    chords are the cost's, and the unavoidable ½ c ∫ φ̇² is added
    (:class:`~pipeline.model.pose.Drift`).
    """
    from pipeline.kinematics.selfmotion import analytic_configurations, wrap

    robot = require_planar_3r(robot, GRID_DP)
    t = np.linspace(0.0, 1.0, steps + 1)
    phi = 2 * np.pi * np.arange(phi_samples) / phi_samples
    Q = np.stack([analytic_configurations(robot.links, path.x(tk), phi).reshape(-1, 3)
                  for tk in t])  # (T+1, S, 3), NaN where infeasible
    S = Q.shape[1]
    ok = ~np.isnan(Q[..., 0])
    for layer, q in ((0, start), (steps, end)):
        if q is not None:  # that layer is the one given state
            Q[layer] = np.asarray(q, dtype=float)
            ok[layer] = np.arange(S) == 0
    W = robot.W
    diagonal = bool(np.all(W == np.diag(np.diag(W))))
    drift = path.drift
    B = np.zeros((steps + 1, 3)) if drift is None else drift.shift(t)
    Q = Q - B[:, None, :]
    if periodic:
        closed = _closed_costs(Q, ok, t, W, diagonal, chunk, say=progress or silent)
        s = int(np.flatnonzero(ok[0])[np.argmin(closed)])
        ok[0] = ok[steps] = np.arange(S) == s  # recover the path: the DP from s back to s
    cost, idx = _layered_dp(Q, ok, t, W, diagonal, chunk, say=progress or silent)
    q = Q[np.arange(steps + 1), idx]
    q = q[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(wrap(np.diff(q, axis=0)), axis=0)])
    q = q + B
    if drift is not None:
        cost += drift.floor(0.0, 1.0)
    kind = "periodic" if periodic else ("fixed" if start is not None or end is not None
                                        else "free")
    return GridDP(cost, t, q, S, ok.sum(axis=1), kind)


def _transitions(qa: np.ndarray, qb: np.ndarray, W: np.ndarray, dt: float,
                 diagonal: bool) -> np.ndarray:
    """½ Δqᵀ W Δq / Δt from every state qa (Sa, 3) to every state qb (Sb, 3), with the joint
    differences taken to the nearest 2π image: (Sa, Sb)."""
    d = qb[None, :, :] - qa[:, None, :]
    d -= 2 * np.pi * np.round(d / (2 * np.pi))
    if diagonal:
        return (d * d) @ (0.5 * np.diag(W) / dt)
    return 0.5 * np.einsum("ijk,kl,ijl->ij", d, W, d) / dt


def _layered_dp(Q: np.ndarray, ok: np.ndarray, t: np.ndarray, W: np.ndarray, diagonal: bool,
                chunk: int, say: Progress = silent) -> tuple[float, list[int]]:
    """The cheapest path through the layered grid (states Q, feasibility ok) from any feasible
    first-layer state to any feasible last-layer state: its cost and state per layer."""
    steps, S = len(t) - 1, Q.shape[1]
    V = np.where(ok[0], 0.0, np.inf)
    back = np.zeros((steps, S), dtype=np.int32)
    for k in range(steps):
        dt = t[k + 1] - t[k]
        new = np.full(S, np.inf)
        arg = np.zeros(S, dtype=np.int32)
        qa = np.nan_to_num(Q[k])
        for j0 in range(0, S, chunk):
            qb = np.nan_to_num(Q[k + 1, j0:j0 + chunk])
            c = _transitions(qa, qb, W, dt, diagonal) + V[:, None]
            i = np.argmin(c, axis=0)
            new[j0:j0 + chunk] = c[i, np.arange(c.shape[1])]
            arg[j0:j0 + chunk] = i
        V = np.where(ok[k + 1], new, np.inf)
        back[k] = arg
        say("dynamic programming: time steps", done=k + 1, total=steps)
    j = int(np.argmin(V))
    cost = float(V[j])
    idx = [j]
    for k in range(steps - 1, -1, -1):
        idx.append(int(back[k, idx[-1]]))
    return cost, idx[::-1]


def _closed_costs(Q: np.ndarray, ok: np.ndarray, t: np.ndarray, W: np.ndarray,
                  diagonal: bool, chunk: int, batch: int = 32,
                  say: Progress = silent) -> np.ndarray:
    """For every feasible first-layer state s, the cost of the cheapest grid path from s back
    to state s of the last layer (a closed task path: the same states).  All start states
    advance together, a (min, +) product per step; no back-pointers (the caller reruns the
    DP of the best one)."""
    steps, S = len(t) - 1, Q.shape[1]
    starts = np.flatnonzero(ok[0])
    V = np.full((len(starts), S), np.inf)
    V[np.arange(len(starts)), starts] = 0.0
    for k in range(steps):
        C = np.empty((S, S))
        qa = np.nan_to_num(Q[k])
        for j0 in range(0, S, chunk):
            C[:, j0:j0 + chunk] = _transitions(qa, np.nan_to_num(Q[k + 1, j0:j0 + chunk]), W,
                                               t[k + 1] - t[k], diagonal)
        new = np.empty_like(V)
        for b0 in range(0, len(starts), batch):
            for j0 in range(0, S, chunk):
                new[b0:b0 + batch, j0:j0 + chunk] = np.min(
                    V[b0:b0 + batch, :, None] + C[None, :, j0:j0 + chunk], axis=1)
        V = np.where(ok[k + 1][None, :], new, np.inf)
        say("closed grid paths from every start state: time steps", done=k + 1, total=steps)
    return V[np.arange(len(starts)), starts]
