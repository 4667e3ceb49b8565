"""Task model: the end-effector path x(t) and the task file that defines it.

A task file (YAML) names the robot, the waypoints of a cubic-spline task path over normalised
time t ∈ [0, 1], the boundary conditions and per-stage parameters.  Only ``name``,
``robot`` and ``path.waypoints`` are required.  Parsing reports the first problem as an
:class:`~pipeline.model.errors.InputError` naming the field; every number must be finite and
within the limits below (so nothing downstream overflows or runs for days), and the file is
read by :mod:`pipeline.model.safe_yaml`.  Geometric checks that need the robot's
structure (reachability, tangency to coregular circles) live in :mod:`pipeline.roadmap.structure`.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from pipeline.model.errors import InputError
from pipeline.model.limits import JointLimits, build_limits, parse_limit_list
from pipeline.model.params import TaskParams, params_dict, parse_params
from pipeline.model.pose import PoseReduction
from pipeline.model.robots import BUILTIN_ROBOTS, PlanarArm, transmission_weights
from pipeline.model.safe_yaml import read_task_yaml
from pipeline.model.urdf import JointMap, read_planar_arm
from pipeline.model.values import key_text, number_text, parse_number, shown

SPLINE_ENDS = ("not-a-knot", "natural", "clamped", "periodic")
TOP_KEYS = {"name", "description", "robot", "path", "boundary", "params"}
PATH_KEYS = {"waypoints", "times", "spline", "orientation", "duration"}
ROBOT_KEYS = {"links", "weights", "name", "urdf", "tool", "joints", "limits"}
JOINT_KEYS = {"names", "offsets", "signs"}


class TaskPath:
    """Cubic-spline task path x(t) through waypoints, t ∈ [0, 1].

    Parameters
    ----------
    waypoints : array_like of shape (N, 2)
        Points the end effector passes, N ≥ 2.
    times : array_like of shape (N,), optional
        Strictly increasing, from 0 to 1; default uniform.
    spline : str
        End condition, one of scipy's ``CubicSpline`` ``bc_type`` names.
    """

    # the cost terms of a varying 4R orientation (pipeline.model.pose.Drift); None otherwise
    drift = None

    def __init__(self, waypoints: np.ndarray, times: np.ndarray | None = None,
                 spline: str = "not-a-knot") -> None:
        self.waypoints = np.asarray(waypoints, dtype=float)
        n = len(self.waypoints)
        self.times = np.linspace(0.0, 1.0, n) if times is None else np.asarray(times, float)
        self.spline_kind = spline
        self._spline = CubicSpline(self.times, self.waypoints, bc_type=spline, axis=0)
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)

    def x(self, t: np.ndarray | float) -> np.ndarray:
        """Task point(s) x(t), shape ``(..., 2)``."""
        return self._spline(t)

    def xdot(self, t: np.ndarray | float) -> np.ndarray:
        """Task velocity ẋ(t)."""
        return self._d1(t)

    def xddot(self, t: np.ndarray | float) -> np.ndarray:
        """Task acceleration ẍ(t)."""
        return self._d2(t)

    def radius(self, t: np.ndarray | float) -> np.ndarray:
        """Distance |x(t)| of the end effector from the base."""
        return np.linalg.norm(self._spline(t), axis=-1)

    @property
    def breaks(self) -> np.ndarray:
        """Spline knots (the waypoint times)."""
        return self._spline.x

    def radius_squared_pieces(self) -> list[np.poly1d]:
        """|x(t)|² on each spline interval as a polynomial in (t − t_i): degree ≤ 6."""
        c = self._spline.c  # (4, pieces, 2), highest power first
        polys = []
        for i in range(c.shape[1]):
            px = np.poly1d(c[:, i, 0])
            py = np.poly1d(c[:, i, 1])
            polys.append(px * px + py * py)
        return polys

    def radius_extrema(self) -> np.ndarray:
        """Times of all local extrema of |x(t)| plus the endpoints and knots, sorted.

        |x(t)|² is a degree-6 polynomial on each spline interval, so its extrema are the real
        roots of a degree-5 polynomial: exact brackets for every crossing."""
        times = [0.0, 1.0]
        breaks = self.breaks
        for i, poly in enumerate(self.radius_squared_pieces()):
            h = breaks[i + 1] - breaks[i]
            for root in poly.deriv().roots:
                if abs(root.imag) < 1e-9 and -1e-12 <= root.real <= h + 1e-12:
                    times.append(float(np.clip(breaks[i] + root.real, 0.0, 1.0)))
            times.append(float(breaks[i]))
        return np.unique(np.array(times))


class WristPath(TaskPath):
    """The wrist path w(t) = x(t) − l₄ (cos φ(t), sin φ(t)) of a 4R pose task whose
    orientation φ(t) varies: no longer a spline of its waypoints, so its derivatives are
    those of the composition, and its radius extrema are found numerically (64 samples per
    knot interval, then the roots of d|w|²/dt between sign changes, to 1e-15)."""

    SAMPLES = 64

    def __init__(self, tool_path: TaskPath, phi: CubicSpline, tool: float, drift) -> None:
        self.tool_path, self.phi, self.tool, self.drift = tool_path, phi, float(tool), drift
        self.times = tool_path.times
        self.spline_kind = tool_path.spline_kind
        self.waypoints = self.x(self.times)
        if self.spline_kind == "periodic":  # φ closes up to whole turns: the same point
            self.waypoints[-1] = self.waypoints[0]
        self._breaks = np.union1d(tool_path.breaks, phi.x)

    def _dirs(self, t):
        phi = np.asarray(self.phi(t))
        return np.stack([np.cos(phi), np.sin(phi)], -1), np.stack([-np.sin(phi), np.cos(phi)], -1)

    def x(self, t: np.ndarray | float) -> np.ndarray:
        u, _ = self._dirs(t)
        return self.tool_path.x(t) - self.tool * u

    def xdot(self, t: np.ndarray | float) -> np.ndarray:
        _, n = self._dirs(t)
        return self.tool_path.xdot(t) - self.tool * np.asarray(self.phi(t, 1))[..., None] * n

    def xddot(self, t: np.ndarray | float) -> np.ndarray:
        u, n = self._dirs(t)
        w1, w2 = np.asarray(self.phi(t, 1))[..., None], np.asarray(self.phi(t, 2))[..., None]
        return self.tool_path.xddot(t) - self.tool * (w2 * n - w1 * w1 * u)

    def radius(self, t: np.ndarray | float) -> np.ndarray:
        return np.linalg.norm(self.x(t), axis=-1)

    @property
    def breaks(self) -> np.ndarray:
        return self._breaks

    def radius_squared_pieces(self) -> list[np.poly1d]:
        raise TypeError("the wrist path of a varying orientation is not a polynomial spline")

    def radius_extrema(self) -> np.ndarray:
        from scipy.optimize import brentq

        def slope(s):  # ½ d|w|²/dt
            return float(np.dot(self.x(s), self.xdot(s)))

        times = [0.0, 1.0, *self._breaks.tolist()]
        for a, b in zip(self._breaks[:-1], self._breaks[1:], strict=True):
            s = np.linspace(a, b, self.SAMPLES + 1)
            f = np.einsum("ni,ni->n", self.x(s), self.xdot(s))
            for i in np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0):
                times.append(brentq(slope, s[i], s[i + 1], xtol=1e-15, rtol=1e-15))
            times.extend(s[1:-1][f[1:-1] == 0].tolist())
        return np.unique(np.clip(np.array(times), 0.0, 1.0))


@dataclass(frozen=True)
class Boundary:
    """Boundary conditions: ``free`` (default), ``fixed`` (given configurations), ``periodic``."""

    kind: str = "free"
    start: tuple[float, ...] | None = None
    end: tuple[float, ...] | None = None


@dataclass(frozen=True, eq=False)
class Task:
    """A resolved task: everything defaulted, validated for types and shapes."""

    name: str
    robot: PlanarArm
    path: TaskPath
    boundary: Boundary
    params: TaskParams
    description: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    pose: PoseReduction | None = None  # a 4R pose task, planned as its wrist's position task
    joints: JointMap | None = None  # the robot's own joint names and zeros (URDF)
    limits: JointLimits | None = None  # robot.limits (or the URDF's), None: no joint limited
    # seconds the task takes (path.duration): bb plans over t ∈ [0, 1], so the duration
    # scales the reported times and costs only (pipeline.model.units), and it is not part of
    # the canonical task: changing it reuses every artifact
    duration: float = 1.0

    def canonical(self) -> dict[str, Any]:
        """The resolved task as plain data: what stage hashes and artifacts record (a pose
        task adds its 4R arm and orientation; a 3R task's data is as it always was; the
        duration and the joint map, which only change how results are shown, are left out)."""
        data = {
            "name": self.name,
            "robot": {"name": self.robot.name, "links": self.robot.links.tolist(),
                      "W": self.robot.W.tolist()},
            "path": {"waypoints": self.path.waypoints.tolist(), "times": self.path.times.tolist(),
                     "spline": self.path.spline_kind},
            "boundary": {"kind": self.boundary.kind,
                         "start": list(self.boundary.start) if self.boundary.start else None,
                         "end": list(self.boundary.end) if self.boundary.end else None},
        }
        if self.pose is not None:
            data["pose"] = self.pose.canonical()
        if self.limits is not None:  # only then: an unlimited task keeps its old hash
            data["robot"].update(self.limits.canonical())
            if self.joints is not None:  # the robot's own angles depend on its joint map
                data["robot"]["joints"] = self.joints.canonical()
        # robot.joints (names, zeros, directions) only relabels what leaves the pipeline
        # (fixed ends are read into bb's angles above): like path.duration it is not hashed,
        # so adding or renaming joints reuses every artifact
        return data

    def self_contained(self) -> dict[str, Any] | None:
        """The task mapping with a URDF robot written out (links, weights, joint map), so a
        run directory's copy loads without the URDF file; None when nothing refers to a
        file (the task file's bytes are copied as they are)."""
        robot = self.source.get("robot")
        if not (isinstance(robot, dict) and "urdf" in robot):
            return None
        arm = self.pose.arm if self.pose is not None else self.robot
        inline = {"links": arm.links.tolist(), "name": arm.name,
                  "joints": self.joints.canonical()}
        if self.limits is not None:
            inline["limits"] = self.limits.canonical()["limits"]
        if robot.get("weights", "transmission") != "transmission":
            inline["weights"] = arm.W.tolist()
        return {**self.source, "robot": inline}

    def stage_params(self, stage: str) -> dict[str, Any]:
        """The parameters of ``stage`` as plain data (for hashing and for the artifact)."""
        return params_dict(self.params.of(stage))

    def hash(self) -> str:
        """sha256 of the canonical task (without parameters; stages add theirs)."""
        return sha256_of(self.canonical())


def sha256_of(obj: Any) -> str:
    """Stable hash of JSON-able data (sorted keys, floats by repr)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)
    return hashlib.sha256(text.encode()).hexdigest()


# -- parsing ---------------------------------------------------------------------------------

# Limits of a task (README, "Task files"): sizes that keep the door checks and Step 1 quick, and
# number ranges far beyond any sensible arm but well inside what floats square and invert.
MAX_WAYPOINTS = 1000
MAX_COORDINATE = 1e4  # |x|, |y| of a waypoint
MIN_TIME_STEP = 1e-6  # between consecutive waypoint times
LINK_RANGE = (1e-3, 1e3)
W_SCALE = (1e-3, 10.0)  # the largest eigenvalue of W: bb's tolerances are in W's units
MAX_CONDITION = 1e6  # of W
MAX_ANGLE = 1e3  # |q_i| of a fixed boundary configuration [rad]
MAX_NAME = 100  # characters of the task's and the robot's name
MIN_DURATION, MAX_DURATION = 1e-3, 1e6  # seconds of path.duration


def _unknown(where: str, mapping: dict, allowed: set[str]) -> None:
    for key in mapping:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise InputError(f"{prefix}{key_text(key)}",
                             f"unknown key; allowed keys are: {', '.join(sorted(allowed))}")


def _number(field_name: str, value: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    """A finite number in [lo, hi], or an InputError naming the field and the range."""
    try:
        out = parse_number(value)
    except ValueError as exc:
        raise InputError(field_name, str(exc)) from None
    if not math.isfinite(out) or not lo <= out <= hi:
        bounds = "" if lo == -math.inf and hi == math.inf else \
            f">= {number_text(lo)} and <= {number_text(hi)}"
        allowed = bounds if math.isfinite(out) else \
            f"finite{f' ({bounds})' if bounds else ''}"
        raise InputError(field_name, f"must be {allowed}, got {shown(value)}")
    return out


def _vector(field_name: str, value: Any, length: int | None = None, lo: float = -math.inf,
            hi: float = math.inf) -> np.ndarray:
    if not isinstance(value, list | tuple):
        raise InputError(field_name, f"must be a list of numbers, got {shown(value)}")
    if length is not None and len(value) != length:
        raise InputError(field_name, f"must have {length} entries, got {len(value)}")
    return np.array([_number(f"{field_name}[{i}]", v, lo, hi) for i, v in enumerate(value)],
                    dtype=float)


def _name(field_name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise InputError(field_name, f"must be a string, got {shown(value)}")
    if len(value) > MAX_NAME:
        raise InputError(field_name, f"must be at most {MAX_NAME} characters, got "
                         f"{len(value)}")
    return value


def _check_conditioning(W: np.ndarray, given: bool) -> None:
    """W (symmetric positive definite) must be well conditioned: the planner and the
    deformations invert it and take its square root."""
    eig = np.linalg.eigvalsh(W)
    if eig.max() / eig.min() > MAX_CONDITION:
        what = "" if given else "the transmission weights of these links: "
        raise InputError("robot.weights", f"{what}the condition number of W must be at most "
                         f"{number_text(MAX_CONDITION)}, got {number_text(eig.max() / eig.min())}"
                         " (W is nearly singular)")


def _check_scale(W: np.ndarray) -> None:
    """W's largest eigenvalue within :data:`W_SCALE`.  The optimum does not depend on W's
    scale (the cost scales with it), but the roadmap's trace step and the planner's and
    deformer's tolerances are lengths in W's norm: at 1e3 the roadmap took 30× longer, at
    1e4 and at 1e-6 it failed."""
    top = float(np.linalg.eigvalsh(W).max())
    lo, hi = W_SCALE
    if top > 0 and not lo <= top <= hi:  # top <= 0: not positive definite, said below
        raise InputError("robot.weights", f"the largest eigenvalue of W must be from "
                         f"{number_text(lo)} to {number_text(hi)}, got {number_text(top)}: "
                         f"{_rescale(top)} (the optimal path does not change, and its cost "
                         "scales by the same factor)")


def _rescale(top: float) -> str:
    """The advice: a power of ten that brings ``top`` to between 1 and 10."""
    e = int(np.floor(np.log10(top)))
    return f"divide W by 1e{e}" if e > 0 else f"multiply W by 1e{-e}"


def _parse_robot(raw: Any, base_dir: Path
                 ) -> tuple[PlanarArm, JointMap | None, tuple | None]:
    """The robot (3 or 4 links), from a URDF or ``robot.joints`` its own joint names and
    zero offsets, and its joint limits (``robot.limits``, else the URDF's; None: no limit);
    a relative ``urdf`` path is taken from ``base_dir`` (the task file's)."""
    if isinstance(raw, str):
        if raw not in BUILTIN_ROBOTS:
            raise InputError("robot", f"unknown built-in robot {shown(raw)}; known: "
                             f"{', '.join(BUILTIN_ROBOTS)} (or give links and weights)")
        return BUILTIN_ROBOTS[raw](), None, None
    if not isinstance(raw, dict):
        raise InputError("robot", "must be a built-in name like paper-3r or a mapping with links")
    _unknown("robot", raw, ROBOT_KEYS)
    joints = None
    urdf_limits: tuple = ()
    if "urdf" in raw:
        for key in ("links", "joints"):
            if key in raw:
                raise InputError(f"robot.{key}", "comes from the URDF: give robot.urdf or "
                                 f"robot.{key}, not both")
        if not isinstance(raw["urdf"], str) or not raw["urdf"].strip():
            raise InputError("robot.urdf", f"must be a file name, got {shown(raw['urdf'])}")
        tool = raw.get("tool")
        if tool is not None and not isinstance(tool, str):
            raise InputError("robot.tool", f"must be a link name, got {shown(tool)}")
        f = Path(raw["urdf"])
        from_urdf = read_planar_arm(f if f.is_absolute() else base_dir / f, tool)
        links_raw: Any = list(from_urdf.links)
        joints, default_name = from_urdf.joints, from_urdf.name
        urdf_limits = from_urdf.limits
    else:
        if "tool" in raw:
            raise InputError("robot.tool", "names a URDF link: it goes with robot.urdf")
        if "links" not in raw:
            raise InputError("robot.links", "missing; give the link lengths, e.g. "
                             "[6/15, 5/15, 4/15] (or robot.urdf: a URDF file)")
        links_raw = raw["links"]
        default_name = "custom-3r"
    if isinstance(links_raw, list | tuple) and len(links_raw) not in (3, 4):
        raise InputError("robot.links", f"bb plans for one degree of redundancy: give 3 link "
                         f"lengths (a position task) or 4 (a pose task, with path.orientation), "
                         f"got {len(links_raw)}")
    links = _vector("robot.links", links_raw)
    n = len(links)
    if np.any(links <= 0):
        raise InputError("robot.links", "link lengths must be positive (lengths in any "
                         "one unit, e.g. [0.4, 0.3333, 0.2667])")
    links = _vector("robot.links", links_raw, n, *LINK_RANGE)
    if "joints" in raw:
        joints = _parse_joints(raw["joints"], n)
    weights = raw.get("weights", "transmission")
    if isinstance(weights, str) and weights == "transmission":
        W = transmission_weights(links)
    elif isinstance(weights, list) and weights and all(isinstance(r, list) for r in weights):
        if len(weights) != n:
            raise InputError("robot.weights", f"must be a {n}x{n} matrix, got {len(weights)} "
                             "rows")
        W = np.array([_vector(f"robot.weights[{i}]", r, n) for i, r in enumerate(weights)])
    elif isinstance(weights, list):
        W = np.diag(_vector("robot.weights", weights, n))
    else:
        raise InputError("robot.weights", f"must be 'transmission', a list (the diagonal) or a "
                         f"{n}x{n} matrix, got {shown(weights)}")
    given = weights != "transmission"
    if given and np.isfinite(W).all() and np.allclose(W, W.T):
        _check_scale(W)
    name = _name("robot.name", raw.get("name", default_name))
    try:
        arm = PlanarArm(links, W, name=name)
    except ValueError as exc:
        raise InputError("robot.weights", str(exc)) from None
    _check_conditioning(arm.W, given)
    if "limits" in raw:
        limits = None if raw["limits"] is None else parse_limit_list(raw["limits"], n)
    else:
        limits = urdf_limits or None
    if limits is not None and all(g is None for g in limits):
        limits = None
    return arm, joints, limits


def _parse_joints(raw: Any, n: int) -> JointMap:
    """``robot.joints``: the robot's joint names, and the offsets and signs that map bb's
    angles to its own (q_robot = sign · (q_bb − offset)); a URDF robot's run directory
    keeps them this way."""
    if not isinstance(raw, dict):
        raise InputError("robot.joints", "must be a mapping: {names: [...], offsets: [...], "
                         "signs: [...]}")
    _unknown("robot.joints", raw, JOINT_KEYS)
    names = raw.get("names", [f"q{i + 1}" for i in range(n)])
    if not isinstance(names, list) or len(names) != n:
        raise InputError("robot.joints.names", f"must be a list of {n} names")
    names = [_name(f"robot.joints.names[{i}]", v) for i, v in enumerate(names)]
    offsets = _vector("robot.joints.offsets", raw.get("offsets", [0.0] * n), n, -MAX_ANGLE,
                      MAX_ANGLE)
    signs = _vector("robot.joints.signs", raw.get("signs", [1.0] * n), n)
    if not np.all(np.abs(signs) == 1):
        raise InputError("robot.joints.signs", "must each be 1 or -1")
    return JointMap(tuple(names), tuple(float(c) for c in offsets),
                    tuple(float(v) for v in signs))

def _parse_path(raw: Any) -> TaskPath:
    if not isinstance(raw, dict):
        raise InputError("path", "must be a mapping with waypoints: [[x, y], ...]")
    _unknown("path", raw, PATH_KEYS)
    if "waypoints" not in raw:
        raise InputError("path.waypoints", "missing; give a list of [x, y] points")
    wps = raw["waypoints"]
    if not isinstance(wps, list):
        raise InputError("path.waypoints", f"must be a list of [x, y] points, got {shown(wps)}")
    if len(wps) < 2:
        raise InputError("path.waypoints", f"needs at least 2 points, got {len(wps)}")
    if len(wps) > MAX_WAYPOINTS:
        raise InputError("path.waypoints", f"at most {MAX_WAYPOINTS} points, got {len(wps)}: "
                         "resample the path")
    pts = np.array([_vector(f"path.waypoints[{i}]", p, 2, -MAX_COORDINATE, MAX_COORDINATE)
                    for i, p in enumerate(wps)])
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) == 0):
        i = int(np.argmin(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
        raise InputError(f"path.waypoints[{i + 1}]", "repeats the previous point")
    times = None
    if raw.get("times") is not None:
        times = _vector("path.times", raw["times"], len(pts))
        if abs(times[0]) > 0 or abs(times[-1] - 1) > 0:
            raise InputError("path.times", "must start at 0 and end at 1 (normalised time)")
        gaps = np.diff(times)
        if np.any(gaps < MIN_TIME_STEP):
            i = int(np.argmin(gaps))
            what = "must be strictly increasing" if gaps[i] <= 0 else \
                f"must be at least {number_text(MIN_TIME_STEP)} apart"
            raise InputError("path.times", f"{what}: times[{i + 1}] - times[{i}] = "
                             f"{number_text(float(gaps[i]))}")
    spline = raw.get("spline", "not-a-knot")
    if not isinstance(spline, str) or spline not in SPLINE_ENDS:
        raise InputError("path.spline", f"must be one of {', '.join(SPLINE_ENDS)}, got "
                         f"{shown(spline)}")
    if spline == "periodic" and np.linalg.norm(pts[0] - pts[-1]) > 0:
        raise InputError("path.spline", "periodic needs the last waypoint equal to the first")
    return TaskPath(pts, times, spline)


def _parse_boundary(raw: Any, pose: PoseReduction | None = None,
                    joints: JointMap | None = None) -> Boundary:
    if raw is None or raw == "free":
        return Boundary("free")
    if raw == "periodic":
        return Boundary("periodic")
    if raw == "fixed":
        raise InputError("boundary", "fixed needs the configurations: "
                         "{type: fixed, start: [q1, q2, q3], end: [q1, q2, q3]}")
    if not isinstance(raw, dict):
        raise InputError("boundary", f"must be free, periodic or a mapping, got {shown(raw)}")
    _unknown("boundary", raw, {"type", "start", "end"})
    kind = raw.get("type")
    if not isinstance(kind, str) or kind not in ("free", "fixed", "periodic"):
        raise InputError("boundary.type", f"must be free, fixed or periodic, got {shown(kind)}")
    if kind != "fixed":
        if "start" in raw or "end" in raw:
            raise InputError("boundary", "start/end configurations only go with type: fixed")
        return Boundary(kind)
    n = 3 if pose is None else 4
    names = ", ".join(f"q{i + 1}" for i in range(n))
    for key in ("start", "end"):
        if key not in raw:
            raise InputError(f"boundary.{key}", f"missing; fixed needs [{names}] in radians")
    ends = [_vector(f"boundary.{key}", raw[key], n, -MAX_ANGLE, MAX_ANGLE)
            for key in ("start", "end")]
    if joints is not None:  # given in the robot's own joint angles
        ends = [joints.to_bb(q) for q in ends]
    if pose is not None:  # the robot's four joints: their sum must be the orientation
        for key, q in zip(("start", "end"), ends, strict=True):
            phi = float(pose.phi(0.0 if key == "start" else 1.0))
            off = float((q.sum() - phi + np.pi) % (2 * np.pi) - np.pi)
            if abs(off) > 1e-9:
                at = "" if not pose.varying else f" at t={0 if key == 'start' else 1}"
                raise InputError(f"boundary.{key}", f"q1 + q2 + q3 + q4 must equal "
                                 f"path.orientation{at} (mod 2π); it is {off:.3g} rad off")
        ends = [q[:3] for q in ends]
    return Boundary("fixed", tuple(ends[0]), tuple(ends[1]))


def parse_task(raw: Any, *, source: str = "task", base_dir: str | Path = ".") -> Task:
    """Validate a task mapping (as loaded from YAML) and fill in every default."""
    if not isinstance(raw, dict):
        raise InputError(source, "must be a YAML mapping with name, robot and path")
    if "seed" in raw:
        raise InputError("seed", "bb makes no random choice, so a seed changes nothing; "
                         "delete the key")
    _unknown("", raw, TOP_KEYS)
    for key in ("name", "robot", "path"):
        if key not in raw:
            raise InputError(key, "missing (required: name, robot, path)")
    name = raw["name"]
    if isinstance(name, (int, float)) and not isinstance(name, bool):
        raise InputError("name", f"YAML reads {shown(name)} as a number, not a name: quote it "
                         f"(name: '{shown(name)}')")
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise InputError("name", f"must be a word of letters, digits, '-', '_' or '.', "
                         f"got {shown(name)}")
    _name("name", name)
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise InputError("description", "must be text")
    robot, joints, given_limits = _parse_robot(raw["robot"], base_dir)
    path = _parse_path(raw["path"])
    orientation = _parse_orientation(raw["path"].get("orientation"), robot, path)
    pose = None
    if orientation is not None:  # a 4R pose task: plan for its wrist (pipeline.model.pose)
        pose = PoseReduction(robot, *orientation)
        robot = pose.wrist_arm()
        given = isinstance(raw["robot"], dict) and raw["robot"].get("weights") not in (
            None, "transmission")
        if given:
            _check_scale(robot.W)
        _check_conditioning(robot.W, given)
        if pose.varying:
            path = WristPath(path, pose.turn, pose.tool, pose.drift())
        else:
            path = TaskPath(pose.wrist_points(path.waypoints), path.times, path.spline_kind)
    boundary = _parse_boundary(raw.get("boundary"), pose, joints)
    limits = None if given_limits is None else _joint_limits(given_limits, joints, pose)
    if boundary.kind == "periodic" and np.linalg.norm(path.waypoints[0] - path.waypoints[-1]) > 0:
        raise InputError("boundary", "periodic needs a closed task path (last waypoint = first)")
    if boundary.kind == "periodic" and path.spline_kind != "periodic":
        # a periodic joint path has q̇(1) = q̇(0), so J q̇ = ẋ needs ẋ(1) = ẋ(0): only a
        # periodic spline guarantees that (any other one has a corner where the loop closes)
        raise InputError("boundary", "periodic ends need a task path that closes smoothly: "
                         "add `spline: periodic` under path")
    if boundary.kind == "fixed":
        for key, q in (("start", boundary.start), ("end", boundary.end)):
            x = path.x(0.0 if key == "start" else 1.0)
            err = float(np.linalg.norm(robot.fk(np.array(q)) - x))
            if err > 1e-9:
                raise InputError(f"boundary.{key}", f"configuration is {err:.3g} away from the "
                                 "task path's endpoint; it must satisfy f(q) = x")
    if limits is not None and boundary.kind == "fixed":
        for key, q in (("start", boundary.start), ("end", boundary.end)):
            _check_inside(limits, np.array(q), 0.0 if key == "start" else 1.0, key)
    params = parse_params(raw.get("params"))
    duration = float(_number("path.duration", raw["path"].get("duration", 1.0), MIN_DURATION,
                             MAX_DURATION))
    return Task(name, robot, path, boundary, params, description, dict(raw), pose, joints,
                limits, duration)


def _joint_limits(given: tuple, joints: JointMap | None, pose: PoseReduction | None
                  ) -> JointLimits | None:
    """The robot's own limits as rows on bb's coordinates (:mod:`pipeline.model.limits`)."""
    n = len(given)
    names = joints.names if joints is not None else tuple(f"q{i + 1}" for i in range(n))
    offsets = joints.offsets if joints is not None else (0.0,) * n
    signs = joints.signs if joints is not None else (1.0,) * n
    phi = None if pose is None or not pose.varying else pose.turn
    phi0 = 0.0 if pose is None else float(pose.orientation)
    return build_limits(given, names, offsets, signs, phi, phi0)


def _check_inside(limits: JointLimits, q: np.ndarray, t: float, key: str) -> None:
    """A fixed end must lie inside the limits, modulo 2π like the end itself (a joint whose
    range is below 2π is inside it in one turn only, the one the path starts in)."""
    margin = limits.margin(q, t)
    for k, j in enumerate(limits.joints):
        if margin[k] < -1e-12:
            raise InputError(f"boundary.{key}", f"the configuration at t={t:g} is outside "
                             f"robot.limits[{j}] ({limits.text(j)}): give an {key} inside "
                             "the limits, or widen them")

def _parse_orientation(raw: Any, robot: PlanarArm, path: TaskPath
                       ) -> tuple[float, CubicSpline | None] | None:
    """``path.orientation``: the end effector's angle φ, for (and only for) 4R arms: one
    constant angle, or one per waypoint, splined like the position (a periodic spline's
    orientation may close after whole turns, φ(1) = φ(0) + 2πk).  Returns (φ(0), the spline
    or None)."""
    if robot.dof == 3:
        if raw is not None:
            raise InputError("path.orientation", "an orientation needs a 4R arm (give 4 link "
                             "lengths); a 3R arm has one degree of redundancy for a position")
        return None
    if raw is None:
        raise InputError("path.orientation", "missing: a 4R arm tracks a pose; give the end "
                         "effector's angle in radians, e.g. orientation: -1.0472")
    if not isinstance(raw, list):
        return float(_number("path.orientation", raw, -MAX_ANGLE, MAX_ANGLE)), None
    n = len(path.times)
    if len(raw) != n:
        raise InputError("path.orientation", f"a varying orientation needs one angle per "
                         f"waypoint: {n} angles, got {len(raw)}")
    phi = np.array([_number(f"path.orientation[{i}]", v, -MAX_ANGLE, MAX_ANGLE)
                    for i, v in enumerate(raw)], dtype=float)
    if np.all(phi == phi[0]):
        return float(phi[0]), None  # constant after all: the exact constant-orientation task
    jumps = np.abs(np.diff(phi))
    if jumps.max() > np.pi:
        i = int(np.argmax(jumps))
        raise InputError(f"path.orientation[{i + 1}]", f"turns {jumps[i]:.3g} rad from the "
                         "previous waypoint (more than π): give the angles unwrapped, each "
                         "within π of the one before")
    if path.spline_kind != "periodic":
        return float(phi[0]), CubicSpline(path.times, phi, bc_type=path.spline_kind)
    turns = round((phi[-1] - phi[0]) / (2 * np.pi))
    if abs(phi[-1] - phi[0] - 2 * np.pi * turns) > 1e-9:
        raise InputError(f"path.orientation[{n - 1}]", "a periodic path's orientation must "
                         f"close: the last angle must equal the first ({phi[0]:.6g}) plus whole "
                         f"turns, got {phi[-1]:.6g}")
    # φ(t) = ψ(t) + 2πk·t with ψ periodic: φ̇ is periodic, so the loop closes smoothly
    sp = CubicSpline(path.times, phi - 2 * np.pi * turns * path.times, bc_type="periodic")
    sp.c[2] += 2 * np.pi * turns
    sp.c[3] += 2 * np.pi * turns * path.times[:-1]
    sp.extrapolate = True  # φ(1) = φ(0) + 2πk, not φ(0): no periodic wrap of the argument
    return float(phi[0]), sp


def _not_a_task_file(path: Path) -> str:
    """Why ``path`` cannot be read as a task file, in the user's words."""
    try:
        st = path.stat()
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "a loop of symbolic links, not a task file: point it at a YAML file"
        if path.is_symlink():
            return "a symbolic link to nothing (broken link): point it at a YAML file"
        if exc.errno == errno.EACCES:
            return "permission denied: make the file readable"
        return "no such task file"
    if stat.S_ISDIR(st.st_mode):
        return "is a directory without task.yaml: give a task file or a run directory"
    return ("not a regular file (a pipe, socket or device): give a task YAML file")


def load_task(path: str | Path) -> Task:
    """Read and validate a task YAML file (read safely: :mod:`pipeline.model.safe_yaml`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), _not_a_task_file(path))
    return parse_task(read_task_yaml(path), source=str(path), base_dir=path.parent)
