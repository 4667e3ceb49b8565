"""Instantaneous resolution (eq. 2) and the bi-directional planner (eqs. 9–11)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics import jointpath
from pipeline.kinematics.planner import SingularityError, bidirectional, qdot, resolve, scaling
from pipeline.kinematics.selfmotion import analytic_configurations, wrap
from pipeline.model.robots import paper_arm
from pipeline.model.task import TaskPath

from ..conftest import solution_space


def test_scaling_is_a_clamped_cubic():
    u = np.linspace(0, 1, 101)
    s = scaling(u)
    assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0)
    h = 1e-6
    assert abs((scaling(h) - scaling(0)) / h) < 1e-5
    assert abs((scaling(1) - scaling(1 - h)) / h) < 1e-5


def test_resolution_holds_the_task_and_uses_min_norm_velocity():
    arm = paper_arm()
    path = TaskPath(np.array([[0.6, 0.1], [0.45, 0.3], [0.2, 0.5]]))
    q0 = analytic_configurations(arm.links, path.x(0.0), np.array([0.4]))[0, 0]
    res = resolve(arm, path, q0, 0.0, 1.0, steps=200)
    assert res.task_error[0] < 1e-12
    v = qdot(arm, path, res.q[0], res.t[0])
    # min-norm: velocity W-orthogonal to the self-motion (null space)
    n = arm.null_vector(res.q[0])
    assert np.abs(np.einsum("ni,ij,nj->n", v, arm.W, n)).max() < 1e-12
    # and the Hermite interpolant of the samples holds the task between them too
    t, q, vv = jointpath.densify(arm, path, res.t[0], res.q[0], v, tol=1e-10)
    assert jointpath.task_error(arm, path, t, q, vv) < 1e-9


def test_resolution_reports_a_singularity_instead_of_garbage():
    arm = paper_arm()
    # head for the outer workspace boundary (fully stretched arm: singular)
    path = TaskPath(np.array([[0.8, 0.0], [0.99999, 0.0]]))
    q0 = analytic_configurations(arm.links, path.x(0.0), np.array([0.3]))[0, 0]
    with pytest.raises(SingularityError, match="singularity"):
        resolve(arm, path, q0, 0.0, 1.0, steps=200, singular_threshold=1e-2)


def test_bidirectional_meets_and_joins_smoothly():
    task, space = solution_space("task2")
    s = space.structure.subtasks[1]
    a = space.nodes[(1, 0)]
    b = space.nodes[(2, space.labels[1].end_perm[0])]
    qa, qb = a.at(0.5 * a.length), b.at(0.5 * b.length)
    plan = bidirectional(task.robot, task.path, qa[None], s.t0, (qa + wrap(qb - qa))[None], s.t1)
    assert plan.status == ["ok"]
    assert plan.gap_q[0] < 1e-3 and plan.gap_qdot[0] < 1e-3
    t, q, v = plan.t[0], plan.q[0], plan.qdot[0]
    # continuous and on the task at every sample, velocities consistent with the task
    assert np.linalg.norm(task.robot.fk(q) - task.path.x(t), axis=1).max() < 1e-12
    J = task.robot.jacobian(q)
    assert np.abs(np.einsum("nij,nj->ni", J, v) - task.path.xdot(t)).max() < 1e-9
    steps = task.robot.w_norm(np.diff(q, axis=0))
    mid = len(t) // 2
    assert steps[mid - 1] < 3 * np.median(steps) and steps[mid] < 3 * np.median(steps)
    # ends are the requested configurations, with the free-boundary (min-norm) velocity
    assert np.allclose(q[0], qa, atol=1e-9)
    n0 = task.robot.null_vector(q[0])
    assert abs(v[0] @ task.robot.W @ n0) < 1e-9


def test_bidirectional_failure_is_reported_not_stored():
    """C2: start on cylinder a, end on cylinder b: no joint path joins them."""
    task, space = solution_space("task2")
    s = space.structure.subtasks[1]
    a = space.nodes[(1, 0)]
    b = space.nodes[(2, space.labels[1].end_perm[1])]  # T_b: the other cylinder
    qa, qb = a.at(0.5 * a.length), b.at(0.5 * b.length)
    plan = bidirectional(task.robot, task.path, qa[None], s.t0, (qa + wrap(qb - qa))[None], s.t1)
    assert plan.status[0] == "no-meet"
    assert "apart" in plan.reason[0]
    assert plan.gap_q[0] > 1e-2
