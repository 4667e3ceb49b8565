"""Planar serial arms from URDF files, read with yourdfpy.

A URDF describes a tree of links joined by joints, each joint with an origin (its frame at
zero angle, relative to the parent link) and an axis.  bb plans for planar serial arms with
three or four revolute joints: the chain from the root link to the ``tool`` link must hold
only revolute (or continuous) and fixed joints, and every revolute axis must be parallel to
the base frame's z axis, so the arm moves in the base x–y plane.  Then, at zero angles, the
joint origins p₁…pₙ and the tool point p_T give the link lengths lᵢ = |pᵢ₊₁ − pᵢ| (the last
one |p_T − pₙ|), and the direction of each link gives the offset between the URDF's zero and
bb's (bb measures qᵢ from the previous link's direction): q_bb,ᵢ = cᵢ + sᵢ q_urdf,ᵢ, with sᵢ =
−1 for an axis along −z.  :class:`JointMap` keeps the names, offsets and signs so results go
back to the robot in its own joint coordinates.

yourdfpy: maintained, pure Python (on lxml), reads URDF without loading meshes; see the
README's design notes.  Kept out of the import path of everything but this module (an
optional extra: ``pip install -e '.[urdf]'``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from pipeline.model.errors import InputError

FIELD = "robot.urdf"
PARALLEL_TOL = 1e-9  # |axis × z| of a joint axis that counts as parallel to z
MIN_LINK = 1e-9  # two joint axes closer than this coincide


@dataclass(frozen=True)
class JointMap:
    """The robot's own joint coordinates: q_robot = signs ⊙ (q_bb − offsets) (radians)."""

    names: tuple[str, ...]
    offsets: tuple[float, ...]
    signs: tuple[float, ...]

    def to_robot(self, q: np.ndarray) -> np.ndarray:
        """bb's relative angles (…, n) → the robot's joint angles."""
        return np.asarray(self.signs) * (np.asarray(q, dtype=float) - np.asarray(self.offsets))

    def rates_to_robot(self, qdot: np.ndarray) -> np.ndarray:
        """Velocities or accelerations (…, n): the offsets drop out."""
        return np.asarray(self.signs) * np.asarray(qdot, dtype=float)

    def to_bb(self, q_robot: np.ndarray) -> np.ndarray:
        """The robot's joint angles → bb's (for configurations a user gives, e.g. fixed ends)."""
        return np.asarray(self.offsets) + np.asarray(self.signs) * np.asarray(q_robot, float)

    def canonical(self) -> dict:
        return {"names": list(self.names), "offsets": list(self.offsets),
                "signs": list(self.signs)}


@dataclass(frozen=True)
class UrdfArm:
    """What bb takes from a planar arm's URDF: its name, link lengths and joint map."""

    name: str
    links: tuple[float, ...]
    joints: JointMap
    # the robot's own joint limits [lower, upper] from <limit>; None for a continuous joint
    # or a range of 2π or more (which limits nothing on a revolute joint)
    limits: tuple[tuple[float, float] | None, ...] = ()


def read_planar_arm(path: str | Path, tool: str | None = None) -> UrdfArm:
    """The planar serial arm from the root link of the URDF at ``path`` to link ``tool``
    (default: the one leaf link, when there is one); raises InputError saying what in the
    file is not a planar chain of 3 or 4 revolute joints."""
    urdf = _load(Path(path))
    robot = urdf.robot
    links = {lk.name for lk in robot.links}
    parent_joint = {}
    for j in robot.joints:
        if j.child in parent_joint:
            raise InputError(FIELD, f"link {j.child!r} has two parent joints: not a tree")
        parent_joint[j.child] = j
    roots = sorted(links - set(parent_joint))
    if len(roots) != 1:
        raise InputError(FIELD, f"needs one root link, found {len(roots)}: {roots[:4]}")
    if tool is None:
        leaves = sorted(links - {j.parent for j in robot.joints})
        if len(leaves) != 1:
            raise InputError("robot.tool", f"missing: the URDF has {len(leaves)} leaf links "
                             f"({', '.join(leaves[:6])}); name the tool link")
        tool = leaves[0]
    if tool not in links:
        raise InputError("robot.tool", f"no link {tool!r} in the URDF; its links are "
                         f"{', '.join(sorted(links)[:8])}")
    chain = []
    at = tool
    while at in parent_joint:
        chain.append(parent_joint[at])
        at = parent_joint[at].parent
    chain.reverse()
    return _planar(robot.name or Path(path).stem, chain)


def _load(path: Path):
    try:
        import yourdfpy
    except ImportError:
        raise InputError(FIELD, "reading URDF needs yourdfpy: pip install -e '.[urdf]'") \
            from None
    if not path.is_file():
        raise InputError(FIELD, f"{path} is not a file (a directory, device or pipe): give "
                         "the .urdf file" if path.exists() else f"no such file {path}")
    try:  # strictly well-formed first: yourdfpy would recover from broken XML and log it
        ElementTree.parse(path)
    except (ElementTree.ParseError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(FIELD, f"{path} is not a readable URDF (not well-formed XML: "
                         f"{str(exc)[:120]})") from None
    log = logging.getLogger("yourdfpy")
    level = log.level
    log.setLevel(logging.CRITICAL)  # its messages would break the one-line error
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False,
                                  load_collision_meshes=False)
    except Exception as exc:  # lxml / yourdfpy parse errors of many kinds
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else ""
        raise InputError(FIELD, f"{path} is not a readable URDF ({type(exc).__name__}: "
                         f"{first})") from None
    finally:
        log.setLevel(level)


def _planar(name: str, chain: list) -> UrdfArm:
    """Link lengths and the joint map of a chain of joints (root first)."""
    T = np.eye(4)
    points, signs, names, limits = [], [], [], []
    for j in chain:
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        T = T @ origin
        if j.type == "fixed":
            continue
        if j.type not in ("revolute", "continuous"):
            raise InputError(FIELD, f"joint {j.name!r} is {j.type}: bb plans for chains of "
                             "revolute joints (fixed joints may sit between them)")
        axis = T[:3, :3] @ (np.array([1.0, 0.0, 0.0]) if j.axis is None else
                            np.asarray(j.axis, dtype=float))
        axis /= np.linalg.norm(axis)
        if np.linalg.norm(np.cross(axis, [0.0, 0.0, 1.0])) > PARALLEL_TOL:
            raise InputError(FIELD, f"joint {j.name!r} turns about {np.round(axis, 6).tolist()}"
                             " in the base frame: a planar arm's joint axes are all parallel "
                             "to the base z axis")
        points.append(T[:2, 3].copy())
        signs.append(1.0 if axis[2] > 0 else -1.0)
        names.append(j.name)
        limits.append(_limit(j))
    if len(points) not in (3, 4):
        raise InputError(FIELD, f"the chain to the tool has {len(points)} revolute joints: bb "
                         "plans for 3 (a position task) or 4 (a pose task)")
    points.append(T[:2, 3].copy())  # the tool point
    steps = np.diff(np.array(points), axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    for i, ln in enumerate(lengths):
        if ln < MIN_LINK:
            what = f"joint {names[i + 1]!r}" if i + 1 < len(names) else "the tool point"
            raise InputError(FIELD, f"joint {names[i]!r} and {what} lie on one axis (link "
                             f"length {ln:.3g}): not an arm bb can plan for")
    absolute = np.arctan2(steps[:, 1], steps[:, 0])
    offsets = np.diff(np.concatenate([[0.0], absolute]))
    offsets = (offsets + np.pi) % (2 * np.pi) - np.pi
    # bb's joint i turns everything beyond it the same way as the robot's (sign s_i); with
    # q_bb = c + s q_robot the offsets are the zero-angle link directions, relative.
    return UrdfArm(name, tuple(float(x) for x in lengths),
                   JointMap(tuple(names), tuple(float(c) for c in offsets), tuple(signs)),
                   tuple(limits))


def _limit(joint) -> tuple[float, float] | None:
    """A revolute joint's [lower, upper] when it limits something (a range below 2π)."""
    lim = getattr(joint, "limit", None)
    if joint.type != "revolute" or lim is None or lim.lower is None or lim.upper is None:
        return None
    lo, hi = float(lim.lower), float(lim.upper)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError(FIELD, f"joint {joint.name!r} has a <limit> that is not finite")
    if hi < lo:
        raise InputError(FIELD, f"joint {joint.name!r} has <limit lower={lo:g} upper={hi:g}>: "
                         "lower must not exceed upper")
    if hi == lo or hi - lo >= 2 * np.pi:  # URDF's "no limit" zeros, or a whole turn
        return None
    return lo, hi
