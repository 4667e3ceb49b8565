"""Planar arms from URDF (issue #11): the reader against the shipped Kazerounian arm, against
the URDF's own chain of transforms (rotated frames, an axis along −z, fixed joints between),
and broken URDFs; and a URDF robot's run directory that loads without the URDF file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("yourdfpy")

from pipeline.model.errors import InputError  # noqa: E402
from pipeline.model.robots import PlanarArm  # noqa: E402
from pipeline.model.task import load_task  # noqa: E402
from pipeline.model.urdf import read_planar_arm  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
KAZ = ROOT / "tasks" / "robots" / "kazerounian-4r.urdf"


def test_the_shipped_kazerounian_arm():
    arm = read_planar_arm(KAZ, "tool")
    assert arm.links == (7.0, 7.0, 4.0, 1.5)
    assert arm.joints.names == ("joint1", "joint2", "joint3", "joint4")
    assert arm.joints.offsets == (0.0,) * 4 and arm.joints.signs == (1.0,) * 4
    assert read_planar_arm(KAZ).links == arm.links  # the one leaf link is the default tool


def _joint(name, parent, child, xyz, rpy="0 0 0", axis="0 0 1", kind="revolute",
           limit="-3.2 3.2"):
    """A URDF joint; ``limit`` "lower upper" (a range of 2π or more limits nothing)."""
    ax = f'<axis xyz="{axis}"/>' if kind != "fixed" else ""
    lo, hi = limit.split()
    lim = (f'<limit lower="{lo}" upper="{hi}" effort="1" velocity="1"/>' if kind == "revolute"
           else "")
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{child}"/><origin xyz="{xyz}" rpy="{rpy}"/>{ax}{lim}</joint>')


def _urdf(tmp_path: Path, joints: list[str], links: list[str], name="arm") -> Path:
    f = tmp_path / f"{name}.urdf"
    f.write_text(f'<?xml version="1.0"?><robot name="{name}">'
                 + "".join(f'<link name="{n}"/>' for n in links) + "".join(joints)
                 + "</robot>")
    return f


LINKS = ["base", "a", "b", "c", "m", "tool"]
ODD = [  # rotated frames, an axis along −z, a z offset and a fixed joint before the tool
    _joint("j1", "base", "a", "0.1 0.2 0.3", "0 0 0.4"),
    _joint("j2", "a", "b", "0.5 0.1 0", "0 0 -0.7"),
    _joint("j3", "b", "c", "0.3 -0.2 0.05", "0 0 1.1", axis="0 0 -1"),
    _joint("f", "c", "m", "0.1 0 0", "0 0 0.3", kind="fixed"),
    _joint("t", "m", "tool", "0.15 0.05 0", kind="fixed"),
]


def _rot(axis: np.ndarray, q: float) -> np.ndarray:
    """Rodrigues: rotation by q about the unit ``axis``, as a 4×4 transform."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(q) * K + (1 - np.cos(q)) * K @ K
    return T


def _urdf_fk(f: Path, q: np.ndarray) -> np.ndarray:
    """The tool point by the URDF's own chain of transforms, at robot joint angles q."""
    import yourdfpy

    robot = yourdfpy.URDF.load(str(f), build_scene_graph=False, load_meshes=False).robot
    by_child = {j.child: j for j in robot.joints}
    chain, at = [], "tool"
    while at in by_child:
        chain.append(by_child[at])
        at = by_child[at].parent
    T, i = np.eye(4), 0
    for j in reversed(chain):
        T = T @ np.asarray(j.origin)
        if j.type != "fixed":
            T = T @ _rot(np.asarray(j.axis, float), q[i])
            i += 1
    return T[:2, 3]


def test_reader_matches_the_urdfs_own_kinematics(tmp_path):
    f = _urdf(tmp_path, ODD, LINKS)
    arm = read_planar_arm(f, "tool")
    assert len(arm.links) == 3 and arm.joints.signs == (1.0, 1.0, -1.0)
    planar = PlanarArm(np.array(arm.links))
    base = np.array([0.1, 0.2])  # the first joint's origin: bb's base sits on the first axis
    rng = np.random.default_rng(3)
    for q in rng.uniform(-np.pi, np.pi, (50, 3)):
        got = planar.fk(arm.joints.to_bb(q)) + base
        assert np.abs(got - _urdf_fk(f, q)).max() < 1e-12
        assert np.allclose(arm.joints.to_robot(arm.joints.to_bb(q)), q)


@pytest.mark.parametrize(("joints", "words"), [
    ([_joint("j1", "base", "a", "0 0 0"), _joint("j2", "a", "b", "1 0 0", kind="prismatic"),
      _joint("j3", "b", "c", "1 0 0"), _joint("t", "c", "tool", "1 0 0", kind="fixed")],
     "is prismatic"),
    ([_joint("j1", "base", "a", "0 0 0"), _joint("j2", "a", "b", "1 0 0", axis="0 1 0"),
      _joint("j3", "b", "c", "1 0 0"), _joint("t", "c", "tool", "1 0 0", kind="fixed")],
     "parallel to the base z axis"),
    ([_joint("j1", "base", "a", "0 0 0"), _joint("j2", "a", "b", "1 0 0"),
      _joint("t", "b", "tool", "1 0 0", kind="fixed")], "has 2 revolute joints"),
    ([_joint("j1", "base", "a", "0 0 0"), _joint("j2", "a", "b", "0 0 0.5"),
      _joint("j3", "b", "c", "1 0 0"), _joint("t", "c", "tool", "1 0 0", kind="fixed")],
     "lie on one axis"),
])
def test_urdfs_that_are_no_planar_chain_are_refused(tmp_path, joints, words):
    import re

    used = sorted(set(re.findall(r'link="([^"]+)"', "".join(joints))))
    f = _urdf(tmp_path, joints, used)
    with pytest.raises(InputError) as exc:
        read_planar_arm(f, "tool")
    assert str(exc.value).startswith("robot.urdf: ") and words in str(exc.value), exc.value


def test_broken_files_and_tools(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(InputError, match="robot.urdf: .* is not a readable URDF"):
        read_planar_arm(bad)
    with pytest.raises(InputError, match="robot.urdf: no such file"):
        read_planar_arm(tmp_path / "missing.urdf")
    with pytest.raises(InputError, match="robot.tool: no link 'gripper'"):
        read_planar_arm(KAZ, "gripper")
    f = _urdf(tmp_path, ODD + [_joint("x", "a", "extra", "0 1 0", kind="fixed")],
              LINKS + ["extra"], name="two-leaves")
    with pytest.raises(InputError, match="robot.tool: missing: the URDF has 2 leaf links"):
        read_planar_arm(f)


def test_a_urdf_task_and_its_run_directory_copy(tmp_path):
    """The task names the URDF relative to itself; the run directory's task.yaml has the
    robot written out and loads to the same task (the same hash) without the URDF."""
    from pipeline.store import stages

    f = _urdf(tmp_path, ODD, LINKS)
    task_file = tmp_path / "t.yaml"
    task_file.write_text(yaml.safe_dump({
        "name": "urdf3", "robot": {"urdf": f.name, "tool": "tool"},
        "path": {"waypoints": [[0.55, 0.3], [0.4, 0.5]]}}))
    task, rd = stages.resolve_target(task_file, tmp_path / "run")
    assert task.joints.names == ("j1", "j2", "j3")
    f.unlink()
    copy = load_task(rd / "task.yaml")
    assert copy.hash() == task.hash() and copy.joints == task.joints
    assert "urdf" not in yaml.safe_load((rd / "task.yaml").read_text())["robot"]


def test_a_urdf_arm_with_three_equal_wrist_links_is_refused_with_a_suggestion_that_works(
        tmp_path):
    """Wrist links [2, 2, 2] put three coregular radii at r = 2, and this path takes the wrist
    across it.  The suggestion must name all four links (the robot's, not the wrist's), say
    where a URDF arm's lengths come from, and work.  The Kazerounian arm's [7, 7, 4] (two at
    r = 4, a double crossing) is planned on the same kind of path."""
    from pipeline.roadmap.characterize import task_structure

    joints = [_joint("j1", "base", "a", "0 0 0"), _joint("j2", "a", "b", "2 0 0"),
              _joint("j3", "b", "c", "2 0 0"), _joint("j4", "c", "d", "2 0 0"),
              _joint("t", "d", "tool", "1.5 0 0", kind="fixed")]
    urdf = _urdf(tmp_path, joints, ["base", "a", "b", "c", "d", "tool"], "equal")
    raw = {"name": "eq", "robot": {"urdf": str(urdf), "tool": "tool", "weights": [1, 1, 1, 1]},
           "path": {"waypoints": [[1.5, 0.5], [2.5, 0.8], [3.5, 1.0]], "orientation": 0.3}}
    task = load_task(_write(tmp_path / "eq.yaml", raw))
    with pytest.raises(InputError) as info:
        task_structure(task, task.params.roadmap)
    msg = info.value.message
    assert info.value.field == "robot.links" and "URDF's joint origins" in msg, msg
    assert "three coregular radii at r = 2" in msg, msg
    links = yaml.safe_load(msg.split("e.g. links ")[1].split(" (")[0])
    assert len(links) == 4 and links[3] == 1.5
    raw["robot"] = {"links": links, "weights": [1, 1, 1, 1]}
    again = load_task(_write(tmp_path / "eq2.yaml", raw))
    task_structure(again, again.params.roadmap)  # the suggested arm runs
    raw = {"name": "kaz", "robot": {"urdf": str(KAZ), "tool": "tool", "weights": [1, 1, 1, 1]},
           "path": {"waypoints": [[2.346, 2.373], [3.185, 1.158], [4.5, 0.6]],
                    "orientation": -1.0472}}
    task = load_task(_write(tmp_path / "k.yaml", raw))
    st = task_structure(task, task.params.roadmap)  # the wrist crosses r = 4: double
    assert any(c.double for c in st.crossings)


def _write(path: Path, raw: dict) -> Path:
    path.write_text(yaml.safe_dump(raw))
    return path


def test_urdf_limits_become_the_tasks_limits_and_robot_limits_overrides_them(tmp_path):
    """<limit lower upper> of revolute joints (a range below 2π) limit the robot's own
    joints, through its joint map; the shipped arm's ±3.1416 is a whole turn: no limit."""
    limited = [_joint("j1", "base", "a", "0.1 0.2 0.3", "0 0 0.4", limit="-3 3"),
               _joint("j2", "a", "b", "0.5 0.1 0", "0 0 -0.7", limit="-3 3"),
               _joint("j3", "b", "c", "0.3 -0.2 0.05", "0 0 1.1", axis="0 0 -1", limit="-3 3"),
               *ODD[3:]]
    f = _urdf(tmp_path, limited, LINKS)
    arm = read_planar_arm(f, "tool")
    assert arm.limits == ((-3.0, 3.0),) * 3
    assert read_planar_arm(_urdf(tmp_path, ODD, LINKS, "wide"), "tool").limits == (None,) * 3
    task = tmp_path / "t.yaml"
    base = {"name": "u", "path": {"waypoints": [[0.6, 0.2], [0.5, 0.4]]}}
    task.write_text(yaml.safe_dump({**base, "robot": {"urdf": f.name, "tool": "tool"}}))
    lim = load_task(task).limits
    assert lim.joints == (0, 1, 2)
    j = arm.joints
    for k in range(3):  # θ = s (q − c): the bounds in bb's angles
        assert sorted([lim.lo[k], lim.hi[k]]) == pytest.approx(
            sorted([j.offsets[k] + j.signs[k] * -3.0, j.offsets[k] + j.signs[k] * 3.0]))
    task.write_text(yaml.safe_dump({**base, "robot": {"urdf": f.name, "tool": "tool",
                                                      "limits": None}}))
    assert load_task(task).limits is None
    assert read_planar_arm(KAZ, "tool").limits == (None,) * 4
