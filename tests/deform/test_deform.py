"""Path deformation (Section 6): exact cost, analytic derivatives, optimality, classes."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.deform.segments import _measure, segment_problem
from pipeline.deform.spline import (
    DeformParams,
    NodeBranch,
    Problem,
    SplineCost,
    _build_frames,
    _State,
    deform,
    deform_many,
    node_spline,
)
from tests.conftest import segments, solution_space


def test_spline_cost_is_exact_against_dense_quadrature(rng):
    t = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 9)]))
    Q = rng.normal(size=(len(t), 3))
    W = np.array([[1.0, 0.2, 0.0], [0.2, 0.5, 0.1], [0.0, 0.1, 0.3]])  # full SPD weights
    for bc in ("free", "periodic"):
        Qb = Q.copy()
        if bc == "periodic":
            Qb[-1] = Qb[0]
        G, _ = SplineCost(t, W, bc).value_and_grad(Qb)
        v = node_spline(t, Qb, bc).derivative()
        tt = np.linspace(0, 1, 400001)
        dense = np.trapezoid(0.5 * np.einsum("ni,ij,nj->n", v(tt), W, v(tt)), tt)
        assert G == pytest.approx(dense, rel=1e-8)


def test_cost_gradient_in_node_values(rng):
    t = np.linspace(0, 1, 12)
    Q = rng.normal(size=(12, 3))
    W = np.diag([1.0, 0.36, 0.0711])
    c = SplineCost(t, W)
    G, dQ = c.value_and_grad(Q)
    h = 1e-6
    for i, j in [(0, 0), (5, 1), (11, 2)]:
        E = np.zeros_like(Q)
        E[i, j] = h
        fd = (c.value_and_grad(Q + E)[0] - c.value_and_grad(Q - E)[0]) / (2 * h)
        assert dQ[i, j] == pytest.approx(fd, rel=1e-7, abs=1e-9)


@pytest.fixture(scope="module")
def c2_problem():
    task, space = solution_space("task2")
    recs, _ = segments("task2")
    rec = next(r for r in recs if r.subtask == 1)
    pr = segment_problem(space, rec, task.robot.W, 60, 12, 0.2)
    return task, space, rec, pr


def test_gradient_and_hessian_in_u_match_finite_differences(c2_problem):
    task, _, _, pr = c2_problem
    robot, path = task.robot, task.path
    st = _State(pr.t, pr.q, pr.branches, "free")
    st.span = 1.0
    st.reset(path)
    frame = _build_frames(robot, path, [st], DeformParams(span=1.0))[0]
    cost = SplineCost(pr.t, robot.W)
    rng = np.random.default_rng(3)
    u = rng.uniform(-0.2, 0.2, len(pr.t)) * np.minimum(frame.hi, -frame.lo) / 1.0

    def parts(u):
        Q, T, C = frame.eval(u, curvature=True)
        G, dQ = cost.value_and_grad(Q)
        g = np.einsum("ij,ij->i", dQ, T)
        H = cost.M_full * (T @ robot.W @ T.T)
        H[np.diag_indices_from(H)] += np.einsum("ij,ij->i", dQ, C)
        return G, g, H

    G, g, H = parts(u)
    h = 1e-6
    for i in (0, 3, len(u) // 2, len(u) - 1):
        e = np.zeros_like(u)
        e[i] = h
        assert g[i] == pytest.approx((parts(u + e)[0] - parts(u - e)[0]) / (2 * h),
                                     rel=1e-5, abs=1e-8)
        col = (parts(u + e)[1] - parts(u - e)[1]) / (2 * h)
        assert np.allclose(H[:, i], col, rtol=1e-4, atol=1e-5 * np.abs(H).max())


def test_cost_never_increases_on_a_fixed_discretisation(c2_problem):
    task, _, _, pr = c2_problem
    p = DeformParams(task_tol=1e-2, point_tol=1e-2, cost_tol=0.0)  # largest allowed: no
    # refinement, no doubling
    res = deform(task.robot, task.path, pr.t, pr.q, branches=pr.branches, params=p)
    assert len(res.t) == len(pr.t)
    assert np.all(np.diff(res.cost_history) <= 1e-12 * res.cost_history[0])
    assert res.cost < res.cost_history[0]


def test_a_deformed_path_holds_the_task_pointwise_not_only_in_eq14(c2_problem):
    """Eq. (14) is an integral: at its 1e-9 a short stretch between two nodes may stray by
    1e-6 (a campaign task's repaired path did, at 1.4e-6).  The deformation also holds the
    largest pointwise error on its mesh to point_tol, and an independent mesh ten times
    denser, uniform in t, finds nothing much above it; with point_tol loose, the same
    problem ends on fewer nodes and strays further."""
    task, _, _, pr = c2_problem
    robot, path = task.robot, task.path
    tight = deform(robot, path, pr.t, pr.q, branches=pr.branches,
                   params=DeformParams(point_tol=1e-9))
    loose = deform(robot, path, pr.t, pr.q, branches=pr.branches,
                   params=DeformParams(point_tol=1e-2))
    assert tight.converged and tight.max_point_error <= 1e-9 and tight.task_error <= 1e-9
    t = np.linspace(tight.t[0], tight.t[-1], 200 * len(tight.t))
    off = np.linalg.norm(robot.fk(tight.spline()(t)) - path.x(t), axis=1).max()
    assert off <= 2e-9
    assert loose.max_point_error > 1e-9 and len(loose.t) < len(tight.t)


@pytest.mark.parametrize("name", ["task2", "task3"])
def test_doubling_the_nodes_changes_the_cost_by_less_than_1e6(name):
    """Independent of the stage's own check: the returned nodes doubled once more."""
    task, space = solution_space(name)
    _, segs = segments(name)
    for seg in segs.segments[::3]:
        r = seg.result
        tm = 0.5 * (r.t[:-1] + r.t[1:])
        t2 = np.sort(np.concatenate([r.t, tm]))
        s = space.structure.subtasks[seg.subtask]
        br = {}
        if s.start is not None:
            br[0] = NodeBranch(space.nodes[(s.index, seg.start_node)])
        if s.end is not None:
            br[len(t2) - 1] = NodeBranch(space.nodes[(s.index + 1, seg.end_node)])
        q2 = r.spline()(t2)
        again = deform_many(task.robot, task.path, [Problem(t2, q2, br)],
                            DeformParams(cost_tol=0.0))[0]
        assert abs(again.cost - r.cost) < 1e-6 * r.cost, (seg.label, again.cost, r.cost)


@pytest.mark.parametrize("name", ["task2", "task3"])
def test_segments_are_locally_optimal_and_stay_in_class(name):
    task, space = solution_space(name)
    recs, segs = segments(name)
    assert segs.jumped == []  # including initial paths from samples next to bifurcations
    assert all(np.isfinite(v) for v in segs.best.values())
    for seg in segs.segments:
        r = seg.result
        assert r.converged
        # projected first-order optimality at interior nodes: |∂G/∂u_i| ≤ 1e-5 max(1, G)
        assert r.residual < 1e-5 * max(1.0, r.cost)
        assert r.task_error < 1e-9  # eq. (14)
        # free ends: q̇ W-orthogonal to the self-motion (|q̇ᵀWn̂|/‖q̇‖_W, to discretisation error)
        assert seg.transversality < 0.1
        assert _measure(task.robot, space, seg.subtask, r).edge == seg.edge
        # the best segment of the class is below every initial path of the class
        assert segs.best[(seg.subtask, seg.edge)] <= min(seg.initial_costs) + 1e-12


def test_task2_segments_match_the_papers_structure():
    """The C2 sub-task of Task 2: two locally optimal paths in some classes (Section 7.2.2)."""
    _, segs = segments("task2")
    c2 = [s for s in segs.segments if s.subtask == 1]
    per_class = {}
    for s in c2:
        per_class.setdefault(s.edge, []).append(s.cost)
    assert len(per_class) == 6
    assert len(c2) >= 7 and max(len(v) for v in per_class.values()) >= 2


def test_duplicates_are_merged():
    _, segs = segments("task2")
    assert any(len(s.sources) >= 2 for s in segs.segments)
    for a in segs.segments:
        for b in segs.segments:
            if a is not b and (a.subtask, a.edge) == (b.subtask, b.edge):
                from pipeline.deform.segments import same_path
                assert not (abs(a.cost - b.cost) <= 1e-6 * a.cost
                            and same_path(a.result, b.result, 1e-3))


@pytest.mark.parametrize("name", ["task2", "task3"])
def test_discretisation_is_converged(name):
    """Every segment: doubling its (graded) nodes moved its cost by less than 1e-6 relative
    (Task 3 has optima ending close to a bifurcation point, in a boundary layer)."""
    _, segs = segments(name)
    for seg in segs.segments:
        assert seg.result.cost_change < 1e-6, (seg.label, seg.result.cost_change)


def test_segments_do_not_depend_on_the_executor():
    """Serial and two worker processes give the same segments, bit for bit."""
    from dataclasses import replace as dc_replace

    from pipeline.deform.segments import PathRecord, deform_segments
    from pipeline.store.executors import make_executor
    from tests.conftest import network

    task, space = solution_space("task1")
    recs = [PathRecord(p.attempt.subtask, p.edge, p.measured.start_node, p.measured.end_node,
                       p.cost, p.t, p.q, p.qdot) for p in network("task1").valid_paths()]
    sp = dc_replace(task.params.deform, batch=8)  # several work items
    serial = deform_segments(task, space, recs, sp)
    ex = make_executor("processes", 2)
    try:
        par = deform_segments(task, space, recs, sp, executor=ex)
    finally:
        ex.close()
    assert [(s.subtask, s.edge) for s in serial.segments] == [
        (s.subtask, s.edge) for s in par.segments]
    for a, b in zip(serial.segments, par.segments, strict=True):
        assert a.cost == b.cost and np.array_equal(a.result.q, b.result.q)


def test_doubling_estimate_is_the_change_of_cost_from_the_midpoints(c2_problem):
    """The per-interval estimate sums to G(nodes + projected midpoints) − G(nodes), and each
    interval's share of G (interval_costs) sums to the exact cost."""
    from pipeline.deform.spline import doubling_estimate, interval_costs
    from pipeline.kinematics.selfmotion import newton_project

    task, _, _, pr = c2_problem
    robot, path = task.robot, task.path
    t, Q = pr.t, newton_project(robot, path.x(pr.t), pr.q)[0]
    G = SplineCost(t, robot.W).value_and_grad(Q)[0]
    assert interval_costs(t, Q, robot.W).sum() == pytest.approx(G, rel=1e-12)
    tm = 0.5 * (t[1:] + t[:-1])
    qm = newton_project(robot, path.x(tm), node_spline(t, Q)(tm))[0]
    t2 = np.concatenate([t, tm])
    order = np.argsort(t2)
    Q2 = np.concatenate([Q, qm])[order]
    G2 = SplineCost(t2[order], robot.W).value_and_grad(Q2)[0]
    est = doubling_estimate(robot, path, t, Q)
    assert est.shape == (len(t) - 1,)
    assert est.sum() == pytest.approx(G2 - G, rel=1e-9, abs=1e-12 * G)


def test_periodic_spline_with_a_2pi_shift_is_exact_and_closes_on_the_image(rng):
    """Q_last = Q_first + c, c ∈ 2πℤ³: the spline interpolates every node, q(1) = q(0) + c,
    q̇(1) = q̇(0), G (SplineCost) equals dense quadrature of the spline, and ∂G/∂Q matches
    finite differences (the last node follows the first: P_last = P_first)."""
    t = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 9)]))
    W = np.array([[1.0, 0.2, 0.0], [0.2, 0.5, 0.1], [0.0, 0.1, 0.3]])
    c = 2 * np.pi * np.array([1.0, 0.0, -1.0])
    Q = rng.normal(size=(len(t), 3))
    Q[-1] = Q[0] + c
    sp = node_spline(t, Q, "periodic")  # c from the nodes
    assert np.allclose(sp(t), Q, atol=1e-12)
    assert np.allclose(sp(1.0) - sp(0.0), c, atol=1e-12)
    v = sp.derivative()
    assert np.allclose(v(1.0), v(0.0), atol=1e-12)
    cost = SplineCost(t, W, "periodic", c)
    G, dQ = cost.value_and_grad(Q)
    tt = np.linspace(0, 1, 400001)
    dense = np.trapezoid(0.5 * np.einsum("ni,ij,nj->n", v(tt), W, v(tt)), tt)
    assert G == pytest.approx(dense, rel=1e-8)
    assert np.allclose(cost.values(Q, tt[::997]), sp(tt[::997]), atol=1e-12)
    h = 1e-6
    for i, j in [(0, 0), (4, 1), (len(t) - 2, 2)]:
        E = np.zeros_like(Q)
        E[i, j] = h
        if i == 0:
            E[-1, j] = h  # the last node is the first node's image
        fd = (cost.value_and_grad(Q + E)[0] - cost.value_and_grad(Q - E)[0]) / (2 * h)
        assert dQ[i, j] == pytest.approx(fd, rel=1e-7, abs=1e-9)
    assert np.all(dQ[-1] == 0)
    with pytest.raises(ValueError, match="2π image"):
        node_spline(t, Q + np.linspace(0, 0.1, len(t))[:, None], "periodic")


@pytest.mark.parametrize("bc", ["free", "periodic"])
def test_the_spline_cost_of_a_short_stretch_at_large_angles_is_accurate(bc):
    """A sub-task of 1.2·10⁻⁵ between two close crossings (links [7, 7.0001, 4]) has nodes
    10⁻⁷ apart at angles of a few radians: the quadratic form must not lose G to rounding
    (it did: −1.2·10⁻⁴ for a true 1.1·10⁻⁴, and a negative Step 5 bound).  Against the
    exact quadrature of the spline's own derivative, which differences first."""
    from pipeline.kinematics.jointpath import piecewise_cost

    rng = np.random.default_rng(11)
    t = 0.5668885 + np.linspace(0.0, 1.2e-5, 121)
    q = np.array([2.9, -3.1, 1.7]) + np.cumsum(rng.normal(scale=2e-7, size=(121, 3)), axis=0)
    W = np.array([[3.0, 2.0, 1.0], [2.0, 2.0, 1.0], [1.0, 1.0, 1.0]])
    if bc == "periodic":
        q[-1] = q[0]
    G, grad = SplineCost(t, W, bc).value_and_grad(q)
    exact = piecewise_cost(node_spline(t, q, bc).derivative(), t, W)
    assert G > 0 and G == pytest.approx(exact, rel=1e-9)
    # the gradient is the form's own: G is quadratic, so a central difference is exact
    e = np.zeros_like(q)
    e[40, 1] = 1e-8
    fd = (SplineCost(t, W, bc).value_and_grad(q + e)[0]
          - SplineCost(t, W, bc).value_and_grad(q - e)[0]) / 2e-8
    assert grad[40, 1] == pytest.approx(fd, rel=1e-5)
