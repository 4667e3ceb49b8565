"""Certificate-guided repair's control loop (pipeline.certify.repair), with the certificate and the
deformer replaced by stand-ins, so every branch is exercised in milliseconds."""

from types import SimpleNamespace

import numpy as np

from pipeline.certify import repair
from pipeline.deform.spline import DeformParams
from pipeline.model.params import CertifyParams


class Clock:
    """A fake perf_counter: each certificate 'takes' ``cost`` seconds."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def patch_repair(monkeypatch, fake_certify, fake_deform) -> None:
    """Stand-ins for the certificate, the deformer and what lies between them in the repair
    loop (a cell path, its chord cost, its deformation problem)."""
    monkeypatch.setattr(repair, "certify", fake_certify)
    monkeypatch.setattr(repair, "cheapest_path", lambda c, r, p: (np.r_[0.0, 1.0],
                                                                   np.zeros((2, 3))))
    monkeypatch.setattr(repair, "chord_cost", lambda t, q, W, drift=None: 1.5)
    monkeypatch.setattr(repair, "deform_and_measure", fake_deform)
    monkeypatch.setattr(repair, "_seed_problem", lambda task, space, t, q: None)


def _setup(monkeypatch, costs, *, cert_s=10.0, lower=1.0):
    """Certificates that each take ``cert_s``; the k-th deformed seed costs ``costs[k]``."""
    clock, budgets, seeds = Clock(), [], iter(costs)
    monkeypatch.setattr(repair.time, "perf_counter", clock)

    def fake_certify(robot, path, upper, params, **kw):
        budgets.append(params.time_budget_s)
        clock.now += cert_s
        gap = (upper - lower) / upper
        return SimpleNamespace(lower_bound=lower, gap=gap, stop_reason="time_budget", levels=[])

    def fake_deform(task, space, problems, params):
        c = next(seeds)
        return [SimpleNamespace(cost=c, task_error=0.0, converged=True, measured=(0,),
                                spline=lambda: None)]

    patch_repair(monkeypatch, fake_certify, fake_deform)
    task = SimpleNamespace(robot=SimpleNamespace(W=None), path=None, boundary=None)
    space = SimpleNamespace(structure=SimpleNamespace(subtasks=[0]))
    return task, space, budgets


def test_one_time_budget_for_the_whole_repair_loop(monkeypatch):
    task, space, budgets = _setup(monkeypatch, [1.8, 1.6, 1.4, 1.2])
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(time_budget_s=35.0, repair_rounds=4),
                                     DeformParams())
    assert budgets[:4] == [35.0, 25.0, 15.0, 5.0]  # what is left, not 35 s each
    assert min(budgets) >= 0.0 and not rep.certified


def test_one_cell_budget_for_the_whole_repair_loop(monkeypatch):
    """Each round spends its levels' cells from one budget, like the time budget, so the
    repair loop as a whole stops where a count (not a clock) says."""
    budgets, seeds = [], iter([1.8, 1.6, 1.4, 1.2])

    def fake_certify(robot, path, upper, params, **kw):
        budgets.append(params.cell_budget)
        return SimpleNamespace(lower_bound=1.0, gap=(upper - 1.0) / upper,
                               stop_reason="cell_budget",
                               levels=[SimpleNamespace(cells=300), SimpleNamespace(cells=100)])

    def fake_deform(task, space, problems, params):
        return [SimpleNamespace(cost=next(seeds), task_error=0.0, converged=True,
                                measured=(0,), spline=lambda: None)]

    patch_repair(monkeypatch, fake_certify, fake_deform)
    task = SimpleNamespace(robot=SimpleNamespace(W=None), path=None, boundary=None)
    space = SimpleNamespace(structure=SimpleNamespace(subtasks=[0]))
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(cell_budget=1000, repair_rounds=4,
                                                   time_budget_s=1e9), DeformParams())
    assert budgets[:4] == [1000, 600, 200, 1]  # what is left (at least 1), not 1000 each
    assert not rep.certified and "cell budget" in rep.rounds[-1].reason


def test_a_repair_that_barely_helps_ends_the_early_rounds(monkeypatch):
    # gap (2 - 1) = 1; the seed gains 0.001 (0.1 % of the gap): adopt it, certify once more
    task, space, budgets = _setup(monkeypatch, [1.999, 1.5, 1.2])
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(time_budget_s=1000.0, repair_rounds=4),
                                     DeformParams())
    assert len(rep.rounds) == 2 and rep.best.cost == 1.999  # kept, but no more rounds
    assert "only" in rep.rounds[0].reason and rep.rounds[0].improved


def test_a_real_improvement_goes_on_repairing(monkeypatch):
    task, space, budgets = _setup(monkeypatch, [1.5, 1.2, 1.1, 1.05])
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(time_budget_s=1000.0, repair_rounds=4),
                                     DeformParams())
    assert [r.improved for r in rep.rounds[:4]] == [True] * 4
    assert rep.best.cost == 1.05


def _certificates_proving(monkeypatch, lowers, stop_reason):
    """Real Certificates (so the repair loop can raise their bound) whose k-th proves
    ``lowers[k]``."""
    from pipeline.certify.bound import Certificate
    it = iter(lowers)

    def fake_certify(robot, path, upper, params, **kw):
        lo = next(it)
        return Certificate(upper, lo, (upper - lo) / upper, [], [], stop_reason, 1.0)

    monkeypatch.setattr(repair, "certify", fake_certify)


def test_a_bound_proved_in_an_earlier_round_is_kept(monkeypatch):
    # round 1 proves 1.5 below Step 5's 2.0; the repair finds 1.7; round 2 runs out of budget
    # (and the final full-budget one) at their first level and prove only 0: the result keeps
    # 1.5 (it holds for every path)
    task, space, _ = _setup(monkeypatch, [1.7])
    _certificates_proving(monkeypatch, [1.5, 0.0, 0.0], "time_budget")
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(gap=0.01, time_budget_s=1000.0,
                                                   repair_rounds=1), DeformParams())
    assert [r.lower for r in rep.rounds] == [1.5, 0.0, 0.0]
    assert rep.certificate.best_cost == 1.7 and rep.certificate.lower_bound == 1.5
    assert np.isclose(rep.certificate.gap, (1.7 - 1.5) / 1.7) and rep.bound_round == 0
    assert not rep.certified


def test_the_best_bound_can_close_the_gap_after_a_repair(monkeypatch):
    # round 1 proves 1.69 (gap 15 % of 2.0); the repair finds 1.7: 1.69 is within 1 % of it,
    # so the loop stops certified although round 2's own certificate proves less
    task, space, _ = _setup(monkeypatch, [1.7])
    _certificates_proving(monkeypatch, [1.69, 1.0], "max_levels")
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(gap=0.01, time_budget_s=1000.0,
                                                   repair_rounds=2), DeformParams())
    assert rep.certified and rep.certificate.lower_bound == 1.69
    assert rep.rounds[-1].reason == "gap closed" and len(rep.rounds) == 2


def test_the_seed_is_resampled_onto_step_5s_nodes_not_every_cell_point():
    """A spline through every chord point of a jagged cell path oscillates (the campaign's
    open-fixed seed 9 started a repair at 10⁸ times the best cost, which ran for more than ten
    minutes); resampled as Step 5 places nodes, it starts near the smooth path's cost."""
    from pipeline.deform.spline import Problem
    from pipeline.model.task import parse_task

    task = parse_task({"name": "seed", "robot": "paper-3r",
                       "path": {"waypoints": [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]}})
    t = np.linspace(0.0, 1.0, 2001)
    smooth = np.stack([0.3 * t, 1.0 + 0.5 * t, -0.4 * t**2], axis=1)
    jagged = smooth + 1e-3 * ((-1.0) ** np.arange(len(t)))[:, None]
    space = SimpleNamespace(structure=SimpleNamespace(subtasks=[0, 1]))
    seed = repair._seed_problem(task, space, t, jagged)
    assert len(seed.t) <= 600 and seed.t[0] == 0.0 and seed.t[-1] == 1.0
    every = repair._start_cost(task, Problem(t, jagged, {}, "free"))
    clean = repair._start_cost(task, Problem(t, smooth, {}, "free"))
    assert every > 10 * clean  # the spline through all points: the oscillation dominates
    assert repair._start_cost(task, seed) < 1.5 * clean


def test_a_hopeless_seed_is_not_deformed(monkeypatch):
    task, space, _ = _setup(monkeypatch, [])  # deforming would exhaust the seeds: an error
    monkeypatch.setattr(repair, "_seed_problem", lambda task, space, t, q: "seed")
    monkeypatch.setattr(repair, "_start_cost", lambda task, seed: 1e6)
    rep = repair.certify_with_repair(task, space, 2.0, None,
                                     CertifyParams(time_budget_s=1000.0, repair_rounds=4),
                                     DeformParams())
    assert "no seed for a repair" in rep.rounds[0].reason and rep.best is None
    assert len(rep.rounds) == 2  # then one certificate to the full budget, and the end
