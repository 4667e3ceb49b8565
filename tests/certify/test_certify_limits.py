"""The certificate with joint limits (issue #12): cells wholly outside the limits leave the
cover, and only they; the bound over limited paths is at least the unlimited one, at most the
cost of a feasible limited path built independently (grid DP + a constrained polish), and
equal to the unlimited one when the limits bind nowhere; repair never adopts a path outside
the limits, and the certificate's statement says which paths it bounds."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.interpolate import interp1d
from scipy.optimize import minimize

from pipeline.baselines.grid_dp import _layered_dp
from pipeline.certify import repair
from pipeline.certify.bound import certify
from pipeline.certify.cells import (
    TWO_PI,
    Cells,
    absolute_metric,
    cover,
    joint_to_absolute,
)
from pipeline.certify.limited import outside_limits, path_violation
from pipeline.deform.spline import DeformParams
from pipeline.kinematics.selfmotion import analytic_configurations, newton_project
from pipeline.model.errors import InputError
from pipeline.model.limits import build_limits
from pipeline.model.params import CertifyParams
from pipeline.model.task import parse_task
from pipeline.store.analysis import certified_statement
from tests.certify.test_repair import patch_repair

PAPER = [6 / 15, 5 / 15, 4 / 15]
TASK1 = [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]  # the paper's Task 1 waypoints
W_PHI = absolute_metric(np.diag([1.0, 0.36, 0.64 / 9]))  # the paper arm's W
# space levels only (max_steps = steps): two certificates of one task refine the same grid
SPACE = CertifyParams(max_levels=4, time_budget_s=1e9, steps=32, max_steps=32)


def _task(waypoints, limits):
    return parse_task({"name": "t", "robot": {"links": PAPER, "limits": limits},
                       "path": {"waypoints": waypoints}})


def _limits(given, phi=None, phi0=0.0):
    n = len(given)
    return build_limits(tuple(given), tuple(f"q{i + 1}" for i in range(n)), (0.0,) * n,
                        (1.0,) * n, phi, phi0)


def _capsules(q_start, q_end, eps):
    """Cells that are the given capsules (joint angles of the chord ends, W-norm ε)."""
    n = len(eps)
    z, z3 = np.zeros(n), np.zeros((n, 3))
    return Cells(np.zeros(n, int), np.ones(n), z, z, z, z, joint_to_absolute(q_start),
                 joint_to_absolute(q_end), np.asarray(eps, float), z3, z3, np.zeros((n, 2)))


# -- the cell test ----------------------------------------------------------------------------


def test_a_cell_wholly_outside_is_removed_and_one_straddling_a_limit_is_kept():
    """q2 ∈ [−1, 1]: chords in q2 ∈ [1.2, 1.5] (outside) and [0.9, 1.1] (straddling); the
    outside one a whole turn away (still outside), inside mod 2π a turn away (kept), and an
    outside chord whose ε-ball reaches over the limit (kept)."""
    lim = _limits([None, (-1.0, 1.0), None])
    base = np.array([0.3, 0.0, -0.2])
    q2 = np.array([[1.2, 1.5], [0.9, 1.1], [1.2 + TWO_PI, 1.5 + TWO_PI],
                   [0.2 - TWO_PI, 0.4 - TWO_PI], [1.2, 1.5], [-1.5, -1.2], [-3.0, 2.9]])
    eps = np.array([1e-3, 1e-3, 1e-3, 1e-3, 0.2, 1e-3, 1e-3])
    qs, qe = np.tile(base, (len(eps), 1)), np.tile(base, (len(eps), 1))
    qs[:, 1], qe[:, 1] = q2[:, 0], q2[:, 1]
    out = outside_limits(_capsules(qs, qe, eps), lim, 0.0, W_PHI)
    # ε = 0.2 in the W-norm moves q2 by up to 0.2·‖e₂ M‖_* > 0.2: reaches 1.0 from 1.2
    assert out.tolist() == [True, False, True, False, False, True, False]


def test_a_limit_on_the_last_joint_of_a_4r_arm_moves_with_the_orientation():
    """The row (−1, −1, −1) + φ(t): the same chord is outside at one time, inside at another."""
    lim = _limits([None, None, None, (-0.5, 0.5)], phi=lambda t: 2.0 * np.asarray(t))
    q = np.array([[0.4, 0.3, 0.3]])  # Σq = 1.0: θ₄ = φ(t) − 1.0
    cells = _capsules(q, q, [1e-3])
    assert outside_limits(cells, lim, 0.0, W_PHI).tolist() == [True]  # θ₄ = −1.0
    assert outside_limits(cells, lim, 0.5, W_PHI).tolist() == [False]  # θ₄ = 0.0


def _in_capsules(phi, cells, w_phi=W_PHI):
    """Per point φ (n, 3): in some capsule of ``cells`` (nearest 2π image per cell)."""
    d = cells.end - cells.start
    dd = np.maximum(np.einsum("ni,ij,nj->n", d, w_phi, d), 1e-300)
    out = np.empty(len(phi), bool)
    for i, p in enumerate(phi):
        w = p + TWO_PI * np.round((cells.centre - p) / TWO_PI) - cells.start
        lam = np.clip(np.einsum("ni,ij,nj->n", w, w_phi, d) / dd, 0, 1)
        v = w - lam[:, None] * d
        out[i] = np.any(np.sqrt(np.einsum("ni,ij,nj->n", v, w_phi, v)) <= cells.eps)
    return out


@pytest.mark.parametrize("x, given", [
    ((0.6, -0.28), [None, (0.3, 2.0), None]),
    ((0.2, 0.1), [None, (-2.5, -0.4), (-1.0, 2.0)]),
    ((7 / 15, 0.0), [(-1.0, 1.0), (-2.0, 0.5), None]),  # on a coregular circle: boxes too
    ((0.45, 0.3), [None, None, None, (-0.4, 0.9)]),  # a 4R arm's last joint, φ = 0.7
])
def test_the_cells_kept_hold_every_limited_configuration_and_some_straddle(x, given):
    """Dense self-motion samples: each one within the limits lies in a kept cell (what the
    bound needs); some kept cells also hold samples outside (a straddling cell is kept)."""
    lim = _limits(given, phi0=0.7)
    cells = cover(np.array(PAPER), W_PHI, np.array(x), width=0.2, eps_target=2e-3)
    out = outside_limits(cells, lim, 0.0, W_PHI)
    kept, gone = cells.take(np.flatnonzero(~out)), cells.take(np.flatnonzero(out))
    phi3 = np.random.default_rng(1).uniform(-np.pi, np.pi, 4000)
    q = analytic_configurations(np.array(PAPER), np.array(x), phi3).reshape(-1, 3)
    q = q[~np.isnan(q[:, 0])]
    inside = lim.inside(q)
    assert 0 < out.sum() < len(cells) and inside.any() and (~inside).any()
    assert _in_capsules(joint_to_absolute(q[inside]), kept).all()
    assert not _in_capsules(joint_to_absolute(q[inside]), gone).any()
    assert _in_capsules(joint_to_absolute(q[~inside]), kept).any()  # straddling cells


@pytest.mark.parametrize("t", [0.2, 0.8])
def test_a_varying_orientation_moves_the_last_joints_limit_with_the_layer_time(t):
    """A 4R pose task whose tool turns: θ₄ = φ(t) − Σq.  At each layer time the cells kept
    hold every wrist configuration with θ₄ ∈ [−0.5, 0.5] at that time, and some are removed."""
    task = parse_task({"name": "v", "robot": {"links": [0.4, 0.35, 0.25, 0.1],
                                              "weights": [1, 1, 1, 1],
                                              "limits": [None, None, None, [-0.5, 0.5]]},
                       "path": {"waypoints": [[0.62, -0.1], [0.5, 0.12], [0.3, 0.3],
                                              [0.12, 0.42]],
                                "orientation": [-0.6, 0.0, 0.7, 1.2]}})
    links, x, lim = task.robot.links, task.path.x(t), task.limits
    w_phi = absolute_metric(task.robot.W)
    cells = cover(links, w_phi, x, width=0.2, eps_target=2e-3)
    out = outside_limits(cells, lim, t, w_phi)
    q = analytic_configurations(links, x, np.linspace(-np.pi, np.pi, 4001)).reshape(-1, 3)
    q = q[~np.isnan(q[:, 0])]
    inside = lim.inside(q, np.full(len(q), t))
    assert 0 < out.sum() < len(cells) and inside.any()
    kept = cells.take(np.flatnonzero(~out))
    assert _in_capsules(joint_to_absolute(q[inside]), kept, w_phi).all()
    # the same cells judged at the other time would not be the same cut
    assert not np.array_equal(out, outside_limits(cells, lim, 1.0 - t, w_phi))


# -- the bound ---------------------------------------------------------------------------------


def _generated(seed):
    """A task of three waypoints (fixed seed) in the annulus 0.35 < |x| < 0.8, hops ≤ 0.25."""
    rng = np.random.default_rng(seed)
    while True:
        r, a = rng.uniform(0.4, 0.75), rng.uniform(-np.pi, np.pi)
        xy = [r * np.array([np.cos(a), np.sin(a)])]
        for _ in range(2):
            h, b = rng.uniform(0.1, 0.25), rng.uniform(-np.pi, np.pi)
            xy.append(xy[-1] + h * np.array([np.cos(b), np.sin(b)]))
        if np.all((np.linalg.norm(xy, axis=1) > 0.35) & (np.linalg.norm(xy, axis=1) < 0.8)):
            return np.array(xy).tolist()


@pytest.mark.parametrize("seed, given", [
    (2, [None, [0.2, 2.6], None]),
    (4, [None, [0.2, 2.6], [-1.0, 1.0]]),
])
def test_limits_only_raise_the_bound(seed, given):
    """On the same grid (space levels only) and against the same upper bound, every level's
    raw bound with the limits is at least the unlimited one's, on generated tasks whose
    manifolds the limits cut — and above it somewhere (the limits bind).

    Fewer cells raise each step's minimum over source cells exactly, but the relaxation is
    not exactly monotone beyond one step: a step folds in the *tangent* at μ = 0 of each
    source's cost bound, and a higher bound can have a lower tangent at the chord ends.  So
    the comparison allows 1e-4 relative (seen: 1.1e-5 on a 4R task after a time level; here
    none).  Not a soundness condition either way (the unlimited bound is below the limited
    optimum too): that is the feasible-path test's.  Any upper bound U gives a bound
    min(DP, U); this one, 1.1 × a limited grid path's discrete cost, only sets the pruning."""
    free, lim = _task(_generated(seed), None), _task(_generated(seed), given)
    upper = 1.1 * _chord_sum(*_limited_grid_path(lim, 32, 180, 0.0), lim.robot.W)
    params = replace(SPACE, max_levels=3)
    a = certify(free.robot, free.path, upper, params)
    b = certify(lim.robot, lim.path, upper, params, limits=lim.limits)
    assert b.limited and b.limit_removed > 0 and not a.limited and a.limit_removed == 0
    assert [r.steps for r in a.levels] == [r.steps for r in b.levels]
    raw_a, raw_b = (np.array([r.raw_bound for r in c.levels]) for c in (a, b))
    assert np.all(raw_b >= raw_a * (1 - 1e-4))
    assert np.any(raw_b > raw_a * (1 + 1e-3)) and raw_a[-1] > 0
    assert b.lower_bound >= a.lower_bound * (1 - 1e-4)
    assert sum(r.limit_removed for r in b.levels) == b.limit_removed


def test_limits_that_bind_nowhere_leave_the_certificate_unchanged():
    """q2 ∈ [−3, 3] where every configuration of the task has |q2| < 2.7: no cell goes,
    and the certificate is the unlimited one, level by level, exactly."""
    free, lim = _task(TASK1, None), _task(TASK1, [None, [-3.0, 3.0], None])
    upper = 0.0441
    a = certify(free.robot, free.path, upper, SPACE)
    b = certify(lim.robot, lim.path, upper, SPACE, limits=lim.limits)
    assert b.limited and b.limit_removed == 0
    assert b.lower_bound == a.lower_bound > 0
    assert [(r.raw_bound, r.cells, r.survivors) for r in b.levels] == \
        [(r.raw_bound, r.cells, r.survivors) for r in a.levels]


def _wrap(a):
    return np.mod(a + np.pi, TWO_PI) - np.pi


def _limited_grid_path(task, steps, phi_samples, margin):
    """The grid DP (closed-form self-motion states, both elbow branches) over the states whose
    every limited joint is ``margin`` inside its limits: node times and configurations."""
    t = np.linspace(0.0, 1.0, steps + 1)
    phi3 = TWO_PI * np.arange(phi_samples) / phi_samples
    Q = np.stack([analytic_configurations(task.robot.links, task.path.x(tk), phi3)
                  .reshape(-1, 3) for tk in t])
    ok = ~np.isnan(Q[..., 0])
    ok &= task.limits.slack(np.nan_to_num(Q), np.broadcast_to(t[:, None], ok.shape)) >= margin
    _, idx = _layered_dp(Q, ok, t, task.robot.W, True, 256)
    q = Q[np.arange(steps + 1), idx]
    return t, q[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(_wrap(np.diff(q, axis=0)),
                                                                 axis=0)])


def _polish(task, t, q, margin):
    """Lower the nodes' chord cost with SLSQP under f(q_k) = x(t_k) and each limited row
    ``margin`` inside its limits (on the image the grid path lies in)."""
    robot, lim, n, dt = task.robot, task.limits, len(t), np.diff(t)
    x, A = task.path.x(t), lim.rows.astype(float)
    v = lim.values(q)
    turns = v - lim.into_range(v)  # the grid path's whole turns, per node and row
    lo, hi = lim.lo + margin, lim.hi - margin

    def cost(z):
        d = np.diff(z.reshape(n, 3), axis=0)
        wd = (d @ robot.W) / dt[:, None]
        g = np.zeros((n, 3))
        g[1:] += wd
        g[:-1] -= wd
        return float(0.5 * (wd * d).sum()), g.ravel()

    def task_jac(z):
        out = np.zeros((n, 2, n, 3))
        out[np.arange(n), :, np.arange(n), :] = robot.jacobian(z.reshape(n, 3))
        return out.reshape(2 * n, 3 * n)

    rows = np.zeros((n, len(A), n, 3))
    rows[np.arange(n), :, np.arange(n), :] = A
    rows = rows.reshape(-1, 3 * n)
    res = minimize(cost, q.ravel(), jac=True, method="SLSQP", options={"maxiter": 400,
                                                                        "ftol": 1e-13},
                   constraints=[{"type": "eq", "jac": task_jac,
                                 "fun": lambda z: (robot.fk(z.reshape(n, 3)) - x).ravel()},
                                {"type": "ineq", "jac": lambda z: np.vstack([rows, -rows]),
                                 "fun": lambda z: np.concatenate([
                                     (z.reshape(n, 3) @ A.T - turns - lo).ravel(),
                                     (hi - z.reshape(n, 3) @ A.T + turns).ravel()])}])
    assert res.success, res.message
    return res.x.reshape(n, 3)


def _continuous(task, t, q, per=400):
    """The path through the nodes: linear in q between them, each point pulled onto the task
    (weighted-minimum-norm Newton from the linear point), on a mesh of ``per`` per step."""
    tt = np.linspace(0.0, 1.0, (len(t) - 1) * per + 1)
    lin = np.stack([np.interp(tt, t, q[:, i]) for i in range(3)], axis=-1)
    qq, err = newton_project(task.robot, task.path.x(tt), lin, tol=1e-13)
    assert err.max() < 1e-12
    return tt, qq


def _chord_sum(t, q, W):
    d = np.diff(q, axis=0)
    return float((0.5 * np.einsum("ni,ij,nj->n", d, W, d) / np.diff(t)).sum())


def test_limited_bound_is_below_a_feasible_limited_path():
    """Independent check: a path within the limits built without the certificate.

    Which comparison is valid: the bound must be ≤ the limited optimum G*.  A grid path's
    *discrete* cost Σ ½ΔqᵀWΔq/Δt can be below G* (it sees the path only at its nodes: here the
    polished nodes' chord sum is below the continuous path's cost), so it is no test.  A
    continuous path P that meets the task and the limits has G(P) ≥ G*; and any chord sum of P
    is ≤ G(P) (Cauchy–Schwarz).  So ``bound ≤ chord sum of P on a dense mesh`` implies
    ``bound ≤ G(P)``, and the dense mesh makes that sum G(P) to ~1e-8: the assertion can fail
    only if the bound exceeds a limited path's cost.

    P: grid DP over the states 1e-3 inside the limits (task 1, q3 ∈ [−0.5, 3], which cuts the
    unlimited optimum's q3 down to −0.8), nodes polished by SLSQP under the task and the
    limits, then linear between nodes and pulled onto the task on a mesh of 6,400 steps; it
    must stay inside the limits on that mesh with room for the change between mesh points."""
    task = _task(TASK1, [None, None, [-0.5, 3.0]])
    t, q = _limited_grid_path(task, 16, 360, 1e-3)
    q = _polish(task, t, q, 1e-3)
    tt, qq = _continuous(task, t, q)
    step = np.abs(np.diff(qq, axis=0)).max()
    assert task.limits.slack(qq).min() > step  # inside between mesh points too
    cost = _chord_sum(tt, qq, task.robot.W)
    assert _chord_sum(t, q, task.robot.W) < cost  # the discrete cost is below G(P)
    cert = certify(task.robot, task.path, cost, replace(SPACE, max_levels=6, max_steps=4096),
                   best_q=interp1d(tt, qq, axis=0), limits=task.limits)
    assert cert.limit_removed > 0
    assert cert.lower_bound <= cost
    # the limits bind: the bound is above the unlimited optimum (certified 0.043994–0.044065)
    assert cert.lower_bound > 0.0441 and cert.lower_bound > 0.95 * cost


def test_limits_that_leave_no_configuration_are_an_input_error():
    """q2 ∈ [−0.1, 0.1] (links 1–2 straight) cannot reach |x| < 0.46: no limited path."""
    task = _task([[0.3, 0.0], [0.0, 0.3]], [None, [-0.1, 0.1], None])
    with pytest.raises(InputError) as err:
        certify(task.robot, task.path, 1.0, SPACE, limits=task.limits)
    assert err.value.field == "robot.limits" and "no configuration" in err.value.message


# -- repair and the statement -----------------------------------------------------------------


def _repair_once(monkeypatch, q_of_t, deformed_cost=1.2):
    """One repair round with stand-ins: the deformed seed is the path ``q_of_t``."""
    calls = []

    def fake_certify(robot, path, upper, params, **kw):
        calls.append(kw.get("limits"))
        return SimpleNamespace(lower_bound=1.0, gap=(upper - 1.0) / upper,
                               stop_reason="time_budget", best_cost=upper, levels=[])

    def fake_deform(task, space, problems, params):
        return [SimpleNamespace(cost=deformed_cost, task_error=0.0, converged=True,
                                measured=(0,), spline=lambda: q_of_t)]

    patch_repair(monkeypatch, fake_certify, fake_deform)
    lim = _limits([None, (-1.0, 1.0), None])
    task = SimpleNamespace(robot=SimpleNamespace(W=None), path=None, boundary=None, limits=lim)
    space = SimpleNamespace(structure=SimpleNamespace(subtasks=[0]))
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(repair_rounds=1, time_budget_s=1e9),
                                     DeformParams())
    return rep, calls, lim


def test_a_repair_path_outside_the_limits_is_not_adopted(monkeypatch):
    """A cheaper deformed seed whose q2 reaches 1.3 (limit 1.0) is rejected, saying why;
    every certificate was given the limits."""
    rep, calls, lim = _repair_once(monkeypatch, lambda t: np.outer(t, [0.0, 1.3, 0.0]))
    assert rep.best is None and not rep.rounds[0].improved
    assert "leaves the joint limits" in rep.rounds[0].reason
    assert "q2 ∈ [-1, 1] by 0.3 rad at t = 1" in rep.rounds[0].reason
    assert calls and all(c is lim for c in calls)


def test_a_repair_path_within_the_limits_is_adopted(monkeypatch):
    rep, _, _ = _repair_once(monkeypatch, lambda t: np.outer(t, [0.0, 0.9, 0.0]))
    assert rep.best is not None and rep.rounds[0].improved


def test_path_violation_finds_the_worst_sample():
    lim = _limits([None, (-1.0, 1.0), None])
    assert path_violation(lim, lambda t: np.outer(np.sin(np.pi * t), [0, 1.2, 0])) == \
        pytest.approx((0.2, 0.5, 1))
    size, t, joint = path_violation(lim, lambda t: np.outer(t, [0, 0.5, 0]))
    assert size == 0 and np.isnan(t) and joint == -1


def _summary(inside):
    lim = {"honoured": True, "joints": [], "cells_removed": 12, "best_path_inside": inside,
           "best_path_violation": None if inside else 0.425, "violation_t": None if inside
           else 0.0, "violation_joint": None if inside else "q3", "samples": 20001}
    return {"boundary": "free", "lower_bound": 0.05, "best_cost": 0.0502, "gap": 0.004,
            "gap_target": 0.005, "certified": inside, "limits": lim}


def test_the_statement_says_the_bound_is_over_limited_paths_and_refuses_an_outside_best():
    ok = certified_statement(_summary(True))
    assert ok.startswith("certified:") and "within the joint limits" in ok
    bad = certified_statement(_summary(False))
    assert bad.startswith("NOT certified: the best path (0.0502) leaves the joint limits "
                          "(q3 by 0.425 rad at t = 0)")
    assert "no joint path of this task within the joint limits" in bad
    plain = _summary(True)
    del plain["limits"]
    assert "within the joint limits" not in certified_statement(plain)




def test_the_repair_seed_is_deformed_within_the_limits():
    """The cheapest cell path's deformation problem carries the task's limits."""
    task = _task(TASK1, [None, None, [-0.5, 3.0]])
    t = np.linspace(0.0, 1.0, 9)
    q = np.outer(1 - t, [-1.0, 2.0, -0.4]) + np.outer(t, [-0.9, 2.2, 0.2])
    problem = repair._seed_problem(task, SimpleNamespace(structure=SimpleNamespace(
        subtasks=[0])), t, q)
    assert problem.limits is task.limits


def test_bb_run_certifies_a_limited_task_over_the_paths_within_its_limits(tmp_path):
    """End to end: task 1 with q3 ∈ [−0.5, 3] (the unlimited optimum goes down to −0.93).
    Steps 1–5 plan inside the limits; the certificate says it honoured them, how many cells
    it removed, that the best path stays within them, and bounds the limited paths only —
    in ``bb run``'s text (its roadmap lines for the limits too) and ``bb certify --json``."""
    from typer.testing import CliRunner

    from bbcli.app import app

    task = tmp_path / "lim.yaml"
    task.write_text("name: lim\nrobot:\n  links: [0.4, 0.3333333333333333, 0.26666666666666666]"
                    "\n  limits: [null, null, [-0.5, 3.0]]\npath:\n  waypoints: "
                    f"{TASK1}\n")
    run = str(tmp_path / "run")
    res = CliRunner().invoke(app, ["run", str(task), "--run-dir", run, "--jobs", "1"])
    assert res.exit_code == 0, res.output
    assert "they cut every self-motion manifold into arcs" in res.stdout  # bb roadmap's
    assert "joint limits     honoured: q3 ∈ [-0.5, 3]" in res.stdout
    assert "best path        within the limits (at 20,001 samples" in res.stdout
    cert = json.loads(CliRunner().invoke(app, ["certify", run, "--json"]).stdout)
    lim = cert["limits"]
    assert lim["honoured"] and lim["cells_removed"] > 0 and lim["best_path_inside"]
    assert f"{lim['cells_removed']:,} cells wholly outside them removed" in res.stdout
    assert cert["certified"] and cert["statement"].startswith("certified:")
    assert "no joint path of this task within the joint limits" in cert["statement"]
    # above the unlimited optimum (certified 0.043994–0.044065): the limits bind
    assert 0.0441 < cert["lower_bound"] <= cert["best_cost"]
