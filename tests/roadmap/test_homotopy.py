"""Connection paths (Section 4.2) and signed crossing counts."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics.selfmotion import torus_distance, trace_batch
from pipeline.roadmap import homotopy
from pipeline.roadmap.structure import singular_configuration

from ..conftest import solution_space


@pytest.mark.parametrize("name", ["task2", "task3", "general"])
def test_connection_paths_satisfy_task_and_constraint_and_reach_singularities(name):
    task, space = solution_space(name)
    arm = task.robot
    st = space.structure
    assert space.connections, "every shipped task but task1 has a C sub-task"
    for k, conns in space.connections.items():
        s = st.subtasks[k]
        for c in conns:
            x = task.path.x(c.t)
            assert np.abs(arm.fk(c.q) - x).max() < 1e-10
            assert np.abs(homotopy.constraint_value(arm, s.constraint, c.q)).max() < 1e-10
            assert homotopy.constraint_alignment(arm, s.constraint, c.q).min() > 1 - 1e-10
            # continuous in the covering space (no 2π jumps)
            assert np.abs(np.diff(c.q, axis=0)).max() < 0.5
            for end, t in ((s.start, s.t0), (s.end, s.t1)):
                xe = task.path.x(t)
                q_s = singular_configuration(st.coregular[end.coregular],
                                             float(np.arctan2(xe[1], xe[0])))
                qi = c.q[0] if t == s.t0 else c.q[-1]
                assert torus_distance(arm, qi, q_s) < 1e-6
        # the two solutions are distinct inside the sub-task and meet at both ends
        gap = torus_distance(arm, conns[0].q, conns[1].q)
        assert gap[len(gap) // 2] > 1e-2
        assert gap[0] < 1e-6 and gap[-1] < 1e-6


def _path_beside(arm, task, conn, t, delta):
    """Joint path at signed arc length δ(t) from a connection path along the self-motion."""
    q_c = np.array([np.interp(t, conn.t, conn.q[:, j]) for j in range(3)]).T
    x = task.path.x(t)
    from pipeline.kinematics.selfmotion import newton_project
    q_c, _ = newton_project(arm, x, q_c)
    n = arm.null_vector(q_c) * np.sign(delta)[:, None]
    traced = trace_batch(arm, x, q_c, n, step=0.002, max_length=np.abs(delta))
    return np.array([tr[1][-1] for tr in traced])


@pytest.fixture(scope="module")
def c2_setting():
    task, space = solution_space("task2")
    s = space.structure.subtasks[1]
    assert s.type_name == "C2"
    conn = space.connections[1][0]
    t = np.linspace(s.t0 + 0.25 * (s.t1 - s.t0), s.t0 + 0.75 * (s.t1 - s.t0), 61)
    return task, s, conn, t


def test_crossing_in_plus_n_direction_counts_plus_one(c2_setting):
    task, s, conn, t = c2_setting
    arm = task.robot
    u = (t - t[0]) / (t[-1] - t[0])
    q = _path_beside(arm, task, conn, t, -0.05 + 0.1 * u)  # from −n side to +n side
    ev = homotopy.find_crossings(arm, s.constraint, t, q)
    assert [(e.solution, e.sign) for e in ev] == [(conn.solution, 1)]
    q = _path_beside(arm, task, conn, t, 0.05 - 0.1 * u)
    ev = homotopy.find_crossings(arm, s.constraint, t, q)
    assert [(e.solution, e.sign) for e in ev] == [(conn.solution, -1)]


def test_crossing_and_coming_back_nets_zero(c2_setting):
    task, s, conn, t = c2_setting
    arm = task.robot
    u = (t - t[0]) / (t[-1] - t[0])
    q = _path_beside(arm, task, conn, t, 0.05 - 0.1 * np.sin(np.pi * u))
    ev = homotopy.find_crossings(arm, s.constraint, t, q)
    assert len(ev) == 2
    assert homotopy.net_crossings(ev)[conn.solution] == 0


def test_crossing_count_invariant_under_resampling(c2_setting):
    task, s, conn, t = c2_setting
    arm = task.robot
    fine = np.linspace(t[0], t[-1], 241)
    for tt in (t, fine):
        u = (tt - tt[0]) / (tt[-1] - tt[0])
        q = _path_beside(arm, task, conn, tt, 0.05 - 0.1 * np.sin(np.pi * u) ** 2 * 1.0)
        ev = homotopy.find_crossings(arm, s.constraint, tt, q)
        assert len(ev) == 2
        assert [e.sign for e in ev] == [-1, 1]


def test_other_collinear_set_is_not_a_crossing(c2_setting):
    """q3 = 0 is collinear too, but only q3 = π is the connection path of this sheet."""
    task, s, conn, t = c2_setting
    arm = task.robot
    q = np.tile(conn.q[len(conn.q) // 2], (5, 1))
    q[:, 2] = np.linspace(-0.2, 0.2, 5)  # passes q3 = 0 (not on the task, but g changes sign)
    assert homotopy.find_crossings(arm, s.constraint, np.linspace(0, 1, 5), q) == []
