"""Tests of the manipulator model (pipeline/robots.py): kinematics, weights, eq. 3 and eq. 7."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.model.robots import (
    PAPER_LINKS,
    PlanarArm,
    check_weight_matrix,
    paper_arm,
    transmission_weights,
    wrist_reduction,
)

ARM = paper_arm()

# A 4R arm (fixed end-effector orientation) seen as a 3R wrist task: a full, non-diagonal W.
LINKS_4R = np.array([0.35, 0.3, 0.2, 0.15])
W4 = transmission_weights(LINKS_4R)
W_WRIST = wrist_reduction(W4)
WRIST_ARM = PlanarArm(LINKS_4R[:3], W_WRIST, name="4r-wrist")

angles = st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False, allow_infinity=False)
configs = arrays(np.float64, (3,), elements=angles)
velocities = arrays(np.float64, (3,), elements=st.floats(-5, 5, allow_nan=False))
task_vels = arrays(np.float64, (2,), elements=st.floats(-5, 5, allow_nan=False))
arms = st.sampled_from([ARM, WRIST_ARM])


def regular(arm: PlanarArm, q: np.ndarray) -> bool:
    """Far enough from a singularity that J has a well-conditioned rank 2."""
    return float(arm.manipulability(q)) > 1e-3


def w_min_norm_solution(W: np.ndarray, J: np.ndarray, xdot: np.ndarray) -> np.ndarray:
    """argmin q̇ᵀWq̇ subject to J q̇ = ẋ, solved directly from the KKT system."""
    n, m = W.shape[0], J.shape[0]
    K = np.block([[W, J.T], [J, np.zeros((m, m))]])
    rhs = np.concatenate([np.zeros(n), xdot])
    return np.linalg.solve(K, rhs)[:n]


# -- forward kinematics and Jacobian ---------------------------------------------------------


@given(q=configs)
def test_fk_is_last_joint_position(q):
    P = ARM.joint_positions(q)
    assert P.shape == (4, 2)
    np.testing.assert_allclose(P[0], 0.0)
    np.testing.assert_allclose(P[-1], ARM.fk(q), atol=1e-14)
    # consecutive joints are one link length apart
    np.testing.assert_allclose(np.linalg.norm(np.diff(P, axis=0), axis=1), ARM.links, rtol=1e-12)


def test_fk_known_configurations():
    np.testing.assert_allclose(ARM.fk(np.zeros(3)), [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ARM.fk(np.array([np.pi / 2, 0, 0])), [0.0, 1.0], atol=1e-15)
    # folded third link: 6/15 + 5/15 - 4/15 = 7/15 (the outer coregular radius)
    np.testing.assert_allclose(ARM.fk(np.array([0, 0, np.pi])), [7 / 15, 0.0], atol=1e-15)


@settings(max_examples=50)
@given(q=configs, arm=arms)
def test_jacobian_equals_central_differences(q, arm):
    h = 1e-6
    J = arm.jacobian(q)
    assert J.shape == (2, 3)
    fd = np.empty((2, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        fd[:, i] = (arm.fk(q + e) - arm.fk(q - e)) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-8)


# -- weighted pseudoinverse (eq. 3) ----------------------------------------------------------


@settings(max_examples=50)
@given(q=configs, xdot=task_vels, arm=arms)
def test_pinv_is_right_inverse_and_w_minimum_norm(q, xdot, arm):
    if not regular(arm, q):
        return
    J = arm.jacobian(q)
    P = arm.pinv(q)
    assert P.shape == (3, 2)
    np.testing.assert_allclose(J @ P, np.eye(2), atol=1e-8)
    qdot = P @ xdot
    expected = w_min_norm_solution(arm.W, J, xdot)
    np.testing.assert_allclose(qdot, expected, atol=1e-8 * (1 + np.abs(expected).max()))
    # W-orthogonal to the null space: every other solution costs more
    n = arm.null_vector(q)
    assert abs(qdot @ arm.W @ n) < 1e-8 * (1 + np.abs(qdot).max())
    for alpha in (-0.3, 0.1, 2.0):
        other = qdot + alpha * n
        assert other @ arm.W @ other > qdot @ arm.W @ qdot


# -- null-space vector (eq. 7) ---------------------------------------------------------------


@settings(max_examples=50)
@given(q=configs, arm=arms)
def test_null_vector_in_kernel_and_w_unit(q, arm):
    if not regular(arm, q):
        return
    n = arm.null_vector(q)
    assert n.shape == (3,)
    np.testing.assert_allclose(arm.jacobian(q) @ n, 0.0, atol=1e-12)
    np.testing.assert_allclose(n @ arm.W @ n, 1.0, rtol=1e-12)
    np.testing.assert_allclose(arm.w_norm(n), 1.0, rtol=1e-12)
    # same direction as the unnormalised cross product of the Jacobian rows
    assert n @ arm.null_raw(q) > 0


@pytest.mark.parametrize("arm", [ARM, WRIST_ARM], ids=["paper", "wrist"])
def test_null_vector_orientation_is_continuous(arm):
    s = np.linspace(0.0, 1.0, 4001)
    q = np.stack([3.0 * np.sin(2 * np.pi * s), 1.0 + 1.5 * s + 0.3 * np.cos(5 * s),
                  -2.5 + 4.0 * s], axis=-1)
    assert arm.manipulability(q).min() > 1e-2  # the path stays away from singularities
    n = arm.null_vector(q)
    dots = np.einsum("ki,ij,kj->k", n[:-1], arm.W, n[1:])  # W-cosine of neighbours
    assert dots.min() > 0.99  # no sign flip anywhere
    assert np.abs(np.diff(n, axis=0)).max() < 0.05  # and no jumps


def test_null_vector_rejects_other_dof():
    arm4 = PlanarArm(LINKS_4R)
    with pytest.raises(ValueError, match="one degree of redundancy"):
        arm4.null_vector(np.zeros(4))


# -- weights ---------------------------------------------------------------------------------


def test_transmission_weights_of_paper_links():
    expected = np.diag([1.0, (9 / 15) ** 2, (4 / 15) ** 2])
    np.testing.assert_allclose(transmission_weights(PAPER_LINKS), expected, rtol=1e-14)
    np.testing.assert_allclose(ARM.W, expected, rtol=1e-14)


def test_paper_arm_model():
    np.testing.assert_allclose(ARM.links, [6 / 15, 5 / 15, 4 / 15])
    assert ARM.dof == 3 and ARM.task_dim == 2 and ARM.name == "paper-3r"
    assert ARM.reach == pytest.approx((0.0, 1.0))
    np.testing.assert_allclose(ARM.W_inv @ ARM.W, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(ARM.W_inv_sqrt @ ARM.W @ ARM.W_inv_sqrt, np.eye(3), atol=1e-13)


def test_wrist_reduction_is_full_spd_matrix():
    assert W_WRIST.shape == (3, 3)
    assert np.abs(W_WRIST - np.diag(np.diag(W_WRIST))).max() > 1e-3  # not diagonal
    check_weight_matrix(W_WRIST, 3)  # symmetric positive definite
    np.testing.assert_allclose(WRIST_ARM.W, W_WRIST)
    np.testing.assert_allclose(WRIST_ARM.W_inv_sqrt @ W_WRIST @ WRIST_ARM.W_inv_sqrt, np.eye(3),
                               atol=1e-12)


@given(qdot=velocities)
def test_wrist_reduction_preserves_cost(qdot):
    full = np.append(qdot, -qdot.sum())  # q̇4 = −(q̇1 + q̇2 + q̇3): orientation held fixed
    np.testing.assert_allclose(full @ W4 @ full, qdot @ W_WRIST @ qdot,
                               rtol=1e-12, atol=1e-12)


def test_wrist_reduction_holds_orientation_on_the_4r_arm():
    arm4 = PlanarArm(LINKS_4R)
    rng = np.random.default_rng(0)
    q3 = rng.uniform(-2, 2, 3)
    phi = 0.7
    q4 = np.append(q3, phi - q3.sum())
    # the 4R end effector minus its last link is the 3R wrist point
    wrist = arm4.fk(q4) - LINKS_4R[3] * np.array([np.cos(phi), np.sin(phi)])
    np.testing.assert_allclose(wrist, WRIST_ARM.fk(q3), atol=1e-14)


def test_check_weight_matrix_accepts_and_rejects():
    np.testing.assert_allclose(check_weight_matrix([1, 2, 3], 3), np.diag([1.0, 2, 3]))
    np.testing.assert_allclose(check_weight_matrix(W_WRIST, 3), W_WRIST)
    with pytest.raises(ValueError, match="symmetric"):
        check_weight_matrix(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]), 3)
    with pytest.raises(ValueError, match="positive definite"):
        check_weight_matrix(np.diag([1.0, -1.0, 1.0]), 3)
    with pytest.raises(ValueError, match="positive definite"):
        check_weight_matrix(np.diag([1.0, 0.0, 1.0]), 3)
    with pytest.raises(ValueError, match="positive definite"):
        check_weight_matrix(np.ones((3, 3)), 3)  # PSD but singular
    with pytest.raises(ValueError, match="shape"):
        check_weight_matrix(np.eye(2), 3)
    with pytest.raises(ValueError, match="shape"):
        check_weight_matrix(np.ones((3, 4)), 3)
    with pytest.raises(ValueError, match="shape"):
        check_weight_matrix([1.0, 2.0], 3)


def test_planar_arm_rejects_bad_inputs():
    with pytest.raises(ValueError, match="symmetric"):
        PlanarArm(PAPER_LINKS, np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(ValueError, match="positive definite"):
        PlanarArm(PAPER_LINKS, [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="links"):
        PlanarArm([0.5, -0.2, 0.1])
    with pytest.raises(ValueError, match="links"):
        PlanarArm([1.0])


# -- vectorisation ---------------------------------------------------------------------------


@pytest.mark.parametrize("arm", [ARM, WRIST_ARM], ids=["paper", "wrist"])
@pytest.mark.parametrize("shape", [(7,), (3, 4)])
def test_vectorised_calls_agree_with_row_by_row(arm, shape):
    rng = np.random.default_rng(42)
    q = rng.uniform(-np.pi, np.pi, shape + (3,))
    q[..., 1] = rng.uniform(0.3, 2.8, shape)  # keep J well conditioned
    flat = q.reshape(-1, 3)
    for name, tail in (("fk", (2,)), ("jacobian", (2, 3)), ("pinv", (3, 2)),
                       ("null_vector", (3,)), ("null_raw", (3,)), ("manipulability", ()),
                       ("joint_positions", (4, 2))):
        fn = getattr(arm, name)
        out = fn(q)
        assert out.shape == shape + tail, name
        rows = np.array([fn(row) for row in flat]).reshape(shape + tail)
        np.testing.assert_allclose(out, rows, rtol=1e-12, atol=1e-14, err_msg=name)
    rows = np.array([arm.w_norm(r) for r in flat]).reshape(shape)
    np.testing.assert_allclose(arm.w_norm(q), rows, rtol=1e-12)


def test_the_written_out_3link_jacobian_and_null_vector_are_the_general_ones_bit_for_bit():
    """The 3-link fast paths (no cumsum, stack or np.cross) change no result: the same sums
    in the same order, so every artifact and golden figure stays as it was."""
    Q = np.random.default_rng(7).uniform(-30, 30, (20000, 3))
    for links in ([0.4, 1 / 3, 4 / 15], [7, 7, 4], [1, 1.2, 0.5]):
        arm = PlanarArm(np.array(links))
        phi = np.cumsum(Q, axis=-1)
        cx, sy = arm.links * np.cos(phi), arm.links * np.sin(phi)
        tail_s = np.cumsum(sy[..., ::-1], axis=-1)[..., ::-1]
        tail_c = np.cumsum(cx[..., ::-1], axis=-1)[..., ::-1]
        J = np.stack([-tail_s, tail_c], axis=-2)
        assert np.array_equal(arm.jacobian(Q), J)
        assert np.array_equal(arm.null_raw(Q), np.cross(J[..., 0, :], J[..., 1, :]))
        assert arm.jacobian(Q[0]).shape == (2, 3) and arm.null_raw(Q[None, :5]).shape == (1, 5, 3)
