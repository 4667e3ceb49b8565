"""A 4R pose task whose orientation varies (issue #11): the wrist path, the cost terms φ̇ gᵀq̇
and ½ w₄₄ φ̇² (pipeline.model.pose.Drift) against direct 4R kinematics and a dense quadrature
of the robot's own ½ q̇ᵀ W₄ q̇, the exact gradient, the chord bounds, and the task format."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from pipeline.baselines.grid_dp import grid_dp
from pipeline.certify.bound import chord_cost
from pipeline.deform.spline import SplineCost, interval_costs
from pipeline.kinematics import jointpath
from pipeline.kinematics.selfmotion import newton_project
from pipeline.model.errors import InputError
from pipeline.model.task import WristPath, parse_task

W4 = [[1.5, 0.2, 0.0, 0.1], [0.2, 1.0, 0.1, 0.0], [0.0, 0.1, 0.8, 0.05],
      [0.1, 0.0, 0.05, 0.6]]  # a full SPD matrix: nothing may assume unit or diagonal weights


def _task(weights=None, orientation=(-0.6, 0.0, 0.7, 1.2), **path):
    raw = {"name": "vo", "robot": {"links": [0.4, 0.35, 0.25, 0.1]},
           "path": {"waypoints": [[0.62, -0.10], [0.50, 0.12], [0.30, 0.30], [0.12, 0.42]],
                    "orientation": list(orientation), **path}}
    if weights is not None:
        raw["robot"]["weights"] = weights
    return parse_task(raw)


def _on_task_path(task, n=41, seed=0):
    """Wrist configurations on the task at n uniform times (a random smooth guess, projected)."""
    t = np.linspace(0, 1, n)
    rng = np.random.default_rng(seed)
    guess = np.array([0.3, 1.2, 1.0]) + 0.01 * np.cumsum(rng.normal(size=(n, 3)), axis=0)
    q, _ = newton_project(task.robot, task.path.x(t), guess)
    assert np.abs(task.robot.fk(q) - task.path.x(t)).max() < 1e-10
    return t, q


def test_the_wrist_path_is_the_tool_path_moved_back_along_the_orientation():
    task = _task()
    assert isinstance(task.path, WristPath) and task.pose.varying
    t = np.linspace(0, 1, 101)
    phi = task.pose.phi(t)
    tool = task.path.tool_path.x(t)
    back = tool - 0.1 * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    assert np.abs(task.path.x(t) - back).max() < 1e-15
    # derivatives of the composition, against central differences
    h, ts = 1e-6, np.array([0.13, 0.5, 0.87])
    fd1 = (task.path.x(ts + h) - task.path.x(ts - h)) / (2 * h)
    fd2 = (task.path.xdot(ts + h) - task.path.xdot(ts - h)) / (2 * h)
    assert np.abs(fd1 - task.path.xdot(ts)).max() < 1e-8
    assert np.abs(fd2 - task.path.xddot(ts)).max() < 1e-7
    # the radius extrema: no sampled radius is beyond the extrema found
    r = task.path.radius(np.linspace(0, 1, 20001))
    ext = task.path.radius(task.path.radius_extrema())
    assert r.max() <= ext.max() + 1e-12 and r.min() >= ext.min() - 1e-12


@pytest.mark.parametrize("weights", [None, [1, 1, 1, 1], W4])
def test_the_cost_of_a_wrist_spline_is_the_4r_cost(weights):
    """SplineCost and piecewise_cost with the drift = ∫ ½ q̇ᵀ W₄ q̇ of the robot's four joints
    (q₄ = φ − Σqᵢ), by a dense Simpson rule; the 4R tool meets the tool path and angle."""
    task = _task(weights)
    pose, dr = task.pose, task.path.drift
    t, q = _on_task_path(task)
    q4 = pose.joints(q, t)
    assert np.abs(pose.arm.fk(q4) - task.path.tool_path.x(t)).max() < 1e-10
    assert np.abs(q4.sum(axis=1) - pose.phi(t)).max() < 1e-12
    G, _ = SplineCost(t, task.robot.W, "free", None, dr).value_and_grad(q)
    sp = CubicSpline(t, q, axis=0, bc_type="not-a-knot")
    tt = np.linspace(0, 1, 200001)
    v4 = pose.joint_rates(sp(tt, 1), tt)
    rate = 0.5 * np.einsum("ni,ij,nj->n", v4, pose.arm.W, v4)
    h = tt[1] - tt[0]
    direct = h / 3 * (rate[0] + rate[-1] + 4 * rate[1:-1:2].sum() + 2 * rate[2:-1:2].sum())
    assert G == pytest.approx(direct, rel=1e-9)
    assert jointpath.piecewise_cost(sp.derivative(), t, task.robot.W, dr) == \
        pytest.approx(G, rel=1e-12)
    shares = interval_costs(t, q, task.robot.W, "free", None, dr)
    assert shares.sum() == pytest.approx(G, rel=1e-12)


def test_the_gradient_carries_the_linear_term():
    task = _task(W4)
    t, q = _on_task_path(task, seed=3)
    cost = SplineCost(t, task.robot.W, "free", None, task.path.drift)
    _, grad = cost.value_and_grad(q)
    rng = np.random.default_rng(4)
    for _ in range(5):
        i, j = int(rng.integers(len(t))), int(rng.integers(3))
        e = np.zeros_like(q)
        e[i, j] = 1e-3  # G is quadratic in the nodes: central differences are exact but
        # for rounding, which a larger step keeps small
        fd = (cost.value_and_grad(q + e)[0] - cost.value_and_grad(q - e)[0]) / 2e-3
        assert grad[i, j] == pytest.approx(fd, rel=1e-8, abs=1e-10)


def test_the_drift_completes_the_square():
    """½ q̇ᵀW₃q̇ + φ̇ gᵀq̇ + ½ w₄₄ φ̇² = ½ ‖q̇ − φ̇d‖²_W₃ + ½ c φ̇² pointwise, c ≥ 0; unit
    weights give d = ¼(1, 1, 1), c = ¼."""
    unit = _task([1, 1, 1, 1]).path.drift
    assert np.allclose(unit.d, 0.25) and unit.c == pytest.approx(0.25)
    task = _task(W4)
    dr, W = task.path.drift, task.robot.W
    rng = np.random.default_rng(5)
    t, v = rng.uniform(0, 1, 200), rng.normal(size=(200, 3))
    lhs = jointpath.cost_rate(t, v, W, dr)
    u = v - dr.phidot(t)[:, None] * dr.d
    rhs = 0.5 * np.einsum("ni,ij,nj->n", u, W, u) + 0.5 * dr.c * dr.phidot(t) ** 2
    assert np.abs(lhs - rhs).max() < 1e-12 * np.abs(lhs).max()
    assert dr.c > 0


def test_chord_bounds_stay_below_the_cost_and_the_dp_reports_its_own_path():
    """Jensen with the drift: the shifted chords plus the floor bound the spline's cost from
    below on any grid; the grid DP's reported cost is the chord cost of the path it returns."""
    task = _task([1, 1, 1, 1])
    t, q = _on_task_path(task, seed=6)
    G, _ = SplineCost(t, task.robot.W, "free", None, task.path.drift).value_and_grad(q)
    sp = CubicSpline(t, q, axis=0, bc_type="not-a-knot")
    for n in (5, 20, 80):
        tk = np.linspace(0, 1, n + 1)
        assert chord_cost(tk, sp(tk), task.robot.W, task.path.drift) <= G
    dp = grid_dp(task.robot, task.path, steps=12, phi_samples=180)
    assert dp.cost == pytest.approx(chord_cost(dp.t, dp.q, task.robot.W, task.path.drift),
                                    rel=1e-12)
    assert np.abs(task.robot.fk(dp.q) - task.path.x(dp.t)).max() < 1e-9


def test_a_constant_list_is_the_constant_orientation_task():
    same = _task(orientation=(0.4, 0.4, 0.4, 0.4))
    assert not same.pose.varying and same.path.drift is None
    assert same.canonical() == _task(orientation=(0.4,) * 4).canonical()


def test_a_closed_path_may_turn_whole_turns_but_must_close():
    pts = [[0.57, 0.1], [0.45, 0.22], [0.33, 0.1], [0.45, -0.02], [0.57, 0.1]]
    raw = {"name": "loop4", "robot": {"links": [0.4, 0.35, 0.25, 0.1]},
           "path": {"waypoints": pts, "spline": "periodic",
                    "orientation": [0.0, 1.5, 3.1, 4.7, 2 * np.pi]},
           "boundary": "periodic"}
    task = parse_task(raw)
    phi = task.pose.turn
    assert phi(1.0) - phi(0.0) == pytest.approx(2 * np.pi, abs=1e-12)
    assert phi(1.0, 1) == pytest.approx(phi(0.0, 1), abs=1e-9)  # the loop closes smoothly
    assert np.abs(task.path.x(1.0) - task.path.x(0.0)).max() < 1e-12
    raw["path"]["orientation"] = [0.0, 1.5, 3.1, 4.7, 6.0]
    with pytest.raises(InputError) as exc:
        parse_task(raw)
    assert exc.value.field == "path.orientation[4]" and "whole turns" in str(exc.value)


def test_fixed_ends_check_the_orientation_at_each_end():
    task = _task()
    t, q = _on_task_path(task)
    start, end = task.pose.joints(q[:1], t[:1])[0], task.pose.joints(q[-1:], t[-1:])[0]
    raw = dict(task.source)
    raw["boundary"] = {"type": "fixed", "start": start.tolist(), "end": end.tolist()}
    fixed = parse_task(raw)
    assert np.allclose(fixed.boundary.end, q[-1])
    raw["boundary"] = {"type": "fixed", "start": start.tolist(), "end": start.tolist()}
    with pytest.raises(InputError) as exc:
        parse_task(raw)
    assert exc.value.field == "boundary.end" and "at t=1" in str(exc.value)

