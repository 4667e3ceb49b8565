"""Step 4 (Sections 3.4 and 5.2): the refined path network.

The sub-task homotopy optimal segments of Step 3 do not share endpoints, so they cannot be
strung together.  Step 4 keeps the segments of every other sub-task (one *parity*) and
plans the sub-tasks between them again, from the end of the kept segment before to the start
of the kept segment after, with the planner of Step 2 (direct and class-guided attempts,
:mod:`pipeline.plan.initial_paths`).  A planned path leaves and reaches a free-boundary optimum
with q̇_N = 0, which is the optimum's own end velocity (transversality), so the joints are
continuous and smooth.

A complete class is a sequence of bb-roadmap edges e_0 … e_{K−1}.  Its *refined route* is:
the best segment of e_k for every kept sub-task k, and for every joined sub-task j the
cheapest planned path of class e_j from the end of best(e_{j−1}) to the start of
best(e_{j+1}) — a *join*, keyed by the triple (e_{j−1}, e_j, e_{j+1}) (−1 for a missing
neighbour at a task end).  The parity whose joins need fewer triples is chosen.

Every join is checked (position gap, velocity gap, task error); triples without a join are
kept with the reason, so Step 5 can count the classes it cannot build a path for.
No I/O here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.deform.spline import node_spline
from pipeline.model.params import PlanParams, RefineParams
from pipeline.model.task import Task
from pipeline.plan.initial_paths import build_attempts, plan_attempts
from pipeline.progress import Progress, silent
from pipeline.roadmap.characterize import SolutionSpace
from pipeline.store.executors import Executor, SerialExecutor

TWO_PI = 2 * np.pi


@dataclass(frozen=True)
class KeptSegment:
    """The sub-task homotopy optimal segment of one class (nodes of its cubic spline)."""

    subtask: int
    edge: int
    start_node: int
    end_node: int
    cost: float
    t: np.ndarray
    q: np.ndarray

    def hermite_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, q, q̇) at the nodes: the Hermite interpolant of these is the spline itself."""
        sp = node_spline(self.t, self.q)
        return self.t, self.q, sp.derivative()(self.t)


@dataclass
class Join:
    """The planned path of one joined sub-task class between two kept segments."""

    subtask: int
    prev_edge: int  # class of the kept sub-task before (−1 at the task start)
    edge: int
    next_edge: int  # class of the kept sub-task after (−1 at the task end)
    status: str  # ok | no-path (no planned path of this class between these ends)
    reason: str = ""
    kind: str = ""  # direct or guided <label>
    t: np.ndarray | None = None
    q: np.ndarray | None = None
    qdot: np.ndarray | None = None
    cost: float = np.inf
    task_error: float = np.nan
    gap_q: float = np.nan  # largest position gap at its two joints (rad, modulo 2π)
    gap_qdot: float = np.nan  # largest velocity gap at its joints, relative to the speed

    @property
    def key(self) -> tuple[int, int, int, int]:
        return (self.subtask, self.prev_edge, self.edge, self.next_edge)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass
class RefinedNetwork:
    """Step 4's output."""

    parity: int  # kept sub-tasks are those with k % 2 == parity
    kept: dict[tuple[int, int], KeptSegment]  # (sub-task, edge) -> best segment
    joins: dict[tuple[int, int, int, int], Join]  # (j, e_{j−1}, e_j, e_{j+1}) -> join
    triples: dict[int, int]  # parity -> joins it needs (the planning the choice is based on)
    attempts: int = 0
    velocity_tol: float = 0.1
    notes: list[str] = field(default_factory=list)
    # Step 3's distinct optima of every class of every sub-task, cheapest first (the kept
    # segments are the first ones of their parity); Step 5 starts block classes from them too
    optima: dict[tuple[int, int], list[KeptSegment]] = field(default_factory=dict)

    def is_kept(self, k: int) -> bool:
        return k % 2 == self.parity

    def pieces(self, route: list[int]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """The (t, q, q̇) pieces of the refined route of a complete class (edge numbers per
        sub-task), each shifted to the 2π image where the previous one ended; None when a
        piece is missing."""
        return self.block_pieces(list(range(len(route))), [-1, *route, -1])

    def block_pieces(self, ks: list[int], full: list[int]
                     ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """Pieces of consecutive sub-tasks ``ks``; ``full`` holds their edge numbers with the
        neighbouring classes before and after (−1: none), which a joined sub-task's piece
        depends on.  Each piece continues on the 2π image where the previous one ended."""
        out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for i, k in enumerate(ks):
            prev, e, nxt = full[i], full[i + 1], full[i + 2]
            if self.is_kept(k):
                seg = self.kept.get((k, e))
                if seg is None:
                    return None
                piece = seg.hermite_data()
            else:
                j = self.joins.get((k, prev, e, nxt))
                if j is None or not j.ok:
                    return None
                piece = (j.t, j.q, j.qdot)
            if out:
                shift = TWO_PI * np.round((out[-1][1][-1] - piece[1][0]) / TWO_PI)
                piece = (piece[0], piece[1] + shift, piece[2])
            out.append(piece)
        return out


def all_optima(segments: list[dict]) -> dict[tuple[int, int], list[KeptSegment]]:
    """Step 3's distinct optima (dicts) of every sub-task class, cheapest first (stable: equal
    costs keep Step 3's order)."""
    out: dict[tuple[int, int], list[KeptSegment]] = {}
    for g in segments:
        out.setdefault((g["subtask"], g["edge"]), []).append(
            KeptSegment(g["subtask"], g["edge"], g["start_node"], g["end_node"], g["cost"],
                        np.asarray(g["t"]), np.asarray(g["q"])))
    return {key: sorted(v, key=lambda s: s.cost) for key, v in sorted(out.items())}


def best_segments(segments: list[dict], best: dict[tuple[int, int], float],
                  parity: int) -> dict[tuple[int, int], KeptSegment]:
    """The sub-task homotopy optimal segment of every class of the kept parity (Step 3's
    distinct optima as dicts; the first of equal-cost ones)."""
    kept: dict[tuple[int, int], KeptSegment] = {}
    for g in segments:
        key = (g["subtask"], g["edge"])
        if g["subtask"] % 2 == parity and g["cost"] == best.get(key) and key not in kept:
            kept[key] = KeptSegment(g["subtask"], g["edge"], g["start_node"], g["end_node"],
                                    g["cost"], np.asarray(g["t"]), np.asarray(g["q"]))
    return kept


def subtask_edges(space: SolutionSpace, k: int) -> list[tuple[int, int, int]]:
    """(start node, end node, edge number) of every class of sub-task k, by edge number."""
    return sorted(((u[1], v[1], key[1]) for u, v, key in space.graph.edges(keys=True)
                   if key[0] == k), key=lambda e: e[2])


def triples(space: SolutionSpace, j: int) -> Iterator[tuple[int, int, int]]:
    """Consistent (e_{j−1}, e_j, e_{j+1}) around sub-task j (−1 where there is no neighbour)."""
    K = len(space.structure.subtasks)
    prev = subtask_edges(space, j - 1) if j > 0 else [(-1, 0, -1)]
    nxt = subtask_edges(space, j + 1) if j + 1 < K else [(0, -1, -1)]
    for u, v, e in subtask_edges(space, j):
        for a in prev:
            if j > 0 and a[1] != u:
                continue
            for b in nxt:
                if j + 1 < K and b[0] != v:
                    continue
                yield (a[2], e, b[2])


def planning_need(space: SolutionSpace, parity: int) -> int:
    """Joins (triples) Step 4 plans when the sub-tasks of ``parity`` are kept."""
    K = len(space.structure.subtasks)
    return sum(sum(1 for _ in triples(space, j)) for j in range(K) if j % 2 != parity)


def choose_parity(space: SolutionSpace, choice: str) -> tuple[int, dict[int, int]]:
    need = {p: planning_need(space, p) for p in (0, 1)}
    if len(space.structure.subtasks) == 1:
        return 0, need  # one sub-task: keep it, nothing to join
    if choice == "even":
        return 0, need
    if choice == "odd":
        return 1, need
    return (0 if need[0] <= need[1] else 1), need


def refine_network(task: Task, space: SolutionSpace, segments: list[dict],
                   best: dict[tuple[int, int], float],
                   step2_samples: dict[tuple[int, int], np.ndarray],
                   plan_params: PlanParams, params: RefineParams, *,
                   executor: Executor | None = None,
                   progress: Progress | None = None) -> RefinedNetwork:
    """Run Step 4: keep the best segment of every class of one parity, join the others.

    ``segments`` are Step 3's distinct optima (dicts with subtask, edge, start_node, end_node,
    cost, t, q); ``step2_samples`` the node samples of Step 2, used where a joined sub-task
    starts or ends at a free task endpoint.
    """
    say = progress or silent
    executor = executor or SerialExecutor()
    K = len(space.structure.subtasks)
    parity, need = choose_parity(space, params.parity)
    kept = best_segments(segments, best, parity)
    net = RefinedNetwork(parity, kept, {}, need, velocity_tol=params.velocity_tol,
                         optima=all_optima(segments))
    joined = [j for j in range(K) if j % 2 != parity]
    if not joined:
        return net
    # Configurations a joined sub-task starts from / ends at, per bb-node, with the kept
    # class each one belongs to (−1: a Step 2 sample at a free task endpoint).
    ends: dict[tuple[int, int], list[tuple[int, np.ndarray, np.ndarray | None]]] = {}
    for (k, e), seg in sorted(kept.items()):
        sp = node_spline(seg.t, seg.q).derivative()
        ends.setdefault((k, seg.start_node), []).append((e, seg.q[0], sp(seg.t[0])))
        ends.setdefault((k + 1, seg.end_node), []).append((e, seg.q[-1], sp(seg.t[-1])))
    for layer, j in ((0, 0), (K, K - 1)):  # free task endpoints: Step 2's samples there
        if j in joined:
            for (lay, i), qs in sorted(step2_samples.items()):
                if lay == layer:
                    ends[(lay, i)] = [(-1, q, None) for q in qs]
    samples = {key: (np.arange(len(v), dtype=float), np.array([c[1] for c in v]))
               for key, v in ends.items()}
    candidates: dict[tuple[int, int, int, int], list] = {}

    def classes_of(a) -> tuple[int, int]:
        return (ends[(a.subtask, a.start_node)][a.start_sample][0],
                ends[(a.subtask + 1, a.end_node)][a.end_sample][0])

    # Round 1: direct and guided plans (Step 2's planner); round 2: the triples still missing,
    # guided with 4× as many guide configurations (classes that wind far around a hole of the
    # solution surface need closer guides for every bi-directional piece to meet).
    wanted = {(j, *tr) for j in joined for tr in triples(space, j)}
    for round_, guides in enumerate((plan_params.guides, 4 * plan_params.guides), start=1):
        pp = replace(plan_params, guides=guides)
        attempts = build_attempts(task, space, samples, pp, subtasks=set(joined))
        if round_ == 1 and not params.direct:
            attempts = [a for a in attempts if a.kind != "direct"
                        or space.structure.subtasks[a.subtask].kind != "C"]
        if round_ == 2:
            attempts = [a for a in attempts if a.kind != "direct" and
                        (a.subtask, classes_of(a)[0], a.planned_edge, classes_of(a)[1])
                        in wanted]
        if not attempts:
            break
        net.attempts += len(attempts)
        say(f"joining (round {round_}): {len(attempts)} planned paths across sub-tasks "
            f"{joined}")
        def done(n: int, total: int, r: int = round_, m: int = len(attempts)) -> None:
            say(f"joining (round {r}): {m} planned paths (batches)", done=n, total=total)

        planned = plan_attempts(task, space, pp, attempts, executor, on_done=done)
        for p in planned:
            if not p.valid:
                continue
            a = p.attempt
            prev = ends[(a.subtask, a.start_node)][a.start_sample]
            nxt = ends[(a.subtask + 1, a.end_node)][a.end_sample]
            key = (a.subtask, prev[0], p.edge, nxt[0])
            candidates.setdefault(key, []).append((p, prev, nxt))
        wanted = {key for key in wanted if key not in candidates}
        if not wanted:
            break
    W = task.robot.W
    for j in joined:
        for e_prev, e, e_next in triples(space, j):
            key = (j, e_prev, e, e_next)
            found = sorted(candidates.get(key, []), key=lambda c: c[0].cost)
            if (j > 0 and (j - 1, e_prev) not in kept) or (j + 1 < K
                                                          and (j + 1, e_next) not in kept):
                net.joins[key] = Join(j, e_prev, e, e_next, "no-path",
                                      "a neighbouring class has no Step 3 segment")
                continue
            if not found:
                net.joins[key] = Join(j, e_prev, e, e_next, "no-path",
                                      "no planned path of this class between these ends")
                continue
            p, prev, nxt = found[0]
            net.joins[key] = _checked_join(task, j, e_prev, e, e_next, p, prev, nxt, W)
    return net


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    d = a - b
    return float(np.abs(d - TWO_PI * np.round(d / TWO_PI)).max())


def _checked_join(task: Task, j: int, e_prev: int, e: int, e_next: int, p, prev, nxt,
                  W: np.ndarray) -> Join:
    """A join with its joint measurements (gaps modulo 2π: the next piece takes the image)."""
    gaps_q = [_gap(p.q[0], prev[1]), _gap(p.q[-1], nxt[1])]
    gaps_v = []
    for v_path, v_seg in ((p.qdot[0], prev[2]), (p.qdot[-1], nxt[2])):
        if v_seg is None:
            continue
        scale = max(float(np.sqrt(v_seg @ W @ v_seg)), 1e-12)
        d = v_path - v_seg
        gaps_v.append(float(np.sqrt(d @ W @ d)) / scale)
    return Join(j, e_prev, e, e_next, "ok", "", p.attempt.kind, p.t, p.q, p.qdot, p.cost,
                p.task_error, max(gaps_q), max(gaps_v, default=0.0))


def route_dp(space: SolutionSpace, piece_value: Callable[[int, int, int, int], float],
             combine: str = "min") -> tuple[float, list[int] | None]:
    """Min (or count) over complete classes of Σ_k piece_value(k, e_{k−1}, e_k, e_{k+1}).

    A piece may depend on its neighbours' classes (joins do), so the dynamic programme runs
    over pairs (e_{k−1}, e_k) of consecutive edges.  ``combine="min"`` returns the least
    total and its route; ``combine="count"`` the number of routes whose pieces are all
    finite (piece values must then be 0 or inf).
    """
    K = len(space.structure.subtasks)
    edges = [subtask_edges(space, k) for k in range(K)]
    ends = {(k, e): (u, v) for k in range(K) for u, v, e in edges[k]}
    periodic = space.graph.graph.get("periodic", False)
    count = combine == "count"
    # state after placing e_0..e_k with pieces 0..k−1 valued:
    # (start node, e_{k−1}, e_k) -> (value, route); the start node is kept only for periodic
    # tasks, whose routes must end on the node they start from
    State = tuple[int | None, int, int]
    state: dict[State, tuple[float, list[int] | None]] = {}
    for u, _, e in edges[0]:
        state[(u if periodic else None, -1, e)] = (1.0 if count else 0.0, [e])
    for k in range(1, K + 1):
        new: dict[State, tuple[float, list[int] | None]] = {}
        for (s, e_pp, e_p), (val, route) in state.items():
            nxt = [-1] if k == K else [e for u, _, e in edges[k] if u == ends[(k - 1, e_p)][1]]
            for e in nxt:
                c = piece_value(k - 1, e_pp, e_p, e)
                if not np.isfinite(c):
                    continue
                if k == K and periodic and ends[(K - 1, e_p)][1] != s:
                    continue
                total = val if count else val + c
                key = (s, e_p, e)
                if count:
                    new[key] = (new.get(key, (0.0, None))[0] + total, None)
                elif key not in new or total < new[key][0]:
                    new[key] = (total, (route or []) + ([e] if e >= 0 else []))
        state = new
    if count:
        return float(sum(v for v, _ in state.values())), None
    if not state:
        return np.inf, None
    return min(state.values(), key=lambda s: s[0])


def piece_cost(net: RefinedNetwork) -> Callable[[int, int, int, int], float]:
    """Cost of the refined route's piece of sub-task k (inf where it is missing)."""

    def value(k: int, e_prev: int, e: int, e_next: int) -> float:
        if net.is_kept(k):
            seg = net.kept.get((k, e))
            return seg.cost if seg else np.inf
        j = net.joins.get((k, e_prev, e, e_next))
        return j.cost if j is not None and j.ok else np.inf

    return value


def joined_classes(space: SolutionSpace, net: RefinedNetwork) -> int:
    """Complete classes whose refined route exists (every kept segment and join present)."""
    cost = piece_cost(net)
    n, _ = route_dp(space, lambda k, a, e, b: 0.0 if np.isfinite(cost(k, a, e, b)) else np.inf,
                    combine="count")
    return int(round(n))
