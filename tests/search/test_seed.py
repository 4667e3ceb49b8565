"""Step 5's DP seed of the upper bound (pipeline.search.seed): a real path, never below the
best, and the same best path and class with and without it — on shipped tasks and on
generated ones (the scaling family of benchmarks/scaling.py and the campaign's families)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.deform.segments import deform_params
from pipeline.search.optimize import optimize
from pipeline.search.seed import dp_seed
from pipeline.store import runner, stages
from tests.conftest import optimized, solution_space, task_file


def _steps_1_to_4(task_path: Path, tmp: Path):
    task, rd = stages.resolve_target(task_path, tmp / "run")
    for name in ("roadmap", "plan", "deform", "refine"):
        runner.run_stage(name, task, rd, jobs=1, executor="serial")
    space = stages.load_solution_space(task, rd)
    net, best = stages.load_refined(rd)
    return task, space, net, best


def _with_and_without(task, space, net, best):
    return [optimize(task, space, net, best, deform_params(task.params.deform),
                     replace(task.params.optimize, seed_steps=s)) for s in (0, 4)]


# Costs of undoubled (coarse) deformations, like the seed's and every path Step 5's search
# deforms, agree with the node-doubled best path only to the discretisation check's
# tolerance, cost_tol = 1e-6 relative (task1: the seed's coarse 0.0440645258 is 4e-8 below
# the polished optimum of the same class).
COARSE = 1e-6


def _never_costlier(without, with_seed) -> None:
    """Step 5 with the seed ends on the same class at the same cost (to 1e-6), or on a
    cheaper path: where the search alone settles in a poor local optimum the seed may find a
    better one (a closed path: class [2,6,2] at 1.0347 against [1,2,1] at 1.1002 without
    it), never a costlier one.  The paper's first UB and promising count do not move."""
    assert without.best is not None and with_seed.best is not None
    a, b = without.best, with_seed.best
    assert b.cost <= a.cost * (1 + COARSE)
    if b.key != a.key:
        assert b.cost < a.cost * (1 - COARSE), (a.key, a.cost, b.key, b.cost)
    seed = with_seed.seed
    if seed["cost"] is not None:  # a real path, so an upper bound; the search prunes at the lower
        assert seed["cost"] >= b.cost * (1 - COARSE)
        assert with_seed.upper_bounds[0] == min(with_seed.first_upper_bound, seed["cost"])
    assert with_seed.first_upper_bound == without.first_upper_bound
    assert with_seed.promising == without.promising


def _same_best(without, with_seed) -> None:
    """The shipped tasks: the same class and cost, and every bound check holds."""
    _never_costlier(without, with_seed)
    assert with_seed.best.key == without.best.key
    assert with_seed.best.cost == pytest.approx(without.best.cost, rel=COARSE)
    assert with_seed.bound_checks["violations"] == 0

@pytest.mark.parametrize("name", ["task1", "task2"])
def test_seed_is_a_real_path_in_a_class_and_changes_nothing_else(name):
    task, space = solution_space(name)
    res = optimized(name)
    seed = res.seed
    assert seed["reason"] == "" and seed["cost"] is not None
    assert len(seed["class"]) == len(space.structure.subtasks) and min(seed["class"]) >= 0
    assert seed["cost"] >= res.best.cost * (1 - COARSE)


def test_seed_path_holds_the_task_and_its_measured_class(tmp_path):
    task, space = solution_space("task2")
    p = task.params.optimize
    s = dp_seed(task, space, p, replace(deform_params(task.params.deform), cost_tol=0.0))
    assert s.path is not None and s.path.in_class
    tt = np.linspace(0, 1, 4001)
    q = s.path.spline()(tt)
    assert np.abs(task.robot.fk(q) - task.path.x(tt)).max() < 1e-6
    assert s.steps == max(26, p.seed_steps * len(space.structure.subtasks))
    # a class path like the search's: a node at every coregular instant (polishing pins it
    # to the class's branch there, and the bound checks restrict the path at its nodes)
    for lt in space.layer_times:
        assert np.min(np.abs(s.path.t - lt)) < 1e-12


def test_seed_says_why_there_is_none():
    task, space = solution_space("task1")
    d = deform_params(task.params.deform)
    off = dp_seed(task, space, replace(task.params.optimize, seed_steps=0), d)
    assert off.path is None and "seed_steps = 0" in off.reason
    periodic = replace(task, boundary=replace(task.boundary, kind="periodic"))
    closed = dp_seed(periodic, space, task.params.optimize, d)
    assert closed.path is None and "periodic" in closed.reason


@pytest.mark.parametrize("name", ["task1", "task2", "task3"])
def test_same_best_path_and_class_with_and_without_the_seed_on_shipped_tasks(name, tmp_path):
    _same_best(*_with_and_without(*_steps_1_to_4(task_file(name), tmp_path)))


def test_same_best_path_and_class_with_and_without_the_seed_on_a_generated_task(tmp_path):
    from benchmarks.scaling import write_task

    _same_best(*_with_and_without(*_steps_1_to_4(write_task(4, tmp_path), tmp_path)))


def _certified_best(task_path: Path, rd: Path, seed_steps: int) -> tuple[float, list]:
    """bb run (with the certificate and its repair) with the given seed_steps: the best
    known path's cost and class."""
    raw = yaml.safe_load(task_path.read_text())
    raw.setdefault("params", {}).setdefault("optimize", {})["seed_steps"] = seed_steps
    f = rd.with_suffix(".yaml")
    f.write_text(yaml.safe_dump(raw))
    task, rd = stages.resolve_target(f, rd)
    summary = runner.run_all(task, rd, jobs=1, executor="serial").summary
    return summary["best_cost"], summary["best_class"]


CAMPAIGN = [(f, s) for f in ("open-free", "open-fixed", "closed-free", "other-arm")
            for s in (1, 2)]


@pytest.mark.slow
@pytest.mark.parametrize("family,seed", CAMPAIGN)
def test_same_best_path_and_class_with_and_without_the_seed_on_random_tasks(family, seed,
                                                                           tmp_path):
    from benchmarks.campaign import generate

    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(generate(family, seed, max_crossings=6)))
    _never_costlier(*_with_and_without(*_steps_1_to_4(path, tmp_path)))


@pytest.mark.slow
@pytest.mark.parametrize("family", ["open-free", "closed-free", "open-fixed"])
def test_same_certified_best_with_and_without_the_seed(family, tmp_path):
    """What a user gets from bb run — Step 5, then the certificate with its repair — is the
    same path (class, and cost to 1e-6) with and without the seed."""
    from benchmarks.campaign import generate

    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(generate(family, 3, max_crossings=4)))
    (c0, k0), (c1, k1) = (_certified_best(path, tmp_path / f"s{s}", s) for s in (0, 4))
    assert k1 == k0 and c1 == pytest.approx(c0, rel=COARSE)


@pytest.mark.slow
def test_same_best_path_and_class_with_and_without_the_seed_on_general(tmp_path):
    _same_best(*_with_and_without(*_steps_1_to_4(task_file("general"), tmp_path)))


CLOSED = """\
name: closed-review
description: closed path, free ends, crossing r = 7/15 twice (6 classes)
robot: paper-3r
path:
  waypoints: [[0.55, 0.0], [0.30, 0.30], [0.38, 0.50], [0.62, 0.30], [0.55, 0.0]]
  spline: periodic
"""


def test_seed_class_path_passes_the_bound_checks_and_polishes_down(tmp_path):
    """Here the seed finds a class (2, 6, 2) the search alone deforms into a costlier local
    optimum (1.889 against 1.0347), so it becomes that class's result and is polished.  Its
    nodes must hit the coregular instants: with the free seed's own nodes the polish pinned
    nodes 0.007 from them and ended costlier than the seed, and the bound checks (restrictions
    at the nearest nodes) reported 2 violations the exact restrictions do not have."""
    path = tmp_path / "closed.yaml"
    path.write_text(CLOSED)
    without, with_seed = _with_and_without(*_steps_1_to_4(path, tmp_path))
    assert with_seed.best.key == ("class", 2, 6, 2)
    assert with_seed.best.cost <= with_seed.seed["cost"] * (1 + COARSE)
    assert with_seed.best.cost < without.best.cost
    assert with_seed.bound_checks["violations"] == 0
    assert with_seed.promising == without.promising
    # the search deformed (2, 6, 2) too, so it counts once, as the search's; and a class
    # that only the seed's path was deformed in would not count as the search's at all
    assert with_seed.seed["searched"] and with_seed.seed["taken"]
    task = stages.resolve_target(path, tmp_path / "run")[0]
    space = stages.load_solution_space(task, tmp_path / "run")
    classes = sum(1 for k in with_seed.deformed if k[0] == "class")
    summary = stages.optimize_summary(task, space, with_seed, {}, 0.0)
    assert summary["deformed_classes"] == classes
    only_seed = replace(with_seed, seed={**with_seed.seed, "searched": False})
    assert stages.optimize_summary(task, space, only_seed, {}, 0.0)["deformed_classes"] == (
        classes - 1)
    assert not any(tuple(u[1]) == (2, 6, 2) for u in with_seed.unbuildable)
