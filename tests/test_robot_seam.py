"""The robot seam (#13 item 6): the generic parts take any Manipulator, the planar-3R-only parts
refuse anything else at one door, and the CLI reports that as ``error: robot: …``, exit 2.

The stand-in is a three-joint planar arm whose joints are *absolute* link angles (each link
driven from the base, as by belts): kinematically the paper's arm under the linear change of
coordinates φ = M q (M lower-triangular ones), but written from scratch, with no ``links``
attribute, so it satisfies :class:`Manipulator` and not :class:`PlanarThreeR`.  Because the
change is linear, every generic computation on it must agree with the same computation on the
paper arm (weights Mᵀ⁻¹ W M⁻¹), which checks that those parts use the protocol and nothing else.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.baselines.grid_dp import grid_dp
from pipeline.certify.bound import certify
from pipeline.deform.spline import DeformParams, deform, initial_nodes
from pipeline.kinematics import jointpath
from pipeline.kinematics.planner import qdot, resolve
from pipeline.kinematics.selfmotion import newton_project, trace_manifolds
from pipeline.model.errors import InputError
from pipeline.model.params import CertifyParams, RoadmapParams
from pipeline.model.robots import (
    PAPER_LINKS,
    Manipulator,
    PlanarArm,
    PlanarThreeR,
    paper_arm,
    require_planar_3r,
)
from pipeline.model.task import TaskPath, parse_task
from pipeline.roadmap.characterize import characterize

M = np.tril(np.ones((3, 3)))  # φ = M q
M_INV = np.linalg.inv(M)


class AbsoluteAngleArm:
    """Planar three-link arm driven in absolute link angles φ; a Manipulator, not a PlanarArm."""

    def __init__(self, lengths, W) -> None:
        self._l = np.asarray(lengths, float)
        self.W = np.asarray(W, float)
        self._W_inv = np.linalg.inv(self.W)

    dof = 3
    task_dim = 2

    def fk(self, q):
        return np.stack([np.cos(q) @ self._l, np.sin(q) @ self._l], axis=-1)

    def jacobian(self, q):
        return np.stack([-self._l * np.sin(q), self._l * np.cos(q)], axis=-2)

    def pinv_of(self, J):
        WiJt = self._W_inv @ J.swapaxes(-1, -2)
        return WiJt @ np.linalg.inv(J @ WiJt)

    def pinv(self, q):
        return self.pinv_of(self.jacobian(q))

    def null_vector(self, q):
        J = self.jacobian(q)
        c = np.cross(J[..., 0, :], J[..., 1, :])
        return c / self.w_norm(c)[..., None]

    def manipulability(self, q):
        J = self.jacobian(q)
        return np.sqrt(np.linalg.eigvalsh(J @ self._W_inv @ J.swapaxes(-1, -2))[..., 0])

    def w_norm(self, dq):
        return np.sqrt(np.einsum("...i,ij,...j->...", dq, self.W, dq))


ARM = paper_arm()
FAKE = AbsoluteAngleArm(PAPER_LINKS, M_INV.T @ ARM.W @ M_INV)
# a path inside one W-sheet (radii between 1/3 and 7/15): no coregular crossing
PATH = TaskPath(np.array([[0.40, 0.05], [0.30, 0.25], [0.10, 0.38]]))
Q0 = np.array([0.3, 1.1, 0.9])  # a paper-arm configuration, projected onto x(0) below


def test_the_stand_in_is_a_manipulator_and_not_a_planar_3r_arm():
    assert isinstance(FAKE, Manipulator) and not isinstance(FAKE, PlanarThreeR)
    assert isinstance(ARM, PlanarThreeR)
    # the same arm: same end effector, null directions related by M
    q = np.array([[0.3, 1.1, 0.9], [-2.0, 0.4, 2.5]])
    np.testing.assert_allclose(FAKE.fk(q @ M.T), ARM.fk(q), atol=1e-15)
    np.testing.assert_allclose(FAKE.null_vector(q @ M.T), ARM.null_vector(q) @ M.T, atol=1e-14)


def test_generic_parts_accept_a_stand_in_manipulator():
    q0, err = newton_project(ARM, PATH.x(0.0), Q0[None])
    assert err[0] < 1e-12
    # Newton projection and instantaneous resolution (eq. 2), each robot in its own joints
    phi0, err_f = newton_project(FAKE, PATH.x(0.0), (q0 @ M.T) + 1e-3)
    assert err_f[0] < 1e-12
    res_a = resolve(ARM, PATH, q0, 0.0, 1.0, steps=200)
    res_f = resolve(FAKE, PATH, q0 @ M.T, 0.0, 1.0, steps=200)
    assert res_f.task_error.max() < 1e-11
    np.testing.assert_allclose(res_f.q[0], res_a.q[0] @ M.T, atol=1e-9)
    # exact joint-path cost: the same number in either coordinates
    t = res_a.t[0]
    v_a, v_f = qdot(ARM, PATH, res_a.q[0], t), qdot(FAKE, PATH, res_f.q[0], t)
    g_a = jointpath.cost(t, res_a.q[0], v_a, ARM.W)
    g_f = jointpath.cost(t, res_f.q[0], v_f, FAKE.W)
    assert g_f == pytest.approx(g_a, rel=1e-9)
    assert jointpath.task_error(FAKE, PATH, t, res_f.q[0], v_f) < 1e-9
    # self-motion tracing: one closed manifold of the same W-length
    m_a = trace_manifolds(ARM, PATH.x(0.0), q0, step=0.01)[0]
    m_f = trace_manifolds(FAKE, PATH.x(0.0), q0 @ M.T, step=0.01)[0]
    assert m_f.length == pytest.approx(m_a.length, rel=1e-6)
    # Step 3's deformation with free ends: the same local optimum
    tk, qk = initial_nodes(t, res_a.q[0], v_a, ARM.W, 0.0, 1.0, density=12, min_nodes=8,
                           max_step=0.2)
    p = DeformParams()
    d_a = deform(ARM, PATH, tk, qk, params=p)
    d_f = deform(FAKE, PATH, tk, qk @ M.T, params=p)
    assert d_f.converged and d_f.task_error < 1e-6
    assert d_f.cost == pytest.approx(d_a.cost, rel=1e-7)
    assert d_f.cost < g_f


TASK = parse_task({"name": "seam", "robot": "paper-3r",
                   "path": {"waypoints": PATH.waypoints.tolist()}})


@pytest.mark.parametrize("robot, got", [
    (FAKE, "this robot (AbsoluteAngleArm) gives no planar link lengths"),
    (PlanarArm([0.3, 0.3, 0.2, 0.2]), "this robot has 4 links"),
    (PlanarArm([0.5, 0.4]), "this robot has 2 links"),
])
def test_planar_3r_entry_points_refuse_other_robots_with_one_line(robot, got):
    task = dataclasses.replace(TASK, robot=robot)
    calls = {
        "Step 1": lambda: characterize(task, RoadmapParams()),
        "bb certify": lambda: certify(robot, PATH, 1.0, CertifyParams()),
        "bb dp": lambda: grid_dp(robot, PATH, steps=4, phi_samples=8),
    }
    for what, call in calls.items():
        with pytest.raises(InputError) as e:
            call()
        msg = str(e.value)
        assert e.value.field == "robot" and "\n" not in msg
        assert msg.startswith(f"robot: {what}") and msg.endswith(got)
        assert "works for planar 3R arms only (links [l1, l2, l3])" in msg
    assert require_planar_3r(ARM, "anything") is ARM


@pytest.mark.parametrize("command", [["roadmap"], ["run"], ["certify"], ["dp"]])
def test_cli_reports_a_refused_robot_as_one_line_exit_2(tmp_path, monkeypatch, command):
    from typer.testing import CliRunner

    from bbcli.app import app
    from pipeline.store import stages

    src = tmp_path / "seam.yaml"
    src.write_text("name: seam\nrobot: paper-3r\npath:\n  waypoints: "
                   f"{PATH.waypoints.tolist()}\n")
    real = stages.load_task

    def four_link(path):  # a task whose robot the task format cannot (yet) express
        return dataclasses.replace(real(path), robot=PlanarArm([0.3, 0.3, 0.2, 0.2]))

    monkeypatch.setattr(stages, "load_task", four_link)
    monkeypatch.chdir(tmp_path)
    try:
        runner = CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        runner = CliRunner()
    out = runner.invoke(app, [*command, str(src)])
    assert out.exit_code == 2, out.output
    lines = [ln for ln in (out.stderr or out.output).splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: robot: ")
    assert "planar 3R arms only" in lines[0] and lines[0].endswith("this robot has 4 links")
