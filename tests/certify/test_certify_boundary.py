"""Boundary conditions in the certificate — fixed ends (exact point cells) and closed paths
(periodic) — and the cheapest cell path that seeds deformations.

Every reference path is generated here: instantaneous (minimum-norm) paths from
configurations sampled on the start's self-motion, deformed with the boundary condition."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from pipeline.certify.bound import certify, cheapest_path, chord_cost, path_in_tube
from pipeline.certify.cells import POINT, point_cells, split
from pipeline.deform.spline import deform
from pipeline.kinematics.planner import SingularityError, resolve
from pipeline.kinematics.selfmotion import analytic_configurations, newton_project
from pipeline.model.errors import InputError
from pipeline.model.params import CertifyParams
from pipeline.model.task import Boundary, load_task

from ..conftest import task_file

COARSE = CertifyParams(max_levels=4, time_budget_s=1e9, steps=16)
CLOSED = {"name": "closed", "robot": "paper-3r", "boundary": "periodic",
          "path": {"spline": "periodic",
                   "waypoints": [[0.57, 0.1], [0.5349, 0.1849], [0.45, 0.22],
                                 [0.3651, 0.1849], [0.33, 0.1], [0.3651, 0.0151],
                                 [0.45, -0.02], [0.5349, 0.0151], [0.57, 0.1]]}}


def _starts(task, n: int = 4) -> list[np.ndarray]:
    """Configurations on the self-motion of x(0): n samples of φ3, both branches."""
    q = analytic_configurations(task.robot.links, task.path.x(0.0),
                                np.linspace(-np.pi, np.pi, n, endpoint=False))
    return [c for c in q.reshape(-1, 3) if not np.isnan(c).any()]


def _instantaneous(task, q0, steps: int = 200, every: int = 10):
    """Nodes of the minimum-norm path from q0 (None if it runs into a singularity)."""
    try:
        res = resolve(task.robot, task.path, q0[None], 0.0, 1.0, steps=steps)
    except SingularityError:
        return None
    return res.t[0][::every], res.q[0][::every]


_DEFORMED: dict[tuple[str, str], list] = {}


def _deformed(task, bc: str) -> list:
    """Deformations with boundary condition ``bc`` of the instantaneous paths from every
    start sample (fixed: each keeps its own ends; periodic: its nodes pulled shut first);
    computed once per task and condition."""
    key = (task.name, bc)
    if key not in _DEFORMED:
        _DEFORMED[key] = _deform_samples(task, bc)
    return _DEFORMED[key]


def _deform_samples(task, bc: str) -> list:
    out = []
    for q0 in _starts(task):
        nodes = _instantaneous(task, q0)
        if nodes is None:
            continue
        t, q = nodes
        if bc == "periodic":
            q = q + t[:, None] * (q[0] - q[-1])[None, :]
            q, _ = newton_project(task.robot, task.path.x(t), q)
            q[-1] = q[0]
        d = deform(task.robot, task.path, t, q, bc=bc)
        if np.isfinite(d.cost) and d.converged:
            out.append(d)
    assert out
    return out


@pytest.fixture(scope="module")
def task1():
    return load_task(task_file("task1"))


@pytest.fixture(scope="module")
def closed(tmp_path_factory):
    f = tmp_path_factory.mktemp("closed") / "closed.yaml"
    f.write_text(yaml.safe_dump(CLOSED))
    return load_task(f)


def _fixed(d) -> Boundary:
    return Boundary("fixed", tuple(d.q[0]), tuple(d.q[-1]))


def _on_task(task, t, q) -> float:
    return float(np.linalg.norm(task.robot.fk(q) - task.path.x(t), axis=1).max())


def _raw_never_drops(cert) -> None:
    raw = np.array([r.raw_bound for r in cert.levels])
    assert np.all(np.diff(raw) >= -1e-12 * max(abs(raw).max(), 1.0)), raw


def test_point_cells_are_exact_and_never_split():
    cells = point_cells(np.array([[0.1, 0.2, 0.3]]))
    assert cells.j[0] == POINT and np.array_equal(cells.start, cells.end)
    assert cells.eps[0] <= 1e-11
    with pytest.raises(ValueError, match="never split"):
        split(cells)


def test_fixed_ends_of_a_free_optimum(task1):
    """Fixed at a free local optimum's own ends: the fixed bound is below that path's cost,
    at least the free bound, the ends stay exact point cells and the path is in the tube."""
    d = min(_deformed(task1, "free"), key=lambda r: r.cost)
    upper = d.cost * (1 + 1e-9)
    free = certify(task1.robot, task1.path, upper, COARSE, best_q=d.spline())
    fixed = certify(task1.robot, task1.path, upper, COARSE, best_q=d.spline(),
                    boundary=_fixed(d))
    assert free.lower_bound - 1e-12 <= fixed.lower_bound <= d.cost * (1 + 1e-9)
    assert fixed.boundary == "fixed" and fixed.best_inside.all()
    for L, q in ((fixed.layers[0], d.q[0]), (fixed.layers[-1], d.q[-1])):
        c = L.cells.cells
        assert len(c) == 1 and c.j[0] == POINT
        assert np.array_equal(c.start[0], np.cumsum(q))
    _raw_never_drops(fixed)


def test_fixed_ends_far_from_the_free_optimum(task1):
    """The costliest fixed-end optimum of the samples: its bound is far above the free
    optimum (which no free bound exceeds), yet below its cost; its cheapest cell path
    starts exactly at the start and ends at an image of the end."""
    free_best = min(r.cost for r in _deformed(task1, "free"))
    d = max(_deformed(task1, "fixed"), key=lambda r: r.cost)
    assert d.cost > 2 * free_best  # the samples hold ends far from the free optimum's
    cert = certify(task1.robot, task1.path, d.cost * (1 + 1e-9), COARSE, best_q=d.spline(),
                   boundary=_fixed(d))
    assert 1.5 * free_best < cert.lower_bound <= d.cost * (1 + 1e-9)
    assert cert.best_inside.all()
    inside, _ = path_in_tube(cert, task1.robot, task1.path, d.spline())
    assert inside.all()
    t, q = cheapest_path(cert, task1.robot, task1.path)
    assert np.array_equal(q[0], d.q[0])
    k = (q[-1] - d.q[-1]) / (2 * np.pi)
    assert np.allclose(k, np.round(k), atol=1e-12)
    assert _on_task(task1, t, q) <= 1e-9
    assert chord_cost(t, q, task1.robot.W) >= cert.lower_bound * (1 - 1e-12)


def test_fixed_ends_must_lie_on_the_task(task1):
    d = _deformed(task1, "free")[0]
    off = Boundary("fixed", tuple(d.q[0] + 0.01), tuple(d.q[-1]))
    with pytest.raises(InputError, match="boundary.start"):
        certify(task1.robot, task1.path, d.cost, COARSE, boundary=off)


def test_periodic_bound_is_below_a_closed_path_and_above_the_free_bound(closed):
    """On a closed task: below the cheapest deformed closed path (which stays in the tube),
    at least the free bound, never lowered by a level; the cheapest cell path is closed
    (q_K ≡ q_0), on the task and costs at least the bound."""
    d = min(_deformed(closed, "periodic"), key=lambda r: r.cost)
    upper = d.cost * (1 + 1e-9)
    free = certify(closed.robot, closed.path, upper, COARSE, best_q=d.spline())
    per = certify(closed.robot, closed.path, upper, COARSE, best_q=d.spline(),
                  boundary=closed.boundary)
    assert free.lower_bound - 1e-12 <= per.lower_bound <= d.cost * (1 + 1e-9)
    assert per.boundary == "periodic" and per.best_inside.all()
    first, last = per.layers[0].cells.cells, per.layers[-1].cells.cells
    assert np.array_equal(first.start, last.start) and np.array_equal(first.eps, last.eps)
    _raw_never_drops(per)
    t, q = cheapest_path(per, closed.robot, closed.path)
    k = (q[-1] - q[0]) / (2 * np.pi)
    assert np.allclose(k, np.round(k), atol=1e-12)
    assert _on_task(closed, t, q) <= 1e-12
    assert chord_cost(t, q, closed.robot.W) >= per.lower_bound * (1 - 1e-12)


def test_periodic_without_momentum_is_still_below_the_closed_path(closed):
    """No best path known: the start groups run without the potential (s = 0); the bound
    stays valid, and more groups never hurt it here."""
    d = min(_deformed(closed, "periodic"), key=lambda r: r.cost)
    bounds = [certify(closed.robot, closed.path, d.cost * (1 + 1e-9),
                      CertifyParams(max_levels=3, time_budget_s=1e9, steps=16, groups=g),
                      boundary=closed.boundary).lower_bound for g in (2, 16)]
    assert bounds[0] - 1e-12 <= bounds[1] <= d.cost * (1 + 1e-9)


def test_periodic_needs_a_closed_task(task1):
    d = _deformed(task1, "free")[0]
    with pytest.raises(InputError, match="closed task path"):
        certify(task1.robot, task1.path, d.cost, COARSE, boundary=Boundary("periodic"))


def test_cheapest_path_of_task1_is_on_task_and_near_the_best(task1):
    """Free task1 certified to its gap: the cheapest cell path is on the task to Newton
    tolerance, unwrapped, costs at least the bound and within 2 % of the best path."""
    best = min(_deformed(task1, "free"), key=lambda r: r.cost)
    cert = certify(task1.robot, task1.path, best.cost, CertifyParams(), best_q=best.spline())
    t, q = cheapest_path(cert, task1.robot, task1.path)
    assert t.shape == (len(cert.layers),) and q.shape == (len(cert.layers), 3)
    assert np.array_equal(t, [L.t for L in cert.layers])
    assert _on_task(task1, t, q) <= 1e-12
    assert np.abs(np.diff(q, axis=0)).max() < np.pi
    c = chord_cost(t, q, task1.robot.W)
    assert cert.lower_bound * (1 - 1e-12) <= c <= 1.02 * best.cost
