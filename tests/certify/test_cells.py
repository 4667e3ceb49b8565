"""Certified cells: the cover holds every self-motion configuration and every cell lies in
its enclosure (a check of the derivation by dense sampling, not the derivation itself)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.certify.cells import (
    BOX,
    TWO_PI,
    absolute_metric,
    configurations,
    cover,
    coverage_threshold,
    joint_to_absolute,
)
from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.robots import paper_arm

ARM = paper_arm()
W_PHI = absolute_metric(ARM.W)
# generic points, points near and exactly on coregular circles (r = 1, 7/15, 5/15, 3/15)
POINTS = [(0.6, -0.28), (0.2, 0.1), (0.47, 0.0), (0.999, 0.0), (0.334, 0.0),
          (7 / 15, 0.0), (0.0, 7 / 15), (5 / 15, 0.0), (0.0, -3 / 15), (0.05, 0.02)]


def _in_some_capsule(phi, start, end, eps):
    """Whether each point φ (n, 3) lies in some capsule (start, end, eps) — nearest 2π image
    of the point per cell."""
    d = end - start
    out = np.empty(len(phi), bool)
    for i, p in enumerate(phi):
        w = p + TWO_PI * np.round(((start + end) / 2 - p) / TWO_PI) - start
        lam = np.clip(((w @ W_PHI) * d).sum(-1) / np.maximum((d @ W_PHI * d).sum(-1), 1e-300),
                      0, 1)
        v = w - lam[:, None] * d
        out[i] = np.any(np.sqrt((v @ W_PHI * v).sum(-1)) <= eps * (1 + 1e-9))
    return out


def _self_motion_samples(x, n=3000, seed=0):
    phi3 = np.random.default_rng(seed).uniform(-np.pi, np.pi, n)
    q = analytic_configurations(ARM.links, np.asarray(x), phi3).reshape(-1, 3)
    return q[~np.isnan(q[:, 0])]


@pytest.mark.parametrize("x", POINTS)
def test_cover_holds_every_self_motion_configuration(x):
    cells = cover(ARM.links, W_PHI, np.array(x), width=0.2, eps_target=1e-3)
    phi = joint_to_absolute(_self_motion_samples(x))
    assert len(phi) > 0
    inside = np.array([_in_some_capsule(p[None], cells.start, cells.end, cells.eps)[0]
                       for p in phi])
    assert inside.all(), f"{(~inside).sum()} of {len(phi)} configurations outside the cover"


@pytest.mark.parametrize("x", POINTS)
def test_parameter_cells_lie_in_their_capsules(x):
    cells = cover(ARM.links, W_PHI, np.array(x), width=0.3, eps_target=3e-3)
    par = cells.take(np.flatnonzero(cells.j != BOX))
    f = np.linspace(0.0, 1.0, 33)
    psi = (par.a[:, None] + (par.b - par.a)[:, None] * f).reshape(-1)
    phi = configurations(ARM.links, np.array(x), np.repeat(par.j, f.size),
                         np.repeat(par.sigma, f.size), psi)
    start = np.repeat(par.start, f.size, axis=0)
    end = np.repeat(par.end, f.size, axis=0)
    phi = start + np.mod(phi - start + np.pi, TWO_PI) - np.pi  # the lift through the cell
    d = end - start
    w = phi - start
    lam = np.clip(((w @ W_PHI) * d).sum(-1) / np.maximum((d @ W_PHI * d).sum(-1), 1e-300), 0, 1)
    v = w - lam[:, None] * d
    dist = np.sqrt((v @ W_PHI * v).sum(-1))
    assert np.all(dist <= np.repeat(par.eps, f.size)), "a cell leaves its capsule"
    # and its ball: centre the chord's midpoint, radius half the chord plus ε
    half = 0.5 * d
    radius = np.sqrt((half @ W_PHI * half).sum(-1)) + np.repeat(par.eps, f.size)
    off = phi - (start + half)
    assert np.all(np.sqrt((off @ W_PHI * off).sum(-1)) <= radius), "a cell leaves its ball"
    # and the enclosure is not vacuous: ε is small where the cells are
    assert par.eps.max() <= 3e-3


@pytest.mark.parametrize("x", [(7 / 15, 0.0), (5 / 15, 0.0), (0.0, -3 / 15)])
def test_singular_boxes_lie_in_their_balls(x):
    cells = cover(ARM.links, W_PHI, np.array(x), width=0.3, eps_target=3e-3)
    boxes = cells.take(np.flatnonzero(cells.j == BOX))
    assert len(boxes) > 0  # exactly on a coregular circle the cover needs them
    q = _self_motion_samples(x, n=200_000, seed=1)
    checked = 0
    for k in range(len(boxes)):
        q2 = boxes.a[k] + np.mod(q[:, 1] - boxes.a[k], TWO_PI)
        q3 = boxes.a2[k] + np.mod(q[:, 2] - boxes.a2[k], TWO_PI)
        hit = (q2 <= boxes.b[k]) & (q3 <= boxes.b2[k])
        if not hit.any():
            continue
        phi = joint_to_absolute(np.stack([q[hit, 0], q2[hit], q3[hit]], axis=1))
        c = boxes.centre[k]
        dphi = phi - c
        dphi -= TWO_PI * np.round(dphi / TWO_PI)
        assert np.all(np.sqrt(np.einsum("ni,ij,nj->n", dphi, W_PHI, dphi)) <= boxes.eps[k])
        checked += hit.sum()
    assert checked > 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi))
def test_coverage_threshold_is_a_lower_bound_on_the_largest_sine(q1, q2, q3):
    q = np.array([q1, q2, q3])
    x = ARM.fk(q)
    largest = max(abs(np.sin(q2)), abs(np.sin(q3)), abs(np.sin(q2 + q3)))
    # μ is a square root of |x|² − R²: rounding in fk(q) (1e-16) can make it 1e-8 at an
    # exact singular configuration; the cover only trusts μ above s_box = 0.05
    assert largest >= coverage_threshold(ARM.links, x) * (1 - 1e-9) - 1e-7
