"""Lower bounds and their lazy ordered enumeration over block graphs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pipeline.roadmap import combinatorics as roadmap
from pipeline.search import bounds
from tests.conftest import solution_space


def _weights(space, seed):
    rng = np.random.default_rng(seed)
    return {key: float(rng.uniform(0, 5)) for _, _, key in space.graph.edges(keys=True)}


def _brute(space, w):
    out = []
    for r in roadmap.enumerate_routes(space.graph):
        nums = tuple(e[2][1] for e in r)
        out.append((sum(w[(k, e)] for k, e in enumerate(nums)), nums))
    return sorted(out)


@pytest.mark.parametrize("size", [1, 2, 3])
def test_block_graph_enumerates_every_class_in_bound_order(size):
    _, space = solution_space("task2")
    w = _weights(space, size)
    K = len(space.structure.subtasks)
    D = bounds.block_graph(space.graph, bounds.block_partition(K, size),
                           lambda b, n: sum(w[(k, e)] for k, e in zip(b, n, strict=True)))
    got = list(bounds.ordered_classes(D))
    want = _brute(space, w)
    assert len(got) == len(want) == space.homotopy_classes
    assert [c for c, _ in got] == pytest.approx([c for c, _ in want], rel=1e-12)
    assert sorted(r for _, r in got) == sorted(r for _, r in want)
    assert all(a[0] <= b[0] for a, b in itertools.pairwise(got))


def test_through_bound_is_the_cheapest_route_through_each_edge():
    _, space = solution_space("task2")
    w = _weights(space, 9)
    D = bounds.block_graph(space.graph, bounds.block_partition(3, 1), lambda b, n: w[(b[0], n[0])])
    through = bounds.through_bound(D)
    routes = _brute(space, w)
    for (u, v, key), lb in through.items():
        k, e = key[0], D.edges[u, v, key]["numbers"][0]
        assert lb == pytest.approx(min(c for c, r in routes if r[k] == e), rel=1e-12)


def test_count_below_counts_exactly_and_stops_at_the_limit():
    _, space = solution_space("task2")
    w = _weights(space, 4)
    D = bounds.block_graph(space.graph, bounds.block_partition(3, 1), lambda b, n: w[(b[0], n[0])])
    routes = _brute(space, w)
    cut = routes[3][0]
    assert bounds.count_below(D, cut, 100) == (sum(c <= cut for c, _ in routes), True)
    assert bounds.count_below(D, np.inf, 2) == (2, False)


def test_partitions():
    assert bounds.block_partition(13, 4) == [(0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11), (12,)]
    assert bounds.block_partition(4, 2) == [(0, 1), (2, 3)]
    assert bounds.block_partition(3, 1) == [(0,), (1,), (2,)]


@pytest.mark.parametrize("size", [1, 2, 4, 8])
def test_block_classes_counts_what_block_graph_lists(size):
    """The count that decides whether a block level is built (a level whose block graph
    would hold more than MAX_BLOCK_CLASSES classes of one block is not), against the block
    graph itself, on the paper task's roadmap (blocks of up to 20,250 classes)."""
    G = roadmap.build_bb_roadmap(roadmap.subtask_sequence("S1 C2 C1 C2 C1 C2 C1 C2 C1 C2 C1 C2 T1"))
    blocks = bounds.block_partition(13, size)
    D = bounds.block_graph(G, blocks, lambda b, n: 0.0)
    listed = [sum(1 for e in D.edges(keys=True) if e[2][0] == b) for b in range(len(blocks))]
    assert [bounds.block_classes(G, b) for b in blocks] == listed
