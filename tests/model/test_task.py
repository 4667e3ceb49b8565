"""Tests of task parsing (pipeline/task.py, pipeline/params.py) and of the geometric checks of
pipeline.roadmap.structure.analyse on task paths."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.model.errors import InputError
from pipeline.model.params import STAGE_PARAMS, RoadmapParams, TaskParams
from pipeline.model.robots import paper_arm, transmission_weights
from pipeline.model.task import TaskPath, load_task, parse_task
from pipeline.roadmap.structure import analyse

TASKS = Path(__file__).resolve().parents[2] / "tasks"
MINIMAL = {
    "name": "minimal",
    "robot": "paper-3r",
    "path": {"waypoints": [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]},
}


def task_with(**changes):
    raw = copy.deepcopy(MINIMAL)
    for key, value in changes.items():
        if value is None:
            raw.pop(key, None)
        else:
            raw[key] = value
    return raw


def path_with(**changes):
    path = copy.deepcopy(MINIMAL["path"])
    for key, value in changes.items():
        if value is None:
            path.pop(key, None)
        else:
            path[key] = value
    return task_with(path=path)


def fails(raw, field: str, *words: str) -> InputError:
    """parse_task(raw) raises InputError naming ``field`` with every word in its message."""
    with pytest.raises(InputError) as info:
        parse_task(raw)
    err = info.value
    assert err.field == field, str(err)
    for word in words:
        assert word.lower() in err.message.lower(), str(err)
    assert str(err) == f"{field}: {err.message}"
    assert err.exit_code == 2
    return err


# -- valid tasks -----------------------------------------------------------------------------


def test_minimal_task_takes_every_default():
    task = parse_task(copy.deepcopy(MINIMAL))
    assert task.name == "minimal"
    assert task.description == ""
    assert task.boundary.kind == "free"
    assert task.boundary.start is None and task.boundary.end is None
    assert task.path.spline_kind == "not-a-knot"
    np.testing.assert_array_equal(task.path.times, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(task.path.waypoints, MINIMAL["path"]["waypoints"])
    assert task.params == TaskParams()
    for stage, cls in STAGE_PARAMS.items():
        assert task.params.of(stage) == cls() and type(getattr(task.params, stage)) is cls
    assert task.params.roadmap == RoadmapParams()
    assert task.stage_params("roadmap")["step"] == RoadmapParams.step
    arm = paper_arm()
    assert task.robot.name == "paper-3r"
    np.testing.assert_allclose(task.robot.links, arm.links)
    np.testing.assert_allclose(task.robot.W, arm.W)
    # the canonical form is plain data and its hash is stable
    assert parse_task(copy.deepcopy(MINIMAL)).hash() == task.hash()
    assert len(task.hash()) == 64


def test_hash_depends_on_task_not_description_or_params():
    base = parse_task(copy.deepcopy(MINIMAL)).hash()
    assert parse_task(task_with(description="words")).hash() == base
    assert parse_task(task_with(params={"roadmap": {"step": 0.006}})).hash() == base
    assert parse_task(path_with(spline="natural")).hash() != base


def test_fractions_in_links_and_waypoints():
    raw = task_with(robot={"links": ["6/15", "5/15", "4/15"]},
                    path={"waypoints": [["7/15", 0], [0.5, "0.42"], [0, " 7/15 "]]})
    task = parse_task(raw)
    np.testing.assert_allclose(task.robot.links, [6 / 15, 5 / 15, 4 / 15], rtol=1e-15)
    np.testing.assert_allclose(task.robot.W, transmission_weights([6 / 15, 5 / 15, 4 / 15]))
    np.testing.assert_allclose(task.path.waypoints, [[7 / 15, 0], [0.5, 0.42], [0, 7 / 15]],
                               rtol=1e-15)
    assert task.robot.name == "custom-3r"


def test_fractions_unquoted_in_yaml(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text("name: frac\nrobot: {links: [6/15, 5/15, 4/15], weights: transmission}\n"
                 "path:\n  waypoints: [[7/15, 0], [0.50, 0.42], [0, 7/15]]\n")
    task = load_task(f)
    np.testing.assert_allclose(task.robot.links, [6 / 15, 5 / 15, 4 / 15], rtol=1e-15)
    np.testing.assert_allclose(task.path.waypoints[0], [7 / 15, 0.0], rtol=1e-15)


def test_task_files_in_repository_parse():
    names = {p.stem: load_task(p) for p in sorted(TASKS.glob("*.yaml"))}
    assert {"general", "task1", "task2", "task3"} <= set(names)
    for stem, task in names.items():
        assert task.name == stem
        assert task.robot.name == "paper-3r"


@pytest.mark.parametrize(
    "weights, expected",
    [
        ("transmission", np.diag([1.0, (9 / 15) ** 2, (4 / 15) ** 2])),
        ([1, "1/2", 0.25], np.diag([1.0, 0.5, 0.25])),
        ([[2, 0.5, 0], [0.5, 1, 0.1], [0, 0.1, "1/2"]],
         np.array([[2, 0.5, 0], [0.5, 1, 0.1], [0, 0.1, 0.5]])),
    ],
    ids=["transmission", "diagonal", "matrix"],
)
def test_robot_links_and_weights(weights, expected):
    raw = task_with(robot={"links": [6 / 15, 5 / 15, 4 / 15], "weights": weights,
                           "name": "mine"})
    task = parse_task(raw)
    assert task.robot.name == "mine"
    np.testing.assert_allclose(task.robot.W, expected, rtol=1e-14)
    assert task.canonical()["robot"]["W"] == task.robot.W.tolist()


def test_boundary_fixed_with_matching_configurations():
    arm = paper_arm()
    qs, qe = np.array([0.2, 0.9, -1.1]), np.array([1.4, 1.2, 0.8])
    raw = task_with(path={"waypoints": [arm.fk(qs).tolist(), [0.3, 0.35],
                                        arm.fk(qe).tolist()]},
                    boundary={"type": "fixed", "start": qs.tolist(), "end": qe.tolist()})
    task = parse_task(raw)
    assert task.boundary.kind == "fixed"
    np.testing.assert_allclose(task.boundary.start, qs)
    np.testing.assert_allclose(task.boundary.end, qe)
    assert task.canonical()["boundary"]["start"] == pytest.approx(qs.tolist())


def test_other_options():
    task = parse_task(task_with(description="x", boundary={"type": "free"},
                                params={"roadmap": {"step": 0.01, "connection_samples": 101}}))
    assert task.description == "x" and task.boundary.kind == "free"
    assert task.params.roadmap.step == 0.01
    assert task.params.roadmap.connection_samples == 101
    assert task.params.roadmap.newton_tol == RoadmapParams.newton_tol
    task = parse_task(path_with(times=[0, "1/4", 1], spline="natural"))
    np.testing.assert_allclose(task.path.times, [0, 0.25, 1])
    assert task.path.spline_kind == "natural"
    closed = [[0.5, 0.0], [0.0, 0.5], [-0.5, 0.0], [0.0, -0.5], [0.5, 0.0]]
    task = parse_task(task_with(path={"waypoints": closed, "spline": "periodic"},
                                boundary="periodic"))
    assert task.boundary.kind == "periodic"
    assert parse_task(task_with(params={"roadmap": None})).params.roadmap == RoadmapParams()
    assert parse_task(task_with(params={})).params.roadmap == RoadmapParams()


# -- bad tasks -------------------------------------------------------------------------------


def test_unknown_top_level_key():
    fails(task_with(colour="red"), "colour", "unknown key", "allowed keys", "path")


def test_unknown_path_key():
    fails(path_with(speed=3), "path.speed", "unknown key", "waypoints")


def test_unknown_robot_and_boundary_keys():
    fails(task_with(robot={"links": [1, 1, 1], "mass": 2}), "robot.mass", "unknown key")
    fails(task_with(boundary={"type": "free", "at": 1}), "boundary.at", "unknown key")


@pytest.mark.parametrize("key", ["name", "robot", "path"])
def test_missing_required_key(key):
    fails(task_with(**{key: None}), key, "missing")


def test_missing_waypoints_and_links():
    fails(task_with(path={"spline": "natural"}), "path.waypoints", "missing")
    fails(task_with(robot={"weights": "transmission"}), "robot.links", "missing")


def test_not_a_mapping():
    fails([1, 2], "task", "mapping")
    fails(task_with(path=[[0.5, 0.1], [0.3, 0.3]]), "path", "mapping")
    fails(task_with(robot=3), "robot", "built-in")
    fails(task_with(params=[1]), "params", "mapping")
    fails(task_with(params={"roadmap": 3}), "params.roadmap", "mapping")


def test_wrong_types():
    fails(path_with(waypoints="0.5, 0.1"), "path.waypoints", "must be a list")
    fails(path_with(waypoints={"a": 1}), "path.waypoints", "must be a list")
    fails(path_with(waypoints=[[0.55, 0.1], [0.3, 0.35, 0.0]]), "path.waypoints[1]",
          "2 entries", "got 3")
    fails(path_with(waypoints=[[0.55, 0.1], 0.3]), "path.waypoints[1]", "list of numbers")
    fails(path_with(waypoints=[[0.55, "abc"], [0.3, 0.35]]), "path.waypoints[0][1]",
          "expected a number", "abc")
    fails(path_with(waypoints=[[0.55, True], [0.3, 0.35]]), "path.waypoints[0][1]",
          "expected a number")
    fails(path_with(waypoints=[[0.55, "1/0"], [0.3, 0.35]]), "path.waypoints[0][1]",
          "expected a number")
    fails(path_with(waypoints=[[0.55, float("nan")], [0.3, 0.35]]), "path.waypoints[0][1]",
          "finite")
    fails(task_with(robot={"links": [0.4, "long", 0.2]}), "robot.links[1]", "expected a number")
    fails(task_with(name=3), "name", "as a number", "quote it")
    fails(task_with(name=[3]), "name", "must be a word")
    fails(task_with(name="two words"), "name", "must be a word")
    fails(task_with(seed=0), "seed", "no random choice", "delete")  # bb is deterministic
    fails(task_with(description=3), "description", "text")
    fails(task_with(robot={"links": [1, 1, 1], "name": 4}), "robot.name", "string")


def test_too_few_waypoints():
    fails(path_with(waypoints=[[0.5, 0.1]]), "path.waypoints", "at least 2", "got 1")
    fails(path_with(waypoints=[]), "path.waypoints", "at least 2", "got 0")


def test_repeated_waypoint():
    fails(path_with(waypoints=[[0.5, 0.1], [0.5, 0.1], [0.3, 0.3]]), "path.waypoints[1]",
          "repeats")


def test_bad_times():
    fails(path_with(times=[0, 0.7, 0.4]), "path.times", "end at 1")
    fails(path_with(times=[0, 0.5, 0.5]), "path.times", "end at 1")
    fails(path_with(times=[0.1, 0.5, 1]), "path.times", "start at 0")
    fails(path_with(times=[0, 1.2, 1]), "path.times", "strictly increasing")
    fails(path_with(times=[0, 0, 1]), "path.times", "strictly increasing")
    fails(path_with(times=[0, 1]), "path.times", "3 entries", "got 2")
    fails(path_with(times="uniform"), "path.times", "list of numbers")


def test_unknown_spline():
    fails(path_with(spline="quintic"), "path.spline", "must be one of", "not-a-knot", "quintic")
    fails(path_with(spline="periodic"), "path.spline", "periodic", "first")


def test_unknown_robot_name():
    fails(task_with(robot="puma560"), "robot", "unknown built-in robot", "puma560", "paper-3r")


def test_bad_links():
    fails(task_with(robot={"links": [0.5, 0.5]}), "robot.links", "3 link lengths", "got 2")
    fails(task_with(robot={"links": [0.5, 0, 0.5]}), "robot.links", "positive")
    fails(task_with(robot={"links": 1.0}), "robot.links", "list of numbers")


def test_bad_weights():
    links = [6 / 15, 5 / 15, 4 / 15]
    fails(task_with(robot={"links": links, "weights": [1, -1, 1]}), "robot.weights",
          "positive definite")
    fails(task_with(robot={"links": links, "weights": [[1, 0, 0], [0, 1, 2], [0, 2, 1]]}),
          "robot.weights", "positive definite")
    fails(task_with(robot={"links": links, "weights": [[1, 0, 0], [0.5, 1, 0], [0, 0, 1]]}),
          "robot.weights", "symmetric")
    fails(task_with(robot={"links": links, "weights": [1, 1]}), "robot.weights", "3 entries")
    fails(task_with(robot={"links": links, "weights": [[1, 0, 0], [0, 1, 0]]}), "robot.weights",
          "3x3")
    fails(task_with(robot={"links": links, "weights": [[1, 0], [0, 1], [0, 0]]}),
          "robot.weights[0]", "3 entries")
    fails(task_with(robot={"links": links, "weights": "inertia"}), "robot.weights",
          "transmission", "inertia")


def test_boundary_fixed_needs_configurations():
    fails(task_with(boundary="fixed"), "boundary", "fixed needs the configurations")
    fails(task_with(boundary={"type": "fixed", "end": [0, 0, 0]}), "boundary.start", "missing")
    fails(task_with(boundary={"type": "fixed", "start": [0, 0, 0]}), "boundary.end", "missing")
    fails(task_with(boundary={"type": "fixed", "start": [0, 0], "end": [0, 0, 0]}),
          "boundary.start", "3 entries")
    fails(task_with(boundary={"type": "stuck"}), "boundary.type", "free, fixed or periodic")
    fails(task_with(boundary="sometimes"), "boundary", "free, periodic")
    fails(task_with(boundary={"type": "free", "start": [0, 0, 0]}), "boundary", "type: fixed")
    fails(task_with(boundary="periodic"), "boundary", "closed")
    loop = {"waypoints": [[0.55, 0.0], [0.42, 0.18], [0.30, 0.05], [0.40, -0.12], [0.55, 0.0]]}
    fails(task_with(path=loop, boundary="periodic"), "boundary", "spline: periodic")
    assert parse_task(task_with(path={**loop, "spline": "periodic"}, boundary="periodic")
                      ).boundary.kind == "periodic"


def test_boundary_fixed_off_the_path():
    arm = paper_arm()
    qs, qe = np.array([0.2, 0.9, -1.1]), np.array([1.4, 1.2, 0.8])
    wps = [arm.fk(qs).tolist(), [0.3, 0.35], arm.fk(qe).tolist()]
    err = fails(task_with(path={"waypoints": wps},
                          boundary={"type": "fixed", "start": (qs + [0, 0, 0.01]).tolist(),
                                    "end": qe.tolist()}),
                "boundary.start", "away from", "f(q) = x")
    assert re.search(r"is \S+ away", err.message)
    fails(task_with(path={"waypoints": wps},
                    boundary={"type": "fixed", "start": qs.tolist(),
                              "end": (qe + [0.01, 0, 0]).tolist()}),
          "boundary.end", "away from")


def test_bad_params():
    fails(task_with(params={"planner": {}}), "params.planner", "unknown stage", "roadmap")
    fails(task_with(params={"roadmap": {"stepsize": 0.01}}), "params.roadmap.stepsize",
          "unknown parameter", "step")
    fails(task_with(params={"roadmap": {"step": "small"}}), "params.roadmap.step",
          "must be float", "small")
    fails(task_with(params={"roadmap": {"step": True}}), "params.roadmap.step", "must be float")
    fails(task_with(params={"roadmap": {"connection_samples": 10.5}}),
          "params.roadmap.connection_samples", "must be int")
    fails(task_with(params={"roadmap": {"step": -0.1}}), "params.roadmap.step", "positive")


def test_load_task_errors(tmp_path):
    with pytest.raises(InputError, match="no such task file"):
        load_task(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\npath: [unclosed\n")
    with pytest.raises(InputError, match="not valid YAML at line"):
        load_task(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(InputError, match="mapping"):
        load_task(empty)


# -- geometric checks of the structure analysis ----------------------------------------------


def _analyse(raw):
    task = parse_task(raw)
    return task, analyse(task.path, task.robot.links)


def test_path_leaving_the_workspace():
    task = parse_task(path_with(waypoints=[[0.9, 0.0], [0.8, 0.7]]))
    with pytest.raises(InputError) as info:
        analyse(task.path, task.robot.links)
    err = info.value
    assert err.field == "path.waypoints"
    assert "workspace" in err.message
    m = re.search(r"t=([0-9.]+).*radius ([0-9.]+)", err.message)
    assert m, err.message
    t, r = float(m.group(1)), float(m.group(2))
    assert r > 1
    assert task.path.radius(t) == pytest.approx(r, rel=1e-5)
    assert r == pytest.approx(np.hypot(0.8, 0.7), rel=1e-5)


def test_path_leaving_the_workspace_in_the_middle():
    task = parse_task(path_with(waypoints=[[0.7, 0.0], [0.8, 0.65], [0.0, 0.7]]))
    with pytest.raises(InputError) as info:
        analyse(task.path, task.robot.links)
    m = re.search(r"t=([0-9.]+).*radius ([0-9.]+)", info.value.message)
    assert m, info.value.message
    t, r = float(m.group(1)), float(m.group(2))
    assert 0 < t < 1 and r > 1
    assert task.path.radius(t) == pytest.approx(r, rel=1e-4)
    dense = np.linspace(0, 1, 20001)
    assert task.path.radius(dense).max() == pytest.approx(r, rel=1e-5)


def test_path_tangent_to_coregular_circle():
    raw = path_with(waypoints=[["7/15", -0.3], ["7/15", 0.3]])
    task = parse_task(raw)
    assert len(task.path.breaks) == 2
    assert task.path.radius(0.5) == pytest.approx(7 / 15, abs=1e-15)
    with pytest.raises(InputError) as info:
        analyse(task.path, task.robot.links)
    assert info.value.field == "path.waypoints"
    assert "tangential" in info.value.message
    assert "0.5000" in info.value.message  # where it touches


def test_path_ending_on_coregular_circle_is_valid():
    task = load_task(TASKS / "task3.yaml")
    st = analyse(task.path, task.robot.links)
    assert [c.t for c in st.crossings] == [0.0, 1.0]
    for c in st.crossings:
        assert c.radius == pytest.approx(7 / 15, abs=1e-12)
        assert c.direction == 0
    assert [s.type_name for s in st.subtasks] == ["C1"]


def test_minimal_task_structure():
    _, st = _analyse(copy.deepcopy(MINIMAL))
    assert [round(c.radius, 12) for c in st.crossings] == [round(7 / 15, 12), round(1 / 3, 12)]
    assert [c.direction for c in st.crossings] == [-1, -1]
    assert [s.type_name for s in st.subtasks] == ["S1", "C2", "T1"]


# -- the task path ---------------------------------------------------------------------------


SPLINE_CASES = [
    (MINIMAL["path"]["waypoints"], None, "not-a-knot"),
    ([[0.62, -0.10], [0.42, 0.10], [0.25, 0.32], [0.05, 0.60]], [0, 0.2, 0.7, 1], "natural"),
    ([[0.6, 0.0], [0.4, 0.3], [0.2, 0.1]], None, "clamped"),
    ([[7 / 15, -0.3], [7 / 15, 0.3]], None, "not-a-knot"),
]


@settings(max_examples=40, deadline=None)
@given(case=st.sampled_from(SPLINE_CASES), t=st.floats(1e-3, 1 - 1e-3))
def test_task_path_derivatives_are_finite_differences(case, t):
    wps, times, spline = case
    path = TaskPath(np.array(wps), None if times is None else np.array(times, float), spline)
    h = 1e-6
    fd1 = (path.x(t + h) - path.x(t - h)) / (2 * h)
    np.testing.assert_allclose(path.xdot(t), fd1, atol=1e-7)
    # ẍ is continuous but x⃛ jumps at the knots: the error there is O(h |Δx⃛|)
    h2 = 1e-7
    fd2 = (path.xdot(t + h2) - path.xdot(t - h2)) / (2 * h2)
    np.testing.assert_allclose(path.xddot(t), fd2, atol=1e-5)
    assert path.radius(t) == pytest.approx(np.linalg.norm(path.x(t)), rel=1e-14)


@pytest.mark.parametrize("case", SPLINE_CASES, ids=["minimal", "natural", "clamped", "line"])
def test_task_path_interpolates_and_vectorises(case):
    wps, times, spline = case
    path = TaskPath(np.array(wps), None if times is None else np.array(times, float), spline)
    np.testing.assert_allclose(path.x(path.times), wps, atol=1e-14)
    t = np.linspace(0, 1, 11)
    assert path.x(t).shape == (11, 2)
    assert path.xdot(t).shape == (11, 2)
    np.testing.assert_allclose(path.x(t), [path.x(s) for s in t], atol=1e-15)
    np.testing.assert_allclose(path.breaks, path.times)


@pytest.mark.parametrize("case", SPLINE_CASES, ids=["minimal", "natural", "clamped", "line"])
def test_radius_squared_pieces(case):
    wps, times, spline = case
    path = TaskPath(np.array(wps), None if times is None else np.array(times, float), spline)
    pieces = path.radius_squared_pieces()
    assert len(pieces) == len(path.breaks) - 1
    for i, poly in enumerate(pieces):
        assert poly.order <= 6
        t0, t1 = path.breaks[i], path.breaks[i + 1]
        t = np.linspace(t0, t1, 50)
        np.testing.assert_allclose(poly(t - t0), np.sum(path.x(t) ** 2, axis=-1),
                                   rtol=1e-12, atol=1e-14)
