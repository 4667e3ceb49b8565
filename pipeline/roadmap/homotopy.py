"""Singularity connection paths and the measured homotopy class of a joint path (Section 4.2).

Planar 3R only (:class:`~pipeline.model.robots.PlanarThreeR`): the reduced mechanism is the
four-bar of a planar 3R arm; robots enter through Step 1's door
(:func:`~pipeline.model.robots.require_planar_3r` in
:func:`pipeline.roadmap.characterize.characterize`).

A connection path joins the singular configurations at both ends of a sub-task between two
coregular values.  It comes from the reduced mechanism of
:func:`pipeline.roadmap.structure.connection_constraint`: two adjacent sides of the quadrilateral
(base, joint 2, joint 3, end effector) are held collinear, leaving a rigid triangle with two
mirror solutions ``σ = ±1`` (solution 0 and 1), both available in closed form at every t.

A joint path *crosses* a connection path where the constraint function
``g(q) = sin(angle between the two sides)`` changes sign with the sides in the constrained
orientation.  Which solution it crossed is the triangle's orientation there; the direction is
positive when the path moves across it in the +n̂ direction of the self-motion (the global
null-vector orientation of :meth:`~pipeline.model.robots.Manipulator.null_vector`).  Both g
and n̂ are 2π-periodic, so crossings of every 2π image of a connection path count alike, as
they must.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from pipeline.kinematics.selfmotion import wrap
from pipeline.model.robots import PlanarThreeR
from pipeline.roadmap.structure import CONSTRAINT_SIDES, ConnectionConstraint


def quadrilateral_sides(robot: PlanarThreeR, q: np.ndarray) -> np.ndarray:
    """Side vectors (link 1, link 2, link 3, −x) of the closed linkage, shape (..., 4, 2)."""
    p = robot.joint_positions(q)  # base, j2, j3, EE
    links = np.diff(p, axis=-2)
    return np.concatenate([links, -p[..., -1:, :]], axis=-2)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _constrained_sides(robot: PlanarThreeR, c: ConnectionConstraint, q: np.ndarray):
    """The two sides the constraint keeps collinear, and the product of their lengths."""
    s = quadrilateral_sides(robot, q)
    a, b = CONSTRAINT_SIDES[c.vertex]
    va, vb = s[..., a, :], s[..., b, :]
    return va, vb, np.linalg.norm(va, axis=-1) * np.linalg.norm(vb, axis=-1)


def constraint_value(robot: PlanarThreeR, c: ConnectionConstraint, q: np.ndarray) -> np.ndarray:
    """g(q): sine of the angle between the two constrained sides (zero on the constraint)."""
    va, vb, norms = _constrained_sides(robot, c, q)
    return _cross(va, vb) / norms


def constraint_alignment(robot: PlanarThreeR, c: ConnectionConstraint, q: np.ndarray) -> np.ndarray:
    """Cosine of the angle between the constrained sides times the wanted orientation (> 0 on
    the connection path; negative on the other collinear set, which is not a connection path)."""
    va, vb, norms = _constrained_sides(robot, c, q)
    return c.orientation * (va * vb).sum(-1) / norms


def triangle_orientation(robot: PlanarThreeR, c: ConnectionConstraint, q: np.ndarray) -> np.ndarray:
    """Sign (±1) of the triangle left by the reduced mechanism: which mirror solution."""
    if c.vertex >= 4:  # opposite sides merged: the triangle of the two other sides
        s = quadrilateral_sides(robot, q)
        other = [i for i in range(4) if i not in CONSTRAINT_SIDES[c.vertex]]
        return np.sign(_cross(s[..., other[0], :], s[..., other[1], :]))
    p = robot.joint_positions(q)
    keep = [i for i in range(4) if i != c.vertex]
    a, b, d = p[..., keep[0], :], p[..., keep[1], :], p[..., keep[2], :]
    return np.sign(_cross(b - a, d - a))


def _apex(P: np.ndarray, Q: np.ndarray, a: float, b: np.ndarray, sigma: float) -> np.ndarray:
    """Point at distance a from P and b from Q, left of P→Q for σ = +1."""
    e = Q - P
    m = np.linalg.norm(e, axis=-1, keepdims=True)
    e = e / m
    cos = np.clip((a * a + m[..., 0] ** 2 - b * b) / (2 * a * m[..., 0]), -1.0, 1.0)
    sin = np.sqrt(1.0 - cos * cos)
    perp = np.stack([-e[..., 1], e[..., 0]], axis=-1)
    return P + a * (cos[..., None] * e + sigma * sin[..., None] * perp)


def connection_configurations(robot: PlanarThreeR, c: ConnectionConstraint, x: np.ndarray,
                              solution: int) -> np.ndarray:
    """Closed-form configurations (wrapped angles) of one connection solution at task points x.

    Solution 0 is the mirror image whose remaining triangle is positively oriented
    (:func:`triangle_orientation` = +1), solution 1 the other.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    q_plus = _mirror_configurations(robot, c, x, 1.0)
    q_minus = _mirror_configurations(robot, c, x, -1.0)
    plus_is_0 = triangle_orientation(robot, c, q_plus) > 0
    pick_plus = plus_is_0 if solution == 0 else ~plus_is_0
    return np.where(pick_plus[:, None], q_plus, q_minus)


def _mirror_configurations(robot: PlanarThreeR, c: ConnectionConstraint, x: np.ndarray,
                           sigma: float) -> np.ndarray:
    """Configurations with the triangle apex left (σ = +1) or right of its base line."""
    l1, l2, l3 = robot.links
    x = np.atleast_2d(np.asarray(x, dtype=float))
    r = np.linalg.norm(x, axis=-1, keepdims=True)
    zero = np.zeros_like(x)
    eps = c.orientation
    if c.vertex == 0:  # link 1 along ∓x: joint 2 on the base–end-effector line
        p2 = -eps * l1 * x / r
        p3 = _apex(p2, x, l2, l3, sigma)
    elif c.vertex == 1:  # q2 fixed: joint 3 on the ray of link 1
        m = l1 + eps * l2
        p3 = _apex(zero, x, abs(m), np.full(len(x), l3), sigma)
        p2 = p3 * (l1 / m)
    elif c.vertex == 2:  # q3 fixed: joint 3 on the segment joint 2 – end effector
        m = l2 + eps * l3
        p2 = _apex(zero, x, l1, np.full(len(x), abs(m)), sigma)
        p3 = p2 + (x - p2) * (l2 / m)
    elif c.vertex == 3:  # link 3 along ±x: joint 3 on the base–end-effector line
        p3 = x * (1.0 + eps * l3 / r)
        p2 = _apex(zero, p3, l1, np.full(len(x), l2), sigma)
    elif c.vertex == 4:  # link 3 = ±link 1's direction: links 1 and 3 add to one of l1 ± l3
        m = l1 + eps * l3
        p = _apex(zero, x, abs(m), np.full(len(x), l2), sigma)
        p2 = p * (l1 / m)
        p3 = p2 + (x - p)
    else:  # link 2 along ∓x: links 1 and 3 reach x ± l2 x̂
        y = x * (1.0 + eps * l2 / r)
        p2 = _apex(zero, y, l1, np.full(len(x), l3), sigma)
        p3 = p2 - eps * l2 * x / r
    phi1 = np.arctan2(p2[:, 1], p2[:, 0])
    d2 = p3 - p2
    d3 = x - p3
    phi2 = np.arctan2(d2[:, 1], d2[:, 0])
    phi3 = np.arctan2(d3[:, 1], d3[:, 0])
    return wrap(np.stack([phi1, phi2 - phi1, phi3 - phi2], axis=-1))


@dataclass
class ConnectionPath:
    """One connection path of a sub-task: samples over t in the covering space (unwrapped)."""

    solution: int  # 0: triangle orientation +1, 1: −1
    t: np.ndarray
    q: np.ndarray


def connection_paths(robot: PlanarThreeR, c: ConnectionConstraint, x_of_t, t0: float, t1: float,
                     samples: int) -> list[ConnectionPath]:
    """Both connection paths of a sub-task, sampled at ``samples`` times from t0 to t1.

    Sampling is denser near the ends (cosine spacing): there the triangle degenerates to the
    collinear singular configuration and the paths turn fastest.
    """
    s = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, samples))
    t = t0 + (t1 - t0) * s
    x = x_of_t(t)
    out = []
    for k in (0, 1):
        q = connection_configurations(robot, c, x, k)
        out.append(ConnectionPath(k, t, np.unwrap(q, axis=0)))
    # Make both solutions start at the same lift of the shared singular configuration.
    shift = 2 * np.pi * np.round((out[0].q[0] - out[1].q[0]) / (2 * np.pi))
    out[1].q = out[1].q + shift
    return out


@dataclass(frozen=True)
class CrossingEvent:
    """A joint path crossing a connection path."""

    t: float
    solution: int  # which mirror solution (0 or 1)
    sign: int  # +1 when moving across it along +n̂ of the self-motion


def find_crossings(robot: PlanarThreeR, c: ConnectionConstraint, t: np.ndarray, q: np.ndarray,
                   q_of_t=None) -> list[CrossingEvent]:
    """Signed crossings of the sub-task's connection paths by a joint path sampled (t, q).

    ``q_of_t`` (optional) evaluates the path between samples for root refinement; by default the
    samples are interpolated linearly in joint space.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    g = constraint_value(robot, c, q)
    align = constraint_alignment(robot, c, q)
    idx = np.flatnonzero((np.sign(g[:-1]) != np.sign(g[1:])) & (g[:-1] != 0))
    events = []
    for i in idx:
        if align[i] <= 0 and align[i + 1] <= 0:
            continue  # the other collinear set (e.g. q3 = 0 when the constraint is q3 = π)

        def along(s: float, i: int = i) -> np.ndarray:
            if q_of_t is not None:
                return np.asarray(q_of_t(s), dtype=float)
            w = (s - t[i]) / (t[i + 1] - t[i])
            return (1 - w) * q[i] + w * q[i + 1]

        ts = brentq(lambda s: float(constraint_value(robot, c, along(s))), t[i], t[i + 1],
                    xtol=1e-14)
        qc = along(ts)
        if constraint_alignment(robot, c, qc) <= 0:
            continue
        n = robot.null_vector(qc)
        h = 1e-6
        dg_dpsi = (constraint_value(robot, c, qc + h * n) - constraint_value(robot, c, qc - h * n))
        moving = np.sign(g[i + 1] - g[i])
        sign = int(moving * np.sign(dg_dpsi))
        sol = 0 if triangle_orientation(robot, c, qc) > 0 else 1
        events.append(CrossingEvent(float(ts), sol, sign))
    return events


def net_crossings(events: list[CrossingEvent]) -> tuple[int, int]:
    """Net signed crossings (h₀, h₁) of solution 0 and solution 1."""
    h = [0, 0]
    for e in events:
        h[e.solution] += e.sign
    return h[0], h[1]
