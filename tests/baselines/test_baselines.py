"""The multi-start baseline of Section 7.3."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from pipeline.baselines.multistart import multistart, start_configurations
from pipeline.deform.segments import deform_params
from pipeline.kinematics.selfmotion import nearest_on_many
from tests.conftest import optimized, solution_space


def test_starts_are_equally_spaced_on_the_start_manifolds():
    task, space = solution_space("general")
    q = start_configurations(space, 10)
    assert q.shape == (10, 3)
    assert np.abs(task.robot.fk(q) - task.path.x(0.0)).max() < 1e-9
    nodes = space.layer_nodes(0)
    assert len(nodes) == 1  # general.yaml starts in a one-manifold sheet
    psi, dist = nearest_on_many(task.robot, nodes[0], q)
    assert dist.max() < 1e-6
    assert np.allclose(psi, (np.arange(10) + 0.5) * nodes[0].length / 10, atol=1e-6)


@pytest.fixture(scope="module")
def task2_multistart():
    task, space = solution_space("task2")
    with threadpool_limits(1):
        return multistart(task, space, 8, deform_params(task.params.deform),
                          task.params.optimize)


@pytest.mark.slow
def test_multistart_optima_are_local_optima_no_cheaper_than_bb(task2_multistart):
    task, _ = solution_space("task2")
    res = task2_multistart
    assert len(res.starts) == 8 and res.optima
    for s in res.starts:
        assert s.status == "ok" and s.result is not None
        assert s.result.cost <= s.initial_cost * (1 + 1e-9)  # deformation only lowers G
        assert s.result.task_error <= task.params.deform.task_tol
    costs = [o.cost for o in res.optima]
    assert costs == sorted(costs)
    assert sum(len(o.starts) for o in res.optima) == 8
    # bb's search is global: no multi-start optimum may beat it
    assert res.best.cost >= optimized("task2").best.cost * (1 - 1e-6)


def test_grid_dp_is_the_exact_minimum_over_its_grid():
    """Brute force over every grid path of a tiny grid equals the DP."""
    import itertools

    from pipeline.baselines.grid_dp import grid_dp
    from pipeline.kinematics.selfmotion import analytic_configurations, wrap

    task, _ = solution_space("task1")
    robot, path = task.robot, task.path
    T, N = 3, 5
    res = grid_dp(robot, path, steps=T, phi_samples=N)
    t = np.linspace(0, 1, T + 1)
    phi = 2 * np.pi * np.arange(N) / N
    Q = [analytic_configurations(robot.links, path.x(tk), phi).reshape(-1, 3) for tk in t]
    Q = [q[~np.isnan(q[:, 0])] for q in Q]
    best = np.inf
    for combo in itertools.product(*[range(len(q)) for q in Q]):
        qs = np.array([Q[k][i] for k, i in enumerate(combo)])
        d = wrap(np.diff(qs, axis=0))
        best = min(best, float(np.sum(0.5 * np.einsum("ni,ij,nj->n", d, robot.W, d))) * T)
    assert res.cost == pytest.approx(best, rel=1e-12)
    assert np.abs(robot.fk(res.q) - path.x(res.t)).max() < 1e-9  # on the task at grid times
    d = np.diff(res.q, axis=0)
    assert float(np.sum(0.5 * np.einsum("ni,ij,nj->n", d, robot.W, d))) * T == pytest.approx(
        res.cost, rel=1e-12)  # the unwrapped path has the DP's cost


def test_grid_dp_approaches_bb_from_above_as_angle_resolution_grows():
    """Staircasing: with Δφ/Δt large the DP overestimates; refining φ brings it down to bb's
    optimum, which no grid path beats (Task 1: bb 0.04406)."""
    from pipeline.baselines.grid_dp import grid_dp

    task, _ = solution_space("task1")
    bb = optimized("task1").best.cost
    coarse = grid_dp(task.robot, task.path, steps=25, phi_samples=180).cost
    fine = grid_dp(task.robot, task.path, steps=25, phi_samples=720).cost
    assert bb <= fine * (1 + 1e-3) and fine < coarse
    assert fine < 1.05 * bb
