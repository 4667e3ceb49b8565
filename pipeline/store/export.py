"""``bb export``: a sampled best path in the task's own time, ready for a robot.

The path comes from :func:`pipeline.store.analysis.ranked_path` (normalised time) and
:func:`~pipeline.store.analysis.robot_view` (the robot's own joints); here it gets seconds
(:mod:`pipeline.model.units`), a sampling grid (a count or a fixed period), wrapped or
unwrapped angles, a check against the task on its own grid, and one of the file formats:

- ``csv``: a header row with units, then one row per sample;
- ``json``, ``npz``: every array and the path's provenance;
- ``joint-trajectory``: a ``trajectory_msgs/JointTrajectory``-shaped mapping (``header``,
  ``joint_names``, ``points`` with ``positions``, ``velocities``, ``accelerations``,
  ``effort`` and ``time_from_start`` as ``{sec, nanosec}``), as YAML, or JSON when the file
  name ends in ``.json``.

Every file is written to a temporary file beside its target and renamed into place.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.model import units
from pipeline.model.errors import InputError
from pipeline.model.task import Task

# libyaml's safe dumper where PyYAML was built with it (byte for byte the same YAML, 3×
# faster on a JointTrajectory of 5,000 points), else the pure-Python one
_SAFE_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

FORMATS = ("csv", "json", "npz", "joint-trajectory")
ANGLES = ("unwrap", "wrap")
MAX_SAMPLES = 1_000_000
PEAK_SAMPLES = 20_001  # the mesh the velocity and acceleration peaks are taken on


def export_times(task: Task, samples: int | None, period: float | None) -> np.ndarray:
    """The normalised times to sample: ``samples`` evenly over [0, 1], or one sample every
    ``period`` seconds from 0, the last at the end (added when the duration is not a
    multiple of the period, moved onto it when it is one up to 0.1 % of a period)."""
    if period is None:
        return np.linspace(0.0, 1.0, samples or 1001)
    if not period > 0:
        raise InputError("--period", f"must be > 0 seconds, got {period:g}")
    n = int(np.floor(task.duration / period * (1 + 1e-12))) + 1
    if n > MAX_SAMPLES:
        raise InputError("--period", f"{period:g} s over the task's {task.duration:g} s is "
                         f"{n:,} samples, above {MAX_SAMPLES:,}: give a longer period")
    seconds = period * np.arange(n)
    if task.duration - seconds[-1] <= 1e-3 * period:  # the end, up to rounding: exactly it
        seconds[-1] = task.duration
    else:  # the path must reach its end: one shorter last step
        seconds = np.append(seconds, task.duration)
    return np.clip(seconds / task.duration, 0.0, 1.0)


def in_seconds(task: Task, data: dict[str, Any]) -> dict[str, Any]:
    """A sampled path in normalised time → the task's time: t in s, q̇ in rad/s, q̈ in
    rad/s², the cost rate per s and the cost of the path run over ``task.duration``."""
    d = task.duration
    return {**data, "t": data["t"] * d, "qdot": data["qdot"] / d, "qddot": data["qddot"] / d**2,
            "cost_rate": data["cost_rate"] / d**2, "cost": units.cost(data["cost"], d),
            "duration_s": d}


def wrap_angles(q: np.ndarray) -> np.ndarray:
    """Joint angles into [−π, π) (a controller that wants them so; the path then jumps)."""
    return (np.asarray(q) + np.pi) % (2 * np.pi) - np.pi


def task_error(task: Task, data: dict[str, Any]) -> float:
    """Largest distance of the exported joints' end effector from the task path on the
    export grid (for a pose task: the 4R tool point, its orientation folded in)."""
    q = np.asarray(data["q"], dtype=float)
    if task.joints is not None:
        q = task.joints.to_bb(q)
    t = np.asarray(data["t"]) / task.duration
    if task.pose is not None:
        target = task.path.x(t) + task.pose.wrist_offset(t)
        reached = task.pose.arm.fk(q)
        turn = np.abs(wrap_angles(q.sum(axis=1) - task.pose.phi(t)))
        return float(max(np.linalg.norm(reached - target, axis=1).max(),
                         task.pose.tool * turn.max()))
    return float(np.linalg.norm(task.robot.fk(q) - task.path.x(t), axis=1).max())


def peaks(data: dict[str, Any]) -> dict[str, list[float]]:
    """Per joint, the largest |q̇| [rad/s] and |q̈| [rad/s²] of a sampled path."""
    return {"velocity": np.abs(data["qdot"]).max(axis=0).tolist(),
            "acceleration": np.abs(data["qddot"]).max(axis=0).tolist()}


def end_speeds(data: dict[str, Any]) -> tuple[float, float]:
    """The largest joint speed [rad/s] at the first and at the last sample: a robot at rest
    can only follow a path that starts (and a controller stop one that ends) at rest."""
    v = np.abs(np.asarray(data["qdot"]))
    return float(v[0].max()), float(v[-1].max())


def joint_names(data: dict[str, Any]) -> list[str]:
    return list(data.get("joint_names") or
                [f"joint{i + 1}" for i in range(np.shape(data["q"])[1])])


def joint_trajectory(data: dict[str, Any]) -> dict[str, Any]:
    """The ``trajectory_msgs/JointTrajectory`` fields (ROS 2 ``builtin_interfaces``
    durations: whole seconds and nanoseconds)."""
    ns = np.rint(np.asarray(data["t"]) * 1e9).astype(np.int64)
    points = [{"positions": q.tolist(), "velocities": v.tolist(), "accelerations": a.tolist(),
               "effort": [], "time_from_start": {"sec": int(n // 10**9),
                                                 "nanosec": int(n % 10**9)}}
              for q, v, a, n in zip(data["q"], data["qdot"], data["qddot"], ns, strict=True)]
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""},
            "joint_names": joint_names(data), "points": points}


def csv_columns(data: dict[str, Any]) -> list[str]:
    names = joint_names(data)
    return (["t [s]"] + [f"{n} [rad]" for n in names] + [f"{n} velocity [rad/s]" for n in names]
            + [f"{n} acceleration [rad/s^2]" for n in names]
            + ["x [link length unit]", "y [link length unit]", "cost_rate [W rad^2/s^2]"])


def write_export(data: dict[str, Any], out: Path, fmt: str) -> None:
    """Write a sampled path (in seconds, see :func:`in_seconds`) as ``fmt``, atomically: to
    a temporary file beside ``out``, renamed into place, removed if anything fails."""
    out = Path(out)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        _write(data, tmp, fmt, out.suffix.lower())
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None:  # a failed write names no file: this one
            raise OSError(exc.errno, exc.strerror, str(out)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _plain(data: dict[str, Any]) -> dict[str, Any]:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in data.items()}


def _write(data: dict[str, Any], tmp: Path, fmt: str, suffix: str) -> None:
    if fmt == "csv":
        table = np.column_stack([data["t"], data["q"], data["qdot"], data["qddot"], data["x"],
                                 data["cost_rate"]])
        np.savetxt(tmp, table, delimiter=",", header=",".join(csv_columns(data)), comments="",
                   fmt="%.17g")
    elif fmt == "json":
        tmp.write_text(json.dumps(_plain(data)))
    elif fmt == "npz":
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in data.items()})
    elif fmt == "joint-trajectory":
        msg = joint_trajectory(data)
        tmp.write_text(json.dumps(msg, indent=1) if suffix == ".json"
                       else yaml.dump(msg, Dumper=_SAFE_DUMPER, sort_keys=False,
                                      default_flow_style=None))
    else:
        raise InputError("--format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
