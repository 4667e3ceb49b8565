"""Boundary conditions: pinning the ends of complete initial paths (fixed, periodic), and the
fixed and periodic Step 5, multi-start and grid DP built on it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.baselines.grid_dp import grid_dp
from pipeline.baselines.multistart import multistart
from pipeline.deform.segments import deform_params
from pipeline.deform.spline import DeformParams, deform, initial_nodes
from pipeline.kinematics.boundary import Unpinnable, end_moves, pin_periodic
from pipeline.kinematics.planner import qdot, resolve
from pipeline.kinematics.selfmotion import analytic_configurations, wrap
from pipeline.model.task import Boundary, parse_task
from pipeline.refine.network import piece_cost, route_dp
from pipeline.roadmap.characterize import characterize, regular_manifolds
from pipeline.roadmap.combinatorics import count_routes, enumerate_routes
from pipeline.search.optimize import (
    boundary_graph,
    class_problems,
    fixed_end_nodes,
    optimize,
)
from tests.conftest import optimized, refined, solution_space

# issue #8, case 2 ("fixed2"): task 2 with fixed ends at its free optimum's own ends, so the fixed
# optimum is the free optimum
FIXED2_START = np.array([0.7493717360141501, -1.0731096613430406, -1.2052879200378863])
FIXED2_END = np.array([1.4021615241872083, -0.6751719266977693, -3.8090456843517466])
FIXED2_COST = 0.494458


def _with_boundary(name: str, boundary: Boundary):
    task, space = solution_space(name)
    return dataclasses.replace(task, boundary=boundary), space


def _circle(radius: float, centre: tuple[float, float], n: int = 9) -> list[list[float]]:
    a = np.linspace(0.0, 2 * np.pi, n)
    pts = [[centre[0] + radius * np.cos(x), centre[1] + radius * np.sin(x)] for x in a]
    pts[-1] = pts[0]
    return [[float(v) for v in p] for p in pts]


def _on_task(task, t, q) -> float:
    return float(np.linalg.norm(task.robot.fk(q) - task.path.x(t), axis=1).max())


def _fixed2():
    return _with_boundary("task2", Boundary("fixed", tuple(FIXED2_START), tuple(FIXED2_END)))


def test_pinning_fixed_ends_keeps_the_nodes_on_the_task_and_meets_the_condition():
    task, space = _fixed2()
    _, _, net = refined("task2")
    _, route = route_dp(space, piece_cost(net))
    built = class_problems(task, space, net, tuple(route), task.params.optimize)
    assert built.reason == "" and len(built.problems) == 4  # each way round, at both ends
    for pr in built.problems:
        assert pr.bc == "fixed"
        assert _on_task(task, pr.t, pr.q) < 1e-12
        assert np.abs(wrap(pr.q[0] - FIXED2_START)).max() < 1e-12
        assert np.abs(wrap(pr.q[-1] - FIXED2_END)).max() < 1e-12
    # the shortest moves first: the first candidate changes the path least
    moved = [np.abs(pr.q - built.problems[0].q).max() for pr in built.problems]
    assert moved[0] == 0 and all(m > 0 for m in moved[1:])


def test_a_node_moves_at_most_its_share_of_the_arc_and_only_inside_the_window():
    task, space = _fixed2()
    _, _, net = refined("task2")
    _, route = route_dp(space, piece_cost(net))
    built = class_problems(task, space, net, tuple(route), task.params.optimize)
    from pipeline.kinematics.boundary import blend_weight, blend_windows, pin_fixed
    from pipeline.search.optimize import edge_nodes, route_problem

    nodes = edge_nodes(space)
    K = len(space.structure.subtasks)
    start_set = space.nodes[(0, nodes[0][route[0]][0])]
    end_set = space.nodes[(K, nodes[K - 1][route[-1]][1])]
    pr = route_problem(task, space, net.pieces(list(route)), list(range(K)), list(route),
                       task.params.optimize, "fixed")
    w0, w1 = blend_windows(space.structure.subtasks)
    cands = pin_fixed(task.robot, task.path, pr.t, pr.q, start_set, end_set, FIXED2_START,
                      FIXED2_END, w0, w1)
    assert np.array_equal(cands[0].q, built.problems[0].q)
    from pipeline.kinematics.selfmotion import newton_project

    q0, _ = newton_project(task.robot, task.path.x(pr.t), pr.q)
    for c in cands:
        chord = task.robot.w_norm(c.q - q0)
        share = np.where(pr.t <= w0, blend_weight(pr.t / w0) * abs(c.start_arc), 0.0)
        share += np.where(pr.t >= 1 - w1, blend_weight((1 - pr.t) / w1) * abs(c.end_arc), 0.0)
        inner = slice(1, -1)
        assert np.all(chord[inner] <= share[inner] * (1 + 1e-6) + 1e-9)  # chord ≤ arc
        assert np.all(chord[(pr.t > w0) & (pr.t < 1 - w1)] == 0)


def test_a_fixed_end_on_another_manifold_cannot_be_met():
    """Task 1 ends in a two-manifold sheet: a fixed end on manifold j rules out the classes
    ending on the other one (out of the search graph; class_problems says why)."""
    task, space = solution_space("task1")
    K = len(space.structure.subtasks)
    other = space.nodes[(K, 1)]
    q_end = other.at(0.3 * other.length)
    with pytest.raises(Unpinnable, match="cannot meet"):
        end_moves(task.robot, space.nodes[(K, 0)], space.nodes[(K, 0)].q[5], q_end)
    q_start = space.nodes[(0, 0)].at(0.1)
    ftask = dataclasses.replace(task, boundary=Boundary("fixed", tuple(q_start), tuple(q_end)))
    ends = fixed_end_nodes(ftask, space)
    assert ends == ([0], [1])
    G = boundary_graph(space.graph, ends)
    assert count_routes(space.graph) == 2 and count_routes(G) == 1
    _, _, net = refined("task1")
    reasons = {}
    for r in enumerate_routes(space.graph):
        route = tuple(e[2][1] for e in r)
        reasons[route] = class_problems(ftask, space, net, route, task.params.optimize).reason
    assert any("cannot meet" in why for why in reasons.values())
    assert any(why == "" for why in reasons.values())


def test_fixed_ends_at_the_free_optimum_give_the_free_optimum():
    """Issue #8 case 2 (fixed2) in process: the fixed optimum ends exactly on the given
    configurations (mod 2π) and costs what the free optimum costs."""
    task, space = _fixed2()
    _, best, net = refined("task2")
    res = optimize(task, space, net, best, deform_params(task.params.deform),
                   task.params.optimize)
    b = res.best
    assert b.bc == "fixed" and res.feasible_classes == space.homotopy_classes
    sp = b.spline()
    assert np.abs(wrap(sp(0.0) - FIXED2_START)).max() < 1e-9
    assert np.abs(wrap(sp(1.0) - FIXED2_END)).max() < 1e-9
    assert b.cost == pytest.approx(FIXED2_COST, abs=1e-5)
    assert b.cost == pytest.approx(optimized("task2").best.cost, abs=1e-5)
    assert res.unbuildable == []


def test_periodic_deformation_with_a_2pi_shift_reaches_the_rigid_rotation():
    """A circle about the base: the end pinned to the start's image one turn on, c = (2π, 0,
    0); the periodic optimum with that shift is the rigid rotation, G = ½ cᵀWc = 2π² W₁₁
    (Jensen: ∫ ½ q̇ᵀWq̇ ≥ ½ cᵀWc, and q = q0 + c t holds the task)."""
    task = parse_task({"name": "around", "robot": "paper-3r",
                       "path": {"waypoints": _circle(0.55, (0.0, 0.0), 13),
                                "spline": "periodic"}, "boundary": "periodic"})
    robot, path = task.robot, task.path
    M = regular_manifolds(robot, path.x(0.0), 1, step=0.005, tol=1e-12)[0]
    q0 = M.at(0.3 * M.length)
    r = resolve(robot, path, q0[None], 0.0, 1.0, steps=400, singular_threshold=0.0)
    t, q = r.t[0], r.q[0]
    tn, qn = initial_nodes(t, q, qdot(robot, path, q, t), robot.W, 0.0, 1.0, density=40,
                           min_nodes=12, max_step=0.2)
    cands = pin_periodic(robot, path, tn, qn, M, 0.5, both_ways=False)
    c = cands[0]
    assert np.allclose(c.shift, [2 * np.pi, 0, 0]) and _on_task(task, c.t, c.q) < 1e-12
    assert np.array_equal(c.q[-1], c.q[0] + c.shift)
    res = deform(robot, path, c.t, c.q, bc="periodic", shift=c.shift,
                 params=DeformParams(cost_tol=0.0))
    assert res.converged and np.array_equal(res.shift, c.shift)
    assert res.cost == pytest.approx(2 * np.pi**2 * robot.W[0, 0], rel=1e-6)
    sp = res.spline()
    assert np.allclose(sp(1.0) - sp(0.0), c.shift, atol=1e-12)
    v = sp.derivative()
    assert np.abs(v(1.0) - v(0.0)).max() < 1e-9


@pytest.fixture(scope="module")
def small_loop():
    """A closed path inside one W-sheet (no coregular crossing): Steps 1–4 in process."""
    from pipeline.deform.segments import PathRecord, deform_segments
    from pipeline.plan.initial_paths import plan_network
    from pipeline.refine.network import refine_network

    task = parse_task({"name": "loop", "robot": "paper-3r",
                       "path": {"waypoints": _circle(0.04, (0.55, 0.1)), "spline": "periodic"},
                       "boundary": "periodic"})
    space = characterize(task, task.params.roadmap)
    net = plan_network(task, space, task.params.plan)
    recs = [PathRecord(p.attempt.subtask, p.edge, p.measured.start_node, p.measured.end_node,
                       p.cost, p.t, p.q, p.qdot) for p in net.valid_paths()]
    segs = deform_segments(task, space, recs, task.params.deform)
    seg_dicts = [{"subtask": g.subtask, "edge": g.edge, "start_node": g.start_node,
                  "end_node": g.end_node, "cost": g.cost, "t": g.result.t, "q": g.result.q}
                 for g in segs.segments]
    samples = {key: q for key, (_, q) in net.samples.items()}
    rnet = refine_network(task, space, seg_dicts, segs.best, samples, task.params.plan,
                          task.params.refine)
    return task, space, segs.best, rnet


def test_periodic_class_problems_close_on_an_image_of_the_start(small_loop):
    task, space, _, net = small_loop
    _, route = route_dp(space, piece_cost(net))
    built = class_problems(task, space, net, tuple(route), task.params.optimize)
    assert built.reason == "" and len(built.problems) == 2  # each way round the manifold
    for pr in built.problems:
        assert pr.bc == "periodic" and _on_task(task, pr.t, pr.q) < 1e-12
        assert np.array_equal(pr.q[-1], pr.q[0] + pr.shift)
        assert np.all(np.round(pr.shift / (2 * np.pi)) * 2 * np.pi == pr.shift)


def test_periodic_step5_returns_a_closed_smooth_path(small_loop):
    task, space, best, net = small_loop
    res = optimize(task, space, net, best, deform_params(task.params.deform),
                   task.params.optimize)
    b = res.best
    assert b is not None and b.bc == "periodic" and b.in_class
    sp = b.spline()
    gap = sp(1.0) - sp(0.0)
    assert np.abs(wrap(gap)).max() < 1e-9 and np.allclose(gap, b.shift, atol=1e-12)
    v = sp.derivative()
    assert np.abs(v(1.0) - v(0.0)).max() < 1e-9
    assert b.task_error <= task.params.deform.task_tol
    for d in res.polished.values():  # the polish kept the boundary condition and the shift
        assert d.bc == "periodic" and np.abs(wrap(d.q[-1] - d.q[0])).max() < 1e-12


def test_multistart_with_fixed_ends_has_one_start_at_the_given_configuration():
    task, space = _fixed2()
    res = multistart(task, space, 5, deform_params(task.params.deform),
                     task.params.optimize)
    assert len(res.starts) == 1 and "one start" in res.note
    assert np.array_equal(res.starts[0].q0, FIXED2_START)
    d = res.starts[0].result
    sp = d.spline()
    assert np.abs(wrap(sp(0.0) - FIXED2_START)).max() < 1e-9
    assert np.abs(wrap(sp(1.0) - FIXED2_END)).max() < 1e-9
    assert d.cost >= FIXED2_COST - 1e-5


def test_multistart_periodic_paths_close(small_loop):
    task, space, _, _ = small_loop
    res = multistart(task, space, 2, deform_params(task.params.deform),
                     task.params.optimize)
    assert res.optima and all(s.status == "ok" for s in res.starts)
    for s in res.starts:
        sp = s.result.spline()
        assert np.abs(wrap(sp(1.0) - sp(0.0))).max() < 1e-9
        v = sp.derivative()
        assert np.abs(v(1.0) - v(0.0)).max() < 1e-9


def test_grid_dp_with_fixed_ends_starts_and_ends_on_them_and_costs_at_least_the_free_dp():
    task, _ = solution_space("task1")
    robot, path = task.robot, task.path
    T, N = 20, 36
    phi = 2 * np.pi * np.arange(N) / N
    start = analytic_configurations(robot.links, path.x(0.0), phi[[7]])[0, 0]  # grid states
    end = analytic_configurations(robot.links, path.x(1.0), phi[[20]])[0, 1]
    free = grid_dp(robot, path, steps=T, phi_samples=N)
    fixed = grid_dp(robot, path, steps=T, phi_samples=N, start=start, end=end)
    assert fixed.boundary == "fixed" and free.boundary == "free"
    assert np.array_equal(fixed.q[0], start)
    assert np.abs(wrap(fixed.q[-1] - end)).max() < 1e-12
    assert fixed.cost >= free.cost
    assert fixed.feasible[0] == 1 and fixed.feasible[-1] == 1


def test_periodic_grid_dp_is_the_best_closed_grid_path():
    """Brute force over every closed grid path of a tiny grid equals the periodic DP."""
    import itertools

    task = parse_task({"name": "loop", "robot": "paper-3r",
                       "path": {"waypoints": _circle(0.04, (0.55, 0.1)), "spline": "periodic"},
                       "boundary": "periodic"})
    robot, path = task.robot, task.path
    T, N = 3, 4
    res = grid_dp(robot, path, steps=T, phi_samples=N, periodic=True)
    t = np.linspace(0, 1, T + 1)
    phi = 2 * np.pi * np.arange(N) / N
    Q = [analytic_configurations(robot.links, path.x(tk), phi).reshape(-1, 3) for tk in t]
    best = np.inf
    S = len(Q[0])
    for combo in itertools.product(range(S), repeat=T):
        idx = [*combo, combo[0]]
        qs = np.array([Q[k][i] for k, i in enumerate(idx)])
        if np.isnan(qs).any():
            continue
        d = wrap(np.diff(qs, axis=0))
        best = min(best, float(np.sum(0.5 * np.einsum("ni,ij,nj->n", d, robot.W, d))) * T)
    assert res.boundary == "periodic"
    assert res.cost == pytest.approx(best, rel=1e-12)
    assert np.abs(wrap(res.q[-1] - res.q[0])).max() < 1e-9
    assert res.cost >= grid_dp(robot, path, steps=T, phi_samples=N).cost


def test_cli_refuses_an_unaffordable_periodic_dp_in_one_line_and_runs_an_affordable_one(
        tmp_path):
    import json

    import yaml
    from typer.testing import CliRunner

    from bbcli.app import app
    from tests.test_cli import one_line_error

    task = tmp_path / "loop.yaml"
    task.write_text(yaml.safe_dump({
        "name": "loop", "robot": "paper-3r", "boundary": "periodic",
        "path": {"waypoints": _circle(0.04, (0.55, 0.1)), "spline": "periodic"}}))
    runner = CliRunner()
    refused = runner.invoke(app, ["dp", str(task), "--run-dir", str(tmp_path / "run")])
    one_line_error(refused, "--phi", "periodic")
    assert not list((tmp_path / "run").glob("dp-*.h5"))
    ok = runner.invoke(app, ["dp", str(task), "--run-dir", str(tmp_path / "run"), "--steps",
                             "10", "--phi", "12", "--json"])
    assert ok.exit_code == 0, ok.output
    s = json.loads(ok.stdout)
    assert s["boundary"] == "periodic" and s["best_cost"] > 0
