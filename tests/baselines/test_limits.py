"""The baselines under joint limits (issue #12): the grid DP, the multi-start and the
deformation they share keep the task's robot.limits.

Tasks are random short paths of the paper arm inside its reachable annulus (fixed seeds).
Besides fixed limits ([-5/6 π, 5/6 π] on joints 2–3), the binding ones are cut from each
task's own unlimited optimum, so they are sure to matter: a forbidden gap in the middle of
the stretch a joint sweeps, a slit the optimum's largest grid step jumps over (a DP that
took nearest 2π images would jump it too), or a bound across a joint's extreme.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import yaml
from threadpoolctl import threadpool_limits

from pipeline.baselines.grid_dp import grid_dp
from pipeline.baselines.multistart import OUTSIDE, multistart
from pipeline.deform.segments import deform_params
from pipeline.deform.spline import deform
from pipeline.kinematics.planner import resolve
from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.errors import InputError
from pipeline.model.limits import LIMIT_TOL
from pipeline.model.task import Task, parse_task
from pipeline.roadmap.characterize import characterize
from tests.conftest import ROOT

PAPER = [6 / 15, 5 / 15, 4 / 15]
SEEDS = (1, 2, 3)
STEPS, PHI = 20, 180
TOL = LIMIT_TOL  # [rad] DeformParams.limit_tol


def _waypoints(seed: int, n: int = 3, step: float = 0.12) -> list[list[float]]:
    """A short random path: ``n`` waypoints ``step`` apart, radii within [0.3, 0.85]."""
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(0.4, 0.8), rng.uniform(-0.5, 0.5)
    pts = [r * np.array([np.cos(a), np.sin(a)])]
    while len(pts) < n:
        b = rng.uniform(-np.pi, np.pi)
        p = pts[-1] + step * np.array([np.cos(b), np.sin(b)])
        if 0.3 <= np.hypot(*p) <= 0.85:
            pts.append(p)
    return [[float(x) for x in p] for p in pts]


def _task(waypoints, limits=None, **extra) -> Task:
    raw = {"name": "limited", "robot": {"links": PAPER, "limits": limits},
           "path": {"waypoints": waypoints}}
    raw.update(extra)
    return parse_task(raw)


@cache
def _free_dp(seed: int):
    task = _task(_waypoints(seed))
    return grid_dp(task.robot, task.path, steps=STEPS, phi_samples=PHI)


def _gap_across_sweep(q: np.ndarray) -> list:
    """Limits whose forbidden gap (at most 0.2 rad) sits in the middle of the stretch the
    joint that sweeps most (of joints 2–3) covers along ``q``: that path must cross it."""
    j = 1 + int(np.argmax(np.ptp(q[:, 1:], axis=0)))
    c = 0.5 * (q[:, j].min() + q[:, j].max())
    gap = min(0.2, 0.5 * np.ptp(q[:, j]))
    limits = [None, None, None]
    limits[j] = [float(c + gap / 2), float(c + 2 * np.pi - gap / 2)]
    return limits


def _slit(values: np.ndarray) -> tuple[float, float]:
    """[lo, hi] whose gap is a slit half as wide as the largest step of ``values`` (one
    limited row along a grid path), in the middle of that step."""
    d = np.diff(values)
    k = int(np.argmax(np.abs(d)))
    c, w = 0.5 * (values[k] + values[k + 1]), 0.5 * abs(d[k])
    return float(c + w / 2), float(c + 2 * np.pi - w / 2)


def _slit_across_a_step(q: np.ndarray) -> list:
    """Limits with a slit (:func:`_slit`) in the largest step of joints 2–3 along ``q``."""
    j = 1 + int(np.argmax(np.abs(np.diff(q[:, 1:], axis=0)).max(axis=0)))
    limits = [None, None, None]
    limits[j] = list(_slit(q[:, j]))
    return limits


def _limits(seed: int, kind: str) -> list:
    if kind == "wide":
        return [None, ["-5/6 pi", "5/6 pi"], ["-5/6 pi", "5/6 pi"]]
    if kind == "slit":
        return _slit_across_a_step(_free_dp(seed).q)
    return _gap_across_sweep(_free_dp(seed).q)


def _in_one_image(lim, q: np.ndarray, t: np.ndarray) -> bool:
    """Whether a grid path (unwrapped) lies inside the limits at every sample and in one
    image of each interval: it never stepped across a gap."""
    v = lim.into_range(lim.values(q, t))
    return bool(lim.inside(q, t).all() and (v >= lim.lo - 1e-12).all()
                and (v <= lim.hi + 1e-12).all())


@cache
def _limited_dp(seed: int, kind: str):
    task = _task(_waypoints(seed), _limits(seed, kind))
    return task, grid_dp(task.robot, task.path, steps=STEPS, phi_samples=PHI,
                         limits=task.limits)


def _discrete_cost(robot, t: np.ndarray, q: np.ndarray) -> float:
    """Σ ½ Δqᵀ W Δq / Δt of a grid path with its plain differences (no 2π images)."""
    d = np.diff(q, axis=0)
    return float(np.sum(0.5 * np.einsum("ni,ij,nj->n", d, robot.W, d) / np.diff(t)))


CASES = [(seed, kind) for seed in SEEDS for kind in ("wide", "gap", "slit")]
BINDING = ("gap", "slit")


@pytest.mark.parametrize("seed, kind", CASES)
def test_dp_path_is_inside_the_limits_at_every_grid_time_without_jumping_a_gap(seed, kind):
    task, res = _limited_dp(seed, kind)
    lim = task.limits
    assert res.removed.sum() > 0  # the limits removed grid states
    if kind in BINDING:  # the unlimited optimum crosses the gap: the limits bind
        assert not _in_one_image(lim, _free_dp(seed).q, res.t)
    assert np.abs(task.robot.fk(res.q) - task.path.x(res.t)).max() < 1e-9
    # inside at every grid time in one image of each interval (it never jumps across the
    # gap), and the DP's cost is that of the path's own plain differences
    assert _in_one_image(lim, res.q, res.t)
    assert _discrete_cost(task.robot, res.t, res.q) == pytest.approx(res.cost, rel=1e-12)


@pytest.mark.parametrize("seed, kind", CASES)
def test_dp_cost_with_limits_is_no_less_than_without(seed, kind):
    _, res = _limited_dp(seed, kind)
    free = _free_dp(seed)
    assert res.cost >= free.cost
    if kind in BINDING:
        assert res.cost > free.cost * (1 + 1e-6)  # the gap bound the optimum


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", ["pi", "around"])
def test_dp_with_limits_that_do_not_bind_equals_the_unlimited_dp_exactly(seed, kind):
    """q1 within [-3.1, 3.1] (the tasks never need |q1| > 3), or within 0.5 rad of the
    unlimited optimum's range of q1 (which removes grid states, but none it uses)."""
    free = _free_dp(seed)
    q1 = free.q[:, 0]
    assert np.abs(q1).max() < 3.0
    limits = [[-3.1, 3.1] if kind == "pi" else [q1.min() - 0.5, q1.max() + 0.5], None, None]
    task = _task(_waypoints(seed), limits)
    res = grid_dp(task.robot, task.path, steps=STEPS, phi_samples=PHI, limits=task.limits)
    if kind == "around":
        assert res.removed.sum() > 0
    assert res.cost == free.cost
    assert np.array_equal(res.q, free.q)


def test_a_time_with_no_grid_state_inside_the_limits_is_an_input_error():
    """A nearly straight arm (every joint within ±0.5) reaches only radii near 1 (at least
    0.93 on the grid): the path from r = 0.95 inwards runs out of configurations part way."""
    waypoints = [[0.95, 0.0], [0.85, 0.1], [0.7, 0.2]]
    task = _task(waypoints, [[-0.5, 0.5]] * 3)
    t = np.linspace(0, 1, STEPS + 1)
    phi = 2 * np.pi * np.arange(PHI) / PHI
    Q = np.stack([analytic_configurations(task.robot.links, task.path.x(tk), phi)
                  .reshape(-1, 3) for tk in t])
    inside = (np.abs(Q) <= 0.5).all(axis=-1)  # NaN (off the task) compares False
    first = t[int(np.argmin(inside.any(axis=1)))]
    assert inside[0].any() and 0 < first < 1
    with pytest.raises(InputError) as err:
        grid_dp(task.robot, task.path, steps=STEPS, phi_samples=PHI, limits=task.limits)
    assert err.value.field == "robot.limits"
    assert f"at t={first:g} " in err.value.message and "\n" not in str(err.value)


def test_dp_with_limits_keeps_fixed_ends_and_goes_the_long_way_round_the_gap():
    """Fixed ends on either side of a gap the unlimited path crosses: given as their images
    inside the interval, the path must turn that joint the long way between them."""
    free = _free_dp(2)
    limits = _gap_across_sweep(free.q)
    j = next(i for i, g in enumerate(limits) if g is not None)
    lo = limits[j][0]
    start, end = free.q[0].copy(), free.q[-1].copy()
    for q in (start, end):
        q[j] -= 2 * np.pi * np.floor((q[j] - lo) / (2 * np.pi))
    task = _task(_waypoints(2), limits, boundary={"type": "fixed", "start": start.tolist(),
                                                  "end": end.tolist()})
    res = grid_dp(task.robot, task.path, steps=STEPS, phi_samples=PHI, start=start, end=end,
                  limits=task.limits)
    assert np.array_equal(res.q[0], start) and np.abs(res.q[-1] - end).max() < 1e-12
    assert _in_one_image(task.limits, res.q, res.t)
    assert abs(res.q[-1, j] - res.q[0, j]) > np.pi  # the long way round
    assert _discrete_cost(task.robot, res.t, res.q) == pytest.approx(res.cost, rel=1e-12)


def test_periodic_dp_with_limits_is_a_closed_path_inside_them():
    a = np.linspace(0, 2 * np.pi, 9)
    loop = [[0.55 + 0.04 * np.cos(x), 0.1 + 0.04 * np.sin(x)] for x in a]
    loop[-1] = loop[0]
    raw = {"name": "loop", "robot": {"links": PAPER},
           "path": {"waypoints": loop, "spline": "periodic"}, "boundary": "periodic"}
    free = parse_task(raw)
    f = grid_dp(free.robot, free.path, steps=8, phi_samples=24, periodic=True)
    raw["robot"]["limits"] = _gap_across_sweep(f.q)
    task = parse_task(raw)
    res = grid_dp(task.robot, task.path, steps=8, phi_samples=24, periodic=True,
                  limits=task.limits)
    assert not _in_one_image(task.limits, f.q, f.t) and _in_one_image(task.limits, res.q, res.t)
    assert np.abs(res.q[-1] - res.q[0]).max() < 1e-9  # closed, with no turn of a joint
    assert res.cost >= f.cost


@pytest.mark.parametrize("kind", ["fixed", "slit"])
def test_dp_keeps_a_4r_arms_last_joint_inside_its_limits(kind):
    """A 4R pose task with a varying orientation: the last joint's row mixes q1..q3 and
    φ(t), and its transitions must not cross that row's gap either (``slit``: one the
    unlimited optimum steps over)."""
    raw = yaml.safe_load((ROOT / "tasks/examples/varying-orientation.yaml").read_text())
    free = parse_task(raw)
    f = grid_dp(free.robot, free.path, steps=12, phi_samples=180)
    q4 = free.pose.joints(f.q, f.t)[:, 3]
    raw["robot"]["limits"] = [None, None, None, [-0.6, 0.9] if kind == "fixed"
                              else list(_slit(q4))]
    task = parse_task(raw)
    res = grid_dp(task.robot, task.path, steps=12, phi_samples=180, limits=task.limits)
    assert not _in_one_image(task.limits, f.q, f.t)
    assert _in_one_image(task.limits, res.q, res.t)
    assert res.cost > f.cost


# -- the multi-start and the deformation -----------------------------------------------------

MS_SEED, MS_STARTS = 4, 8


def _spaced(d) -> tuple[np.ndarray, np.ndarray]:
    """A deformed path on a mesh 200× denser than its nodes: (t, q)."""
    tt = np.linspace(d.t[0], d.t[-1], 200 * (len(d.t) - 1) + 1)
    return tt, d.spline()(tt)


@cache
def _multistart(limits_json: str | None):
    limits = None if limits_json is None else yaml.safe_load(limits_json)
    task = _task(_waypoints(MS_SEED), limits)
    space = characterize(task, task.params.roadmap)
    with threadpool_limits(1):
        return task, multistart(task, space, MS_STARTS, deform_params(task.params.deform),
                                task.params.optimize)


def _cut_at_the_best(best) -> list:
    """Limits that bound the joint the unlimited best path sweeps most (of 2–3) halfway
    across that sweep (the side the path starts on stays inside)."""
    _, q = _spaced(best.result)
    j = 1 + int(np.argmax(np.ptp(q[:, 1:], axis=0)))
    mid = float(0.5 * (q[:, j].min() + q[:, j].max()))
    limits = [None, None, None]
    limits[j] = [mid - 3.0, mid] if q[0, j] < mid else [mid, mid + 3.0]
    return limits


def test_multistart_with_limits_keeps_them_and_counts_the_rejected_starts():
    _, free = _multistart(None)
    limits = _cut_at_the_best(free.best)
    task, res = _multistart(yaml.safe_dump(limits))
    lim = task.limits
    assert not lim.inside(_spaced(free.best.result)[1], _spaced(free.best.result)[0]).all()
    assert lim.inside(np.array([s.q0 for s in res.starts]), 0.0).all()
    assert res.rejected_for_limits == sum(s.status == OUTSIDE for s in res.starts) > 0
    assert res.best is not None and np.isfinite(res.best.cost)
    tt, q = _spaced(res.best.result)
    assert lim.worst(q, tt)[0] <= TOL
    assert res.best.cost > free.best.cost  # the cut bound the unlimited best path
    for o in res.optima:
        tt, q = _spaced(o.result)
        assert lim.worst(q, tt)[0] <= TOL
    # the rejected starts are those whose instantaneous path (eq. 2) leaves the limits
    path = resolve(task.robot, task.path, np.array([s.q0 for s in res.starts]), 0.0, 1.0,
                   steps=2000, singular_threshold=0.0, grading=2.0)
    leaves = [lim.worst(q, t)[0] > TOL for t, q in zip(path.t, path.q, strict=True)]
    assert [s.status == OUTSIDE for s in res.starts] == leaves
    assert [s.reason.startswith("the instantaneous path leaves") for s in res.starts] == leaves


def test_a_deformed_multistart_path_past_the_limits_is_rejected():
    from pipeline.baselines.multistart import Start, _check_deformed

    _, free = _multistart(None)
    task = _task(_waypoints(MS_SEED), _cut_at_the_best(free.best))
    st = Start(0, free.best.result.q[0], result=free.best.result)
    _check_deformed(task.limits, st, deform_params(task.params.deform))
    assert st.status == OUTSIDE and "exceeds the limits" in st.reason
    inside = Start(1, free.best.result.q[0], result=free.best.result)
    _check_deformed(_task(_waypoints(MS_SEED), [[-3.1, 3.1], None, None]).limits, inside,
                    deform_params(task.params.deform))
    assert inside.status == "ok"


def test_multistart_with_limits_that_do_not_bind_equals_the_unlimited_one():
    _, free = _multistart(None)
    task, res = _multistart(yaml.safe_dump([[-3.1, 3.1], None, None]))
    assert np.abs(_spaced(free.best.result)[1][:, 0]).max() < 3.0
    assert res.rejected_for_limits == 0
    assert [s.q0.tolist() for s in res.starts] == [s.q0.tolist() for s in free.starts]
    assert [o.cost for o in res.optima] == [o.cost for o in free.optima]
    for a, b in zip(res.optima, free.optima, strict=True):
        assert np.array_equal(a.result.q, b.result.q)


DEFORM_SEED = 7  # its free optimum's q3 has an interior maximum 0.15 rad above its ends


@cache
def _deformed(limits_json: str | None):
    """An instantaneous path of DEFORM_SEED (from a start away from the DP's), deformed."""
    task = _task(_waypoints(DEFORM_SEED),
                 None if limits_json is None else yaml.safe_load(limits_json))
    q0 = _free_dp(DEFORM_SEED).q[:1] + [0.0, 0.4, -0.8]
    r = resolve(task.robot, task.path, q0, 0.0, 1.0, steps=400)
    idx = np.linspace(0, 400, 30).astype(int)
    d = deform(task.robot, task.path, r.t[0][idx], r.q[0][idx],
               params=deform_params(task.params.deform), limits=task.limits)
    return task, r, d


def _cut_the_bump(q: np.ndarray) -> list:
    """Limits that cut 30 % off the most prominent interior extreme of a joint along ``q``
    (above or below both ends): the optimum must press on the bound along a stretch."""
    ends_hi, ends_lo = np.maximum(q[0], q[-1]), np.minimum(q[0], q[-1])
    top, bottom = q.max(axis=0) - ends_hi, ends_lo - q.min(axis=0)
    j = int(np.argmax(np.maximum(top, bottom)))
    limits = [None, None, None]
    if top[j] >= bottom[j]:
        hi = float(q[:, j].max() - 0.3 * top[j])
        limits[j] = [hi - 3.0, hi]
    else:
        lo = float(q[:, j].min() + 0.3 * bottom[j])
        limits[j] = [lo, lo + 3.0]
    return limits


def test_a_deformed_path_with_limits_stays_inside_them_on_a_200x_denser_mesh():
    _, r, free = _deformed(None)
    limits = _cut_the_bump(_spaced(free)[1])
    task, _, d = _deformed(yaml.safe_dump(limits))
    lim = task.limits
    assert lim.inside(r.q[0], r.t[0]).all()  # the initial path keeps the limits …
    assert lim.worst(_spaced(free)[1], _spaced(free)[0])[0] > 1e-2  # … its free optimum not
    tt, q = _spaced(d)
    assert d.converged and d.task_error <= task.params.deform.task_tol
    assert lim.worst(q, tt)[0] <= TOL and d.limit_violation <= TOL
    assert (lim.slack(d.q, d.t) < 1e-7).sum() >= 3  # a stretch of nodes on the bound (with
    # LIMIT_TOL 1e-7 the refinement needs fewer of them than at 1e-9: 4 here, 5 then)
    assert d.cost > free.cost


def test_deforming_with_limits_that_do_not_bind_changes_nothing():
    _, _, free = _deformed(None)
    _, _, d = _deformed(yaml.safe_dump([[-3.1, 3.1], None, None]))
    assert d.cost == free.cost and np.array_equal(d.q, free.q) and d.limit_violation == 0.0
