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

from pipeline.model.errors import InputError
from pipeline.model.limits import TWO_PI, JointLimits
from pipeline.model.robots import Manipulator, require_planar_3r
from pipeline.model.task import TaskPath
from pipeline.progress import Progress, silent

LIMIT_TOL = 1e-12  # [rad] a grid state this close past a bound is inside (a fixed end's tolerance)


@dataclass
class GridDP:
    """Dynamic programming over a (time × self-motion) grid: an independent reference."""

    cost: float  # Σ ½ Δqᵀ W Δq / Δt of the best grid path (its discrete cost)
    t: np.ndarray  # (T+1,)
    q: np.ndarray  # (T+1, 3) the best grid path, unwrapped into the covering space
    states: int  # grid states per time step (2 elbow branches × φ3 samples)
    feasible: np.ndarray  # (T+1,) feasible states per time (inside the limits, if any)
    boundary: str = "free"  # free | fixed | periodic
    removed: np.ndarray | None = None  # (T+1,) states on the task removed by the joint limits


GRID_DP = "bb dp (the grid DP's closed-form self-motions)"


def periodic_dp_work(steps: int, phi_samples: int) -> float:
    """Elementary operations of the periodic grid DP: every start state's own DP, (2N)³·T."""
    return float(2 * phi_samples) ** 3 * steps


def grid_dp(robot: Manipulator, path: TaskPath, *, steps: int, phi_samples: int, chunk: int = 256,
            start: np.ndarray | None = None, end: np.ndarray | None = None,
            periodic: bool = False, limits: JointLimits | None = None,
            progress: Progress | None = None) -> GridDP:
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

    Joint limits (``limits``, the task's ``robot.limits``): states outside them are removed like
    infeasible ones (an InputError names the first time with none left), and a limited joint
    is differenced inside its interval, never across the forbidden gap
    (:func:`_limited_differences`); the path returned lies in one image of every interval.
    """
    from pipeline.kinematics.selfmotion import analytic_configurations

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
    removed, diff = None, _Differences()
    if limits is not None:
        Q, ok, removed, diff = _apply_limits(limits, Q, ok, B, t)
    Q = Q - B[:, None, :]
    say = progress or silent
    if periodic:
        closed = _closed_costs(Q, ok, t, W, diagonal, chunk, diff, say=say)
        _require_path(limits, float(np.min(closed)))
        s = int(np.flatnonzero(ok[0])[np.argmin(closed)])
        ok[0] = ok[steps] = np.arange(S) == s  # recover the path: the DP from s back to s
    cost, idx = _layered_dp(Q, ok, t, W, diagonal, chunk, diff, say=say)
    _require_path(limits, cost)
    q = Q[np.arange(steps + 1), idx]
    q = q[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(diff.along(np.diff(q, axis=0)),
                                                           axis=0)])
    q = q + B
    if limits is not None:
        _check_path_inside(limits, q, t)
    if drift is not None:
        cost += drift.floor(0.0, 1.0)
    kind = "periodic" if periodic else ("fixed" if start is not None or end is not None
                                        else "free")
    return GridDP(cost, t, q, S, ok.sum(axis=1), kind, removed)


@dataclass(frozen=True)
class _Differences:
    """How the DP takes a transition's joint differences.  By default each to the nearest 2π
    image.  With joint limits: the joints of ``plain`` (each limited on its own, its values
    unwrapped into its interval) by plain subtraction, so never across the gap; and a mixed
    row a·q (a 4R arm's last joint, ``rows`` (g, 3)) must change by the difference of its
    in-interval values (``anchor`` (T+1, S, g), in the DP's coordinates) or the transition
    is dropped."""

    plain: np.ndarray | None = None  # (3,) bool
    rows: np.ndarray | None = None  # (g, 3)
    anchor: np.ndarray | None = None  # (T+1, S, g)

    def transition(self, d: np.ndarray) -> np.ndarray:
        """Differences ``d`` (…, 3) of the DP's coordinates as its transitions take them."""
        if self.plain is None:
            return d - 2 * np.pi * np.round(d / (2 * np.pi))
        return np.where(self.plain, d, d - 2 * np.pi * np.round(d / (2 * np.pi)))

    def along(self, d: np.ndarray) -> np.ndarray:
        """The same for the steps of the path found: to (−π, π] as before limits existed,
        except a limited joint's step of π or more, which goes the long way (inside its
        interval); so limits that do not bind leave the path as it was, bit for bit."""
        from pipeline.kinematics.selfmotion import wrap

        if self.plain is None:
            return wrap(d)
        return np.where(self.plain & (np.abs(d) >= np.pi), d, wrap(d))

    def gate(self, k: int, cols: slice = slice(None)) -> tuple | None:
        """The mixed rows' check of the transitions from layer k to states ``cols`` of k + 1."""
        if self.rows is None:
            return None
        return self.rows, self.anchor[k], self.anchor[k + 1, cols]


def _unit_joint(row: np.ndarray) -> int | None:
    """The joint a limit row ±e_j limits on its own; None for a mixed row."""
    nz = np.flatnonzero(row)
    return int(nz[0]) if len(nz) == 1 and abs(row[nz[0]]) == 1 else None


def _apply_limits(limits: JointLimits, Q: np.ndarray, ok: np.ndarray, B: np.ndarray,
                  t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Differences]:
    """The grid with limits: states (T+1, S, 3) unwrapped (:func:`_unwrap_limited`), which
    are kept (inside the limits and feasible), how many each time lost to the limits, and
    the differencing rule for drift shift B (:func:`_limited_differences`)."""
    inside = _inside_limits(limits, Q, ok, t)
    removed = (ok & ~inside).sum(axis=1)
    Q, plain = _unwrap_limited(limits, Q, t)
    return Q, ok & inside, removed, _limited_differences(limits, Q, B, t, plain)


def _inside_limits(limits: JointLimits, Q: np.ndarray, ok: np.ndarray,
                   t: np.ndarray) -> np.ndarray:
    """Which grid states (T+1, S) lie inside the limits; an InputError (robot.limits) names the
    first time at which none of the states on the task does."""
    inside = np.asarray(limits.inside(Q, t[:, None], tol=LIMIT_TOL))
    empty = np.flatnonzero(ok.any(axis=1) & ~(ok & inside).any(axis=1))
    if empty.size:
        k = int(empty[0])
        near = int(np.flatnonzero(ok[k])[np.argmax(limits.slack(Q[k, ok[k]], t[k]))])
        size, _, joint = limits.worst(Q[k, near][None], t[k])
        raise InputError("robot.limits", f"no configuration of the grid at t={t[k]:g} lies "
                         f"inside the limits (the nearest is {size:.3g} rad outside "
                         f"{limits.text(joint)}): widen them, or use a finer --phi")
    return inside


def _unwrap_limited(limits: JointLimits, Q: np.ndarray, t: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Q (T+1, S, 3) with each joint limited on its own (a row ±e_j) moved by whole turns so
    its row value lies in [lo, lo + 2π) (unchanged, bit for bit, where it already does), and
    which joints those are."""
    Q = Q.copy()
    plain = np.zeros(3, dtype=bool)
    turns = np.floor((limits.values(Q, t[:, None]) - limits.lo) / TWO_PI)  # (T+1, S, m)
    for k, row in enumerate(limits.rows):
        j = _unit_joint(row)
        if j is not None:
            Q[..., j] -= row[j] * TWO_PI * turns[..., k]
            plain[j] = True
    return Q, plain


def _limited_differences(limits: JointLimits, Q: np.ndarray, B: np.ndarray, t: np.ndarray,
                         plain: np.ndarray) -> _Differences:
    """The differencing rule with limits (:class:`_Differences`) for unwrapped states Q and
    drift shift B: a mixed row's in-interval value in the DP's coordinates is
    a·(q − B) − 2π·(whole turns of a·q + b(t) past lo)."""
    mixed = [k for k, row in enumerate(limits.rows) if _unit_joint(row) is None]
    if not mixed:
        return _Differences(plain)
    rows = limits.rows[mixed].astype(float)
    turns = np.floor((limits.values(Q, t[:, None])[..., mixed] - limits.lo[mixed]) / TWO_PI)
    anchor = np.nan_to_num(Q - B[:, None, :]) @ rows.T - TWO_PI * turns
    return _Differences(plain, rows, np.nan_to_num(anchor))


def _require_path(limits: JointLimits | None, cost: float) -> None:
    """With limits, some grid path must stay inside them (a mixed row can close every way)."""
    if limits is not None and not np.isfinite(cost):
        raise InputError("robot.limits", "no grid path stays inside the limits at every time "
                         "step: widen them, or use a finer --phi or more --steps")


def _check_path_inside(limits: JointLimits, q: np.ndarray, t: np.ndarray) -> None:
    """The DP's path lies inside the limits at every grid time, in one image of each interval
    (it never jumped across a gap): a broken invariant, not bad input."""
    v = limits.into_range(limits.values(q, t))
    size, k, joint = limits.worst(q, t)
    literal = (v >= limits.lo - 1e-9) & (v <= limits.hi + 1e-9)
    if size > LIMIT_TOL or not literal.all():
        raise RuntimeError(f"grid DP: the path leaves the limits (joint {joint}, sample {k}, "
                           f"{size:.3g} rad) or crosses a gap")


def _transitions(qa: np.ndarray, qb: np.ndarray, W: np.ndarray, dt: float,
                 diagonal: bool, diff: _Differences | None = None,
                 gate: tuple | None = None) -> np.ndarray:
    """½ Δqᵀ W Δq / Δt from every state qa (Sa, 3) to every state qb (Sb, 3), with the joint
    differences taken to the nearest 2π image (with limits: as ``diff`` says, and +inf where
    ``gate``'s mixed rows would cross their gap): (Sa, Sb)."""
    d = qb[None, :, :] - qa[:, None, :]
    if diff is None or diff.plain is None:
        d -= 2 * np.pi * np.round(d / (2 * np.pi))
    else:
        d = diff.transition(d)
    if diagonal:
        c = (d * d) @ (0.5 * np.diag(W) / dt)
    else:
        c = 0.5 * np.einsum("ijk,kl,ijl->ij", d, W, d) / dt
    if gate is not None:
        rows, ra, rb = gate
        through = np.abs(d @ rows.T - (rb[None, :, :] - ra[:, None, :])) > np.pi
        c = np.where(through.any(axis=-1), np.inf, c)
    return c


def _layered_dp(Q: np.ndarray, ok: np.ndarray, t: np.ndarray, W: np.ndarray, diagonal: bool,
                chunk: int, diff: _Differences | None = None,
                say: Progress = silent) -> tuple[float, list[int]]:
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
            gate = None if diff is None else diff.gate(k, slice(j0, j0 + chunk))
            c = _transitions(qa, qb, W, dt, diagonal, diff, gate) + V[:, None]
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
                  diagonal: bool, chunk: int, diff: _Differences | None = None,
                  batch: int = 32, say: Progress = silent) -> np.ndarray:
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
            gate = None if diff is None else diff.gate(k, slice(j0, j0 + chunk))
            C[:, j0:j0 + chunk] = _transitions(qa, np.nan_to_num(Q[k + 1, j0:j0 + chunk]), W,
                                               t[k + 1] - t[k], diagonal, diff, gate)
        new = np.empty_like(V)
        for b0 in range(0, len(starts), batch):
            for j0 in range(0, S, chunk):
                new[b0:b0 + batch, j0:j0 + chunk] = np.min(
                    V[b0:b0 + batch, :, None] + C[None, :, j0:j0 + chunk], axis=1)
        V = np.where(ok[k + 1][None, :], new, np.inf)
        say("closed grid paths from every start state: time steps", done=k + 1, total=steps)
    return V[np.arange(len(starts)), starts]
