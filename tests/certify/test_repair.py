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


def _setup(monkeypatch, costs, *, cert_s=10.0, lower=1.0):
    """Certificates that each take ``cert_s``; the k-th deformed seed costs ``costs[k]``."""
    clock, budgets, seeds = Clock(), [], iter(costs)
    monkeypatch.setattr(repair.time, "perf_counter", clock)

    def fake_certify(robot, path, upper, params, **kw):
        budgets.append(params.time_budget_s)
        clock.now += cert_s
        gap = (upper - lower) / upper
        return SimpleNamespace(lower_bound=lower, gap=gap, stop_reason="time_budget")

    def fake_deform(task, space, problems, params):
        c = next(seeds)
        return [SimpleNamespace(cost=c, task_error=0.0, converged=True, measured=(0,),
                                spline=lambda: None)]

    monkeypatch.setattr(repair, "certify", fake_certify)
    monkeypatch.setattr(repair, "cheapest_path", lambda c, r, p: (np.r_[0.0, 1.0],
                                                                   np.zeros((2, 3))))
    monkeypatch.setattr(repair, "chord_cost", lambda t, q, W: 1.5)
    monkeypatch.setattr(repair, "deform_and_measure", fake_deform)
    monkeypatch.setattr(repair, "_seed_problem", lambda task, t, q: None)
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
