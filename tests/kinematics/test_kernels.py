"""The compiled planar-3R kernels against the numpy code they replace (same formulas, so the
results must agree to rounding), and the robots that do not take them."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics import kernels, selfmotion
from pipeline.model.robots import PlanarArm, paper_arm


@pytest.fixture
def numpy_only(monkeypatch):
    """Run the numpy path for every robot."""
    monkeypatch.setattr(kernels, "arm_arrays", lambda robot: None)


ARMS = [paper_arm(), PlanarArm(np.array([0.5, 0.3, 0.35]), W=np.diag([2.0, 1.0, 0.3])),
        PlanarArm(np.array([0.4, 0.4, 0.2]),
                  W=np.array([[1.0, 0.2, 0.0], [0.2, 0.8, 0.1], [0.0, 0.1, 0.5]]))]


def _reachable(arm: PlanarArm, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 3))
    return q, arm.fk(q)


@pytest.mark.parametrize("arm", ARMS, ids=["paper", "diag", "full-W"])
def test_newton_projection_agrees_with_numpy(arm, monkeypatch):
    q, x = _reachable(arm, 400, 1)
    start = q + np.random.default_rng(2).normal(0.0, 0.05, q.shape)
    fast, e_fast = selfmotion.newton_project(arm, x, start, tol=1e-12)
    monkeypatch.setattr(kernels, "arm_arrays", lambda robot: None)
    slow, e_slow = selfmotion.newton_project(arm, x, start, tol=1e-12)
    assert np.all(e_fast <= 1e-12) and np.all(e_slow <= 1e-12)
    assert np.abs(fast - slow).max() < 1e-9
    assert np.abs(start - selfmotion.newton_project(arm, x, start)[0]).max() > 1e-3  # it moved


def test_newton_projection_keeps_the_shape_of_its_input():
    arm = paper_arm()
    q = np.zeros((2, 5, 3)) + [0.3, 0.5, -0.4]
    x = arm.fk(q) + 0.01
    out, err = selfmotion.newton_project(arm, x, q)
    assert out.shape == q.shape and err.shape == (2, 5)
    assert np.abs(arm.fk(out) - x).max() < 1e-12


@pytest.mark.parametrize("arm", ARMS, ids=["paper", "diag", "full-W"])
def test_trace_agrees_with_numpy(arm, monkeypatch):
    q, x = _reachable(arm, 200, 3)
    n0 = arm.null_vector(q)
    fast = selfmotion.trace_fixed(arm, x, q, n0, step=0.04, length=1.0, tol=1e-12)
    monkeypatch.setattr(kernels, "arm_arrays", lambda robot: None)
    slow = selfmotion.trace_fixed(arm, x, q, n0, step=0.04, length=1.0, tol=1e-12)
    for a, b in zip(fast, slow, strict=True):
        assert a.shape == b.shape
        assert np.nanmax(np.abs(a - b)) < 1e-9
    ps, qs, tang = fast
    assert np.median(np.abs(ps[:, -1] - 1.0)) < 1e-4  # chords of steps 1.0 long in all
    assert np.abs(arm.fk(qs) - x[:, None]).max() < 1e-11  # every sample on the task
    assert np.allclose(np.einsum("nsi,ij,nsj->ns", tang, arm.W, tang), 1.0)


def test_only_a_three_link_planar_arm_takes_the_kernels():
    assert kernels.arm_arrays(paper_arm()) is not None
    assert kernels.arm_arrays(PlanarArm(np.array([0.3, 0.3, 0.2, 0.1]))) is None

    class Shifted(PlanarArm):  # a subclass may change its kinematics
        pass

    assert kernels.arm_arrays(Shifted(np.array([0.4, 0.3, 0.2]))) is None


@pytest.mark.parametrize("arm", ARMS, ids=["paper", "diag", "full-W"])
@pytest.mark.parametrize("with_preferred", [False, True])
def test_resolved_rates_agree_with_numpy(arm, with_preferred, monkeypatch):
    from pipeline.kinematics.planner import qdot
    from pipeline.model.task import TaskPath

    path = TaskPath(np.array([[0.5, 0.1], [0.3, 0.4], [-0.1, 0.5]]))
    rng = np.random.default_rng(4)
    q = rng.uniform(-np.pi, np.pi, (300, 3))
    t = rng.uniform(0.0, 1.0, 300)
    pref = rng.normal(size=(300, 3)) if with_preferred else None
    fast = qdot(arm, path, q, t, pref, sign=-1.0)
    monkeypatch.setattr(kernels, "arm_arrays", lambda robot: None)
    slow = qdot(arm, path, q, t, pref, sign=-1.0)
    scale = np.abs(slow).max(axis=1)
    assert np.all(np.abs(fast - slow).max(axis=1) <= 1e-9 * np.maximum(scale, 1.0))
    assert np.abs(np.einsum("nij,nj->ni", arm.jacobian(q), fast) + path.xdot(t)).max() < 1e-8


@pytest.mark.parametrize("closed", [True, False], ids=["manifold", "open-path"])
def test_nearest_point_agrees_with_numpy(closed):
    arm = paper_arm()
    x = np.array([0.45, 0.2])
    seed = selfmotion.analytic_configurations(arm.links, x, np.array([0.3]))[0, 0]
    (path,) = selfmotion.trace_manifolds(arm, x, seed, step=0.02)
    if not closed:  # an open stretch of it, as a bifurcation branch is
        keep = slice(5, len(path.psi) // 2)
        path = selfmotion.SelfMotionPath(path.t, x, path.psi[keep] - path.psi[keep][0],
                                         path.q[keep], path.tangent[keep], "branch")
    rng = np.random.default_rng(5)
    q = path.at(rng.uniform(-0.1, path.length + 0.1, 60)) + rng.normal(0, 0.02, (60, 3))
    q[::7] += 2 * np.pi  # another 2π image
    fast = selfmotion.nearest_on_many(arm, path, q)
    slow = selfmotion._nearest_numpy(arm, path, q, 4)
    assert np.abs(fast[0] - slow[0]).max() < 1e-9
    assert np.abs(fast[1] - slow[1]).max() < 1e-12
    assert np.all(fast[1] < 0.1)  # every row found its stretch of the path


@pytest.mark.parametrize("curvature", [False, True])
def test_frame_evaluation_agrees_with_numpy(curvature):
    from pipeline.deform.spline import _Frame

    rng = np.random.default_rng(6)
    k, S = 40, 25
    u = np.sort(rng.uniform(-1, 1, (k, S)), axis=1)
    u[:, 0], u[:, -1] = -1.0, 1.0
    fr = _Frame(u, rng.normal(size=(k, S, 3)), rng.normal(size=(k, S, 3)), -np.ones(k),
                np.ones(k))
    at = rng.uniform(-1.2, 1.2, k)  # beyond the grid too: both extrapolate the end cells
    fast, slow = fr.eval(at, curvature), fr.eval_numpy(at, curvature)
    assert len(fast) == len(slow) == (3 if curvature else 2)
    for a, b in zip(fast, slow, strict=True):
        assert np.abs(a - b).max() <= 1e-9 * max(1.0, np.abs(b).max())


def test_exactly_singular_configurations_give_nan_not_an_exception():
    """A zero determinant divides by zero: numpy's rule (inf/NaN), as the numpy code had,
    never a ZeroDivisionError (the bifurcation points are exactly such configurations)."""
    from pipeline.kinematics.planner import qdot
    from pipeline.model.task import TaskPath

    arm = paper_arm()
    path = TaskPath(np.array([[0.5, 0.1], [0.3, 0.4]]))
    singular = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, np.pi], [0.0, np.pi, 0.0]])
    v = qdot(arm, path, singular, np.full(3, 0.5), np.ones((3, 3)))
    assert v.shape == (3, 3)
    q, err = selfmotion.newton_project(arm, path.x(np.full(3, 0.5)), singular)
    assert q.shape == (3, 3) and err.shape == (3,)
    fr_q = np.zeros((1, 3, 3))
    from pipeline.deform.spline import _Frame
    fr = _Frame(np.zeros((1, 3)), fr_q, fr_q.copy(), np.zeros(1), np.zeros(1))  # h = 0
    assert np.all(~np.isfinite(fr.eval(np.zeros(1))[1]) | (fr.eval(np.zeros(1))[1] == 0))
