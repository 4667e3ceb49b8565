"""The five cases of issue #8 (a wrong optimum called certain, fixed ends ignored, periodic
ends crashing, a one-class task crashing, baselines silently solving the free problem), run
end to end as a user would: the right optimum, certified, or a clear refusal."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.kinematics.selfmotion import wrap
from pipeline.store import analysis, runner, stages

LOOP = [[0.57, 0.1], [0.5349, 0.1849], [0.45, 0.22], [0.3651, 0.1849], [0.33, 0.1],
        [0.3651, 0.0151], [0.45, -0.02], [0.5349, 0.0151], [0.57, 0.1]]
TASK2 = [[0.62, -0.10], [0.42, 0.10], [0.25, 0.32], [0.05, 0.60]]
FIXED_ENDS = {"type": "fixed",
              "start": [0.7493717360141501, -1.0731096613430406, -1.2052879200378863],
              "end": [1.4021615241872083, -0.6751719266977693, -3.8090456843517466]}


def _run(tmp_path: Path, raw: dict) -> tuple[dict, dict, dict, object]:
    """``bb run`` (serial) with the certificate: the optimize and certificate summaries, the
    best path sampled and the task.  The certificate's wall-clock budget is lifted: its
    levels (params.certify.max_levels) decide, not the machine's load (under load the
    default 60 s ended the periodic loop's certificate before its gap closed)."""
    certify = raw.setdefault("params", {}).setdefault("certify", {})
    certify.setdefault("time_budget_s", 1e5)
    f = tmp_path / f"{raw['name']}.yaml"
    f.write_text(yaml.safe_dump(raw))
    task, rd = stages.resolve_target(f, tmp_path / raw["name"])
    for name in runner.STAGES:
        opt = runner.run_stage(name, task, rd, jobs=1, executor="serial").summary
    cert = runner.run_stage("certify", task, rd).summary
    return opt, cert, analysis.ranked_path(task, rd, 1, 4001), task


@pytest.mark.slow
def test_closed_path_free_ends_finds_the_class_step5_pruned(tmp_path):
    """Without the DP seed of its upper bound, Step 5's block bound pruned class [1, 1, 1]
    (0.436568, found by a 50-start multi-start); the certificate's gap exposes it and repair
    finds it.  (With the seed Step 5 finds it itself: the next test.)"""
    raw = {"name": "loop", "robot": "paper-3r",
           "path": {"waypoints": LOOP, "spline": "periodic"}, "boundary": "free",
           "params": {"optimize": {"seed_steps": 0}}}
    opt, cert, best, task = _run(tmp_path, raw)
    assert cert["certified"] and cert["statement"].startswith("certified: ")
    assert best["cost"] == pytest.approx(0.436568, abs=2e-6)
    assert cert["best_cost"] == best["cost"] <= opt["best_cost"]
    assert cert["best_class_numbers"] == [1, 1, 1]
    # the repaired path is rank 1 and Step 5's ranking follows it: its best stays exportable
    second = analysis.ranked_path(task, tmp_path / "loop", 2, 201)
    assert second["source"] == "optimize" and second["optimize_rank"] == 1
    assert second["cost"] == pytest.approx(opt["best_cost"], rel=1e-12)
    assert cert["lower_bound"] <= best["cost"] <= cert["lower_bound"] / (1 - 0.005)


@pytest.mark.slow
def test_closed_path_free_ends_step5_with_the_seed_finds_the_class_itself(tmp_path):
    """The same closed path with the DP seed (the default): Step 5's own best is class
    [1, 1, 1] at 0.436568, so the certificate has nothing to repair."""
    raw = {"name": "loop", "robot": "paper-3r",
           "path": {"waypoints": LOOP, "spline": "periodic"}, "boundary": "free"}
    opt, cert, best, _ = _run(tmp_path, raw)
    assert cert["certified"] and cert["best_class_numbers"] is None  # no repaired path
    assert opt["best_class_numbers"] == [1, 1, 1]
    assert opt["best_cost"] == pytest.approx(0.436568, abs=2e-6) == best["cost"]


@pytest.mark.slow
def test_fixed_ends_are_met_and_the_optimum_is_the_free_one(tmp_path):
    """The free optimum's own ends as fixed ends: the fixed optimum is the free one."""
    raw = {"name": "fixed2", "robot": "paper-3r", "path": {"waypoints": TASK2},
           "boundary": FIXED_ENDS}
    _, cert, best, _ = _run(tmp_path, raw)
    assert cert["certified"] and cert["boundary"] == "fixed"
    assert best["cost"] == pytest.approx(0.494458, abs=2e-6)
    assert np.abs(wrap(best["q"][0] - FIXED_ENDS["start"])).max() < 1e-9
    assert np.abs(wrap(best["q"][-1] - FIXED_ENDS["end"])).max() < 1e-9


# The campaign's open-fixed seed 4: no crossing, one class, fixed ends far apart along the one
# self-motion loop. Step 2 used to plan from the two given configurations only: one attempt,
# whose halves ended 1.44 apart, so no class was covered and bb gave up on a solvable task.
FAR_ENDS_PATH = [[0.7834, -0.2719], [0.4545, -0.7734], [0.1689, -0.491], [-0.0664, -0.8132],
                 [-0.5174, -0.8114]]
FAR_ENDS = {"type": "fixed",
            "start": [-0.2052198905848126, -0.9052337825305115, -4.754741912349991],
            "end": [-1.8330123435526737, -0.37462091561371175, -0.3040800708319565]}


@pytest.mark.slow
def test_fixed_ends_far_apart_on_one_loop_are_planned_and_met(tmp_path):
    raw = {"name": "far", "robot": "paper-3r", "path": {"waypoints": FAR_ENDS_PATH},
           "boundary": FAR_ENDS}
    opt, cert, best, task = _run(tmp_path, raw)
    assert opt["homotopy_classes"] == 1
    assert cert["certified"] and cert["boundary"] == "fixed"
    assert cert["lower_bound"] <= best["cost"] <= cert["lower_bound"] / (1 - 0.005)
    assert np.abs(wrap(best["q"][0] - FAR_ENDS["start"])).max() < 1e-9
    assert np.abs(wrap(best["q"][-1] - FAR_ENDS["end"])).max() < 1e-9
    assert np.abs(best["x"] - task.path.x(best["t"])).max() < 1e-6


@pytest.mark.slow
def test_periodic_closed_path_crossing_coregular_circles(tmp_path):
    raw = {"name": "loopper", "robot": "paper-3r",
           "path": {"waypoints": LOOP, "spline": "periodic"}, "boundary": "periodic"}
    opt, cert, best, task = _run(tmp_path, raw)
    assert cert["certified"] and cert["boundary"] == "periodic"
    assert cert["best_cost"] <= opt["best_cost"]
    q, v = best["q"], best["qdot"]
    assert np.abs(wrap(q[-1] - q[0])).max() < 1e-9
    assert np.abs(v[-1] - v[0]).max() < 1e-6 * np.abs(v).max()
    assert np.abs(best["x"] - task.path.x(best["t"])).max() < 1e-6
    # periodic is a restriction of free: its certified bound is at least the free optimum's
    # lower bound, and its best path costs at least the free best (0.436568)
    assert best["cost"] >= 0.436568 * (1 - 0.005)


@pytest.mark.slow
def test_one_class_task_runs_end_to_end(tmp_path):
    res = CliRunner().invoke(app, ["run", "--json", "--jobs", "1", "--run-dir",
                                   str(tmp_path / "one"), str(_write(tmp_path, {
                                       "name": "one", "robot": "paper-3r",
                                       "path": {"waypoints": [[0.62, 0.05], [0.55, 0.15],
                                                              [0.58, 0.25]]}}))])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["homotopy_classes"] == 1 and out["certified"] is True


def _write(tmp_path: Path, raw: dict) -> Path:
    f = tmp_path / f"{raw['name']}.yaml"
    f.write_text(yaml.safe_dump(raw))
    return f


def test_baselines_and_certificate_honour_or_refuse_the_boundary(tmp_path):
    """dp with fixed ends starts and ends on the given states; a periodic dp too large to
    run is refused in one line with exit 2 (never the free problem without a word)."""
    f = _write(tmp_path, {"name": "loopdp", "robot": "paper-3r",
                          "path": {"waypoints": LOOP, "spline": "periodic"},
                          "boundary": "periodic"})
    res = CliRunner().invoke(app, ["dp", str(f), "--run-dir", str(tmp_path / "p"),
                                   "--steps", "200", "--phi", "1440"])
    assert res.exit_code == 2 and res.output.startswith("error: ")
    assert len(res.output.strip().splitlines()) == 1
    assert not list((tmp_path / "p").glob("dp-*.h5"))
    ok = CliRunner().invoke(app, ["dp", str(f), "--run-dir", str(tmp_path / "p"),
                                  "--steps", "20", "--phi", "36", "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["boundary"] == "periodic"


@pytest.mark.slow
def test_a_circle_round_the_base_without_crossings_is_planned(tmp_path):
    """q1 gains 2π going round: Step 2 pulled each plan towards the end sample's image
    nearest to the start and planned 0 of 9 (found by a fresh-eyes probe); the image the
    task's own motion leads to is now tried too."""
    raw = {"name": "circle", "robot": "paper-3r",
           "path": {"waypoints": [[0.6, 0], [0, 0.6], [-0.6, 0], [0, -0.6], [0.6, 0]],
                    "spline": "periodic"},
           "params": {"certify": {"time_budget_s": 1e5}}}
    opt, cert, best, task = _run(tmp_path, raw)
    assert cert["certified"] and cert["lower_bound"] <= best["cost"]
    assert best["cost"] <= cert["lower_bound"] / (1 - 0.005)
    assert np.abs(best["x"] - task.path.x(best["t"])).max() < 1e-6
    assert abs(best["q"][-1, 0] - best["q"][0, 0]) > np.pi  # it does go round
