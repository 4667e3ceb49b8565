"""Bifurcation-branch roadmap (bb-roadmap): pure combinatorics of Section 4 of the paper.

A task path is split at its coregular-value crossings into ``K`` sub-tasks.  Each sub-task has a
*kind* and ``w``, the number of self-motion manifolds of the W-sheet it lies in:

* ``'S'``: regular task start -> coregular crossing,
* ``'C'``: coregular crossing -> coregular crossing (Tables 1 and 2 of the paper),
* ``'T'``: coregular crossing -> regular task end,
* ``'F'``: a whole task without crossings (regular -> regular).

Node layer 0 holds the start nodes, layer ``k`` the nodes at the end of sub-task ``k``.  Nodes
are ``(layer, physical_index)``; a crossing layer has the two bifurcation branches ``0`` and
``1``, a regular layer has ``w`` nodes.  Each sub-task edge (one homotopy class without a
self-motion cycle) joins local names ``S``/``S_a``/``S_b`` to ``T``/``T_a``/``T_b``; the local
``a``/``b`` are mapped to physical indices by the spec's ``start_perm``/``end_perm`` (measured
geometrically in Step 1), so routes through the concatenated roadmap are joint-path homotopy
classes of the whole task (eq. 6 counts them).

Besides building and counting, the module enumerates routes lazily in nondecreasing cost
(:func:`best_first_routes`, A* with the exact cost-to-go), which is what the upper/lower bound
pruning of Step 5 needs without ever materialising millions of routes.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import count as _counter
from typing import Any

import networkx as nx

KINDS = ("S", "C", "T", "F")
_STARTS_AT_CROSSING = frozenset("CT")
_ENDS_AT_CROSSING = frozenset("SC")

Node = tuple[int, int]
"""A roadmap node: ``(layer, physical_index)``."""
Edge = tuple[Node, Node, tuple[int, int]]
"""A roadmap edge ``(u, v, key)`` with ``key = (subtask_index, edge_number)``."""
Weight = str | Callable[[Node, Node, Hashable, dict], float]

# Node sequences of each sub-task bb-roadmap, edges numbered 1.. in this order.
_TABLES: dict[tuple[str, int], tuple[str, ...]] = {
    ("S", 1): ("S,T_a", "S,T_b"),
    ("S", 2): ("S_a,T_a", "S_b,T_b"),
    ("T", 1): ("S_a,T", "S_b,T"),
    ("T", 2): ("S_a,T_a", "S_b,T_b"),
    ("F", 1): ("S,T",),
    ("F", 2): ("S_a,T_a", "S_b,T_b"),
    # Table 1 (R^{C_2}): A lives on cylinder a, B on cylinder b.
    ("C", 2): ("S_a,T_a", "S_a,A+,T_a", "S_a,A-,T_a", "S_b,T_b", "S_b,B+,T_b", "S_b,B-,T_b"),
    # Table 2 (R^{C_1}).
    ("C", 1): (
        "S_a,T_a", "S_a,A+,B+,T_a", "S_a,B-,A-,T_a", "S_a,A+,T_b", "S_a,B-,T_b",
        "S_b,T_b", "S_b,A-,B-,T_b", "S_b,B+,A+,T_b", "S_b,A-,T_a", "S_b,B+,T_a",
    ),
}


def _check_kind_w(kind: object, w: object) -> None:
    if kind not in KINDS:
        raise ValueError(f"sub-task kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if isinstance(w, bool) or w not in (1, 2):
        raise ValueError(f"sub-task w (self-motion manifolds in the W-sheet) must be 1 or 2, "
                         f"got {w!r}")


def _check_perm(name: str, perm: object) -> tuple[int, int]:
    try:
        perm = tuple(perm)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"{name} must be (0, 1) or (1, 0), got {perm!r}") from None
    if perm not in ((0, 1), (1, 0)) or any(isinstance(p, bool) for p in perm):
        raise ValueError(f"{name} must be (0, 1) or (1, 0), got {perm!r}")
    return (int(perm[0]), int(perm[1]))


@dataclass(frozen=True)
class SubtaskSpec:
    """One sub-task of the split task path: its kind, ``w`` and local-to-physical branch maps.

    ``start_perm[i]`` / ``end_perm[i]`` is the physical node index of local branch ``i``
    (``a = 0``, ``b = 1``) in the start / end layer; ignored on a single-node side.

    A *double* crossing end (two coregular radii coincide there;
    ``docs/double-bifurcation-design.md``) has four nodes, the four edges between its two
    singular configurations, and ``start_lobes`` / ``end_lobes`` give each edge's lobe
    (0 = local ``a``, 1 = ``b``; two edges per lobe): the sub-task table's local name then
    stands for both edges of its lobe, with the same crossings h.  None: a single end.
    """

    kind: str
    w: int
    start_perm: tuple[int, int] = (0, 1)
    end_perm: tuple[int, int] = (0, 1)
    start_lobes: tuple[int, int, int, int] | None = None
    end_lobes: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        _check_kind_w(self.kind, self.w)
        object.__setattr__(self, "start_perm", _check_perm("start_perm", self.start_perm))
        object.__setattr__(self, "end_perm", _check_perm("end_perm", self.end_perm))
        for side, at_crossing in (("start", self.starts_at_crossing),
                                  ("end", self.ends_at_crossing)):
            lobes = getattr(self, f"{side}_lobes")
            if lobes is None:
                continue
            if not at_crossing:
                raise ValueError(f"{side}_lobes only go with a crossing {side} "
                                 f"({self.type_name} has a regular one)")
            lobes = tuple(int(v) for v in lobes)
            if sorted(lobes) != [0, 0, 1, 1]:
                raise ValueError(f"{side}_lobes must give two of the four edges to each lobe "
                                 f"(0 = a, 1 = b), got {lobes!r}")
            object.__setattr__(self, f"{side}_lobes", lobes)

    @property
    def type_name(self) -> str:
        """Paper name of the sub-task roadmap, e.g. ``"C2"`` for :math:`R^{C_2}`."""
        return f"{self.kind}{self.w}"

    @property
    def starts_at_crossing(self) -> bool:
        """Whether the sub-task starts on a coregular value (two bifurcation branches)."""
        return self.kind in _STARTS_AT_CROSSING

    @property
    def ends_at_crossing(self) -> bool:
        """Whether the sub-task ends on a coregular value (two bifurcation branches)."""
        return self.kind in _ENDS_AT_CROSSING

    @property
    def double_start(self) -> bool:
        """Whether the sub-task starts on a double crossing (four edge nodes)."""
        return self.start_lobes is not None

    @property
    def double_end(self) -> bool:
        """Whether the sub-task ends on a double crossing (four edge nodes)."""
        return self.end_lobes is not None

    @property
    def n_start(self) -> int:
        """Number of nodes in the sub-task's start layer."""
        if self.double_start:
            return 4
        return 2 if self.starts_at_crossing else self.w

    @property
    def n_end(self) -> int:
        """Number of nodes in the sub-task's end layer."""
        if self.double_end:
            return 4
        return 2 if self.ends_at_crossing else self.w

    def physicals(self, local_name: str) -> tuple[int, ...]:
        """Every physical node a local endpoint name stands for: one, or at a double
        crossing the two edges of its lobe."""
        side, _, branch = local_name.partition("_")
        lobes = self.start_lobes if side == "S" else self.end_lobes
        if lobes is None or side not in ("S", "T"):
            return (self.physical(local_name),)
        if branch not in ("a", "b"):
            raise ValueError(f"a double crossing's endpoint needs its lobe: {local_name!r}")
        want = 0 if branch == "a" else 1
        return tuple(i for i, lobe in enumerate(lobes) if lobe == want)

    def physical(self, local_name: str) -> int:
        """Physical node index of a local endpoint name (``S``, ``S_a``, ``T_b``, ...)."""
        side, _, branch = local_name.partition("_")
        if side not in ("S", "T") or branch not in ("", "a", "b"):
            raise ValueError(f"not a sub-task endpoint name: {local_name!r}")
        if not branch:
            return 0
        perm = self.start_perm if side == "S" else self.end_perm
        return perm[0 if branch == "a" else 1]


@dataclass(frozen=True)
class SubtaskEdge:
    """One bb-edge of a sub-task roadmap: a sub-task homotopy class without self-motion cycle.

    ``h = (h_A, h_B)`` are the net signed crossings of singularity connection paths A and B.
    """

    number: int
    label: str
    start: str
    end: str
    h: tuple[int, int]

    @property
    def h_A(self) -> int:  # noqa: N802 - paper notation
        """Net signed crossings of connection path A."""
        return self.h[0]

    @property
    def h_B(self) -> int:  # noqa: N802 - paper notation
        """Net signed crossings of connection path B."""
        return self.h[1]

    @property
    def h_dict(self) -> dict[str, int]:
        """``{"A": h_A, "B": h_B}``."""
        return {"A": self.h[0], "B": self.h[1]}


def _edge_from_label(number: int, label: str) -> SubtaskEdge:
    tokens = label.split(",")
    h = {"A": 0, "B": 0}
    for tok in tokens[1:-1]:
        h[tok[0]] += 1 if tok[1] == "+" else -1
    return SubtaskEdge(number, label, tokens[0], tokens[-1], (h["A"], h["B"]))


_EDGES: dict[tuple[str, int], tuple[SubtaskEdge, ...]] = {
    key: tuple(_edge_from_label(i, lab) for i, lab in enumerate(labels, start=1))
    for key, labels in _TABLES.items()
}


def subtask_edges(kind: str, w: int) -> tuple[SubtaskEdge, ...]:
    """Edges of the sub-task bb-roadmap :math:`R^{kind_w}` (Fig. 8, Tables 1 and 2)."""
    _check_kind_w(kind, w)
    return _EDGES[(kind, w)]


def spec_edges(spec: SubtaskSpec) -> list[tuple[int, int, SubtaskEdge]]:
    """The sub-task's bb-edges as (start node, end node, table edge), numbered by position.

    A single crossing's table edge is one bb-edge; at a double crossing each local name
    stands for the two edges of its lobe, so a table edge becomes two bb-edges per double
    end, with its h unchanged (``docs/double-bifurcation-design.md``, §2)."""
    out = []
    for e in subtask_edges(spec.kind, spec.w):
        for u in spec.physicals(e.start):
            for v in spec.physicals(e.end):
                out.append((u, v, e))
    return out


def classes_per_start_node(kind: str, w: int) -> int:
    """Sub-task homotopy classes per start node, :math:`N_h` of eq. (6).

    3 for C2, 5 for C1, 2 for S1 (one start node, two branches) and 1 for S2, T and F.
    """
    edges = subtask_edges(kind, w)
    return len(edges) // len({e.start for e in edges})


def subtask_sequence(items: str | Iterable[str | tuple[str, int]]) -> tuple[SubtaskSpec, ...]:
    """Identity-permutation specs from paper names, e.g. ``"S1 C2 C1 T2"`` or ``[("S", 1)]``."""
    if isinstance(items, str):
        items = items.replace(",", " ").split()
    specs = []
    for item in items:
        if isinstance(item, str):
            if len(item) != 2 or not item[1].isdigit():
                raise ValueError(f"sub-task name must look like 'C2', got {item!r}")
            specs.append(SubtaskSpec(item[0].upper(), int(item[1])))
        else:
            kind, w = item
            specs.append(SubtaskSpec(kind, w))
    return tuple(specs)


def _validate_sequence(specs: Sequence[SubtaskSpec], alternate_w: bool) -> None:
    if len(specs) == 0:
        raise ValueError("a task needs at least one sub-task spec")
    for k, spec in enumerate(specs):
        if not isinstance(spec, SubtaskSpec):
            raise ValueError(f"specs[{k}] must be a SubtaskSpec, got {type(spec).__name__}")
    last = len(specs) - 1
    for k, spec in enumerate(specs):
        if k > 0 and not spec.starts_at_crossing:
            raise ValueError(f"specs[{k}] ({spec.type_name}) starts at a regular task start, "
                             f"so it can only be the first sub-task")
        if k < last and not spec.ends_at_crossing:
            raise ValueError(f"specs[{k}] ({spec.type_name}) ends at a regular task end, "
                             f"so it can only be the last sub-task")
        if k < last and spec.double_end != specs[k + 1].double_start:
            raise ValueError(f"specs[{k}] and specs[{k + 1}] disagree on whether the crossing "
                             "between them is double")
        if k < last and spec.double_end:  # two bifurcations at once: w is the same both sides
            if specs[k + 1].w != spec.w:
                raise ValueError(f"specs[{k}] and specs[{k + 1}] ({spec.type_name}, "
                                 f"{specs[k + 1].type_name}) meet at a double crossing, where "
                                 "w is the same on both sides")
        elif alternate_w and k < last and specs[k + 1].w == spec.w:
            raise ValueError(f"specs[{k}] and specs[{k + 1}] ({spec.type_name}, "
                             f"{specs[k + 1].type_name}) both have w={spec.w}; w must alternate "
                             f"between 1 and 2 across a coregular crossing")


def _node_name(layer: int, index: int, n_nodes: int, coregular: bool) -> str:
    if coregular:  # a double crossing's four edge nodes are a–d
        return f"{layer}{'abcd'[index]}"
    base = "S" if layer == 0 else "T"
    return base if n_nodes == 1 else f"{base}_{'ab'[index]}"


def build_bb_roadmap(specs: Sequence[SubtaskSpec], *, periodic: bool = False,
                     alternate_w: bool = True) -> nx.MultiDiGraph:
    """Concatenate the sub-task bb-roadmaps into the task's layered bb-roadmap (Section 4.3).

    Parameters
    ----------
    specs
        The sub-tasks in task order.  The first is ``'S'``/``'F'`` for a regular task start, or
        ``'C'``/``'T'`` for a task that starts on a coregular value; likewise the last is
        ``'T'``/``'F'`` or ``'C'``/``'S'``.
    periodic
        Record that start and end are the same task point (cyclic task); the first and last
        layers must then be of the same type and size.  Counting/enumeration functions default
        to this flag.
    alternate_w
        Require ``w`` to alternate between 1 and 2 across each crossing (closed manifolds).

    Returns
    -------
    networkx.MultiDiGraph
        Nodes ``(layer, index)`` with ``layer``, ``index``, ``name``, ``coregular``; edges keyed
        ``(k, number)`` with ``subtask``, ``number``, ``label``, ``h_A``, ``h_B``, ``type_name``,
        ``start_name``, ``end_name``.  ``graph`` holds ``specs``, ``periodic``, ``n_layers``.
    """
    specs = tuple(specs)
    _validate_sequence(specs, alternate_w)
    first, last = specs[0], specs[-1]
    if periodic:
        if first.starts_at_crossing != last.ends_at_crossing or first.n_start != last.n_end:
            raise ValueError(f"periodic task: start layer ({first.n_start} nodes, "
                             f"{'coregular' if first.starts_at_crossing else 'regular'}) and end "
                             f"layer ({last.n_end} nodes, "
                             f"{'coregular' if last.ends_at_crossing else 'regular'}) must match")
        if not first.starts_at_crossing and first.w != last.w:
            raise ValueError(f"periodic task: regular start and end are the same task point, "
                             f"so w must agree, got {first.type_name} ... {last.type_name}")
    n_layers = len(specs) + 1
    G = nx.MultiDiGraph(specs=specs, periodic=bool(periodic), n_layers=n_layers)
    sizes = [first.n_start] + [s.n_end for s in specs]
    coreg = [first.starts_at_crossing] + [s.ends_at_crossing for s in specs]
    for layer, (n, c) in enumerate(zip(sizes, coreg, strict=True)):
        for i in range(n):
            G.add_node((layer, i), layer=layer, index=i, coregular=c,
                       name=_node_name(layer, i, n, c))
    for k, spec in enumerate(specs):
        double = spec.double_start or spec.double_end
        for number, (i, j, e) in enumerate(spec_edges(spec), start=1):
            # single crossings keep the table's numbers and labels; at a double one the
            # label names the edge nodes too (S_a → S_a:2, the lobe and its edge)
            extra = {"table_number": e.number} if double else {}
            label = e.label if not double else _double_label(e, i, j, spec)
            G.add_edge((k, i), (k + 1, j), key=(k, number if double else e.number),
                       subtask=k, number=number if double else e.number, label=label,
                       h_A=e.h[0], h_B=e.h[1], type_name=spec.type_name,
                       start_name=e.start, end_name=e.end, **extra)
    return G


def _double_label(e: SubtaskEdge, start: int, end: int, spec: SubtaskSpec) -> str:
    """A table edge's label with the edge node of each double end: ``S_a:2,A+,T_b``."""
    tokens = e.label.split(",")
    if spec.double_start:
        tokens[0] = f"{tokens[0]}:{start}"
    if spec.double_end:
        tokens[-1] = f"{tokens[-1]}:{end}"
    return ",".join(tokens)


def eq6_count(specs: Sequence[SubtaskSpec]) -> int:
    """Paper eq. (6): :math:`N_H = 2 \\prod_{k=2}^{K-1} N_h(R_k)` for an ``S, C..., T`` task."""
    specs = tuple(specs)
    kinds = "".join(s.kind for s in specs)
    if len(specs) < 2 or kinds[0] != "S" or kinds[-1] != "T" or set(kinds[1:-1]) - {"C"}:
        raise ValueError(f"eq. (6) applies to tasks of the form S, C..., T; got {kinds!r}")
    return 2 * math.prod(classes_per_start_node(s.kind, s.w) for s in specs[1:-1])


# --------------------------------------------------------------------------------------------
# Layered-graph helpers


def layers(G: nx.MultiDiGraph) -> list[list[Node]]:
    """Nodes of each layer, sorted by physical index."""
    out: list[list[Node]] = [[] for _ in range(G.graph["n_layers"])]
    for node, layer in G.nodes(data="layer"):
        out[layer].append(node)
    return [sorted(nodes) for nodes in out]


def _out_edges(G: nx.MultiDiGraph, node: Node) -> list[tuple[Node, Node, Any, dict]]:
    return sorted(G.out_edges(node, keys=True, data=True), key=lambda e: e[2])


def _periodic_flag(G: nx.MultiDiGraph, periodic: bool | None) -> bool:
    periodic = G.graph.get("periodic", False) if periodic is None else periodic
    if periodic:
        lay = layers(G)
        if len(lay[0]) != len(lay[-1]):
            raise ValueError(f"periodic routes need equally many start and end nodes, got "
                             f"{len(lay[0])} and {len(lay[-1])}")
    return bool(periodic)


def _sources_and_targets(G: nx.MultiDiGraph, periodic: bool) -> list[tuple[Node, set[Node]]]:
    """(start node, admissible end nodes) pairs."""
    lay = layers(G)
    if periodic:
        return [(s, {(len(lay) - 1, s[1])}) for s in lay[0]]
    return [(s, set(lay[-1])) for s in lay[0]]


def count_routes(G: nx.MultiDiGraph, *, periodic: bool | None = None) -> int:
    """Number of routes (homotopy classes) from layer 0 to the last layer, exact, by DP.

    With ``periodic`` (default: ``G.graph["periodic"]``) only routes that end on the same
    physical index they start on are counted.
    """
    periodic = _periodic_flag(G, periodic)
    lay = layers(G)
    total = 0
    starts = [[s] for s in lay[0]] if periodic else [lay[0]]
    for group in starts:
        ways: dict[Node, int] = {s: 1 for s in group}
        for layer in lay[:-1]:
            for u in layer:
                n = ways.get(u, 0)
                if n:
                    for _, v in G.out_edges(u):
                        ways[v] = ways.get(v, 0) + n
        ends = [(len(lay) - 1, group[0][1])] if periodic else lay[-1]
        total += sum(ways.get(t, 0) for t in ends)
    return total


def enumerate_routes(G: nx.MultiDiGraph, *, periodic: bool | None = None) -> Iterator[list[Edge]]:
    """All routes by depth-first search (small graphs only), in edge-key order."""
    periodic = _periodic_flag(G, periodic)
    for source, targets in _sources_and_targets(G, periodic):
        stack: list[tuple[Node, list[Edge]]] = [(source, [])]
        while stack:
            node, route = stack.pop()
            edges = _out_edges(G, node)
            if not edges:
                if node in targets:
                    yield route
                continue
            for u, v, key, _ in reversed(edges):
                stack.append((v, route + [(u, v, key)]))


def _weight_fn(weight: Weight) -> Callable[[Node, Node, Any, dict], float]:
    if callable(weight):
        fn = weight
    else:
        def fn(u: Node, v: Node, key: Any, data: dict) -> float:
            try:
                return data[weight]
            except KeyError:
                raise ValueError(f"edge {u}->{v} {key} has no weight attribute "
                                 f"{weight!r}") from None

    def checked(u: Node, v: Node, key: Any, data: dict) -> float:
        c = float(fn(u, v, key, data))
        if not c >= 0.0:
            raise ValueError(f"edge {u}->{v} {key} has weight {c!r}; weights must be "
                             f"non-negative numbers")
        return c

    return checked


def _edge_costs(G: nx.MultiDiGraph, weight: Weight) -> dict[tuple[Node, Node, Any], float]:
    fn = _weight_fn(weight)
    return {(u, v, k): fn(u, v, k, d) for u, v, k, d in G.edges(keys=True, data=True)}


def _cost_to_go(G: nx.MultiDiGraph, costs: dict, targets: set[Node]) -> dict[Node, float]:
    lay = layers(G)
    ctg: dict[Node, float] = {}
    for layer in reversed(lay):
        for u in layer:
            best = 0.0 if u in targets else math.inf
            for _, v, k in G.out_edges(u, keys=True):
                best = min(best, costs[(u, v, k)] + ctg[v])
            ctg[u] = best
    return ctg


def cost_to_go(G: nx.MultiDiGraph, weight: Weight, *,
               targets: Iterable[Node] | None = None) -> dict[Node, float]:
    """Exact minimal remaining cost from every node to the end layer (backward DP).

    ``targets`` restricts the admissible end nodes (default: the whole last layer); nodes that
    cannot reach a target get ``inf``.
    """
    costs = _edge_costs(G, weight)
    targets = set(layers(G)[-1]) if targets is None else set(targets)
    return _cost_to_go(G, costs, targets)


def min_route_cost(G: nx.MultiDiGraph, weight: Weight, *, periodic: bool | None = None) -> float:
    """Cost of the cheapest route (``inf`` if there is none)."""
    periodic = _periodic_flag(G, periodic)
    costs = _edge_costs(G, weight)
    return min((_cost_to_go(G, costs, t)[s] for s, t in _sources_and_targets(G, periodic)),
               default=math.inf)


def _astar(G: nx.MultiDiGraph, costs: dict, source: Node,
           targets: set[Node]) -> Iterator[tuple[float, list[Edge]]]:
    ctg = _cost_to_go(G, costs, targets)
    if math.isinf(ctg[source]):
        return
    adj = {u: [(v, key, costs[(u, v, key)]) for _, v, key, _ in _out_edges(G, u)
               if not math.isinf(ctg[v])] for u in G}
    tie = _counter()
    # Entry: (f = g + h, -depth, counter, g, node, route as a parent-linked tuple).  Preferring
    # deeper partial routes on ties keeps the work per emitted route O(K) even with many ties.
    heap: list = [(ctg[source], 0, next(tie), 0.0, source, None)]
    while heap:
        _, negdepth, _, g, node, link = heapq.heappop(heap)
        if node in targets and not adj[node]:
            route: list[Edge] = []
            while link is not None:
                edge, link = link
                route.append(edge)
            yield g, route[::-1]
            continue
        for v, key, c in adj[node]:
            gv = g + c
            heapq.heappush(heap, (gv + ctg[v], negdepth - 1, next(tie), gv, v,
                                  ((node, v, key), link)))


def best_first_routes(G: nx.MultiDiGraph, weight: Weight, *,
                      periodic: bool | None = None) -> Iterator[tuple[float, list[Edge]]]:
    """Lazily yield ``(cost, route)`` for all routes in nondecreasing cost.

    A* over the layered graph with the exact cost-to-go as heuristic, so each route costs
    ``O(K log)`` heap work and the ``k`` cheapest routes are found without touching the rest.

    Parameters
    ----------
    weight
        Edge-attribute name or callable ``(u, v, key, data) -> float``; must be non-negative.
    periodic
        Only routes ending on their start index (default: ``G.graph["periodic"]``).

    Notes
    -----
    Ties are broken deterministically (deeper partial routes, then insertion order).  Costs are
    float sums in route order; the order is exact up to floating-point rounding.
    """
    periodic = _periodic_flag(G, periodic)
    costs = _edge_costs(G, weight)
    gens = [_astar(G, costs, s, t) for s, t in _sources_and_targets(G, periodic)]
    if len(gens) == 1:
        yield from gens[0]
    else:
        yield from heapq.merge(*gens, key=lambda item: item[0])



def count_at_most(G: nx.MultiDiGraph, weight: Weight, limit_cost: float, limit_count: int, *,
                  periodic: bool | None = None) -> tuple[int, bool]:
    """Routes of cost ≤ ``limit_cost``, counting at most ``limit_count`` (flag: exact).

    The same count as taking :func:`best_first_routes` until a cost exceeds the limit, but
    by depth-first search with the least and the largest cost-to-go: a partial route that
    cannot stay within the limit is dropped, and one whose every completion does is counted
    whole (its number of completions, by DP), so only the partial routes near the limit are
    expanded.  Millions of routes are counted in the time A* takes for thousands.  Within a
    relative 1e-12 of the limit a partial route is expanded, so every borderline route is
    judged by its own float sum in route order.  A route of infinite cost (a class without a
    Step 3 optimum) counts only under an infinite limit."""
    periodic = _periodic_flag(G, periodic)
    costs = _edge_costs(G, weight)
    lay = layers(G)
    margin = 1e-12 * abs(limit_cost) if math.isfinite(limit_cost) else 0.0
    lo_limit, hi_limit = limit_cost - margin, limit_cost + margin
    adj = {u: [(v, costs[(u, v, key)]) for _, v, key, _ in _out_edges(G, u)] for u in G}
    total = 0
    for source, targets in _sources_and_targets(G, periodic):
        least = _cost_to_go(G, costs, targets)
        most: dict[Node, float] = {}
        ways: dict[Node, int] = {}
        for layer in reversed(lay):
            for u in layer:
                hi, n = (0.0, 1) if u in targets else (-math.inf, 0)
                for _, v, k in G.out_edges(u, keys=True):
                    if ways[v]:
                        hi, n = max(hi, costs[(u, v, k)] + most[v]), n + ways[v]
                most[u], ways[u] = hi, n
        stack = [(source, 0.0)]
        while stack:
            u, prefix = stack.pop()
            if not ways[u] or prefix + least[u] > hi_limit:
                continue
            if u in targets and not adj[u]:
                total += prefix <= limit_cost
            elif prefix + most[u] <= lo_limit:
                total += ways[u]
            else:
                stack.extend((v, prefix + c) for v, c in adj[u])
            if total >= limit_count:
                return limit_count, False
    return total, True


# --------------------------------------------------------------------------------------------
# Route helpers


def route_nodes(route: Sequence[Edge]) -> list[Node]:
    """The ``K + 1`` nodes a route visits, layer 0 first."""
    if not route:
        return []
    return [route[0][0]] + [v for _, v, _ in route]


def route_physical(route: Sequence[Edge]) -> tuple[int, ...]:
    """Physical node index at each layer, e.g. ``(0, 1, 1, 0)``."""
    return tuple(node[1] for node in route_nodes(route))


def route_numbers(route: Sequence[Edge]) -> tuple[int, ...]:
    """Sub-task edge number of each step: a compact homotopy-class identifier."""
    return tuple(key[1] for _, _, key in route)


def route_labels(G: nx.MultiDiGraph, route: Sequence[Edge]) -> list[str]:
    """Node-sequence labels (Tables 1 and 2) of the route's edges, in order."""
    return [G.edges[u, v, key]["label"] for u, v, key in route]


def route_names(G: nx.MultiDiGraph, route: Sequence[Edge]) -> list[str]:
    """Readable node names along the route, e.g. ``["S", "1a", "2b", "T"]``."""
    return [G.nodes[n]["name"] for n in route_nodes(route)]


def route_from_numbers(G: nx.MultiDiGraph, numbers: Sequence[int]) -> list[Edge]:
    """Inverse of :func:`route_numbers`: the route with the given edge numbers per sub-task."""
    by_key = {key: (u, v, key) for u, v, key in G.edges(keys=True)}
    n_sub = G.graph["n_layers"] - 1
    if len(numbers) != n_sub:
        raise ValueError(f"need one edge number per sub-task ({n_sub}), got {len(numbers)}")
    route = []
    for k, num in enumerate(numbers):
        if (k, num) not in by_key:
            raise ValueError(f"sub-task {k} has no edge number {num}")
        route.append(by_key[(k, num)])
    for (_, v, _), (u, _, _) in zip(route, route[1:], strict=False):
        if v != u:
            raise ValueError(f"edge numbers {tuple(numbers)} do not form a connected route")
    return route
