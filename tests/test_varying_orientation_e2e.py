"""A 4R pose task with a varying orientation end to end (issue #11): bb run certifies its
optimum, and a multi-start and the grid DP, both carrying the orientation's cost terms, find
nothing cheaper; the result in the robot's four joints meets the tool path and its angle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.baselines.grid_dp import grid_dp
from pipeline.certify.bound import chord_cost
from pipeline.store import analysis, runner
from tests.conftest import certified_run

TASK = Path(__file__).resolve().parents[1] / "tasks" / "examples" / "varying-orientation.yaml"


@pytest.mark.slow
def test_a_varying_orientation_optimum_is_certified_and_unbeaten(tmp_path):
    task, rd, cert, best = certified_run(TASK, tmp_path / "vo")

    ms = runner.run_stage("multistart", task, rd, starts=20).summary
    assert ms["best_cost"] >= best["cost"] * (1 - 1e-7)  # no start beats the certified path

    dp = grid_dp(task.robot, task.path, steps=40, phi_samples=720)
    assert dp.cost >= cert["lower_bound"]  # a grid path is a path: never below the bound
    at_dp = analysis.ranked_path(task, rd, 1, dp.t)
    # bb's path sampled on the DP's own times is no dearer than the DP's best grid path
    assert chord_cost(at_dp["t"], at_dp["q"], task.robot.W, task.path.drift) <= dp.cost

    view = analysis.robot_view(task, best)
    assert view["q"].shape[1] == 4
    assert np.abs(view["q"].sum(axis=1) - task.pose.phi(best["t"])).max() < 1e-9
    tool = task.path.tool_path.x(best["t"])
    assert np.abs(task.pose.arm.fk(view["q"]) - tool).max() < 1e-6
