"""Joint limits end to end (issue #12), on the shipped limited tasks and on random limited
tasks whose limits cut every manifold: bb run certifies a best path that stays inside the
limits, and neither the grid DP nor a multi-start that honour the limits find a cheaper one."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.model.limits import LIMIT_TOL
from pipeline.model.task import parse_task
from pipeline.roadmap.holes import count_classes, limited_structure
from pipeline.store import runner
from tests.conftest import certified_run

ROOT = Path(__file__).resolve().parents[1]
DP_SLACK = 0.005  # the grid DP's own discretisation error may put it this far below


def _unbeaten(task, rd, best):
    """The best path inside the limits on its dense samples; the limited DP and a limited
    multi-start no cheaper (the DP up to its discretisation)."""
    assert task.limits.slack(best["q"], best["t"]).min() >= -LIMIT_TOL
    dp = runner.run_stage("dp", task, rd, steps=100, phi=720).summary
    assert dp["best_cost"] >= best["cost"] * (1 - DP_SLACK)
    ms = runner.run_stage("multistart", task, rd, starts=30).summary
    if ms["best_cost"] is not None:
        assert ms["best_cost"] >= best["cost"] * (1 - 1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sweep-limited", "general-limited"])
def test_shipped_limited_tasks_are_certified_inside_their_limits(name, tmp_path):
    task, rd, cert, best = certified_run(ROOT / "tasks" / "examples" / f"{name}.yaml",
                                         tmp_path / name)
    assert cert["limits"]["honoured"] and cert["limits"]["best_path_inside"]
    _unbeaten(task, rd, best)


@functools.cache
def _random_arcs_tasks(n: int, seed: int = 11) -> list[dict]:
    """Random short paths of the paper arm with limits on q2 and q3 (and sometimes q1) that
    cut every manifold into arcs and leave at least two classes."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        k = int(rng.integers(2, 4))
        r = rng.uniform(0.25, 0.85, k)
        th = np.cumsum(rng.uniform(0.3, 1.0, k)) + rng.uniform(0, 2 * np.pi)
        wps = np.stack([r * np.cos(th), r * np.sin(th)], 1).round(4).tolist()
        lim = [None] + [sorted([round(float(c - w), 3), round(float(c + w), 3)])
                        for c, w in zip(rng.uniform(-0.6, 0.6, 2), rng.uniform(2.0, 2.9, 2),
                                        strict=True)]
        raw = {"name": f"rand{len(out)}", "robot": {"links": [6 / 15, 5 / 15, 4 / 15],
                                                    "limits": lim},
               "path": {"waypoints": wps}}
        try:
            task = parse_task(raw)
            s = limited_structure(task.robot.links, task.limits, task.path)
        except Exception:  # noqa: BLE001 - unreachable paths: draw again
            continue
        if s.regime == "arcs" and s.empty_at is None and count_classes(s) >= 2:
            out.append(raw)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("i", range(3))
def test_random_limited_tasks_are_certified_and_unbeaten(i, tmp_path):
    raw = _random_arcs_tasks(3)[i]  # drawn when run, not when collected
    f = tmp_path / "task.yaml"
    f.write_text(yaml.safe_dump(raw))
    task, rd, cert, best = certified_run(f, tmp_path / "run")
    assert cert["limits"]["best_path_inside"]
    _unbeaten(task, rd, best)
