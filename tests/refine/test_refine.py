"""Step 4: joins between kept segments, refined routes, parity choice, route DP."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.refine.network import choose_parity, joined_classes, planning_need, route_dp
from pipeline.roadmap import combinatorics as roadmap
from pipeline.roadmap.classify import classify

from ..conftest import refined, solution_space


def _numbers(route):
    return [e[2][1] for e in route]


def test_joins_are_continuous_smooth_on_task_and_in_their_class():
    task, space = solution_space("task2")
    _, _, net = refined("task2")
    assert net.joins and all(j.ok for j in net.joins.values())
    for j in net.joins.values():
        assert j.gap_q < 1e-9  # position gap at both joints (modulo 2π)
        assert j.gap_qdot <= net.velocity_tol
        assert j.task_error <= task.params.plan.task_tol
        m = classify(task.robot, space, j.subtask, j.t, j.q)
        assert m.edge == j.edge


def test_every_class_has_a_refined_route_that_is_one_continuous_path():
    task, space = solution_space("task2")
    _, _, net = refined("task2")
    routes = list(roadmap.enumerate_routes(space.graph))
    assert len(routes) == space.homotopy_classes == joined_classes(space, net) == 6
    for r in routes:
        pieces = net.pieces(_numbers(r))
        assert pieces is not None
        assert pieces[0][0][0] == 0.0 and pieces[-1][0][-1] == 1.0
        for a, b in zip(pieces[:-1], pieces[1:], strict=True):
            assert a[0][-1] == pytest.approx(b[0][0], abs=1e-12)
            assert np.abs(a[1][-1] - b[1][0]).max() < 1e-9  # same 2π image, no gap
        for k, (t, q, _) in enumerate(pieces):
            assert classify(task.robot, space, k, t, q, node_tol=1e-5).edge == _numbers(r)[k]


def test_a_missing_join_removes_exactly_the_routes_through_it():
    _, space = solution_space("task2")
    _, _, net = refined("task2")
    key = sorted(net.joins)[0]
    broken = replace(net, joins={**net.joins, key: replace(net.joins[key], status="no-path")})
    through = [r for r in roadmap.enumerate_routes(space.graph)
               if (key[0], *(_numbers(r)[key[0] - 1:key[0]] or [-1]), _numbers(r)[key[0]],
                   *(_numbers(r)[key[0] + 1:key[0] + 2] or [-1])) == key]
    assert through
    assert joined_classes(space, broken) == space.homotopy_classes - len(through)
    for r in through:
        assert broken.pieces(_numbers(r)) is None


def test_parity_is_the_one_that_needs_less_planning():
    _, space = solution_space("general")
    need = {p: planning_need(space, p) for p in (0, 1)}
    assert need == {0: 660, 1: 462}  # joined C2 sub-tasks vs joined C1/S/T sub-tasks
    assert choose_parity(space, "auto") == (1, need)
    assert choose_parity(space, "even")[0] == 0


def test_route_dp_counts_every_class_of_the_general_task():
    _, space = solution_space("general")
    n, _ = route_dp(space, lambda k, a, e, b: 0.0, combine="count")
    assert n == space.homotopy_classes == 4_556_250


def test_route_dp_minimum_with_neighbour_dependent_pieces_is_brute_force():
    _, space = solution_space("task2")
    rng = np.random.default_rng(3)
    table: dict = {}

    def value(k, a, e, b):
        return table.setdefault((k, a, e, b), float(rng.uniform(0, 10)))

    brute = []
    for r in roadmap.enumerate_routes(space.graph):
        n = _numbers(r)
        full = [-1, *n, -1]
        brute.append((sum(value(k, full[k], n[k], full[k + 2]) for k in range(len(n))), n))
    c, route = route_dp(space, value)
    assert c == pytest.approx(min(brute)[0], rel=1e-12)
    assert route == min(brute)[1]
