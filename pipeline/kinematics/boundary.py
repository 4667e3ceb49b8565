"""Boundary conditions on complete initial paths: pinning the end nodes (fixed, periodic).

Step 5 builds a class's initial path from free-end pieces, so its end nodes lie anywhere on
the start and end self-motion sets.  Before a fixed or periodic deformation the ends are
*pinned*: each end node moves along its own self-motion set to the configuration the
boundary condition asks for, and the nodes within a blend window next to that end follow
along their own self-motions by a share of the move that decays smoothly to zero at the
window's edge.  Every node is on the task to Newton tolerance (all are projected first, the
moves are traced with Newton correction), the path stays continuous, and the deformer starts
from a path that already meets the condition:

* ``fixed``: the start node becomes an image q_start + 2πk of the given start configuration
  (and the end node one of q_end).  The path's end node lies on one self-motion set of the
  task point; the given configuration must lie on the same one, else the class cannot meet
  the condition (:class:`Unpinnable`).  On a closed manifold the node may go either way round:
  the nearest image each way is a candidate, and the two are different fixed-end classes
  (different windings); on a bifurcation branch there is one way.
* ``periodic``: the end node moves along the end set to the nearest image of the start node
  (x(1) = x(0): the same self-motion sets), and the shift c = q_end − q_start ∈ 2πℤⁿ is the
  one the periodic deformation keeps.

A blend window lies within the first (last) sub-task, so no node moves across a coregular
instant.  Pure functions; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.kinematics.selfmotion import (
    TWO_PI,
    SelfMotionPath,
    nearest_on,
    newton_project,
    trace_batch,
)
from pipeline.model.robots import Manipulator
from pipeline.model.task import TaskPath

BLEND = 0.5  # blend window: this fraction of the first (last) sub-task's duration
NODE_TOL = 1e-5  # a configuration this close (W-norm, mod 2π) to a self-motion set is on it


class Unpinnable(ValueError):
    """The path cannot meet the boundary condition in its class (the reason says why)."""


@dataclass(frozen=True)
class EndMove:
    """One way for an end node to reach its target along its self-motion set."""

    psi: float  # the node's arc-length position on the set
    arc: float  # signed arc length of the move (along the set's ψ)
    target: np.ndarray  # where the node goes, in the covering space


@dataclass
class Pinned:
    """Nodes of a path whose ends meet the boundary condition."""

    t: np.ndarray
    q: np.ndarray
    start_arc: float  # arc length the start node moved (signed, along its set's ψ)
    end_arc: float
    shift: np.ndarray | None = None  # periodic: q[-1] − q[0] ∈ 2πℤⁿ


def _image(q: np.ndarray, near: np.ndarray) -> np.ndarray:
    """The 2π image of q nearest to ``near`` (joint by joint)."""
    return q + TWO_PI * np.round((near - q) / TWO_PI)


def containing_sets(robot: Manipulator, sets: list[SelfMotionPath], q: np.ndarray,
                    tol: float = NODE_TOL) -> list[int]:
    """Indices of the self-motion sets (of one task point) that q lies on, modulo 2π.

    A closed manifold or a bifurcation branch; a singular configuration lies on both branches
    of its coregular self-motion."""
    return [i for i, s in enumerate(sets) if nearest_on(robot, s, q)[1] <= tol]


def end_moves(robot: Manipulator, sm: SelfMotionPath, q_node: np.ndarray, q_target: np.ndarray,
              *, tol: float = NODE_TOL) -> list[EndMove]:
    """The moves of an end node along its self-motion set ``sm`` to an image of ``q_target``.

    Closed manifold: the nearest image each way round, shortest first (the other one goes
    round the rest of the manifold); bifurcation branch: the one point on the branch.
    Raises :class:`Unpinnable` when the node or the target is not on ``sm``.
    """
    q_node = np.asarray(q_node, dtype=float)
    q_target = np.asarray(q_target, dtype=float)
    psi_n, d_n = nearest_on(robot, sm, q_node)
    if d_n > tol:
        raise Unpinnable(f"the path's end node is {d_n:.2e} away from its self-motion set")
    psi_t, d_t = nearest_on(robot, sm, q_target)
    if d_t > tol:
        raise Unpinnable(f"the target configuration {np.round(q_target, 6).tolist()} is not on "
                         f"the self-motion {sm.kind} this class passes (distance {d_t:.2e}): "
                         "the class cannot meet the boundary condition")
    offset = q_node - sm.at(psi_n)  # the node's 2π image relative to the parametrisation
    if sm.closed:
        L = sm.length
        ahead = float(np.mod(psi_t - psi_n, L))
        if L - ahead <= 1e-12 * L:
            ahead = 0.0
        arcs = sorted([ahead, ahead - L], key=abs)
    else:
        arcs = [psi_t - psi_n]
    moves = []
    for a in arcs:
        reached = sm.at(psi_n + a) + offset
        moves.append(EndMove(psi_n, float(a), _image(q_target, reached)))
    return moves


def blend_weight(tau: np.ndarray) -> np.ndarray:
    """Share of the end's move a node at relative distance τ ∈ [0, 1] from the end takes:
    1 at the end, 0 at the window's edge, with zero slope at both (C¹ blend)."""
    tau = np.clip(tau, 0.0, 1.0)
    return 1.0 - tau * tau * (3.0 - 2.0 * tau)


def _aligned_directions(robot: Manipulator, q: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Null vectors at the configurations q (ordered away from the end), each signed to agree
    with the previous one (the first with ``first``): one consistent direction of travel."""
    n = robot.null_vector(q)
    prev = np.vstack([first[None], n[:-1]])
    s = np.sign(np.einsum("ni,ij,nj->n", n, robot.W, prev))
    s[s == 0] = 1.0
    return n * np.cumprod(s)[:, None]


def blended_moves(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray, end: int,
                  sm: SelfMotionPath, moves: list[EndMove], window: float, *,
                  step: float = 0.02, tol: float = 1e-12) -> list[tuple[np.ndarray, np.ndarray]]:
    """For every move of end node ``end`` (0 or −1), the node indices that change and their
    new configurations: the end node at the move's target, each node within ``window`` (in
    time) of the end moved :func:`blend_weight` × arc along its own self-motion, in the
    direction continuing the end node's.  All moves are traced in one batch."""
    k = len(t)
    i_end = 0 if end == 0 else k - 1
    tau = np.abs(t - t[i_end]) / window
    inner = np.flatnonzero((tau < 1.0) & (np.arange(k) != i_end))
    inner = inner if end == 0 else inner[::-1]  # ordered away from the end
    w = blend_weight(tau[inner])
    rows_x, rows_q, rows_d, rows_len, owner = [], [], [], [], []
    for m, mv in enumerate(moves):
        if len(inner) == 0 or mv.arc == 0.0:
            continue
        d_end = sm.derivative(mv.psi) * np.sign(mv.arc)
        dirs = _aligned_directions(robot, q[inner], d_end)
        length = w * abs(mv.arc)
        go = length > 1e-15
        rows_x.append(path.x(t[inner[go]]))
        rows_q.append(q[inner[go]])
        rows_d.append(dirs[go])
        rows_len.append(length[go])
        owner.extend((m, int(i)) for i in inner[go])
    traced = []
    if owner:
        traced = trace_batch(robot, np.concatenate(rows_x), np.concatenate(rows_q),
                             np.concatenate(rows_d), step=step,
                             max_length=np.concatenate(rows_len), tol=tol)
    out = []
    for m, mv in enumerate(moves):
        idx = [i_end] + [i for (mm, i) in owner if mm == m]
        new = [mv.target] + [traced[r][1][-1] for r, (mm, _) in enumerate(owner) if mm == m]
        out.append((np.array(idx), np.array(new)))
    return out


def blend_windows(subtasks) -> tuple[float, float]:
    """Blend windows (durations) at the start and the end of a complete path: ``BLEND`` of
    the first and of the last sub-task, so no blended node lies beyond a coregular instant
    (with one sub-task the two windows meet in its middle)."""
    first, last = subtasks[0], subtasks[-1]
    return BLEND * (first.t1 - first.t0), BLEND * (last.t1 - last.t0)


def _windows(t: np.ndarray, start_window: float, end_window: float) -> None:
    if start_window + end_window > (t[-1] - t[0]) * (1 + 1e-12):
        raise ValueError("the blend windows of the two ends overlap")


def pin_fixed(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray,
              start_set: SelfMotionPath, end_set: SelfMotionPath, q_start: np.ndarray,
              q_end: np.ndarray, start_window: float, end_window: float, *,
              both_ways: bool = True, step: float = 0.02) -> list[Pinned]:
    """Candidates of the path (t, q) with q[0] an image of ``q_start`` and q[−1] one of
    ``q_end``, the neighbouring nodes blended (see the module docstring).

    ``start_set``/``end_set``: the self-motion sets (bb-nodes) the path's end nodes lie on.
    With ``both_ways`` every combination of the nearest image each way round at each end
    (up to four, the shortest moves first); otherwise only the shortest.  Raises
    :class:`Unpinnable` when a target is not on its end's set."""
    _windows(t, start_window, end_window)
    q, _ = newton_project(robot, path.x(t), q)
    s_moves = end_moves(robot, start_set, q[0], q_start)
    e_moves = end_moves(robot, end_set, q[-1], q_end)
    if not both_ways:
        s_moves, e_moves = s_moves[:1], e_moves[:1]
    s_new = blended_moves(robot, path, t, q, 0, start_set, s_moves, start_window, step=step)
    e_new = blended_moves(robot, path, t, q, -1, end_set, e_moves, end_window, step=step)
    out = []
    for (si, sq), sm_ in zip(s_new, s_moves, strict=True):
        for (ei, eq), em in zip(e_new, e_moves, strict=True):
            Q = q.copy()
            Q[si] = sq
            Q[ei] = eq
            out.append(Pinned(t, Q, sm_.arc, em.arc))
    out.sort(key=lambda p: abs(p.start_arc) + abs(p.end_arc))
    return out


def pin_periodic(robot: Manipulator, path: TaskPath, t: np.ndarray, q: np.ndarray,
                 end_set: SelfMotionPath, end_window: float, *, both_ways: bool = True,
                 step: float = 0.02) -> list[Pinned]:
    """Candidates of the path (t, q) ending on an image q[0] + c of its start node (c ∈ 2πℤⁿ):
    the end node moved along ``end_set`` (the set it lies on, which must contain the start
    node: x(1) = x(0)) to the nearest image each way round (shortest first; only that one
    without ``both_ways``), its neighbours blended.  Raises :class:`Unpinnable` when the
    start node is not on the end node's set."""
    _windows(t, 0.0, end_window)
    q, _ = newton_project(robot, path.x(t), q)
    moves = end_moves(robot, end_set, q[-1], q[0])
    if not both_ways:
        moves = moves[:1]
    out = []
    for (ei, eq), mv in zip(blended_moves(robot, path, t, q, -1, end_set, moves, end_window,
                                          step=step), moves, strict=True):
        Q = q.copy()
        Q[ei] = eq
        c = TWO_PI * np.round((Q[-1] - Q[0]) / TWO_PI)
        Q[-1] = Q[0] + c
        out.append(Pinned(t, Q, 0.0, mv.arc, c))
    return out
