"""The Kazerounian and Wang 4R benchmark end to end (issue #11): its wrist links [7, 7, 4]
cross the double coregular radius r = 4 twice (docs/double-bifurcation-design.md).  bb run
certifies its optimum; a multi-start and the grid DP find nothing cheaper; the optimum lies
next to the one of the near-degenerate arm [7, 7.0001, 4], as the limit demands."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.baselines.grid_dp import grid_dp
from pipeline.certify.bound import chord_cost
from pipeline.store import analysis, runner
from tests.conftest import certified_run

TASK = Path(__file__).resolve().parents[1] / "tasks" / "examples" / "kazerounian.yaml"
NEAR_OPTIMUM = 8.6406822  # bb run --certify on kazerounian-near.yaml ([7, 7.0001, 4]), README


@pytest.mark.slow
def test_the_kazerounian_benchmark_is_certified_and_unbeaten(tmp_path):
    task, rd, cert, best = certified_run(TASK, tmp_path / "kaz")
    # continuity in the links: the arm 1e-4 away has its optimum within 1e-4 relative
    assert best["cost"] == pytest.approx(NEAR_OPTIMUM, rel=1e-4)

    ms = runner.run_stage("multistart", task, rd, starts=20).summary
    assert ms["best_cost"] >= best["cost"] * (1 - 1e-7)  # no start beats the certified path

    dp = grid_dp(task.robot, task.path, steps=60, phi_samples=720)
    assert dp.cost >= cert["lower_bound"]  # a grid path is a path: never below the bound
    at_dp = analysis.ranked_path(task, rd, 1, dp.t)
    # bb's path sampled on the DP's own times is no dearer than the DP's best grid path
    assert chord_cost(at_dp["t"], at_dp["q"], task.robot.W, task.path.drift) <= dp.cost
