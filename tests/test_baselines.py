"""The multi-start baseline of Section 7.3."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from pipeline.baselines import multistart, start_configurations
from pipeline.segments import deform_params
from pipeline.selfmotion import nearest_on_many

from .conftest import optimized, solution_space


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
        return multistart(task, space, 8, deform_params(task.params["deform"]),
                          task.params["optimize"])


def test_multistart_optima_are_local_optima_no_cheaper_than_bb(task2_multistart):
    task, _ = solution_space("task2")
    res = task2_multistart
    assert len(res.starts) == 8 and res.optima
    for s in res.starts:
        assert s.status == "ok" and s.result is not None
        assert s.result.cost <= s.initial_cost * (1 + 1e-9)  # deformation only lowers G
        assert s.result.task_error <= task.params["deform"].task_tol
    costs = [o.cost for o in res.optima]
    assert costs == sorted(costs)
    assert sum(len(o.starts) for o in res.optima) == 8
    # bb's search is global: no multi-start optimum may beat it
    assert res.best.cost >= optimized("task2").best.cost * (1 - 1e-6)
