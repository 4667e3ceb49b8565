"""Lower bounds on the cost of complete homotopy classes, and their ordered enumeration.

*Sub-task bound* (Section 3.3): the restriction of a complete path to sub-task k is a path of
class e_k, so its cost is at least that class's homotopy optimal cost with free ends; summed
over the sub-tasks this bounds the whole path from below.

*Block bound* (beyond the paper): the same holds for a block of consecutive sub-tasks — the
restriction to sub-tasks k, k+1 is a path of the pair class (e_k, e_{k+1}), whose free-boundary
optimum bounds it from below and is at least the sum of the two sub-task optima (the
optimum of the pair restricted to each sub-task is a free-boundary path of that sub-task).
Over a partition of the sub-tasks into blocks, the block bounds add up to a bound that can
only be higher.  Both rest, like the paper's, on each class's optimum being the best local
optimum the deformation found.

Routes are enumerated lazily in increasing bound by A* over a *block graph* whose edges are
the block classes (:func:`pipeline.roadmap.combinatorics.best_first_routes`), so the millions of
classes
are never listed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import networkx as nx

from pipeline.roadmap import combinatorics as roadmap

Edge = tuple  # (u, v, key) of the bb-roadmap
Block = tuple[int, ...]  # consecutive sub-task indices


def block_partition(n_subtasks: int, size: int) -> list[Block]:
    """Sub-tasks in consecutive aligned blocks of ``size`` (the last one may be shorter)."""
    return [tuple(range(k, min(k + size, n_subtasks))) for k in range(0, n_subtasks, size)]


def subtask_routes(G: nx.MultiDiGraph, block: Block, start: tuple) -> list[list[Edge]]:
    """All edge sequences through the sub-tasks of ``block`` leaving bb-node ``start``."""
    routes: list[list[Edge]] = [[]]
    for k in block:
        new = []
        for r in routes:
            node = r[-1][1] if r else start
            for u, v, key in sorted(G.out_edges(node, keys=True), key=lambda e: e[2]):
                if key[0] == k:
                    new.append(r + [(u, v, key)])
        routes = new
    return routes



def block_classes(G: nx.MultiDiGraph, block: Block) -> int:
    """How many block classes (edge sequences through ``block``'s sub-tasks, from any of its
    start nodes) :func:`block_graph` would hold for ``block``: counted by DP, not listed."""
    lay = roadmap.layers(G)
    ways = {node: 1 for node in lay[block[0]]}
    for k in block:
        nxt: dict = {}
        for u, n in ways.items():
            for _, v, key in G.out_edges(u, keys=True):
                if key[0] == k:
                    nxt[v] = nxt.get(v, 0) + n
        ways = nxt
    return sum(ways.values())


def block_graph(G: nx.MultiDiGraph, blocks: Sequence[Block],
                weight: Callable[[Block, tuple[int, ...]], float]) -> nx.MultiDiGraph:
    """The layered graph whose edges are the classes of each block.

    Layer b holds the bb-nodes at the start of block b; an edge carries ``edges`` (the
    bb-roadmap edges it stands for), ``numbers`` (their edge numbers) and ``lb``
    (``weight(block, numbers)``).
    """
    lay = roadmap.layers(G)
    D = nx.MultiDiGraph(n_layers=len(blocks) + 1, periodic=G.graph.get("periodic", False))
    for b, block in enumerate(blocks):
        for node in lay[block[0]]:
            D.add_node((b, node[1]), layer=b)
            for n, r in enumerate(subtask_routes(G, block, node)):
                end = r[-1][1]
                numbers = tuple(e[2][1] for e in r)
                D.add_node((b + 1, end[1]), layer=b + 1)
                D.add_edge((b, node[1]), (b + 1, end[1]), key=(b, n), edges=tuple(r),
                           numbers=numbers, lb=float(weight(block, numbers)))
    for node in lay[blocks[-1][-1] + 1] if blocks else []:
        D.add_node((len(blocks), node[1]), layer=len(blocks))
    return D


def ordered_classes(D: nx.MultiDiGraph) -> Iterator[tuple[float, tuple[int, ...]]]:
    """(lower bound, edge numbers of the complete class) in nondecreasing bound."""
    for lb, route in roadmap.best_first_routes(D, "lb"):
        numbers: tuple[int, ...] = ()
        for u, v, key in route:
            numbers += D.edges[u, v, key]["numbers"]
        yield lb, numbers


def count_below(D: nx.MultiDiGraph, limit_cost: float, limit_count: int) -> tuple[int, bool]:
    """Classes with bound ≤ ``limit_cost`` (at most ``limit_count`` counted; flag: exact)."""
    return roadmap.count_at_most(D, "lb", limit_cost, limit_count)


def count_bounded(ordered: Iterable[tuple[float, Any]], limit_cost: float, limit_count: int
                  ) -> tuple[int, bool]:
    """How many of ``ordered`` (bound, item) pairs, bounds nondecreasing, have a bound ≤
    ``limit_cost``, counting at most ``limit_count`` (flag: the count is exact)."""
    n = 0
    for bound, _ in ordered:
        if bound > limit_cost:
            return n, True
        n += 1
        if n >= limit_count:
            return n, False
    return n, True


def through_bound(D: nx.MultiDiGraph) -> dict[tuple, float]:
    """For every edge of a layered graph, the least bound of a complete route through it
    (cost-to-come + edge + cost-to-go): edges above the upper bound are never needed."""
    costs = {(u, v, k): d["lb"] for u, v, k, d in D.edges(keys=True, data=True)}
    lay = roadmap.layers(D)
    ctg = roadmap.cost_to_go(D, "lb")
    ctc: dict = {n: (0.0 if n in lay[0] else math.inf) for n in D}
    for layer in lay:
        for u in layer:
            for _, v, k in D.out_edges(u, keys=True):
                ctc[v] = min(ctc[v], ctc[u] + costs[(u, v, k)])
    return {e: ctc[e[0]] + c + ctg[e[1]] for e, c in costs.items()}
