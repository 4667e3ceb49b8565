"""Tests of the bb-roadmap combinatorics (paper Section 4, Tables 1-2, eq. 6)."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.roadmap.combinatorics import (
    SubtaskEdge,
    SubtaskSpec,
    best_first_routes,
    build_bb_roadmap,
    classes_per_start_node,
    cost_to_go,
    count_at_most,
    count_routes,
    enumerate_routes,
    eq6_count,
    layers,
    min_route_cost,
    route_from_numbers,
    route_labels,
    route_names,
    route_numbers,
    route_physical,
    subtask_edges,
    subtask_sequence,
)

PAPER_TASK = "S1 C2 C1 C2 C1 C2 C1 C2 C1 C2 C1 C2 T1"

TABLE_1 = [
    (1, "S_a,T_a", "S_a", "T_a", (0, 0)),
    (2, "S_a,A+,T_a", "S_a", "T_a", (1, 0)),
    (3, "S_a,A-,T_a", "S_a", "T_a", (-1, 0)),
    (4, "S_b,T_b", "S_b", "T_b", (0, 0)),
    (5, "S_b,B+,T_b", "S_b", "T_b", (0, 1)),
    (6, "S_b,B-,T_b", "S_b", "T_b", (0, -1)),
]
TABLE_2 = [
    (1, "S_a,T_a", "S_a", "T_a", (0, 0)),
    (2, "S_a,A+,B+,T_a", "S_a", "T_a", (1, 1)),
    (3, "S_a,B-,A-,T_a", "S_a", "T_a", (-1, -1)),
    (4, "S_a,A+,T_b", "S_a", "T_b", (1, 0)),
    (5, "S_a,B-,T_b", "S_a", "T_b", (0, -1)),
    (6, "S_b,T_b", "S_b", "T_b", (0, 0)),
    (7, "S_b,A-,B-,T_b", "S_b", "T_b", (-1, -1)),
    (8, "S_b,B+,A+,T_b", "S_b", "T_b", (1, 1)),
    (9, "S_b,A-,T_a", "S_b", "T_a", (-1, 0)),
    (10, "S_b,B+,T_a", "S_b", "T_a", (0, 1)),
]
ENDPOINT_TABLES = {
    ("S", 1): [(1, "S,T_a", "S", "T_a"), (2, "S,T_b", "S", "T_b")],
    ("S", 2): [(1, "S_a,T_a", "S_a", "T_a"), (2, "S_b,T_b", "S_b", "T_b")],
    ("T", 1): [(1, "S_a,T", "S_a", "T"), (2, "S_b,T", "S_b", "T")],
    ("T", 2): [(1, "S_a,T_a", "S_a", "T_a"), (2, "S_b,T_b", "S_b", "T_b")],
    ("F", 1): [(1, "S,T", "S", "T")],
    ("F", 2): [(1, "S_a,T_a", "S_a", "T_a"), (2, "S_b,T_b", "S_b", "T_b")],
}


def _rows(edges: tuple[SubtaskEdge, ...]) -> list[tuple]:
    return [(e.number, e.label, e.start, e.end, e.h) for e in edges]


# --------------------------------------------------------------------------------------------
# Sub-task tables


def test_table_1_c2() -> None:
    edges = subtask_edges("C", 2)
    assert _rows(edges) == TABLE_1
    assert classes_per_start_node("C", 2) == 3
    assert {e.start: sum(f.start == e.start for f in edges) for e in edges} == {"S_a": 3, "S_b": 3}


def test_table_2_c1() -> None:
    edges = subtask_edges("C", 1)
    assert _rows(edges) == TABLE_2
    assert classes_per_start_node("C", 1) == 5
    assert {e.start: sum(f.start == e.start for f in edges) for e in edges} == {"S_a": 5, "S_b": 5}


def test_h_accessors_and_hashable() -> None:
    e = subtask_edges("C", 1)[1]
    assert (e.h_A, e.h_B) == (1, 1)
    assert e.h_dict == {"A": 1, "B": 1}
    assert len(set(subtask_edges("C", 1)) | set(subtask_edges("C", 1))) == 10


@pytest.mark.parametrize(("kind", "w"), sorted(ENDPOINT_TABLES))
def test_endpoint_tables(kind: str, w: int) -> None:
    edges = subtask_edges(kind, w)
    assert [(e.number, e.label, e.start, e.end) for e in edges] == ENDPOINT_TABLES[(kind, w)]
    assert all(e.h == (0, 0) for e in edges)


def test_classes_per_start_node_endpoints() -> None:
    assert classes_per_start_node("S", 1) == 2  # one start node, two branches
    for kind, w in [("S", 2), ("T", 1), ("T", 2), ("F", 1), ("F", 2)]:
        assert classes_per_start_node(kind, w) == 1


# --------------------------------------------------------------------------------------------
# Building and counting


def test_paper_twelve_crossing_task() -> None:
    specs = subtask_sequence(PAPER_TASK)
    assert [s.type_name for s in specs] == PAPER_TASK.split()
    G = build_bb_roadmap(specs)
    assert count_routes(G) == 4_556_250 == eq6_count(specs) == 2 * 3**6 * 5**5
    assert G.graph["specs"] == specs
    assert G.number_of_edges() == 2 + 6 * 6 + 5 * 10 + 2


def test_node_names_and_edge_attributes() -> None:
    specs = (SubtaskSpec("S", 1), SubtaskSpec("C", 2, start_perm=(1, 0), end_perm=(1, 0)),
             SubtaskSpec("T", 1))
    G = build_bb_roadmap(specs)
    names = {n: d["name"] for n, d in G.nodes(data=True)}
    assert names == {(0, 0): "S", (1, 0): "1a", (1, 1): "1b", (2, 0): "2a", (2, 1): "2b",
                     (3, 0): "T"}
    assert all(G.nodes[n]["layer"] == n[0] and G.nodes[n]["index"] == n[1] for n in G)
    # C2 local S_a is physical 1 here, so edge 2 ("S_a,A+,T_a") runs 1b -> 2b.
    (u, v, key, d), = [e for e in G.edges(keys=True, data=True) if e[2] == (1, 2)]
    assert (u, v) == ((1, 1), (2, 1))
    assert d == {"subtask": 1, "number": 2, "label": "S_a,A+,T_a", "h_A": 1, "h_B": 0,
                 "type_name": "C2", "start_name": "S_a", "end_name": "T_a"}
    F2 = build_bb_roadmap([SubtaskSpec("F", 2)])
    assert {d["name"] for _, d in F2.nodes(data=True)} == {"S_a", "S_b", "T_a", "T_b"}


def test_coregular_start_and_end_single_c1() -> None:
    G = build_bb_roadmap([SubtaskSpec("C", 1)])
    assert [len(layer) for layer in layers(G)] == [2, 2]
    assert {d["name"] for _, d in G.nodes(data=True)} == {"0a", "0b", "1a", "1b"}
    assert count_routes(G) == 10 == len(list(enumerate_routes(G)))
    # Periodic: same branch at start and end; identity perms -> edges 1,2,3 and 6,7,8.
    assert count_routes(G, periodic=True) == 6
    same = [r for r in enumerate_routes(G) if route_physical(r)[0] == route_physical(r)[-1]]
    assert sorted(route_numbers(r) for r in same) == [(1,), (2,), (3,), (6,), (7,), (8,)]
    assert sorted(map(route_numbers, enumerate_routes(G, periodic=True))) == \
        sorted(map(route_numbers, same))
    Gp = build_bb_roadmap([SubtaskSpec("C", 1)], periodic=True)
    assert Gp.graph["periodic"] and count_routes(Gp) == 6 and count_routes(Gp, periodic=False) == 10
    # Swapping the end branches turns the 4 branch-changing classes into the periodic ones.
    Gs = build_bb_roadmap([SubtaskSpec("C", 1, end_perm=(1, 0))])
    assert count_routes(Gs) == 10 and count_routes(Gs, periodic=True) == 4


def test_periodic_needs_matching_layers() -> None:
    G = build_bb_roadmap(subtask_sequence("S1 C2 T2"), alternate_w=False)
    with pytest.raises(ValueError, match="equally many start and end nodes"):
        count_routes(G, periodic=True)
    with pytest.raises(ValueError, match="periodic task"):
        build_bb_roadmap(subtask_sequence("S1 C2 T2"), periodic=True, alternate_w=False)
    Gp = build_bb_roadmap(subtask_sequence("S2 C1 T2"), periodic=True)
    routes = list(enumerate_routes(Gp))
    assert count_routes(Gp) == len(routes) == 3 + 3  # S2/T2 keep the branch: C1 edges 1-3, 6-8
    assert all(route_physical(r)[0] == route_physical(r)[-1] for r in routes)


def test_other_boundary_shapes() -> None:
    assert count_routes(build_bb_roadmap([SubtaskSpec("F", 1)])) == 1
    assert count_routes(build_bb_roadmap([SubtaskSpec("F", 2)])) == 2
    assert count_routes(build_bb_roadmap(subtask_sequence("S1"))) == 2
    assert count_routes(build_bb_roadmap(subtask_sequence("T2"))) == 2
    assert count_routes(build_bb_roadmap(subtask_sequence("S2 C1 C2"))) == 2 * 5 * 3
    assert count_routes(build_bb_roadmap(subtask_sequence("C2 C1 T2"))) == 2 * 3 * 5


# --------------------------------------------------------------------------------------------
# Property tests

PERM = st.sampled_from([(0, 1), (1, 0)])


@st.composite
def sct_specs(draw: st.DrawFn, max_c: int = 8) -> tuple[SubtaskSpec, ...]:
    """Random S, C..., T task with alternating w and random branch permutations."""
    w = draw(st.sampled_from([1, 2]))
    n_c = draw(st.integers(0, max_c))
    specs = []
    for k in range(n_c + 2):
        kind = "S" if k == 0 else "T" if k == n_c + 1 else "C"
        specs.append(SubtaskSpec(kind, w, draw(PERM), draw(PERM)))
        w = 3 - w
    return tuple(specs)


@settings(max_examples=60, deadline=None)
@given(sct_specs())
def test_dp_count_matches_eq6_and_brute_force(specs: tuple[SubtaskSpec, ...]) -> None:
    G = build_bb_roadmap(specs)
    n = count_routes(G)
    assert n == eq6_count(specs)
    if n < 3000:
        routes = list(enumerate_routes(G))
        assert len(routes) == n
        assert len({tuple(r) for r in routes}) == n
        for r in routes[:50]:
            assert [u[0] for u, _, _ in r] == list(range(len(specs)))
            assert all(r[i][1] == r[i + 1][0] for i in range(len(r) - 1))
            assert route_from_numbers(G, route_numbers(r)) == r


@settings(max_examples=40, deadline=None)
@given(sct_specs(max_c=5), st.data())
def test_perms_move_edges_but_not_count(
    specs: tuple[SubtaskSpec, ...], data: st.DataObject
) -> None:
    identity = tuple(SubtaskSpec(s.kind, s.w) for s in specs)
    G, G0 = build_bb_roadmap(specs), build_bb_roadmap(identity)
    assert count_routes(G) == count_routes(G0) == eq6_count(specs)
    for (u, v, key, d) in G.edges(keys=True, data=True):
        spec = specs[key[0]]
        assert u[1] == spec.physical(d["start_name"]) and v[1] == spec.physical(d["end_name"])
    k = data.draw(st.integers(1, len(specs) - 2)) if len(specs) > 2 else None
    if k is not None:  # a C sub-task with a swapped end: every two-node edge lands elsewhere
        swapped = list(identity)
        swapped[k] = SubtaskSpec(identity[k].kind, identity[k].w, end_perm=(1, 0))
        Gs = build_bb_roadmap(swapped)
        ends0 = {key: v for _, v, key in G0.edges(keys=True) if key[0] == k}
        ends1 = {key: v for _, v, key in Gs.edges(keys=True) if key[0] == k}
        assert all(ends0[key][1] != ends1[key][1] for key in ends0)
        assert count_routes(Gs) == count_routes(G0)


@st.composite
def weighted_roadmap(draw: st.DrawFn):
    specs = draw(sct_specs(max_c=3))
    if draw(st.booleans()):  # also coregular-start / coregular-end shapes
        specs = specs[1:] if draw(st.booleans()) else specs[:-1]
        if not specs:
            specs = (SubtaskSpec("C", 1),)
    G = build_bb_roadmap(specs)
    for u, v, key in G.edges(keys=True):
        G.edges[u, v, key]["cost"] = float(draw(st.integers(0, 6)))  # exact sums, many ties
    return G


def _brute(G, periodic: bool = False) -> list[tuple[float, tuple]]:
    out = []
    for r in enumerate_routes(G, periodic=periodic):
        out.append((sum(G.edges[e]["cost"] for e in r), tuple(r)))
    return out


@settings(max_examples=60, deadline=None)
@given(weighted_roadmap(), st.booleans())
def test_best_first_matches_sorted_brute_force(G, periodic: bool) -> None:
    if periodic and len(layers(G)[0]) != len(layers(G)[-1]):
        periodic = False
    brute = _brute(G, periodic)
    got = list(best_first_routes(G, "cost", periodic=periodic))
    assert [c for c, _ in got] == sorted(c for c, _ in brute)
    assert {tuple(r) for _, r in got} == {r for _, r in brute}
    assert len(got) == len(brute) == count_routes(G, periodic=periodic)
    costs = {r: c for c, r in brute}
    assert all(costs.get(tuple(r)) == c for c, r in got)
    expected_min = got[0][0] if got else math.inf  # periodic roadmaps can have no route
    assert min_route_cost(G, "cost", periodic=periodic) == expected_min



@settings(max_examples=120, deadline=None)
@given(weighted_roadmap(), st.booleans(), st.one_of(st.integers(0, 40), st.just(math.inf)),
       st.integers(1, 400), st.integers(-1, 30))
def test_count_at_most_is_the_best_first_count(G, periodic: bool, limit: float, cap: int,
                                               infinite: int) -> None:
    """The depth-first counter agrees with brute force (every route's sum; integer costs put
    many routes exactly on the limit), capped counts included; an edge of infinite cost (a
    class without a Step 3 optimum) and an infinite limit (no first upper bound) too."""
    if periodic and len(layers(G)[0]) != len(layers(G)[-1]):
        periodic = False
    edges = sorted(G.edges(keys=True), key=lambda e: str(e))
    if 0 <= infinite < len(edges):
        G.edges[edges[infinite]]["cost"] = math.inf
    n = sum(1 for c, _ in _brute(G, periodic) if c <= limit)
    expected = (cap, False) if n >= cap else (n, True)
    assert count_at_most(G, "cost", float(limit), cap, periodic=periodic) == expected


def test_count_at_most_counts_millions_fast() -> None:
    """On the paper task's roadmap (4,556,250 routes) an exact count of every route and of
    those under a middle limit, against the DP count and the count by enumeration."""
    G = build_bb_roadmap(subtask_sequence(PAPER_TASK))
    rng = np.random.default_rng(3)
    for u, v, key in G.edges(keys=True):
        G.edges[u, v, key]["cost"] = float(rng.uniform(0.1, 5.0))
    assert count_at_most(G, "cost", math.inf, 10**9) == (count_routes(G), True)
    limit = min_route_cost(G, "cost") + 6.0
    by_enumeration = sum(1 for _ in itertools.takewhile(
        lambda e: e[0] <= limit, best_first_routes(G, "cost")))
    assert count_at_most(G, "cost", limit, 10**9) == (by_enumeration, True)


def test_best_first_float_weights_and_callable() -> None:
    rng = np.random.default_rng(7)
    G = build_bb_roadmap(subtask_sequence("S2 C1 C2 C1 T2"))
    table = {key: float(rng.uniform(0.0, 10.0)) for _, _, key in G.edges(keys=True)}
    def weight(u, v, key, data):
        return table[key]

    brute = sorted(sum(table[k] for _, _, k in r) for r in enumerate_routes(G))
    got = [c for c, _ in best_first_routes(G, weight)]
    assert len(got) == len(brute) == 2 * 5 * 3 * 5
    assert np.allclose(got, brute, rtol=0, atol=1e-12)
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(got))
    ctg = cost_to_go(G, weight)
    assert math.isclose(min(ctg[s] for s in layers(G)[0]), brute[0])
    assert all(ctg[t] == 0.0 for t in layers(G)[-1])


def test_best_first_is_lazy_on_paper_task() -> None:
    G = build_bb_roadmap(subtask_sequence(PAPER_TASK))
    rng = np.random.default_rng(0)
    for u, v, key in G.edges(keys=True):
        G.edges[u, v, key]["cost"] = float(rng.uniform(0.1, 5.0))
    t0 = time.perf_counter()
    first = list(itertools.islice(best_first_routes(G, "cost"), 5))
    assert time.perf_counter() - t0 < 1.0
    assert len(first) == 5
    costs = [c for c, _ in first]
    assert costs == sorted(costs)
    assert math.isclose(costs[0], min_route_cost(G, "cost"))
    for c, r in first:
        assert len(r) == 13 and r[0][0][0] == 0 and r[-1][1][0] == 13
        assert math.isclose(c, sum(G.edges[e]["cost"] for e in r))
    assert len({tuple(r) for _, r in first}) == 5
    labels = route_labels(G, first[0][1])
    assert labels[0] in ("S,T_a", "S,T_b") and labels[-1] in ("S_a,T", "S_b,T")
    names = route_names(G, first[0][1])
    assert names[0] == "S" and names[-1] == "T" and names[1] in ("1a", "1b")


def test_all_zero_weights_many_ties_still_fast() -> None:
    G = build_bb_roadmap(subtask_sequence(PAPER_TASK))
    t0 = time.perf_counter()
    first = list(itertools.islice(best_first_routes(G, lambda u, v, k, d: 0.0), 2000))
    assert time.perf_counter() - t0 < 2.0
    assert len({tuple(r) for _, r in first}) == 2000 and all(c == 0.0 for c, _ in first)


# --------------------------------------------------------------------------------------------
# Validation


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "X", "w": 1}, "kind must be one of"),
        ({"kind": "C", "w": 3}, "w .* must be 1 or 2"),
        ({"kind": "C", "w": True}, "must be 1 or 2"),
        ({"kind": "C", "w": 1, "start_perm": (0, 0)}, "start_perm"),
        ({"kind": "C", "w": 1, "end_perm": (0, 2)}, "end_perm"),
        ({"kind": "C", "w": 1, "end_perm": 5}, "end_perm"),
    ],
)
def test_bad_spec(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SubtaskSpec(**kwargs)


@pytest.mark.parametrize(
    ("seq", "match"),
    [
        ("S1 S2 T1", r"specs\[1\] \(S2\) starts at a regular task start"),
        ("S1 T2 C1 T2", r"specs\[1\] \(T2\) ends at a regular task end"),
        ("F1 C2 T1", r"specs\[0\] \(F1\) ends at a regular task end"),
        ("S1 C1 T2", "w must alternate"),
    ],
)
def test_bad_sequences(seq: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build_bb_roadmap(subtask_sequence(seq))


def test_other_errors() -> None:
    with pytest.raises(ValueError, match="at least one"):
        build_bb_roadmap([])
    with pytest.raises(ValueError, match="must be a SubtaskSpec"):
        build_bb_roadmap([("S", 1)])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="S, C..., T"):
        eq6_count(subtask_sequence("C2 C1 T2"))
    with pytest.raises(ValueError, match="look like"):
        subtask_sequence("S12")
    G = build_bb_roadmap(subtask_sequence("S1 T2"), alternate_w=False)
    with pytest.raises(ValueError, match="non-negative"):
        list(best_first_routes(G, lambda u, v, k, d: -1.0))
    with pytest.raises(ValueError, match="no weight attribute 'cost'"):
        cost_to_go(G, "cost")
    with pytest.raises(ValueError, match="no edge number 7"):
        route_from_numbers(G, (1, 7))
    with pytest.raises(ValueError, match="connected route"):
        route_from_numbers(G, (1, 2))


# -- double crossings (docs/double-bifurcation-design.md, §2) ---------------------------------

LOBES = (0, 1, 0, 1)  # edges 0 and 2 in lobe a, 1 and 3 in lobe b


@pytest.mark.parametrize(("kind", "w", "start", "end", "per_start", "total"), [
    ("C", 2, False, True, 6, 12), ("C", 2, True, False, 3, 12), ("C", 2, True, True, 6, 24),
    ("C", 1, False, True, 10, 20), ("C", 1, True, False, 5, 20), ("C", 1, True, True, 10, 40),
    ("S", 2, False, True, 2, 4), ("T", 2, True, False, 1, 4),
    ("S", 1, False, True, 4, 4), ("T", 1, True, False, 1, 4),
])
def test_a_double_crossing_expands_each_lobe_into_its_two_edges(kind, w, start, end,
                                                                 per_start, total):
    """The design's table: every local name at a double end stands for the two edges of its
    lobe, with the table edge's h; the counts per start node and in all."""
    from pipeline.roadmap.combinatorics import SubtaskSpec, spec_edges, subtask_edges

    spec = SubtaskSpec(kind, w, start_lobes=LOBES if start else None,
                       end_lobes=LOBES if end else None)
    edges = spec_edges(spec)
    assert len(edges) == total
    starts = {u for u, _, _ in edges}
    assert len(starts) == spec.n_start and all(
        sum(1 for u, _, _ in edges if u == s) == per_start for s in starts)
    for u, v, e in edges:  # each bb-edge is its table edge between nodes of the right lobes
        if start:
            assert LOBES[u] == (0 if e.start.endswith("_a") else 1)
        if end:
            assert LOBES[v] == (0 if e.end.endswith("_a") else 1)
    # and each table edge appears once per combination of edge nodes, nothing else
    n = (2 if start else 1) * (2 if end else 1)
    assert len(edges) == n * len(subtask_edges(kind, w))
    assert len({(u, v, e.number) for u, v, e in edges}) == len(edges)


def test_the_kazerounian_wrist_has_216_classes_across_its_double_crossings():
    """S1 C2 C2 C2 T1 with double crossings between the C2s (r = 4 of links [7, 7, 4],
    crossed twice): 2·6·6·3 routes = 216 (the design's count), where the generic arm
    [7, 7.0001, 4] has 1350 (bb roadmap)."""
    from pipeline.roadmap.combinatorics import SubtaskSpec, build_bb_roadmap, count_routes

    specs = [SubtaskSpec("S", 1), SubtaskSpec("C", 2, end_lobes=LOBES),
             SubtaskSpec("C", 2, start_lobes=LOBES, end_lobes=(1, 0, 0, 1)),
             SubtaskSpec("C", 2, start_lobes=(1, 0, 0, 1)), SubtaskSpec("T", 1)]
    G = build_bb_roadmap(specs)
    assert [len([n for n in G if n[0] == k]) for k in range(6)] == [1, 2, 4, 4, 2, 1]
    assert count_routes(G) == 216
    names = {G.nodes[n]["name"] for n in G if n[0] == 2}
    assert names == {"2a", "2b", "2c", "2d"}


@pytest.mark.parametrize(("specs", "words"), [
    (lambda S: [S("S", 1), S("C", 2, end_lobes=LOBES), S("T", 2)], "disagree"),
    (lambda S: [S("S", 1), S("C", 2, end_lobes=LOBES), S("T", 1, start_lobes=LOBES)],
     "same on both sides"),
])
def test_a_double_crossing_sequence_is_checked(specs, words):
    from pipeline.roadmap.combinatorics import SubtaskSpec, build_bb_roadmap

    with pytest.raises(ValueError, match=words):
        build_bb_roadmap(specs(SubtaskSpec))


def test_lobes_must_split_the_four_edges_two_and_two():
    from pipeline.roadmap.combinatorics import SubtaskSpec

    with pytest.raises(ValueError, match="two of the four edges"):
        SubtaskSpec("C", 2, end_lobes=(0, 0, 0, 1))
    with pytest.raises(ValueError, match="regular one"):
        SubtaskSpec("S", 2, start_lobes=LOBES)
