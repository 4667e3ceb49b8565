"""Step 5 inside joint limits: routes through the roadmap of arcs, cheapest bound first.

A route takes one tube (arc) per sub-task between limit events.  Its *bound* is the sum of
its tubes' free-end optima (Step 3): the part of any path of the route over a sub-task is a
path in that tube, so it costs at least the tube's optimum.  Routes come out of an A*
search over the layered roadmap in order of bound (the cost-to-go is exact, so the order is
exact); each is deformed as a complete path, and the search stops when the next bound is not
below the best complete cost (no route left can be cheaper, as far as the tube optima are
the tubes' minima: :mod:`pipeline.certify` checks the answer independently).

No I/O.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass
class RouteSearch:
    """What the search did: the routes in the order it took them (bound, route, cost)."""

    order: list[tuple[float, tuple[int, ...], float]] = field(default_factory=list)
    best: tuple[int, ...] | None = None
    best_cost: float = np.inf
    stop_bound: float = np.inf  # the bound of the first route not deformed (inf: none left)
    capped: bool = False  # stopped at the deformation limit with routes below the best left


def routes_by_bound(costs: list[np.ndarray], links: list[np.ndarray], first: np.ndarray,
                    last: np.ndarray) -> Iterator[tuple[float, tuple[int, ...]]]:
    """Every route (one arc per layer, consecutive arcs linked) from an arc allowed by
    ``first`` to one allowed by ``last``, in nondecreasing order of its summed costs."""
    J = len(costs)
    togo = [np.where(last, costs[-1], np.inf)]
    for j in range(J - 2, -1, -1):
        nxt = togo[0]
        L = links[j]
        best_next = np.array([np.min(np.where(L[a], nxt, np.inf)) if L[a].any() else np.inf
                              for a in range(len(costs[j]))])
        togo.insert(0, costs[j] + best_next)
    heap = [(float(togo[0][a]), 0.0, (a,)) for a in np.flatnonzero(first)
            if np.isfinite(togo[0][a])]
    heapq.heapify(heap)
    while heap:
        f, g, route = heapq.heappop(heap)
        j = len(route) - 1
        g = g + float(costs[j][route[-1]])
        if j == J - 1:
            yield f, route
            continue
        for b in np.flatnonzero(links[j][route[-1]]):
            h = float(togo[j + 1][b])
            if np.isfinite(h):
                heapq.heappush(heap, (g + h, g, route + (int(b),)))


def periodic_routes(costs: list[np.ndarray], links: list[np.ndarray], back: np.ndarray
                    ) -> Iterator[tuple[float, tuple[int, ...]]]:
    """Closed routes (the last arc continues into the first one: ``back[last, first]``), in
    nondecreasing order of bound: one search per first arc, merged."""
    n = len(costs[0])
    return heapq.merge(*[routes_by_bound(costs, links, np.arange(n) == a, back[:, a])
                         for a in range(n)])


def search(routes: Iterator[tuple[float, tuple[int, ...]]],
           deform_route: Callable[[tuple[int, ...]], float], *,
           max_routes: int, rel_tol: float = 1e-9) -> RouteSearch:
    """Deform ``routes`` (cheapest bound first) until the next bound reaches the best cost
    (within ``rel_tol``) or ``max_routes`` deformations were made."""
    out = RouteSearch()
    for bound, route in routes:
        if bound >= out.best_cost * (1 - rel_tol):
            out.stop_bound = bound
            return out
        if len(out.order) >= max_routes:
            out.stop_bound, out.capped = bound, True
            return out
        cost = float(deform_route(route))
        out.order.append((bound, route, cost))
        if cost < out.best_cost:
            out.best, out.best_cost = route, cost
    return out
