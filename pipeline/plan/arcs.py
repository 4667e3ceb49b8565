"""Step 2 inside joint limits: initial paths through the tubes of the roadmap of arcs.

Between two limit events the arcs of the limited self-motion set move continuously; an arc
followed over its sub-task is a *tube* (one node of the roadmap of arcs,
:mod:`pipeline.roadmap.holes`), and every path inside a tube is in one class there.  A tube's
initial path runs through the middle of its arc at every sampled time; a *route's* path
(one tube per sub-task) runs along each arc from the node it shares with the previous tube at
their event to the node it shares with the next, so it is continuous.

A position along an arc is its fraction s ∈ [0, 1] from one end; consecutive fibers orient
their arcs alike (:func:`_oriented`), so s(t) is continuous in t.

No I/O.  Configurations come from the closed-form self-motions, exact on the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.kinematics.selfmotion import analytic_configurations, wrap
from pipeline.model.task import TaskPath
from pipeline.roadmap.holes import Fiber, LimitedStructure, overlap

MIN_DT = 1e-4  # sampled fibers crowd (to t_tol) next to events: an initial path keeps samples
# at least this far apart, so its velocities come from steps of sensible length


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


def thinned(t: np.ndarray) -> np.ndarray:
    """Indices of samples at least :data:`MIN_DT` apart, the first and last kept."""
    keep = [0]
    for k in range(1, len(t) - 1):
        if t[k] - t[keep[-1]] >= MIN_DT and t[-1] - t[k] >= MIN_DT:
            keep.append(k)
    if len(t) > 1:
        keep.append(len(t) - 1)
    return np.array(keep)


STRIDE = 2  # the DP's states: every STRIDE-th grid node along an arc (and its ends)
DP_DT = 0.01  # the DP's time step (events kept): a grid path's staircase costs about
# ½ (2δ)²/Δt per step for a state spacing δ, so its steps must be long next to δ²


def _node_configurations(links: np.ndarray, path: TaskPath, t: float, nodes: np.ndarray,
                         samples: int) -> np.ndarray:
    """Configurations (m, 3) of flat grid nodes at one time (angles wrapped)."""
    b, i = np.divmod(np.asarray(nodes), samples)
    Q = analytic_configurations(links, path.x(float(t)), 2 * np.pi * i / samples)
    return Q[np.arange(len(nodes)), b]


def _coarse(t: np.ndarray, anchors: set[int]) -> list[int]:
    """Sample indices at least :data:`DP_DT` apart, with the first, the last and the
    ``anchors`` (event samples) always in."""
    keep = sorted({0, len(t) - 1, *anchors})
    out = [keep[0]]
    for k in range(1, len(t)):
        if k in anchors or k == len(t) - 1:
            out.append(k)
        elif t[k] - t[out[-1]] >= DP_DT and min(
                (t[a] - t[k] for a in keep if a > k), default=np.inf) >= 0.5 * DP_DT:
            out.append(k)
    return sorted(set(out))


FILL_WINDOW = 24  # grid nodes either side of the straight line the fill DP may take


def _dp_indices(links: np.ndarray, W: np.ndarray, path: TaskPath, t: np.ndarray,
                states: list[np.ndarray], samples: int) -> list[int]:
    """The layered DP over ``states[k]`` (flat grid nodes at ``t[k]``): the index in each
    layer of the cheapest sequence, Σ ½ Δqᵀ W Δq / Δt with nearest-image differences."""
    Qs = [_node_configurations(links, path, tk, a, samples) for tk, a in zip(t, states,
                                                                           strict=True)]
    V = np.zeros(len(states[0]))
    back = []
    for k in range(len(t) - 1):
        d = wrap(Qs[k + 1][None, :, :] - Qs[k][:, None, :])
        C = 0.5 * np.einsum("abi,ij,abj->ab", d, W, d) / (t[k + 1] - t[k]) + V[:, None]
        arg = np.argmin(C, axis=0)
        V = C[arg, np.arange(C.shape[1])]
        back.append(arg)
    idx = [int(np.argmin(V))]
    for arg in reversed(back):
        idx.append(int(arg[idx[-1]]))
    return idx[::-1]


def _dp(links: np.ndarray, W: np.ndarray, path: TaskPath, t: np.ndarray,
        states: list[np.ndarray], samples: int) -> list[int]:
    """The nodes of :func:`_dp_indices`."""
    return [int(a[i]) for a, i in zip(states, _dp_indices(links, W, path, t, states, samples),
                                      strict=True)]


def dense_nodes(links: np.ndarray, W: np.ndarray, path: TaskPath, t: np.ndarray,
                allowed: list[np.ndarray], samples: int,
                anchors: set[int] | None = None) -> list[int]:
    """The DP of :func:`cheapest_nodes` on every sample, over every :data:`DENSE_STRIDE`-th
    node: continuous wherever the arcs change fast, but its short steps make it prefer
    paths that move in whole grid steps (a staircase's cost), which can pick a dearer
    winding round a whole manifold."""
    states = [a if len(a) <= 2 else a[np.unique(np.r_[np.arange(0, len(a), DENSE_STRIDE),
                                                      len(a) - 1])] for a in allowed]
    return _dp(links, W, path, t, states, samples)


DENSE_STRIDE = 4


def cheapest_nodes(links: np.ndarray, W: np.ndarray, path: TaskPath, t: np.ndarray,
                   allowed: list[np.ndarray], samples: int,
                   anchors: set[int] | None = None) -> list[int]:
    """One grid node per time ``t[k]`` out of ``allowed[k]`` (flat grid nodes along an arc),
    the sequence of least Σ ½ Δqᵀ W Δq / Δt (joint differences to the nearest 2π image):
    a grid DP restricted to one tube or route, on steps of about :data:`DP_DT` (``anchors``
    always among them), then between each two of its steps a DP over a window of the arc
    round the straight line joining them, so the path follows the arc continuously.  A good
    initial path inside the tube or route."""
    coarse = _coarse(t, anchors or set())
    states = [allowed[k] if len(allowed[k]) <= 2 else allowed[k][
        np.unique(np.r_[np.arange(0, len(allowed[k]), STRIDE), len(allowed[k]) - 1])]
        for k in coarse]
    idx = _dp_indices(links, W, path, t[coarse], states, samples)
    out = {k: int(a[i]) for k, a, i in zip(coarse, states, idx, strict=True)}
    Qc = {k: _node_configurations(links, path, t[k], np.array([out[k]]), samples)[0]
          for k in coarse}
    for a, b in zip(coarse[:-1], coarse[1:], strict=True):
        if b == a + 1:
            continue
        ks = list(range(a, b + 1))
        step = wrap(Qc[b] - Qc[a])
        cand = [np.array([out[a]])]
        for k in ks[1:-1]:  # a window of the arc round the node nearest the straight line
            target = Qc[a] + step * (t[k] - t[a]) / (t[b] - t[a])
            Q = _node_configurations(links, path, t[k], allowed[k], samples)
            d = wrap(Q - target[None, :])
            c = int(np.argmin(np.einsum("ni,ij,nj->n", d, W, d)))
            cand.append(allowed[k][max(0, c - FILL_WINDOW):c + FILL_WINDOW + 1])
        cand.append(np.array([out[b]]))
        for k, node in zip(ks, _dp(links, W, path, t[ks], cand, samples), strict=True):
            out[k] = node
    return [out[k] for k in range(len(t))]


DPS = {"dense": dense_nodes, "coarse": cheapest_nodes}  # the two initial-path DPs


def tube_path(links: np.ndarray, W: np.ndarray, path: TaskPath, tube: Tube,
              dp: str = "dense") -> tuple[np.ndarray, np.ndarray]:
    """A tube's initial path (t, q): the cheapest sequence of grid nodes on its arc over its
    sampled times (free ends), by the DP ``dp`` ("dense" or "coarse", :data:`DPS`)."""
    keep = thinned(tube.t)
    t = tube.t[keep]
    nodes = DPS[dp](links, W, path, t, [tube.order[k] for k in keep], tube.fibers[0].samples)
    return t, configurations(links, path, t, np.array(nodes), tube.fibers[0].samples)


def shared_nodes(before: Tube, after: Tube) -> np.ndarray:
    """The grid nodes the last fiber of ``before`` and the first fiber of ``after`` share
    (the event between them), in order along ``before``'s arc."""
    fa, fb = before.fibers[-1], after.fibers[0]
    ca, cb = before.components[-1], after.components[0]
    both = np.flatnonzero((fb.label.ravel() == cb) & (fa.label.ravel() == ca))
    return before.order[-1][np.isin(before.order[-1], both)]


def route_path(links: np.ndarray, W: np.ndarray, path: TaskPath, route: list[Tube],
               start: int | None = None, end: int | None = None, dp: str = "dense"
               ) -> tuple[np.ndarray, np.ndarray]:
    """A route's initial path (t, q): the cheapest sequence of grid nodes through its tubes,
    on each tube's arc, and at each event on the nodes the two tubes share (so the path goes
    from one to the next there); ``start``/``end``: grid nodes a fixed end must take;
    ``dp``: which DP (:data:`DPS`)."""
    ts, allowed, anchors = [], [], set()
    for j, tube in enumerate(route):
        nxt = route[j + 1] if j + 1 < len(route) else None
        for k in thinned(tube.t):
            if j > 0 and k == 0:
                continue  # the event's fiber: the previous tube's last sample stands for it
            states = tube.order[k]
            if nxt is not None and k == len(tube.t) - 1:
                states = shared_nodes(tube, nxt)
                if states.size == 0:
                    raise ValueError(f"tubes {tube.subtask}.{tube.arc} and {nxt.subtask}."
                                     f"{nxt.arc} do not meet at their event")
                anchors.add(len(ts))
            ts.append(tube.t[k])
            allowed.append(states)
    if start is not None:
        allowed[0] = np.array([start])
    if end is not None:
        allowed[-1] = np.array([end])
    t = np.array(ts)
    samples = route[0].fibers[0].samples
    nodes = DPS[dp](links, W, path, t, allowed, samples, anchors)
    return t, configurations(links, path, t, np.array(nodes), samples)
