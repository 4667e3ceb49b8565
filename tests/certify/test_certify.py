"""The certified lower bound: below every path the project produces, every such path inside
the tube, levels never lowering the bound, the compiled pair loop equal to a brute-force
evaluation, and random planner paths never beating it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.interpolate import CubicHermiteSpline

from pipeline.baselines.multistart import multistart
from pipeline.certify.bound import (
    DIST_SAFETY,
    IMAGE_OFFSETS,
    Metric,
    Prepared,
    _candidate_pairs,
    _pair_tangents,
    certify,
    path_in_tube,
)
from pipeline.certify.cells import TWO_PI, cover
from pipeline.deform.segments import deform_params
from pipeline.kinematics.jointpath import cost as hermite_cost
from pipeline.kinematics.planner import SingularityError, qdot, resolve
from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.errors import InputError
from pipeline.model.params import CertifyParams
from pipeline.model.robots import paper_arm
from pipeline.model.task import TaskPath, load_task
from tests.conftest import optimized, solution_space, task_file

COARSE = CertifyParams(max_levels=3, time_budget_s=1e9)


def _multistart_paths(name: str, n: int):
    task, space = solution_space(name)
    res = multistart(task, space, n, deform_params(task.params.deform),
                     task.params.optimize)
    return [(o.cost, o.result.spline()) for o in res.optima]


def _check_paths(task, paths, params=COARSE, within=0.2):
    """One certificate pruned at the costliest path within ``within`` of the cheapest: every
    such path must lie in its tube at every grid time, and every path costs at least the
    bound."""
    cheapest = min(c for c, _ in paths)
    near = [(c, q) for c, q in paths if c <= cheapest * (1 + within)]
    upper = max(c for c, _ in near) * (1 + 1e-9)
    cert = certify(task.robot, task.path, upper, params)
    assert cert.lower_bound <= cheapest * (1 + 1e-9)
    for c, q_of_t in near:
        inside, _ = path_in_tube(cert, task.robot, task.path, q_of_t)
        assert inside.all(), f"a path of cost {c:.6f} leaves the tube at " \
                             f"t = {np.array([L.t for L in cert.layers])[~inside]}"
    # the tube was pruned (else containment would be vacuous)
    assert any(r.survivors < r.cells for r in cert.levels)
    return cert


@pytest.mark.parametrize("name", ["task1", "task2",
                                  pytest.param("task3", marks=pytest.mark.slow)])
def test_bound_is_below_every_deformed_and_multistart_optimum(name):
    task = load_task(task_file(name))
    res = optimized(name)
    paths = [(d.cost, d.spline()) for d in res.complete()]
    paths += _multistart_paths(name, 12)
    assert len(paths) >= 2
    _check_paths(task, paths)


@pytest.mark.slow
def test_bound_is_below_every_multistart_optimum_of_the_general_task():
    task = load_task(task_file("general"))
    paths = _multistart_paths("general", 8)
    assert paths
    _check_paths(task, paths, replace(COARSE, max_levels=2))


def test_certificate_of_task1_reaches_the_gap_and_encloses_only_the_best_basin():
    task = load_task(task_file("task1"))
    best = optimized("task1").best
    cert = certify(task.robot, task.path, best.cost, CertifyParams(),
                   best_q=best.spline())
    assert cert.stop_reason == "gap" and cert.gap <= 0.005
    assert 0 < cert.lower_bound <= best.cost
    assert cert.best_inside.all()
    assert cert.tube_contains_only_best is True


@pytest.mark.parametrize("name", ["task1", "task3"])
def test_refinement_never_lowers_the_bound(name):
    """Space levels (cells split) and time levels (steps doubled) alike."""
    task = load_task(task_file(name))
    best = optimized(name).best
    cert = certify(task.robot, task.path, best.cost,
                   CertifyParams(gap=1e-5, max_levels=6, time_budget_s=1e9, time_factor=100.0),
                   best_q=best.spline())
    kinds = {r.kind for r in cert.levels}
    assert {"space", "time"} <= kinds, kinds
    raw = np.array([r.raw_bound for r in cert.levels])
    assert np.all(np.diff(raw) >= -1e-12 * abs(raw).max()), raw
    assert raw[-1] > raw[0]


def test_pair_kernel_equals_brute_force_over_all_pairs_and_images():
    arm = paper_arm()
    task = load_task(task_file("task1"))
    metric = Metric.of(arm.W)
    a = Prepared.of(cover(arm.links, metric.W_phi, task.path.x(0.5), width=0.2,
                          eps_target=2e-3), metric)
    b = Prepared.of(cover(arm.links, metric.W_phi, task.path.x(0.53), width=0.2,
                          eps_target=2e-3), metric)
    rng = np.random.default_rng(0)
    m = rng.uniform(0, 0.02, len(a.cells))
    g = rng.uniform(-0.01, 0.01, len(a.cells))
    dt, upper = 0.03, 0.044
    floor = np.maximum(m - np.abs(g), 0)
    rest = np.zeros(len(b.cells))
    ai, bi = _candidate_pairs(a, b, np.ones(len(a.cells), bool), floor, rest, dt, upper, metric)
    lo, hi = np.full(len(b.cells), np.inf), np.full(len(b.cells), np.inf)
    _pair_tangents(ai, bi, a.centre, 0.5 * (a.p + a.q), 0.5 * (a.q - a.p), a.cells.eps,
                   a.extent, m, g, floor, b.centre, 0.5 * (b.p + b.q), 0.5 * (b.q - b.p),
                   b.cells.eps, b.extent, rest, metric.R, metric.sqrt_lmin, dt, upper,
                   IMAGE_OFFSETS, lo, hi)
    # brute force: every pair, the nearest image and its 26 neighbours
    ua, ub = 0.5 * (a.q - a.p), 0.5 * (b.q - b.p)
    oa, ob = 0.5 * (a.p + a.q), 0.5 * (b.p + b.q)
    lb = np.linalg.norm(ub, axis=1)
    lo2, hi2 = np.full(len(b.cells), np.inf), np.full(len(b.cells), np.inf)
    for i in range(len(a.cells)):
        k = np.round((b.centre - a.centre[i]) / TWO_PI)
        la = np.linalg.norm(ua[i])
        eps = a.cells.eps[i] + b.cells.eps
        for off in np.vstack([np.zeros(3), IMAGE_OFFSETS]):
            w = ob - oa[i] - (TWO_PI * (k + off)) @ metric.R.T
            wn = np.linalg.norm(w, axis=1)
            ok = floor[i] + 0.5 * np.maximum(wn - la - lb - eps - DIST_SAFETY, 0) ** 2 / dt \
                < upper
            lam = np.clip(((w * ua[i]).sum(1) - dt * g[i]) / max(la * la, 1e-300), -1, 1)
            r = w - lam[:, None] * ua[i]
            f0 = m[i] + g[i] * lam + (0.5 * (r * r).sum(1)
                                      - (eps + DIST_SAFETY) * (wn + la + lb + DIST_SAFETY)) / dt
            f1 = (r * ub).sum(1) / dt
            lo2 = np.where(ok, np.minimum(lo2, f0 - f1), lo2)
            hi2 = np.where(ok, np.minimum(hi2, f0 + f1), hi2)
    assert np.isfinite(lo2).sum() > 10
    assert np.array_equal(np.isfinite(lo), np.isfinite(lo2))
    fin = np.isfinite(lo2)
    assert np.allclose(lo[fin], lo2[fin], rtol=0, atol=1e-12)
    assert np.allclose(hi[fin], hi2[fin], rtol=0, atol=1e-12)


ARM = paper_arm()


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.floats(0.25, 0.8), st.floats(-np.pi, np.pi),
       st.lists(st.tuples(st.floats(0.05, 0.25), st.floats(-np.pi, np.pi)), min_size=1,
                max_size=2),
       st.floats(-np.pi, np.pi), st.integers(0, 1))
def test_bound_is_below_random_planner_paths(r0, a0, hops, phi3, branch):
    """Random short tasks (a start point and one or two hops of 0.05–0.25): the weighted
    minimum-norm path from a random start (the instantaneous planner, eq. 2) costs at least
    the bound and stays in the tube."""
    xy = [np.array([r0 * np.cos(a0), r0 * np.sin(a0)])]
    for length, angle in hops:
        xy.append(xy[-1] + length * np.array([np.cos(angle), np.sin(angle)]))
    xy = np.array(xy)
    assume(np.all(np.linalg.norm(xy, axis=1) < 0.95))
    path = TaskPath(xy)
    q0 = analytic_configurations(ARM.links, path.x(0.0), np.array([phi3]))[0, branch]
    assume(not np.isnan(q0).any())
    try:
        res = resolve(ARM, path, q0[None], 0.0, 1.0, steps=300)
    except SingularityError:
        assume(False)
    t, q = res.t[0], res.q[0]
    v = qdot(ARM, path, q, t)
    c = hermite_cost(t, q, v, ARM.W)
    assume(c < 5.0)  # near-singular planner paths cost arbitrarily much; nothing to test
    cert = certify(ARM, path, c * (1 + 1e-6), CertifyParams(max_levels=2, time_budget_s=1e9,
                                                            steps=16))
    assert cert.lower_bound <= c * (1 + 1e-6)
    inside, _ = path_in_tube(cert, ARM, path, CubicHermiteSpline(t, q, v))
    assert inside.all()


def test_too_coarse_a_time_grid_is_refused():
    """An input error naming the parameter to raise (one line, exit 2), not a ValueError."""
    task = load_task(task_file("general"))
    with pytest.raises(InputError) as info:
        certify(task.robot, task.path, 1e4, CertifyParams(steps=2, max_steps=4, max_levels=1))
    err = info.value
    assert err.field == "params.certify.max_steps" and err.exit_code == 2
    assert "too coarse" in err.message and "raise it (now 4)" in err.message
    assert "\n" not in str(err)


def test_a_level_too_big_for_memory_ends_the_certificate_with_the_last_bound(monkeypatch):
    """The cell cap (2,000,000 per layer) used to escape as MemoryError and crash `bb run`
    (the campaign's on-circle seed 9); now the certificate stops there, and the bound it had
    proved still holds."""
    from pipeline.certify import bound

    task = load_task(task_file("task1"))
    best = optimized("task1").best
    real, calls = bound._next_cells, []

    def capped(*args, **kwargs):
        calls.append(1)
        if len(calls) >= 3:
            raise MemoryError("more than 2000000 cells needed at x = [0 0]")
        return real(*args, **kwargs)

    monkeypatch.setattr(bound, "_next_cells", capped)
    cert = certify(task.robot, task.path, best.cost, replace(COARSE, max_levels=6),
                   best_q=best.spline())
    assert cert.stop_reason == "cell_limit" and len(cert.levels) == 3
    assert cert.lower_bound == cert.levels[-1].certified <= best.cost


def test_the_default_certificate_stops_on_counts_not_on_the_clock(monkeypatch):
    """`bb run`'s verdict must not depend on how busy the machine is.  Under the old 60 s
    default time budget, a clock 20× slower (a loaded machine) stopped task1's certificate
    levels early; now the limits that bind by default are counted (gap, levels, cells), the
    clock is only a 600 s safety net, and the certificate is the same.  A cell budget stops
    it where the count says, with the bound proved so far."""
    from pipeline.certify import bound

    task = load_task(task_file("task1"))
    best = optimized("task1").best
    normal = certify(task.robot, task.path, best.cost, CertifyParams(), best_q=best.spline())
    real = bound.time.perf_counter
    monkeypatch.setattr(bound.time, "perf_counter", lambda: 20.0 * real())
    slow = certify(task.robot, task.path, best.cost, CertifyParams(), best_q=best.spline())
    monkeypatch.setattr(bound.time, "perf_counter", real)
    assert slow.levels[-1].elapsed_s > 60.0  # the old default budget would have stopped it
    assert slow.stop_reason == normal.stop_reason == "gap"
    assert [r.cells for r in slow.levels] == [r.cells for r in normal.levels]
    assert slow.lower_bound == normal.lower_bound

    cells = [r.cells for r in normal.levels]
    budget = cells[0] + cells[1]  # the third level cannot fit after the second
    capped = certify(task.robot, task.path, best.cost, CertifyParams(cell_budget=budget),
                     best_q=best.spline())
    used = [r.cells for r in capped.levels]
    assert capped.stop_reason == "cell_budget" and 1 <= len(used) <= 2
    assert used == cells[:len(used)]  # the same levels, up to where the budget stopped them
    assert sum(used) + CertifyParams().growth * used[-1] > budget
    assert capped.lower_bound == capped.levels[-1].certified <= best.cost


def test_a_stalled_bound_bisects_the_intervals_of_largest_gain_and_their_neighbours():
    """The intervals chosen make up half the gain, largest first, with their neighbours."""
    from pipeline.certify.bound import _worst_midpoints

    t = np.linspace(0.0, 1.0, 6)
    add = _worst_midpoints(t, np.array([0.0, 0.0, 3.0, 0.5, 1.0]))
    assert [len(a) for a in add] == [0, 1, 1, 1, 0] and add[2][0] == pytest.approx(0.5)
    add = _worst_midpoints(t, np.array([1.0, 1.0, 1.0, 1.0, 1.0]))
    assert [len(a) for a in add] == [1, 1, 1, 1, 0]



def _brute_components(prep, metric, tol=1e-9) -> int:
    """All pairs, all 27 nearest images: the tube's pieces the slow, obvious way."""
    from scipy.sparse.csgraph import connected_components

    from pipeline.certify.bound import segment_distance

    n = len(prep.cells)
    offsets = 2 * np.pi * np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1)
                                    for k in (-1, 0, 1)], dtype=float) @ metric.R.T
    a, b, o = (g.ravel() for g in np.meshgrid(np.arange(n), np.arange(n), np.arange(27),
                                             indexing="ij"))
    d = segment_distance(prep.p[a], prep.q[a], prep.p[b] + offsets[o], prep.q[b] + offsets[o])
    touch = (d <= prep.cells.eps[a] + prep.cells.eps[b] + tol).reshape(n, n, 27).any(-1)
    return int(connected_components(touch, directed=False)[0])


@pytest.mark.parametrize("weights", ["diagonal", "full"])
def test_tube_pieces_match_brute_force_across_the_2pi_seam(weights):
    """The k-d tree count equals the all-pairs, all-images count on random capsules that
    straddle φ = 0 ≡ 2π (the all-pairs version used to move a seam neighbour the wrong way
    and count one piece as two)."""
    from pipeline.certify.bound import Metric, Prepared, tube_components
    from pipeline.certify.cells import Cells

    rng = np.random.default_rng(7)
    W = np.diag([1.0, 0.36, 0.07]) if weights == "diagonal" else \
        np.array([[1.0, 0.2, 0.05], [0.2, 0.5, 0.1], [0.05, 0.1, 0.2]])
    metric = Metric.of(W)
    for trial in range(6):
        n = 40
        start = rng.uniform(-0.4, 0.4, (n, 3)) + np.where(rng.random((n, 1)) < 0.5, 0, 2 * np.pi)
        end = start + rng.normal(0, 0.15, (n, 3))
        z = np.zeros(n)
        cells = Cells(z.astype(int), z.astype(int), z, z, z, z, start, end,
                      rng.uniform(0.01, 0.12, n), np.zeros((n, 3)), np.zeros((n, 3)),
                      np.zeros((n, 2)))
        prep = Prepared.of(cells, metric)
        assert tube_components(prep, metric) == _brute_components(prep, metric), trial
        # a few large cells (boxes round singular configurations) among small ones: they
        # search with their own radius, the rest with the small ones' (on-circle seed 13 of
        # the campaign asked for 8 GiB of candidate pairs when one radius set them all)
        eps = cells.eps.copy()
        eps[rng.choice(n, 2, replace=False)] = rng.uniform(0.5, 1.5, 2)
        big = Cells(z.astype(int), z.astype(int), z, z, z, z, start, end, eps,
                    np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 2)))
        prep = Prepared.of(big, metric)
        assert tube_components(prep, metric) == _brute_components(prep, metric), trial
