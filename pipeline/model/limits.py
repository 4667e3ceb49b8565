"""Joint limits: what ``robot.limits`` (or a URDF's ``<limit>``) allows each joint.

A limit is given on the robot's own joint angle θ_j, ``lo ≤ θ_j ≤ hi`` with a range below
2π.  bb plans in its own coordinates (relative angles of the 3R arm, or of a 4R pose task's
wrist), so each limit becomes a row

    L_k ≤ a_k · q + b_k(t) ≤ H_k            (mod 2π)

with a_k an integer row (e_j for joints 1–3; (−1, −1, −1) for a 4R arm's last joint, whose
angle is φ(t) − q₁ − q₂ − q₃, so b_k = φ(t)), and [L_k, H_k] the robot's [lo, hi] through its
joint map θ = s (q − c).

Why *mod 2π*: bb's joint angles live in the covering space, and a path's lift may sit a
whole turn away from the robot's reading.  A joint whose range is below 2π cannot turn a
whole turn along a path that stays inside it, so the path lies in one image of [L, H], and
"inside mod 2π" along a continuous path is the same as "inside" for the robot, after one
shift by 2πk (:meth:`JointLimits.into_range` at export).

Pure data and arithmetic; no I/O.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.model.errors import InputError
from pipeline.model.values import number_text, parse_number, shown

TWO_PI = 2 * np.pi
MAX_LIMIT = 1e3  # |lo|, |hi| [rad]
LIMIT_TOL = 1e-7  # [rad] a path this close past a bound counts as inside: the tolerance of
# every check of a path against the limits (deformation, Step 5, the certificate)

_PI_TEXT = re.compile(r"^\s*([+-]?)\s*([0-9./eE+-]*?)\s*\*?\s*(?:pi|π)\s*(?:/\s*(\d+))?\s*$",
                      re.IGNORECASE)


def parse_angle(value: object) -> float:
    """An angle in radians: a number, a fraction (``"5/6"``) or a multiple of π written as
    text (``"-5/6 pi"``, ``"pi/2"``, ``"0.5π"``, ``"-pi"``); raise ValueError otherwise."""
    if isinstance(value, str):
        m = _PI_TEXT.match(value)
        if m:
            sign, factor, den = m.groups()
            f = 1.0 if factor in ("", None) else parse_number(factor)
            if den is not None:
                if int(den) == 0:
                    raise ValueError(f"expected an angle, got {shown(value)} (a division by "
                                     "zero)")
                f /= int(den)
            return (-1.0 if sign == "-" else 1.0) * f * math.pi
    try:
        return parse_number(value)
    except ValueError:
        raise ValueError(f"expected an angle in radians like 2.6, -5/6 pi or pi/2, got "
                         f"{shown(value)}") from None


@dataclass(frozen=True, eq=False)
class JointLimits:
    """The limits of the joints that have one, as rows on bb's planning coordinates.

    ``rows`` (m, 3) integer coefficients a_k, ``lo``/``hi`` (m,) the bounds L_k < H_k in bb's
    angles (H_k − L_k < 2π), ``joints`` the robot joint (0-based) each row limits, ``names``
    the robot's joint names, ``given`` the robot's own [lo, hi] per joint (None: no limit),
    and ``phi`` the 4R orientation φ(t) that the last joint's row adds (None otherwise)."""

    rows: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    joints: tuple[int, ...]
    names: tuple[str, ...]
    given: tuple[tuple[float, float] | None, ...]
    phi: Callable[[np.ndarray], np.ndarray] | None = None
    shifted: np.ndarray | None = None  # (m,) 1 where the row adds φ(t), else 0

    @property
    def count(self) -> int:
        """Rows (limited joints)."""
        return len(self.joints)

    def values(self, q: np.ndarray, t: np.ndarray | float | None = None) -> np.ndarray:
        """a_k · q + b_k(t) of configurations ``q`` (…, 3) at times ``t`` (broadcast with
        ``q``'s leading axes; needed only when a row adds φ(t)): shape (…, m)."""
        v = np.asarray(q, dtype=float) @ self.rows.T.astype(float)
        if self.phi is not None and self.shifted is not None and self.shifted.any():
            if t is None:
                raise ValueError("this limit depends on the orientation φ(t): give the times")
            v = v + np.asarray(self.phi(np.asarray(t, dtype=float)))[..., None] * self.shifted
        return v

    def margin(self, q: np.ndarray, t: np.ndarray | float | None = None) -> np.ndarray:
        """Signed distance of each limited joint to its bounds, on the circle: ≥ 0 inside
        [L, H] (the distance to the nearer bound), < 0 outside (minus the distance to the
        nearer bound, going either way round); shape (…, m)."""
        v = self.values(q, t)
        r = np.mod(v - self.lo, TWO_PI)  # ∈ [0, 2π): position past L, once round
        width = self.hi - self.lo
        inside = np.minimum(r, width - r)
        outside = -np.minimum(r - width, TWO_PI - r)
        return np.where(r <= width, inside, outside)

    def slack(self, q: np.ndarray, t: np.ndarray | float | None = None) -> np.ndarray:
        """The smallest margin over the limited joints (…,); +inf with no rows."""
        if self.count == 0:
            return np.full(np.shape(q)[:-1], np.inf)
        return self.margin(q, t).min(axis=-1)

    def inside(self, q: np.ndarray, t: np.ndarray | float | None = None,
               tol: float = 0.0) -> np.ndarray:
        """Whether every limited joint is within its bounds (up to ``tol``), shape (…,)."""
        return self.slack(q, t) >= -tol

    def worst(self, q: np.ndarray, t: np.ndarray | None = None) -> tuple[float, int, int]:
        """The largest violation of configurations ``q`` (N, 3): (its size ≥ 0, the sample
        index, the robot joint); (0, −1, −1) when every sample is inside."""
        m = self.margin(q, t)
        if m.size == 0 or m.min() >= 0:
            return 0.0, -1, -1
        i, k = np.unravel_index(int(np.argmin(m)), m.shape)
        return float(-m[i, k]), int(i), self.joints[int(k)]

    def into_range(self, values: np.ndarray) -> np.ndarray:
        """Shift each limited row's values (…, m) by whole turns so the first sample lies in
        [L, H] (one turn for every sample, so a path stays continuous); a path inside the
        limits mod 2π then lies in [L, H] everywhere."""
        v = np.asarray(values, dtype=float)
        first = v.reshape(-1, v.shape[-1])[0] if v.ndim > 1 else v
        k = np.floor((first - self.lo) / TWO_PI)
        return v - TWO_PI * k

    def describe(self) -> list[dict]:
        """The robot's own limits, per joint, for summaries and JSON."""
        return [{"joint": self.names[j], "lo": self.given[j][0], "hi": self.given[j][1]}
                for j in range(len(self.given)) if self.given[j] is not None]

    def canonical(self) -> dict:
        """Plain data for the task hash: the robot's own limits (null for a free joint)."""
        return {"limits": [None if g is None else [float(g[0]), float(g[1])]
                           for g in self.given]}

    def text(self, joint: int) -> str:
        """``q2 ∈ [-2.618, 2.618]``: the robot's own limit of one joint, for messages."""
        lo, hi = self.given[joint]  # type: ignore[misc]
        return f"{self.names[joint]} ∈ [{number_text(lo)}, {number_text(hi)}]"


def parse_limit_list(raw: object, n: int, field: str = "robot.limits"
                     ) -> tuple[tuple[float, float] | None, ...]:
    """``robot.limits``: one entry per robot joint, ``[lo, hi]`` in radians or null."""
    if not isinstance(raw, list):
        raise InputError(field, f"must be a list with one entry per joint ({n}): [lo, hi] in "
                         f"radians, or null for a joint without limits, got {shown(raw)}")
    if len(raw) != n:
        raise InputError(field, f"needs one entry per joint: {n} entries ([lo, hi] or null), "
                         f"got {len(raw)}")
    out: list[tuple[float, float] | None] = []
    for j, entry in enumerate(raw):
        where = f"{field}[{j}]"
        if entry is None:
            out.append(None)
            continue
        if not isinstance(entry, list | tuple) or len(entry) != 2:
            raise InputError(where, f"must be [lo, hi] in radians (e.g. [-5/6 pi, 5/6 pi]) or "
                             f"null, got {shown(entry)}")
        bounds = []
        for side, value in zip(("lo", "hi"), entry, strict=True):
            try:
                x = parse_angle(value)
            except ValueError as exc:
                raise InputError(where, f"{side}: {exc}") from None
            if not math.isfinite(x) or abs(x) > MAX_LIMIT:
                raise InputError(where, f"{side} must be finite and within "
                                 f"±{number_text(MAX_LIMIT)} rad, got {shown(value)}")
            bounds.append(x)
        lo, hi = bounds
        if not lo < hi:
            raise InputError(where, f"needs lo < hi, got [{number_text(lo)}, {number_text(hi)}]")
        if hi - lo >= TWO_PI:
            raise InputError(where, f"a range of 2π or more ({number_text(hi - lo)} rad) limits "
                             "nothing on a revolute joint: use null for a joint without limits")
        out.append((lo, hi))
    return tuple(out)


def build_limits(given: tuple[tuple[float, float] | None, ...], names: tuple[str, ...],
                 offsets: tuple[float, ...], signs: tuple[float, ...],
                 phi: Callable[[np.ndarray], np.ndarray] | None = None,
                 phi0: float = 0.0) -> JointLimits | None:
    """The rows on bb's coordinates of the robot's own limits ``given`` (None when no joint
    has one).  A fourth joint is a pose task's last joint: its row is (−1, −1, −1) plus the
    orientation (``phi`` when it varies, else the constant ``phi0``)."""
    rows, lo, hi, joints, shifted, consts = [], [], [], [], [], []
    for j, g in enumerate(given):
        if g is None:
            continue
        c, s = offsets[j], signs[j]
        a, b = sorted((c + s * g[0], c + s * g[1]))  # θ = s (q − c) ⇔ q = c + s θ
        if j < 3:
            rows.append(np.eye(3, dtype=int)[j])
            consts.append(0.0)
            shifted.append(0.0)
        else:
            rows.append(-np.ones(3, dtype=int))
            consts.append(0.0 if phi is not None else phi0)
            shifted.append(1.0 if phi is not None else 0.0)
        lo.append(a)
        hi.append(b)
        joints.append(j)
    if not rows:
        return None
    const = np.array(consts)
    return JointLimits(np.array(rows), np.array(lo) - const, np.array(hi) - const,
                       tuple(joints), tuple(names), tuple(given), phi, np.array(shifted))
