"""Step 2: the configuration roadmap — coverage, measured classes, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.plan.initial_paths import plan_network, sample_nodes
from pipeline.roadmap.classify import classify
from pipeline.store.executors import make_executor

from ..conftest import network, solution_space


def test_samples_span_each_node_with_two_near_the_bounds():
    _, space = solution_space("task3")
    samples = sample_nodes(space, 5, 0.01)
    for key, (psi, _q) in samples.items():
        node = space.nodes[key]
        assert len(psi) == 5
        assert np.allclose(np.diff(psi), np.diff(psi)[0])
        if not node.closed:
            assert psi[0] == pytest.approx(0.01 * node.length)
            assert psi[-1] == pytest.approx(0.99 * node.length)


@pytest.mark.parametrize("name", ["task2", "task3"])
def test_full_coverage_and_every_valid_path_is_accurate(name):
    task, space = solution_space(name)
    net = network(name)
    assert all(c == t for c, t in net.coverage.values()), net.uncovered
    valid = net.valid_paths()
    assert valid
    for p in valid:
        assert p.task_error < 1e-9
        assert p.measured.edge == p.edge is not None
        assert np.linalg.norm(task.robot.fk(p.q) - task.path.x(p.t), axis=1).max() < 1e-11


def test_task2_has_paths_in_all_six_classes_of_its_c2_subtask():
    net = network("task2")
    edges = {p.edge for p in net.valid_paths(1)}
    assert edges == {1, 2, 3, 4, 5, 6}


def test_task3_three_classes_of_fig13_from_one_start_configuration():
    """Direct, across A and across B, all from the middle sample of start branch a."""
    _, space = solution_space("task3")
    net = network("task3")
    from_mid = [p for p in net.valid_paths(0)
                if p.attempt.start_node == 0 and p.attempt.start_sample == 1]
    labels = {p.measured.label for p in from_mid}
    assert {"S_a,T_a", "S_a,A+,T_b", "S_a,B-,T_b"} <= labels
    q0 = {tuple(np.round(p.q[0], 12)) for p in from_mid}
    assert len(q0) == 1  # one and the same start configuration


def test_stored_label_is_the_measured_one():
    """Re-measuring a stored path (more densely resampled) gives its filed class."""
    task, space = solution_space("task3")
    net = network("task3")
    for p in net.valid_paths()[::7]:
        m = classify(task.robot, space, p.attempt.subtask, p.t, p.q)
        assert m.edge == p.edge
        from pipeline.kinematics.jointpath import hermite
        tt = np.linspace(p.t[0], p.t[-1], 4 * len(p.t))
        m2 = classify(task.robot, space, p.attempt.subtask, tt, hermite(p.t, p.q, p.qdot)(tt))
        assert (m2.h_A, m2.h_B, m2.edge) == (m.h_A, m.h_B, m.edge)


def test_failures_carry_reasons_and_are_never_valid():
    net = network("task3")
    failed = [p for p in net.paths if not p.valid]
    assert failed  # the paper's planner does fail on far-apart pairs (Section 7.2.3)
    for p in failed:
        assert p.reason
        assert p.edge is None or p.status == "inaccurate"


def test_results_do_not_depend_on_the_executor():
    task, space = solution_space("task2")
    serial = network("task2")
    ex = make_executor("processes", 2)
    try:
        par = plan_network(task, space, task.params.plan, executor=ex)
    finally:
        ex.close()
    assert len(par.paths) == len(serial.paths)
    for a, b in zip(serial.paths, par.paths, strict=True):
        assert a.status == b.status and a.edge == b.edge
        if a.t is not None:
            assert np.array_equal(a.q, b.q) and a.cost == b.cost
