"""Steps 2–5 inside joint limits that cut every self-motion manifold into arcs (issue #12):
on generated tasks of every boundary condition, the best path stays inside the limits on a
mesh far denser than its nodes, holds the task, is the cheapest route the search deformed,
and every route it left has a bound no lower; limits that touch nothing change nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import PPoly

from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.limits import LIMIT_TOL
from pipeline.model.task import parse_task
from pipeline.roadmap.holes import limited_structure, transfer
from pipeline.store import records as R
from pipeline.store import runner

PAPER = [6 / 15, 5 / 15, 4 / 15]
SWEEP = [[0.55, 0.1], [0.2, 0.45], [-0.3, 0.35], [-0.5, -0.1]]
CUT = [None, ["-5/6 pi", "5/6 pi"], ["-5/6 pi", "5/6 pi"]]
LOOP = {"waypoints": [[0.5, 0.0], [0.1, 0.45], [-0.4, 0.1], [0.05, -0.4], [0.5, 0.0]],
        "spline": "periodic"}


def _raw(limits, path=None, **extra):
    return {"name": "lim", "robot": {"links": PAPER, "limits": limits},
            "path": path or {"waypoints": SWEEP}, **extra}


def _run(raw, tmp_path: Path):
    task = parse_task(raw)
    report = runner.run_all(task, tmp_path / "run", certify=False, jobs=1,
                            executor="serial")
    return task, report.results["optimize"].summary, R.load(tmp_path / "run", "optimize")[1]


def _check_best(task, rec):
    """The stored best path: inside the limits and on the task on a mesh 50× its samples."""
    best = rec.best
    sp = PPoly(best.spline_c, best.spline_x)
    tt = np.linspace(best.spline_x[0], best.spline_x[-1], 50 * len(best.t))
    q = sp(tt)
    assert task.limits.slack(q, tt).min() >= -LIMIT_TOL
    assert np.abs(task.robot.fk(q) - task.path.x(tt)).max() < 1e-6
    return best


def _check_search(summary, rec):
    """The best cost is the least of the routes deformed, and the search stopped only where
    the next bound reached it (or it deformed every route)."""
    costs = np.array([c for c in rec.search.upper_bounds])
    assert summary["best_cost"] == pytest.approx(costs.min(), rel=1e-12)
    assert not summary["capped"]
    assert summary["stop_bound"] >= summary["best_cost"] * (1 - 1e-9)
    bounds = rec.search.lower_bound
    assert np.all(np.diff(bounds) >= -1e-12)  # cheapest bound first


def test_free_ends_inside_cutting_limits(tmp_path):
    task, summary, rec = _run(_raw(CUT), tmp_path)
    assert summary["limited"] and summary["limited_classes"] == 4
    _check_best(task, rec)
    _check_search(summary, rec)


def test_a_closed_path_inside_cutting_limits(tmp_path):
    raw = _raw([None, ["-5/6 pi", "5/6 pi"], ["-2/3 pi", "2/3 pi"]], LOOP, boundary="periodic")
    task, summary, rec = _run(raw, tmp_path)
    best = _check_best(task, rec)
    sp = PPoly(best.spline_c, best.spline_x)
    gap = sp(1.0) - sp(0.0)
    assert np.abs(gap - 2 * np.pi * np.round(gap / (2 * np.pi))).max() < 1e-9  # it closes
    _check_search(summary, rec)


def _fixed_ends(raw):
    """Fixed ends on two arcs a path inside the limits can join: the middle of an arc at
    t = 0, and the middle of an arc at t = 1 that one continues into."""
    task = parse_task(raw)
    s = limited_structure(task.robot.links, task.limits, task.path)
    first, last = s.chain[0], s.chain[-1]
    M = transfer(s, first.t, last.t)
    a, b = [int(v) for v in np.argwhere(M > 0)[-1]]

    def middle(f, c, t):
        nodes = f.ordered(c)
        k, i = divmod(int(nodes[len(nodes) // 2]), f.samples)
        return analytic_configurations(task.robot.links, task.path.x(t),
                                       np.array([2 * np.pi * i / f.samples]))[0, k]
    return middle(first, a, 0.0).tolist(), middle(last, b, 1.0).tolist()


def test_fixed_ends_inside_cutting_limits(tmp_path):
    start, end = _fixed_ends(_raw(CUT))
    raw = _raw(CUT, boundary={"type": "fixed", "start": start, "end": end})
    task, summary, rec = _run(raw, tmp_path)
    best = _check_best(task, rec)
    sp = PPoly(best.spline_c, best.spline_x)
    for t, q in ((0.0, start), (1.0, end)):
        d = sp(t) - np.array(q)
        assert np.abs(d - 2 * np.pi * np.round(d / (2 * np.pi))).max() < 1e-9
    _check_search(summary, rec)


def test_limits_that_touch_nothing_change_nothing(tmp_path):
    near = {"waypoints": [[0.7, 0.2], [0.5, 0.5], [0.2, 0.7]]}
    wide = _run(_raw([None, [-2.5, 2.5], [-2.5, 2.5]], near), tmp_path / "wide")
    free = _run(_raw(None, near), tmp_path / "free")
    assert "limited" not in wide[1]
    assert wide[1]["best_cost"] == free[1]["best_cost"]
    assert wide[1]["best_class"] == free[1]["best_class"]
    assert wide[0].limits.inside(wide[2].best.q).all()


def test_limits_that_leave_some_manifolds_whole_plan_on_routes(tmp_path):
    """Elbow up only: some manifolds stay whole inside the limits ("mixed"); they are nodes of
    the roadmap of arcs too, Step 5 says it counts routes, and its best path is inside."""
    task, summary, rec = _run(_raw([None, [0.1, 2.8], None]), tmp_path)
    assert summary["limited"] and summary["whole_manifolds"]
    _check_best(task, rec)
    _check_search(summary, rec)


P4 = [[0.5, -0.3], [0.3, 0.1], [0.25, 0.3], [-0.2, 0.5], [-0.5, 0.2]]


def test_the_grid_dp_refuses_limits_no_continuous_path_gets_through(tmp_path):
    """A grid path can jump a gap that no continuous path crosses (a reviewer's task: its
    cost grew with the number of steps); bb dp now says there is no path, as Step 1 does."""
    from pipeline.model.errors import InputError

    task = parse_task(_raw([[-1.386, 1.985], None, [-1.603, -0.003]], {"waypoints": P4}))
    with pytest.raises(InputError, match="every arc the task can start on ends by t="):
        runner.run_stage("dp", task, tmp_path / "run", steps=20, phi=60)


def test_fixed_ends_on_arcs_that_never_meet_say_so():
    """Elbow-up start, elbow-down end, q3 limited to ±0.3: the start's arc lasts to t = 1 but
    never holds the end (a reviewer read "ends by t=1" as wrong)."""
    from pipeline.model.errors import InputError

    p1 = {"waypoints": [[0.75, 0.10], [0.55, 0.45], [0.10, 0.70]]}
    ends = {"type": "fixed", "start": [-0.7709571568638715, 1.5248370659442987,
                                       -0.15387990908042726],
            "end": [2.430890242766514, -1.5006119209218944, -0.23027832184461983]}
    task = parse_task(_raw([None, None, [-0.3, 0.3]], p1, boundary=ends))
    with pytest.raises(InputError, match="none of them holds the fixed end"):
        from pipeline.roadmap.characterize import characterize
        characterize(task, task.params.roadmap)
