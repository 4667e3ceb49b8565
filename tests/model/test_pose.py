"""4R pose tasks (issue #11): the reduction to the 3R wrist task against direct 4R kinematics,
the task format's checks, and a pose task end to end through the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicSpline
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.model.errors import InputError
from pipeline.model.pose import PoseReduction
from pipeline.model.robots import PlanarArm
from pipeline.model.task import parse_task

LINKS4 = [0.4, 1 / 3, 0.25, 0.12]
W4 = np.array([[1.5, 0.2, 0.0, 0.1], [0.2, 1.0, 0.1, 0.0], [0.0, 0.1, 0.8, 0.05],
               [0.1, 0.0, 0.05, 0.6]])  # a full SPD matrix: the reduction must not assume diag


def _pose(phi: float = -1.0472) -> PoseReduction:
    return PoseReduction(PlanarArm(np.array(LINKS4), W4, name="four"), phi)


def test_wrist_configurations_are_4r_poses():
    """Any wrist configuration, completed by q4 = φ − Σq, puts the 4R tool at the wrist point
    plus l4 (cos φ, sin φ) with the orientation φ."""
    pose = _pose()
    q3 = np.random.default_rng(1).uniform(-np.pi, np.pi, (500, 3))
    q4 = pose.joints(q3)
    wrist = pose.wrist_arm()
    assert np.abs(pose.arm.fk(q4) - (wrist.fk(q3) + pose.wrist_offset())).max() < 1e-14
    assert np.abs(q4.sum(axis=1) - pose.orientation).max() < 1e-12
    # and the wrist point of the tool point is the wrist arm's end effector
    assert np.abs(pose.wrist_points(pose.arm.fk(q4)) - wrist.fk(q3)).max() < 1e-14


def test_the_cost_of_a_path_is_the_same_computed_both_ways():
    """½ q̇ᵀ W₄ q̇ over the robot's four joints equals ½ q̇₃ᵀ (Aᵀ W₄ A) q̇₃ of the wrist."""
    pose = _pose(0.3)
    rng = np.random.default_rng(2)
    t = np.linspace(0, 1, 9)
    sp = CubicSpline(t, rng.uniform(-2, 2, (9, 3)), axis=0)
    tt = np.linspace(0, 1, 20001)
    v3 = sp.derivative()(tt)
    v4 = pose.joint_rates(v3)
    rate3 = 0.5 * np.einsum("ni,ij,nj->n", v3, pose.wrist_arm().W, v3)
    rate4 = 0.5 * np.einsum("ni,ij,nj->n", v4, W4, v4)
    assert np.abs(rate3 - rate4).max() < 1e-12 * rate4.max()
    g3, g4 = np.trapezoid(rate3, tt), np.trapezoid(rate4, tt)
    assert g3 == pytest.approx(g4, rel=1e-13)


def _raw(**path) -> dict:
    return {"name": "pose", "robot": {"links": LINKS4, "weights": [1, 1, 1, 1]},
            "path": {"waypoints": [[0.62, -0.10], [0.42, 0.10], [0.25, 0.32]], **path}}


def test_a_pose_task_plans_for_the_wrist():
    task = parse_task(_raw(orientation=0.5))
    assert task.robot.dof == 3 and task.pose is not None and task.pose.orientation == 0.5
    off = LINKS4[3] * np.array([np.cos(0.5), np.sin(0.5)])
    assert np.abs(task.path.waypoints - (np.array(_raw()["path"]["waypoints"]) - off)
                  ).max() < 1e-15
    A = np.vstack([np.eye(3), -np.ones((1, 3))])
    assert np.array_equal(task.robot.W, A.T @ np.eye(4) @ A)
    assert task.canonical()["pose"]["orientation"] == 0.5
    # a 3R task's canonical data (its hash, every cached artifact's key) is as it was
    assert "pose" not in parse_task({**_raw(), "robot": "paper-3r"}).canonical()


@pytest.mark.parametrize(("robot", "path", "field", "words"), [
    ({"links": LINKS4}, {}, "path.orientation", "missing"),
    ("paper-3r", {"orientation": 0.5}, "path.orientation", "needs a 4R arm"),
    ({"links": LINKS4}, {"orientation": [0.1, 0.2]}, "path.orientation",
     "one angle per waypoint: 3 angles, got 2"),
    ({"links": LINKS4}, {"orientation": [0.1, 3.5, 0.3]}, "path.orientation[1]",
     "more than π"),
    ({"links": LINKS4}, {"orientation": [0.1, "x", 0.3]}, "path.orientation[1]", "number"),
    ({"links": LINKS4}, {"orientation": ".nan"}, "path.orientation", "finite"),
    ({"links": [0.4, 0.3, 0.2, 0.1, 0.05]}, {"orientation": 0}, "robot.links", "or 4"),
    ({"links": LINKS4, "weights": [1, 1, 1]}, {"orientation": 0}, "robot.weights",
     "4 entries"),
])
def test_pose_task_format_errors(robot, path, field, words):
    raw = _raw(**path)
    raw["robot"] = robot
    with pytest.raises(InputError) as exc:
        parse_task(raw)
    assert str(exc.value).startswith(field + ":") and words in str(exc.value), exc.value


def test_fixed_ends_of_a_pose_task_are_the_robots_four_joints():
    base = parse_task(_raw(orientation=0.5))
    wrist = base.robot
    from pipeline.kinematics.selfmotion import newton_project

    ends = []
    for t in (0.0, 1.0):
        q, _ = newton_project(wrist, base.path.x(np.array([t])), np.array([[0.1, 1.0, -1.0]]))
        ends.append(base.pose.joints(q[0]).tolist())
    raw = _raw(orientation=0.5)
    raw["boundary"] = {"type": "fixed", "start": ends[0], "end": ends[1]}
    task = parse_task(raw)
    assert np.allclose(task.boundary.start, ends[0][:3]) and len(task.boundary.end) == 3
    raw["boundary"]["start"] = [*ends[0][:3], ends[0][3] + 0.1]
    with pytest.raises(InputError, match=r"boundary.start: q1 \+ q2 \+ q3 \+ q4 must equal"):
        parse_task(raw)
    raw["boundary"]["start"] = ends[0][:3]
    with pytest.raises(InputError, match="boundary.start: must have 4 entries"):
        parse_task(raw)


@pytest.mark.slow
def test_a_pose_task_end_to_end_exports_four_joints_that_meet_it(tmp_path):
    """bb run and bb export on a short 4R pose task: the exported joints put the tool on the
    task path at the orientation, on a dense mesh, and the exported cost rate is the robot's
    own ½ q̇ᵀ W₄ q̇."""
    raw = {"name": "pose-e2e", "robot": {"links": LINKS4, "weights": np.diag(W4).tolist()},
           "path": {"waypoints": [[0.55, 0.05], [0.5, 0.2], [0.4, 0.3]],
                    "orientation": 0.7},
           "params": {"certify": {"time_budget_s": 1e5}}}  # a wall-clock budget: not on load
    f = tmp_path / "pose.yaml"
    f.write_text(yaml.safe_dump(raw))
    rd = tmp_path / "run"
    res = CliRunner().invoke(app, ["run", str(f), "--run-dir", str(rd), "--jobs", "1",
                                   "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["certified"] is True
    out = tmp_path / "p.json"
    res = CliRunner().invoke(app, ["export", str(rd), "--format", "json", "--samples", "4001",
                                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    q, v = np.array(d["q"]), np.array(d["qdot"])
    assert q.shape == (4001, 4) and v.shape == (4001, 4)
    task = parse_task(raw)
    tool = CubicSpline(np.linspace(0, 1, 3), np.array(raw["path"]["waypoints"]), axis=0)
    arm = task.pose.arm
    assert np.abs(arm.fk(q) - tool(np.array(d["t"]))).max() < 1e-6
    assert np.abs(q.sum(axis=1) - 0.7).max() < 1e-9
    rate = 0.5 * np.einsum("ni,ij,nj->n", v, arm.W, v)
    assert np.abs(rate - np.array(d["cost_rate"])).max() < 1e-9 * rate.max()
    assert np.trapezoid(rate, d["t"]) == pytest.approx(d["cost"], rel=1e-5)


def test_a_pose_task_out_of_reach_names_its_wrist_path():
    """The reach that fails is the first three links' for the wrist, not the whole arm's for
    the tool point the user wrote: the error must say which, or it reads as a wrong number."""
    from pipeline.roadmap.characterize import task_structure

    raw = _raw(orientation=0.5)
    raw["robot"] = {"links": [0.4, 0.3, 0.2, 0.1]}
    raw["path"]["waypoints"] = [[0.5, 0.0], [0.9, 0.3], [1.05, 0.1]]  # tool reach 1.0, wrist 0.9
    task = parse_task(raw)
    with pytest.raises(InputError, match=r"the wrist path \(the tool path moved 0.1 back along "
                       r"path.orientation\) leaves .* ≥ the first three links' full reach 0.9"):
        task_structure(task, task.params.roadmap)
    with pytest.raises(InputError, match="the path leaves .* the arm's full reach"):
        task_structure(parse_task({**raw, "robot": {"links": [0.4, 0.3, 0.2]},
                                   "path": {"waypoints": raw["path"]["waypoints"]}}),
                       task.params.roadmap)
