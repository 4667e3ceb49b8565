"""Self-motion tracing (Section 4.4): accuracy, closure, branches, analytic agreement."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics.selfmotion import (
    analytic_configurations,
    singular_directions,
    torus_distance,
    trace_batch,
    wrap,
)
from pipeline.model.robots import PAPER_LINKS, PlanarArm
from pipeline.roadmap.structure import coregular_values
from tests.conftest import solution_space

STEP = 0.005


def _dense(path, factor=10):
    return np.linspace(0.0, path.length, factor * len(path.psi))


@pytest.mark.parametrize("name", ["task1", "task2", "task3", "general"])
def test_spline_task_error_on_a_10x_mesh(name):
    task, space = solution_space(name)
    for key, p in space.nodes.items():
        q = p.at(_dense(p))
        err = np.linalg.norm(task.robot.fk(q) - p.x, axis=-1).max()
        assert err < 1e-8, (key, err)
        assert p.max_error < 1e-12


def test_closed_manifolds_close(arm):
    _, space = solution_space("task1")
    manifolds = [p for p in space.nodes.values() if p.kind == "manifold"]
    assert len(manifolds) == 3  # 1 at the start (W-sheet 4), 2 at the end (W-sheet 3)
    for m in manifolds:
        # last sample is the start up to a whole number of turns, reached within one step
        assert torus_distance(arm, m.q[-1], m.q[0]) < 1e-9
        assert np.allclose(np.mod(m.shift + 1e-9, 2 * np.pi), 1e-9, atol=1e-8)
        assert 0.3 * STEP <= arm.w_norm(m.q[-1] - m.q[-2]) <= 1.5 * STEP
        # periodic continuation is continuous and smooth across the seam
        eps = 1e-6
        before, after = m.at(m.length - eps), m.at(m.length + eps)
        assert arm.w_norm(after - before) < 3 * eps
        assert arm.w_norm(m.derivative(0.0) - m.derivative(m.length - 1e-9)) < 1e-3


def _analytic_length(links, x, n=400001):
    """Length of the whole coregular self-motion from the φ3 parametrisation (chord sum)."""
    arm = PlanarArm(links)
    phi = np.linspace(-np.pi, np.pi, n)
    sols = analytic_configurations(links, x, phi)
    total = 0.0
    for j in range(2):
        q = sols[:, j]
        ok = ~np.isnan(q[:, 0])
        q = np.unwrap(q[ok], axis=0)
        steps = arm.w_norm(np.diff(q, axis=0))
        total += steps[steps < 0.1].sum()  # drop the jump where an elbow branch ends
    return total


def test_branch_lengths_add_up_to_the_coregular_self_motion(arm):
    _, space = solution_space("general")
    seen = set()
    for layer in range(1, len(space.layer_times) - 1):
        b0, b1 = space.nodes[(layer, 0)], space.nodes[(layer, 1)]
        r = round(float(np.linalg.norm(b0.x)), 6)
        if r in seen:
            continue
        seen.add(r)
        ref = _analytic_length(arm.links, b0.x)
        assert b0.length + b1.length == pytest.approx(ref, rel=2e-5)
    assert len(seen) == 3


def test_traced_samples_agree_with_the_analytic_parametrisation(arm):
    _, space = solution_space("task2")
    for p in space.nodes.values():
        phi3 = p.q.sum(axis=1)
        sols = analytic_configurations(arm.links, p.x, phi3)  # (k, 2, 3)
        d = np.min(np.stack([arm.w_norm(wrap(sols[:, j] - p.q)) for j in range(2)]), axis=0)
        # Away from the folds of the φ3 parametrisation (links 1 and 2 aligned), where its
        # arccos loses half the digits, traced and analytic configurations coincide.
        regular = np.abs(np.sin(p.q[:, 1])) > 1e-3
        assert np.nanmax(d[regular]) < 1e-9
        assert np.nanmax(d) < 1e-6


def test_branches_start_and_end_at_the_singularity(arm):
    _, space = solution_space("general")
    for p in space.nodes.values():
        if p.kind != "branch":
            continue
        assert arm.manipulability(p.q[0]) < 1e-12
        assert torus_distance(arm, p.q[-1], p.q[0]) < 1e-12
        assert np.allclose(np.mod(p.shift + 1e-9, 2 * np.pi), 1e-9, atol=1e-8)
    # the two branches of a crossing are distinct lobes (mean elbow sign opposite for the
    # paper arm, whose lobes are elbow up and elbow down)
    for layer in range(1, len(space.layer_times) - 1):
        s0 = np.mean(np.sin(space.nodes[(layer, 0)].q[:, 1]))
        s1 = np.mean(np.sin(space.nodes[(layer, 1)].q[:, 1]))
        assert s0 * s1 < 0


def test_singular_directions_lie_on_the_second_order_cone():
    arm = PlanarArm(np.array(PAPER_LINKS))
    for c in coregular_values(arm.links):
        from pipeline.roadmap.structure import singular_configuration
        q_s = singular_configuration(c, 0.9)
        x = arm.fk(q_s)
        for d in singular_directions(arm, q_s):
            for h in (1e-2, 5e-3):
                err = np.linalg.norm(arm.fk(q_s + h * d) - x)
                assert err < 3 * h**2 * 1e-1 + 1e-3 * h  # first and second order vanish
            # and a generic null direction leaves the task at second order
        d1, d2 = singular_directions(arm, q_s)
        assert abs(np.dot(d1, arm.W @ d2)) < 0.999


def test_trace_batch_stops_at_the_arc_length_budget(arm):
    x = np.array([0.5, 0.2])
    q0 = analytic_configurations(arm.links, x, np.array([0.3]))[0, 0]
    out = trace_batch(arm, x[None], q0[None], arm.null_vector(q0)[None], step=0.01,
                      max_length=0.237)
    psi, q, tang, err = out[0]
    assert psi[-1] == pytest.approx(0.237, abs=1e-6)
    assert np.linalg.norm(arm.fk(q) - x, axis=1).max() < 1e-12
    assert np.allclose(arm.w_norm(tang), 1.0)


DOUBLE_ARMS = [
    pytest.param([7, 7, 4], id="7-7-4 (l1 = l2, two manifolds a side)"),
    pytest.param([1, 2, 1], id="1-2-1 (l1 = l3, one manifold a side)"),
    pytest.param([4, 4, 7], marks=pytest.mark.slow, id="4-4-7"),
    pytest.param([0.4, 0.3, 0.3], marks=pytest.mark.slow, id="0.4-0.3-0.3"),
    pytest.param([0.3, 0.4, 0.4], marks=pytest.mark.slow, id="0.3-0.4-0.4"),
    pytest.param([2, 1, 2], marks=pytest.mark.slow, id="2-1-2"),
]


def _double_crossing(links):
    """The four traced edges of a double coregular self-motion (W = I, task point at angle
    0.4 on the double radius) and what they were traced from."""
    from types import SimpleNamespace

    from pipeline.kinematics.selfmotion import trace_edges
    from pipeline.roadmap.structure import (
        coincident_groups,
        coregular_values,
        singular_configuration,
    )

    links = np.array(links, float)
    arm = PlanarArm(links, np.eye(3))
    cv = coregular_values(links)
    (ka, kb), = [g for g in coincident_groups(cv) if len(g) == 2]
    d, theta = cv[ka].radius, 0.4
    x = d * np.array([np.cos(theta), np.sin(theta)])
    qa, qb = singular_configuration(cv[ka], theta), singular_configuration(cv[kb], theta)
    edges = trace_edges(arm, x, qa, qb, step=0.03 * d / links.sum(), first_step=1e-3)
    return SimpleNamespace(links=links, arm=arm, cv=cv, ka=ka, kb=kb, d=d, theta=theta, x=x,
                           qa=qa, qb=qb, edges=edges)


@pytest.mark.parametrize("links", DOUBLE_ARMS)
def test_a_double_crossing_is_four_edges_whose_pairings_are_the_manifolds(links):
    """Two coregular radii coincide (docs/double-bifurcation-design.md): at that radius the
    self-motion set is two singular configurations joined by four edges, and the manifolds
    just inside and just outside are the cycles the vertices' second-order pairings predict.
    Checked against manifolds found without any of that (sampling + IK + tracing at
    r = d(1 ∓ 10⁻²)), each labelled by the edges its samples lie nearest."""
    from pipeline.kinematics.selfmotion import (
        double_crossing_cycles,
        numeric_manifolds,
        torus_distance,
    )

    dc = _double_crossing(links)
    arm, x, qa, qb, edges, d, theta = dc.arm, dc.x, dc.qa, dc.qb, dc.edges, dc.d, dc.theta
    for e in edges:  # regular arcs on the task from one vertex to the other
        assert e.max_error < 1e-10
        assert np.abs(arm.fk(e.q[1:-1]) - x).max() < 1e-10
        assert torus_distance(arm, e.q[-1], qb) < 1e-9
    cycles = double_crossing_cycles(arm, x, qa, qb, edges)
    for side, r in (("inner", d * (1 - 1e-2)), ("outer", d * (1 + 1e-2))):
        xr = r * np.array([np.cos(theta), np.sin(theta)])
        found = []
        for m in numeric_manifolds(arm, xr, np.random.default_rng(5), samples=48):
            near = [np.argmin([torus_distance(arm, e.q, q).min() for e in edges])
                    for q in m.q[::5]]
            found.append(tuple(sorted(set(int(i) for i in near))))
        assert sorted(found) == cycles[side], side
    # the two sides pair the edges differently whenever each has two manifolds
    if len(cycles["inner"]) == 2:
        assert cycles["inner"] != cycles["outer"]


@pytest.mark.parametrize("links", DOUBLE_ARMS)
def test_the_lobes_of_a_double_crossing_are_the_manifolds_halves_between_anchor_passages(links):
    """A sub-task beside a double radius names its end nodes by lobes
    (docs/double-bifurcation-design.md §2): the two edges the self-motions on its side join at
    the vertex that is not the anchor.  Checked without that rule on manifolds traced from
    sampled IK just inside and just outside: a lone manifold (w = 1) is cut where it passes
    the anchor's singular configuration, and each half runs along exactly one lobe's two
    edges; two manifolds (w = 2) are one lobe each."""
    from pipeline.kinematics.selfmotion import (
        double_crossing_pairs,
        numeric_manifolds,
        torus_distance,
    )
    from pipeline.roadmap.structure import double_anchor

    dc = _double_crossing(links)
    arm, x, qa, qb, edges, d, theta = dc.arm, dc.x, dc.qa, dc.qb, dc.edges, dc.d, dc.theta
    links, cv, ka, kb = dc.links, dc.cv, dc.ka, dc.kb
    pairs = double_crossing_pairs(arm, x, qa, qb, edges)
    for side, r in (("inner", d * (1 - 1e-2)), ("outer", d * (1 + 1e-2))):
        anchor = double_anchor(links, cv, ka, kb, outer=side == "outer")
        lobes = sorted(pairs[side]["b" if anchor == ka else "a"])
        q_anchor = qa if anchor == ka else qb
        xr = r * np.array([np.cos(theta), np.sin(theta)])
        found = []
        for m in numeric_manifolds(arm, xr, np.random.default_rng(5), samples=48):
            q = m.q[:-1]
            gap = torus_distance(arm, q, q_anchor)
            pieces = [q]
            near = np.flatnonzero(gap < 0.25 * gap.max())
            runs = np.split(near, np.flatnonzero(np.diff(near) > 1) + 1)
            if len(runs) > 1 and runs[0][0] == 0 and runs[-1][-1] == len(q) - 1:
                runs = [np.concatenate([runs[-1], runs[0]])] + runs[1:-1]  # wraps round
            cuts = sorted(int(run[np.argmin(gap[run])]) for run in runs)
            if len(cuts) == 2:  # a lone manifold: two passages by the anchor
                pieces = [q[cuts[0]:cuts[1]], np.vstack([q[cuts[1]:], q[:cuts[0]]])]
            for piece in pieces:
                away = piece[torus_distance(arm, piece, q_anchor) > 0.3 * gap.max()][::3]
                near_edge = {int(np.argmin([torus_distance(arm, e.q, p).min() for e in edges]))
                             for p in away}
                found.append(tuple(sorted(near_edge)))
        assert sorted(found) == lobes, side
