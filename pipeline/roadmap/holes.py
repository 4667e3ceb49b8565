"""Step 1 with joint limits: the holes the limits cut in the solution space (issue #12).

At time t the self-motion set of the planar 3R arm is parametrised by the absolute angle φ3
of link 3 and the elbow branch of links 1–2 (:func:`analytic_configurations`): over each
interval of reachable φ3 the two branches are glued at the singular configurations where
the wrist is at a coregular distance, so the unlimited set is a union of circles (the
self-motion manifolds).  Joint limits keep the part where every limited joint is inside
(:class:`~pipeline.model.limits.JointLimits`): a circle that a limit cuts becomes arcs.

This module finds, on a grid of ``samples`` φ3 values per branch,

* the *components* of the limited self-motion set at any t: arcs (with two ends where a
  limit is active) or whole circles that no limit touches (:func:`fiber`);
* the *limit events*: the instants where the components change in number or connectivity
  (an arc born or dying where a self-motion touches a limit tangentially, two arcs merging or
  one splitting where a singular configuration or a second limit meets a limit, a circle
  opening into an arc), located by bisection to ``t_tol`` (:func:`limited_structure`);
* the *roadmap* of arcs: one node per arc of every sub-task between events, edges where an
  arc continues into the next sub-task's arc ("a joint path homotopy class splits in two when
  its self-motion manifold splits in two"), and its class count by dynamic programming over
  the layers (:func:`count_classes`).

Arcs are contractible, so when every component at every t is an arc (``regime`` "arcs"), a
homotopy class of limited paths is exactly a route through this roadmap.  A whole circle
inside the limits (``regime`` "mixed" where circles and arcs mix) is a node too, but the
paths along it may wind round it: a route then stands for all its windings, which the
roadmap does not tell apart (the cheapest is what a deformation finds; the certificate
covers the others).  When no limit touches the solution space anywhere (``regime``
"unbound"), the limited problem *is* the unlimited one.

No I/O.  Planar 3R (and pose tasks through their wrist) only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.limits import JointLimits
from pipeline.model.task import TaskPath

REACH = -1  # "constraint" index of the wrist's reach (a singular configuration), not a joint


@dataclass(frozen=True)
class Fiber:
    """The limited self-motion set at one time, on the φ3 grid.

    ``feasible`` (2, N): grid node (branch, i) is reachable and inside the limits;
    ``label`` (2, N): its component (−1 where infeasible); ``closed`` (n,): component c is a
    whole circle (no end); ``size`` (n,): its grid nodes."""

    t: float
    feasible: np.ndarray
    label: np.ndarray
    closed: np.ndarray
    size: np.ndarray
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=int))  # (E, 2)
    # flat grid nodes b·N + i joined in the fiber

    @property
    def count(self) -> int:
        return int(self.closed.size)

    @property
    def samples(self) -> int:
        return int(self.feasible.shape[1])

    def ordered(self, c: int) -> np.ndarray:
        """The flat grid nodes of component ``c`` in order along it, from one end to the
        other (a whole circle: from its first node round)."""
        nodes = np.flatnonzero(self.label.ravel() == c)
        inside = np.isin(self.edges[:, 0], nodes)
        nbr: dict[int, list[int]] = {int(v): [] for v in nodes}
        for a, b in self.edges[inside]:
            if a != b and b not in nbr[int(a)]:
                nbr[int(a)].append(int(b))
                nbr[int(b)].append(int(a))
        ends = [v for v, ns in nbr.items() if len(ns) < 2]
        at = ends[0] if ends else int(nodes[0])
        out, seen = [at], {at}
        while True:
            nxt = [v for v in nbr[at] if v not in seen]
            if not nxt:
                return np.array(out)
            at = nxt[0]
            out.append(at)
            seen.add(at)


def _grid(samples: int) -> np.ndarray:
    return 2 * np.pi * np.arange(samples) / samples


def fiber_configurations(links: np.ndarray, x: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Configurations (2, N, 3) of both elbow branches at the φ3 grid (NaN: out of reach)."""
    return analytic_configurations(links, x, phi).transpose(1, 0, 2)


def fiber(links: np.ndarray, limits: JointLimits | None, x: np.ndarray, t: float,
          samples: int) -> Fiber:
    """Components of the limited self-motion set at the task point ``x`` (time ``t``).

    Grid neighbours on one branch are joined when both are feasible; the two branches are
    glued at a reach boundary (between a reachable and an unreachable φ3 sample) when both
    branch samples on the reachable side are feasible."""
    phi = _grid(samples)
    Q = fiber_configurations(links, x, phi)  # (2, N, 3)
    reach = ~np.isnan(Q[..., 0])
    ok = reach.copy()
    if limits is not None:
        ok[reach] = limits.inside(Q[reach], np.full(int(reach.sum()), t))
    n = 2 * samples
    idx = np.arange(n).reshape(2, samples)
    nxt = np.roll(idx, -1, axis=1)
    ring = ok & np.roll(ok, -1, axis=1)
    rows = [idx[ring]]
    cols = [nxt[ring]]
    both = ok[0] & ok[1]
    for side in (1, -1):  # a reachable sample with an unreachable neighbour on that side:
        glue = both & ~np.roll(reach[0], side)  # one gluing edge per side (a one-sample
        rows.append(idx[0][glue])  # interval is glued twice: a small circle, not an arc)
        cols.append(idx[1][glue])
    r, c = np.concatenate(rows), np.concatenate(cols)
    A = coo_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    _, lab = connected_components(A, directed=False)
    lab = lab.reshape(2, samples)
    # renumber the feasible components 0..k−1 in order of first grid node
    lab = np.where(ok, lab, -1)
    uniq, first = np.unique(lab[ok], return_index=True)
    order = uniq[np.argsort(first)]
    remap = np.full(n, -1)
    remap[order] = np.arange(order.size)
    label = np.where(ok, remap[np.maximum(lab, 0)], -1)
    degree = np.zeros(n, dtype=int)
    np.add.at(degree, r, 1)
    np.add.at(degree, c, 1)
    degree = degree.reshape(2, samples)
    k = order.size
    closed = np.ones(k, dtype=bool)
    size = np.zeros(k, dtype=int)
    np.add.at(size, label[ok], 1)
    ends = ok & (degree < 2)
    closed[np.unique(label[ends])] = False
    return Fiber(float(t), ok, label, closed, size, np.stack([r, c], axis=1))


def overlap(a: Fiber, b: Fiber) -> np.ndarray:
    """(a.count, b.count) counts of grid nodes feasible in both, by component pair."""
    both = a.feasible & b.feasible
    M = np.zeros((a.count, b.count), dtype=int)
    np.add.at(M, (a.label[both], b.label[both]), 1)
    return M


def same_structure(a: Fiber, b: Fiber) -> bool:
    """Whether the components of ``a`` continue one to one into those of ``b``, each arc an
    arc and each circle a circle (no event between the two times)."""
    if a.count != b.count:
        return False
    if a.count == 0:
        return True
    M = overlap(a, b) > 0
    if not (np.all(M.sum(axis=0) == 1) and np.all(M.sum(axis=1) == 1)):
        return False
    return bool(np.all(a.closed == b.closed[np.argmax(M, axis=1)]))


@dataclass(frozen=True)
class LimitEvent:
    """An instant where the limited self-motion set changes: ``before``/``after`` the fibers
    on either side (``t_tol`` apart), ``links`` the (before, after) component pairs that
    continue into each other, ``kind`` a word for people (born, dies, merge, split, opens,
    closes, changes) and ``joint`` the constraint active there (a robot joint index, or
    :data:`REACH` for a singular configuration, or None when unclear)."""

    t: float
    before: Fiber
    after: Fiber
    links: tuple[tuple[int, int], ...]
    kind: str
    joint: int | None


@dataclass(frozen=True)
class LimitedStructure:
    """The limited solution space of a task: fibers between events, events, and the regime.

    ``layers[j]`` is the fiber of sub-task j (between ``events[j-1]`` and ``events[j]``),
    sampled at its middle; its arcs are the roadmap's nodes of layer j.  ``regime`` is
    "unbound" (no limit touches the solution space: the unlimited problem), "arcs" (every
    component an arc at every time: routes are the classes) or "mixed" (some whole circle
    inside the limits somewhere, beside cut ones)."""

    events: tuple[LimitEvent, ...]
    layers: tuple[Fiber, ...]
    regime: str
    min_slack: float  # smallest limit margin over the sampled solution space [rad]
    samples: int
    t_tol: float
    empty_at: float | None = None  # a time with no configuration inside the limits
    closed_at: float | None = None  # a time with a whole circle inside the limits (mixed)
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    chain: tuple[Fiber, ...] = ()  # every sampled fiber, in time order (for tracking)
    live: tuple[np.ndarray, ...] = ()  # per chain fiber: components some full path uses
    dead_end_events: int = 0  # events among arcs no path from t = 0 to 1 uses (dropped)

    def live_at(self, f: Fiber) -> np.ndarray:
        """Which components of a sampled fiber some path from t = 0 to t = 1 uses."""
        return self.live[[g.t for g in self.chain].index(f.t)]

    @property
    def arcs(self) -> list[int]:
        """Arcs (roadmap nodes) per sub-task that some path from t = 0 to 1 uses."""
        return [int(self.live_at(f).sum()) for f in self.layers]


def _slack(links: np.ndarray, limits: JointLimits, x: np.ndarray, t: float,
           samples: int) -> float:
    """The smallest limit margin over the (sampled) unlimited self-motion set at x."""
    Q = fiber_configurations(links, x, _grid(samples))
    reach = ~np.isnan(Q[..., 0])
    if not reach.any():
        return np.inf
    return float(limits.slack(Q[reach], np.full(int(reach.sum()), t)).min())


def _event(a: Fiber, b: Fiber, links: np.ndarray, limits: JointLimits,
           path: TaskPath, samples: int) -> LimitEvent:
    """The event between the fibers ``a`` and ``b`` (close in time)."""
    M = overlap(a, b) > 0
    pairs = tuple((int(i), int(j)) for i, j in zip(*np.nonzero(M), strict=True))
    into = M.sum(axis=1)
    outof = M.sum(axis=0)
    if a.count < b.count and np.any(outof == 0):
        kind = "born"
    elif a.count > b.count and np.any(into == 0):
        kind = "dies"
    elif np.any(outof > 1):
        kind = "merge"
    elif np.any(into > 1):
        kind = "split"
    elif a.closed.sum() > b.closed.sum():
        kind = "opens"
    elif a.closed.sum() < b.closed.sum():
        kind = "closes"
    else:
        kind = "changes"
    return LimitEvent(0.5 * (a.t + b.t), a, b, pairs, kind,
                      _active(links, limits, path, a, b, samples))


def _active(links: np.ndarray, limits: JointLimits, path: TaskPath, a: Fiber, b: Fiber,
            samples: int) -> int | None:
    """The constraint active where ``a`` and ``b`` differ: the limited joint whose margin is
    smallest at the grid nodes that changed, or :data:`REACH` when a reach boundary is
    nearer."""
    changed = a.feasible ^ b.feasible
    if not changed.any():
        changed = a.feasible & b.feasible
    t = 0.5 * (a.t + b.t)
    Q = fiber_configurations(links, path.x(t), _grid(samples))[changed]
    reach = ~np.isnan(Q[:, 0])
    if not reach.any():
        return REACH
    m = np.abs(limits.margin(Q[reach], np.full(int(reach.sum()), t)))
    k = int(np.argmin(m.min(axis=0)))
    grid_step = 2 * np.pi / samples
    if m.min() > 4 * grid_step * (1 + np.abs(links).sum() / links[2]):
        return REACH
    return limits.joints[k]


def limited_structure(links: np.ndarray, limits: JointLimits, path: TaskPath, *,
                      samples: int = 1024, steps: int = 400, t_tol: float = 1e-6
                      ) -> LimitedStructure:
    """Fibers on ``steps`` + 1 times, events between them located by bisection to ``t_tol``.

    Between two grid times whose fibers do not continue one to one, the interval is halved
    until it is ``t_tol`` wide; the halves that do continue need no more work, so a change
    that undoes itself inside one step is still found once the halves see it."""
    links = np.asarray(links, dtype=float)
    times = np.linspace(0.0, 1.0, steps + 1)
    cache: dict[float, Fiber] = {}

    def at(t: float) -> Fiber:
        if t not in cache:
            cache[t] = fiber(links, limits, path.x(t), t, samples)
        return cache[t]

    events: list[LimitEvent] = []

    def scan(t0: float, t1: float) -> None:
        a, b = at(t0), at(t1)
        if same_structure(a, b):
            return
        if t1 - t0 <= t_tol:
            events.append(_event(a, b, links, limits, path, samples))
            return
        tm = 0.5 * (t0 + t1)
        scan(t0, tm)
        scan(tm, t1)

    for t0, t1 in zip(times[:-1], times[1:], strict=True):
        scan(float(t0), float(t1))
    events.sort(key=lambda e: e.t)
    live = live_components(tuple(sorted(cache.values(), key=lambda f: f.t)))
    kept = [e for e in events if _essential(e, live)]
    edges = [0.0] + [e.t for e in kept] + [1.0]
    middles = [float(0.5 * (lo + hi)) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    layers = tuple(at(t) for t in middles)
    chain = tuple(sorted(cache.values(), key=lambda f: f.t))
    live = live_components(chain)
    empty = [f.t for f in chain if f.count == 0]
    slack = min(_slack(links, limits, path.x(f.t), f.t, samples) for f in chain)
    closed = [f.t for f in chain if f.closed.any()]
    if slack > 0:  # every sampled configuration inside: the limited sets are the unlimited
        regime = "unbound"  # ones (a limit that cut one between samples would be an event
    elif not closed:  # where an arc opens, whose fibers are sampled: slack ≤ 0 there)
        regime = "arcs"
    else:
        regime = "mixed"
    return LimitedStructure(tuple(kept), layers, regime, slack, samples, t_tol,
                            empty[0] if empty else None,
                            closed[0] if (closed and regime == "mixed") else None, times,
                            chain, tuple(live[f.t] for f in chain), len(events) - len(kept))


def live_components(chain: tuple[Fiber, ...]) -> dict[float, np.ndarray]:
    """For every sampled fiber (by time), which components some path from t = 0 to t = 1
    passes: reachable forwards from the first fiber and backwards from the last."""
    fwd = [np.ones(chain[0].count, dtype=bool)]
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        fwd.append((fwd[-1].astype(int) @ (overlap(a, b) > 0).astype(int)) > 0)
    bwd = [np.ones(chain[-1].count, dtype=bool)]
    for a, b in zip(chain[-2::-1], chain[:0:-1], strict=True):
        bwd.append(((overlap(a, b) > 0).astype(int) @ bwd[-1].astype(int)) > 0)
    bwd.reverse()
    return {f.t: fw & bw for f, fw, bw in zip(chain, fwd, bwd, strict=True)}


def _essential(e: LimitEvent, live: dict[float, np.ndarray]) -> bool:
    """Whether an event changes the components paths can use: its live components do not
    simply continue one to one (an arc born and dying between paths' arcs, say, does not)."""
    a, b = live[e.before.t], live[e.after.t]
    M = (overlap(e.before, e.after) > 0)[np.ix_(a, b)]
    if not (np.all(M.sum(axis=0) == 1) and np.all(M.sum(axis=1) == 1)):
        return True
    return bool(np.any(e.before.closed[a] != e.after.closed[b][np.argmax(M, axis=1)])) \
        if M.size else False


def transfer(s: LimitedStructure, t0: float, t1: float) -> np.ndarray:
    """(components at t0, components at t1) route counts: the product of the overlaps of
    consecutive sampled fibers from t0 to t1 (both sampled times).  Between events each
    step continues one to one, so a pair's count is the number of ways one continues into
    the other (0 or 1 without events; more across splits and merges)."""
    ts = [f.t for f in s.chain]
    i, j = ts.index(t0), ts.index(t1)
    M = np.eye(s.chain[i].count, dtype=object)
    for a, b in zip(s.chain[i:j], s.chain[i + 1:j + 1], strict=True):
        M = M @ (overlap(a, b) > 0).astype(object)
    return M


def layer_links(s: LimitedStructure) -> list[np.ndarray]:
    """For each event j, the (arcs of layer j, arcs of layer j+1) boolean matrix of arcs that
    continue into each other across it (tracked through the sampled fibers)."""
    return [transfer(s, a.t, b.t) > 0 for a, b in zip(s.layers[:-1], s.layers[1:], strict=True)]


def end_mask(layer: Fiber, q: np.ndarray | None, samples: int) -> np.ndarray:
    """Which components of an end fiber a path may start or end on: all of them, or with a
    fixed end ``q`` the one holding it."""
    if q is None:
        return np.ones(layer.count, dtype=bool)
    i, b = grid_node(q, samples)
    mask = np.zeros(layer.count, dtype=bool)
    c = layer.label[b, i]
    if c >= 0:
        mask[c] = True
    return mask


def grid_node(q: np.ndarray, samples: int) -> tuple[int, int]:
    """The φ3 grid node (index, branch) nearest to configuration ``q``: φ3 = q1 + q2 + q3,
    branch 0 for q2 ≥ 0."""
    phi3 = float(np.sum(q)) % (2 * np.pi)
    i = int(np.round(phi3 / (2 * np.pi) * samples)) % samples
    return i, 0 if float(np.sin(q[1])) >= 0 else 1


def count_classes(s: LimitedStructure, *, boundary: str = "free",
                  start: np.ndarray | None = None, end: np.ndarray | None = None) -> int:
    """Routes through the roadmap of arcs: the homotopy classes of limited paths when every
    component is an arc (``regime`` "arcs").  Free ends: any arc at t = 0 to any arc at
    t = 1; fixed: from the arc holding ``start`` to the one holding ``end``; periodic: from
    each arc back to the same arc (the fibers at t = 0 and 1 coincide)."""
    first, last = s.chain[0], s.chain[-1]
    M = transfer(s, first.t, last.t)
    if boundary == "periodic":
        back = overlap(last, first) > 0  # arc at t = 1 ↔ the same arc at t = 0
        return int(sum(M[a, b] for a in range(first.count) for b in np.flatnonzero(back[:, a])))
    a = end_mask(first, start, s.samples)
    b = end_mask(last, end, s.samples)
    return int(a.astype(object) @ M @ b.astype(object))


LIMIT_SAMPLES = 1024  # φ3 grid of the limited fibers (per elbow branch)
LIMIT_STEPS = 400  # time grid before bisection
LIMIT_T_TOL = 1e-6  # events are located to this width in t


def analyse_limits(links: np.ndarray, limits: JointLimits | None, path: TaskPath
                   ) -> LimitedStructure | None:
    """Step 1's look at the joint limits of a task (None without limits); a time at which no
    configuration lies inside them is an InputError that says when."""
    from pipeline.model.errors import InputError

    if limits is None:
        return None
    s = limited_structure(links, limits, path, samples=LIMIT_SAMPLES, steps=LIMIT_STEPS,
                          t_tol=LIMIT_T_TOL)
    if s.empty_at is not None:
        where = {0.0: "the start (t=0)", 1.0: "the end (t=1)"}.get(
            s.empty_at, f"t={s.empty_at:.6g}")
        raise InputError("robot.limits", f"no configuration of the arm at {where} lies inside "
                         "the joint limits: widen them, or change the path there")
    return s


def require_a_path(s: LimitedStructure, boundary: str, start: np.ndarray | None,
                   end: np.ndarray | None) -> None:
    """A task none of whose routes gets from t = 0 to t = 1 (under its boundary condition)
    has no path inside the limits at all: an InputError that says where the last arcs end."""
    from pipeline.model.errors import InputError

    if s.regime == "unbound" or count_classes(s, boundary=boundary, start=start, end=end):
        return
    reach = _furthest(s, start)
    what = {"fixed": " from the fixed start to the fixed end",
            "periodic": " that closes on itself"}.get(boundary, "")
    if reach >= 1.0:  # the start's arcs last, but none is (or comes back to) the end's
        fix = ("give an end on an arc the start's reaches (elbow up or down as the start), or "
               "widen the limits" if boundary == "fixed" else "widen the limits")
        raise InputError("robot.limits", f"no joint path{what} stays inside the joint limits: "
                         f"the arcs the task can start on last to t=1, but none of them "
                         f"{'holds the fixed end' if boundary == 'fixed' else 'closes'}; {fix}")
    raise InputError("robot.limits", f"no joint path{what} stays inside the joint limits: "
                     f"every arc the task can start on ends by t={reach:.6g}; widen the limits")


def _furthest(s: LimitedStructure, start: np.ndarray | None) -> float:
    """The latest sampled time some arc reached from t = 0 is still alive."""
    alive = end_mask(s.chain[0], start, s.samples).astype(int)
    last = s.chain[0].t
    for a, b in zip(s.chain[:-1], s.chain[1:], strict=True):
        alive = (alive @ (overlap(a, b) > 0).astype(int) > 0).astype(int)
        if not alive.any():
            return last
        last = b.t
    return last


def summary(s: LimitedStructure, limits: JointLimits, boundary: str = "free",
            start: np.ndarray | None = None, end: np.ndarray | None = None) -> dict:
    """What ``bb roadmap`` reports about the limits (JSON-ready)."""
    out = {
        "joints": limits.describe(),
        "regime": s.regime,
        "min_margin_rad": None if not np.isfinite(s.min_slack) else round(s.min_slack, 6),
        "events": [{"t": round(e.t, 7), "kind": e.kind,
                    "joint": ("singular" if e.joint == REACH else
                              None if e.joint is None else limits.names[e.joint])}
                   for e in s.events],
        "arcs_per_subtask": s.arcs,
        "dead_end_events": s.dead_end_events,
        "event_resolution_t": s.t_tol,
        "phi3_samples": s.samples,
    }
    if s.regime != "unbound":
        out["limited_classes"] = count_classes(s, boundary=boundary, start=start, end=end)
    if s.closed_at is not None:
        out["whole_manifold_inside_at_t"] = round(s.closed_at, 6)
    return out


def require_unbound(s: LimitedStructure | None, limits: JointLimits | None, what: str) -> None:
    """The door of the bb-roadmap's Steps 2–5, which know no limits: pass when there are no
    limits or they touch no configuration the task can take (cutting limits go to the
    roadmap of arcs before this is asked, so it guards against a caller that forgot)."""
    from pipeline.model.errors import InputError

    if s is None or s.regime == "unbound":
        return
    cut = ("cut the self-motion manifolds into arcs" if s.regime == "arcs" else
           "cut some self-motion manifolds and leave others whole")
    raise InputError("robot.limits", f"the joint limits {cut} ({len(s.events)} limit events; "
                     f"`bb roadmap` reports them): {what} does not plan inside cutting limits "
                     "yet (issue #12); `bb dp` and `bb multistart` honour them")
