"""Joint limits in the certificate: cells wholly outside the limits leave the cover.

A path within the limits (:class:`~pipeline.model.limits.JointLimits`) has, at every grid
time t_k, a configuration q(t_k) whose every limited row ``v_k = a_k·q + b_k(t)`` lies in
[L_k, H_k] mod 2π.  The dynamic program bounds every path whose grid configurations lie in
the cells it keeps, so removing a cell keeps the bound a bound over limited paths exactly
when no limited configuration lies in that cell.  :func:`outside_limits` proves that, never
from samples:

- a cell lies in its *capsule*, the chord from ``start`` to ``end`` (absolute angles φ)
  thickened by ε in the W_φ-norm (:mod:`pipeline.certify.cells`), and in the 2π images
  of that capsule;
- ``v = c·φ + b(t)`` with ``c = a M`` (``q = M φ``) is affine, so over the chord it ranges
  between its values at the two ends, and a W_φ-ball of radius ε moves it by at most
  ``ε ‖c‖_*``, ``‖c‖_* = √(c W_φ⁻¹ cᵀ)`` (Cauchy–Schwarz in the W_φ inner product);
- a 2π image shifts φ by 2π n (n integer), so v by 2π (c·n), a whole number of turns (the
  rows are integer and M is unimodular): "mod 2π" sees every image alike;
- so every configuration of the cell has ``v ∈ [lo, hi]`` mod 2π (the enclosure widened by
  ``LIMIT_SAFETY`` against rounding).  If, for some row, that interval lies wholly in the
  forbidden arc (H, L + 2π) mod 2π, no configuration of the cell is within the limits and
  the cell is removed.  A cell partly inside is always kept.

No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.certify.cells import TWO_PI, Cells, absolute_to_joint
from pipeline.model.limits import JointLimits

LIMIT_SAFETY = 1e-9  # rad, added to each side of a row's enclosure against rounding
M_JOINT = np.array([[1.0, 0, 0], [-1.0, 1, 0], [0, -1.0, 1]])  # q = M φ


def value_ranges(cells: Cells, limits: JointLimits, t: float, W_phi: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Intervals [lo, hi] (N, m) holding every limited row's value a_k·q + b_k(t) over each
    cell's capsule at time ``t`` (up to whole turns): the chord ends' values, widened by
    ε ‖a_k M‖_* and ``LIMIT_SAFETY``."""
    n = len(cells)
    times = np.full(n, float(t))
    v0 = limits.values(absolute_to_joint(cells.start), times)
    v1 = limits.values(absolute_to_joint(cells.end), times)
    c = limits.rows.astype(float) @ M_JOINT  # (m, 3): the rows on absolute angles
    dual = np.sqrt(np.einsum("ki,ij,kj->k", c, np.linalg.inv(W_phi), c))
    reach = cells.eps[:, None] * dual[None, :] * (1 + 1e-9)
    pad = LIMIT_SAFETY + 1e-15 * np.maximum(np.abs(v0), np.abs(v1))
    return np.minimum(v0, v1) - reach - pad, np.maximum(v0, v1) + reach + pad


def outside_limits(cells: Cells, limits: JointLimits, t: float, W_phi: np.ndarray
                   ) -> np.ndarray:
    """Cells (N,) whose every configuration is outside the limits at time ``t``: for some
    row, the cell's value interval lies in the forbidden arc (H, L + 2π) mod 2π (see the
    module's argument).  Conservative: False whenever that is not proven."""
    if len(cells) == 0 or limits.count == 0:
        return np.zeros(len(cells), bool)
    lo, hi = value_ranges(cells, limits, t, W_phi)
    width = limits.hi - limits.lo  # (m,) < 2π
    past = np.mod(lo - limits.lo, TWO_PI)  # where lo sits, once round from L
    span = hi - lo
    forbidden = (past > width) & (past + span < TWO_PI)
    return np.all(np.isfinite(lo) & np.isfinite(hi), axis=1) & forbidden.any(axis=1)


@dataclass
class LimitCut:
    """Removes the cells wholly outside ``limits`` from every layer the certificate builds,
    and counts them (``removed``, over all levels)."""

    limits: JointLimits
    W_phi: np.ndarray
    removed: int = 0

    def keep(self, cells: Cells, t: float) -> Cells:
        """The cells of the layer at time ``t`` that may hold a configuration within the
        limits (``cells`` itself when none is removed)."""
        out = outside_limits(cells, self.limits, t, self.W_phi)
        if not out.any():
            return cells
        self.removed += int(out.sum())
        return cells.take(np.flatnonzero(~out))


def path_violation(limits: JointLimits, q_of_t, samples: int = 20001
                   ) -> tuple[float, float, int]:
    """The largest violation of the limits by a joint path ``q_of_t`` (vectorised over t ∈
    [0, 1]) on ``samples`` uniform times: (its size ≥ 0 [rad], the time, the robot joint);
    (0, nan, −1) when every sample is inside.  A check on a mesh, not a proof."""
    t = np.linspace(0.0, 1.0, samples)
    size, i, joint = limits.worst(np.asarray(q_of_t(t), float), t)
    return size, (float(t[i]) if i >= 0 else float("nan")), joint
