"""Step 2 inside joint limits: initial paths through the tubes of the roadmap of arcs.

Between two limit events the arcs of the limited self-motion set move continuously; an arc
followed over its sub-task is a *tube* (one node of the roadmap of arcs,
:mod:`pipeline.roadmap.holes`), and every path inside a tube is in one class there.  A tube's
initial path runs through the middle of its arc at every sampled time; a *route's* path
(one tube per sub-task) runs from the middle towards the node its arc shares with the next
tube at the event, so it is continuous, and back to the middle after it.

A position along an arc is its fraction s ∈ [0, 1] from one end; consecutive fibers orient
their arcs alike (:func:`_oriented`), so s(t) is continuous in t.

No I/O.  Configurations come from the closed-form self-motions, exact on the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.task import TaskPath
from pipeline.roadmap.holes import Fiber, LimitedStructure, overlap

MIN_DT = 1e-4  # sampled fibers crowd (to t_tol) next to events: an initial path keeps samples
# at least this far apart, so its velocities come from steps of sensible length
RAMP = 0.25  # fraction of a sub-task over which a route's path moves between the middle of
# its arc and the node it shares with the neighbouring tube at an event


@dataclass(frozen=True)
class Tube:
    """Arc ``arc`` of sub-task ``subtask`` followed over the sampled fibers ``fibers`` of
    [t0, t1]: ``components[k]`` is its component in ``fibers[k]`` and ``order[k]`` that
    component's flat grid nodes along the arc, oriented alike from fiber to fiber."""

    subtask: int
    arc: int
    t0: float
    t1: float
    fibers: tuple[Fiber, ...]
    components: tuple[int, ...]
    order: tuple[np.ndarray, ...]

    @property
    def t(self) -> np.ndarray:
        return np.array([f.t for f in self.fibers])


def subtask_bounds(s: LimitedStructure) -> list[tuple[Fiber, Fiber]]:
    """The first and last sampled fiber of every sub-task (the fibers just after and just
    before its events; t = 0 and 1 at the ends)."""
    firsts = [s.chain[0]] + [e.after for e in s.events]
    lasts = [e.before for e in s.events] + [s.chain[-1]]
    return list(zip(firsts, lasts, strict=True))


def _oriented(order: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """``order`` or its reverse, whichever runs the same way as ``previous`` over the nodes
    they share (both directions of an arc list the same nodes)."""
    _, ia, ib = np.intersect1d(order, previous, return_indices=True)
    if ia.size >= 2 and np.corrcoef(ia, ib)[0, 1] < 0:
        return order[::-1]
    return order


def tubes(s: LimitedStructure) -> list[list[Tube]]:
    """Every tube of every sub-task, followed from the sub-task's middle fiber both ways."""
    out = []
    ts = [f.t for f in s.chain]
    for j, (first, last) in enumerate(subtask_bounds(s)):
        lo, hi = ts.index(first.t), ts.index(last.t)
        mid = ts.index(s.layers[j].t)
        fibers = s.chain[lo:hi + 1]
        m = mid - lo
        layer = []
        for a in range(s.layers[j].count):
            comp = [0] * len(fibers)
            comp[m] = a
            for k in range(m + 1, len(fibers)):  # forwards from the middle
                comp[k] = int(np.argmax(overlap(fibers[k - 1], fibers[k])[comp[k - 1]]))
            for k in range(m - 1, -1, -1):  # and backwards
                comp[k] = int(np.argmax(overlap(fibers[k + 1], fibers[k])[comp[k + 1]]))
            order = [np.zeros(0, dtype=int)] * len(fibers)
            order[m] = fibers[m].ordered(a)
            for k in list(range(m + 1, len(fibers))) + list(range(m - 1, -1, -1)):
                ref = order[k - 1] if k > m else order[k + 1]
                order[k] = _oriented(fibers[k].ordered(comp[k]), ref)
            layer.append(Tube(j, a, first.t, last.t, tuple(fibers), tuple(comp), tuple(order)))
        out.append(layer)
    return out


def configurations(links: np.ndarray, path: TaskPath, t: np.ndarray, nodes: np.ndarray,
                   samples: int) -> np.ndarray:
    """Configurations (k, 3) of flat grid nodes b·N + i at times ``t``, unwrapped along the
    sequence (the covering space: no jump of 2π between consecutive ones)."""
    b, i = np.divmod(np.asarray(nodes), samples)
    phi = 2 * np.pi * i / samples
    q = np.array([analytic_configurations(links, path.x(float(tk)), np.array([ph]))[0, bk]
                  for tk, ph, bk in zip(t, phi, b, strict=True)])
    return np.unwrap(q, axis=0)


def at_fraction(order: np.ndarray, s: float) -> int:
    """The grid node a fraction ``s`` along an ordered arc."""
    return int(order[int(round(np.clip(s, 0.0, 1.0) * (len(order) - 1)))])


def fraction_of(order: np.ndarray, node: int) -> float:
    """Where ``node`` lies along an ordered arc, as a fraction from its first node."""
    k = int(np.flatnonzero(order == node)[0])
    return k / max(len(order) - 1, 1)


def thinned(t: np.ndarray) -> np.ndarray:
    """Indices of samples at least :data:`MIN_DT` apart, the first and last kept."""
    keep = [0]
    for k in range(1, len(t) - 1):
        if t[k] - t[keep[-1]] >= MIN_DT and t[-1] - t[k] >= MIN_DT:
            keep.append(k)
    if len(t) > 1:
        keep.append(len(t) - 1)
    return np.array(keep)


def tube_path(links: np.ndarray, path: TaskPath, tube: Tube) -> tuple[np.ndarray, np.ndarray]:
    """A tube's initial path: the middle of its arc at the sampled times (t, q)."""
    keep = thinned(tube.t)
    nodes = np.array([at_fraction(tube.order[k], 0.5) for k in keep])
    t = tube.t[keep]
    return t, configurations(links, path, t, nodes, tube.fibers[0].samples)


def shared_node(before: Tube, after: Tube) -> int:
    """The grid node in the middle of what the last fiber of ``before`` and the first fiber
    of ``after`` share (the event between them), along ``before``'s arc."""
    fa, fb = before.fibers[-1], after.fibers[0]
    ca, cb = before.components[-1], after.components[0]
    both = before.order[-1][np.isin(before.order[-1],
                                    np.flatnonzero((fb.label.ravel() == cb)
                                                   & (fa.label.ravel() == ca)))]
    if both.size == 0:
        raise ValueError(f"tubes {before.subtask}.{before.arc} and {after.subtask}.{after.arc} "
                         "do not meet at their event")
    return int(both[both.size // 2])


def route_path(links: np.ndarray, path: TaskPath, route: list[Tube]
               ) -> tuple[np.ndarray, np.ndarray]:
    """A continuous path (t, q) through one tube per sub-task: in each tube from the node
    it shares with the previous tube to the middle of its arc (over the first
    :data:`RAMP` of the sub-task), along the middle, and on to the node it shares with the
    next tube."""
    links_at = [shared_node(a, b) for a, b in zip(route[:-1], route[1:], strict=True)]
    ts, nodes = [], []
    for j, tube in enumerate(route):
        s_in = 0.5 if j == 0 else fraction_of(tube.order[0], links_at[j - 1])
        s_out = 0.5 if j == len(route) - 1 else fraction_of(tube.order[-1], links_at[j])
        span = max(tube.t1 - tube.t0, 1e-300)
        for k, (tk, order) in enumerate(zip(tube.t, tube.order, strict=True)):
            if j > 0 and k == 0:
                continue  # the event's shared node: the previous tube's last sample
            u = (tk - tube.t0) / span
            w_in = max(0.0, 1.0 - u / RAMP)
            w_out = max(0.0, 1.0 - (1.0 - u) / RAMP)
            s = 0.5 + w_in * (s_in - 0.5) + w_out * (s_out - 0.5)
            ts.append(tk)
            nodes.append(at_fraction(order, s))
    t = np.array(ts)
    keep = thinned(t)
    return t[keep], configurations(links, path, t[keep], np.array(nodes)[keep],
                                   route[0].fibers[0].samples)
