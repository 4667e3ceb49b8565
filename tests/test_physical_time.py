"""path.duration and bb export: costs scale as 1/duration (exactly), every artifact is reused
when only the duration changes, and the robot-ready export round-trips with the right
fields, units and a checked task error."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from bbcli.app import app
from pipeline.model import units
from pipeline.model.errors import InputError
from pipeline.model.task import parse_task

TASK = {"name": "timed", "robot": "paper-3r",
        "path": {"waypoints": [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]},
        "params": {"certify": {"time_budget_s": 1e5}}}  # levels decide, not the load
D = 2.5

# numeric summary fields that are not costs (counts, times, errors, ratios, radii, …); with
# units.COSTS they must cover every numeric field, so a new cost field cannot slip past the
# duration unscaled
NOT_COSTS = {
    "worst_excess",  # bound_checks: (bound − cost)/cost, relative, so no unit
    "homotopy_classes", "promising_classes", "deformed_classes", "block_deformations",
    "max_task_error", "elapsed_s", "t", "radius", "singular", "sheets", "sheet_indices",
    "bb_nodes", "bb_edges", "max_selfmotion_error", "coverage", "covered_classes", "total_classes",
    "paths", "attempts", "failed", "no-meet", "mismatched", "max_meeting_gap", "segments",
    "classes_with_several_optima", "subtask", "edge", "optima", "spread", "classes_covered",
    "classes_total", "deformed", "jumped", "unconverged", "on_class_boundary",
    "max_point_error", "max_residual", "max_transversality", "nodes", "classes",
    "kept_subtasks", "joined_subtasks", "even", "odd", "planned_paths", "joins", "joins_ok",
    "joins_failed", "kept_segments", "joined_classes", "max_position_gap", "max_velocity_gap",
    "velocity_tol", "velocity_gaps_above_tol", "block_level", "block_extra_starts",
    "blocks_with_several_optima", "needed_with_subtask_bounds", "deformations_saved",
    "search_rounds", "best_class_numbers", "best_nodes", "left_class", "unbuildable_promising",
    "checked", "violations", "rel_tol", "resumed_deformations", "rank", "class", "roadmap",
    "plan", "deform", "refine", "optimize", "gap", "gap_target", "repair_rounds",
    "bound_round", "certify_s", "task_error", "max_tube_components", "tube_max_radius",
    "levels", "steps", "tube_cells", "measured", "starts", "not-on-a-bb-node",
    "cannot-meet-boundary", "distinct_optima", "left_initial_class", "phi_samples",
    "states_per_step", "min_feasible_states", "grid_step_phi", "time_s", "rank_among_bb",
    "vs_bb", "duration_s", "feasible_classes", "several_optima_widest",
}


def _numeric_fields(obj, key="", out=None):
    """(field name, value) of every number in a JSON summary."""
    out = [] if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            _numeric_fields(v, k, out)
    elif isinstance(obj, list):
        for v in obj:
            _numeric_fields(v, key, out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out.append((key, obj))
    return out


def _bb(*args) -> dict:
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout) if "--json" in args else res.stdout


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The task run at 1 s (every stage, a multi-start, a DP), then the same run directory
    copied and told the task takes 2.5 s: each command again, on the reused artifacts."""
    root = tmp_path_factory.mktemp("timed")
    out = {}
    for duration in (1.0, D):
        raw = {**TASK, "path": {**TASK["path"], "duration": duration}}
        rd = root / f"d{duration}"
        if duration != 1.0:
            shutil.copytree(root / "d1.0", rd)
        f = root / f"task-{duration}.yaml"
        f.write_text(yaml.safe_dump(raw))
        out[duration] = {
            "rd": rd,
            "run": _bb("run", f, "--run-dir", rd, "--jobs", "1", "--json"),
            "multistart": _bb("multistart", rd, "--starts", "4", "--jobs", "1", "--json"),
            "dp": _bb("dp", rd, "--steps", "20", "--phi", "60", "--json"),
            "compare": _bb("compare", rd, "--json"),
            "quick": _bb("quick", rd, "--json"),
        }
    return out


def test_duration_is_parsed_and_checked():
    assert parse_task(TASK).duration == 1.0
    assert parse_task({**TASK, "path": {**TASK["path"], "duration": "5/2"}}).duration == 2.5
    for bad in (0, -1, "soon", 1e9):
        with pytest.raises(InputError, match="path.duration"):
            parse_task({**TASK, "path": {**TASK["path"], "duration": bad}})


def test_the_duration_is_not_part_of_any_stage_hash():
    timed = parse_task({**TASK, "path": {**TASK["path"], "duration": D}})
    assert timed.hash() == parse_task(TASK).hash()


def test_every_numeric_summary_field_is_known_as_cost_or_not(runs):
    for what, summary in runs[1.0].items():
        if what == "rd":
            continue
        unknown = {k for k, _ in _numeric_fields(summary)} - units.COSTS - NOT_COSTS
        assert not unknown, (what, unknown)


def test_costs_scale_as_one_over_the_duration_and_nothing_is_recomputed(runs):
    one, timed = runs[1.0], runs[D]
    assert all(s["cached"] for s in timed["run"]["stages"].values())
    assert timed["run"]["certificate"]["cached"] and timed["dp"]["cached"]
    for what in ("run", "multistart", "dp", "compare", "quick"):
        a, b = _numeric_fields(one[what]), _numeric_fields(timed[what])
        assert [k for k, _ in a] == [k for k, _ in b], what
        for (k, x), (_, y) in zip(a, b, strict=True):
            if k in units.COSTS:
                assert y == pytest.approx(x / D, rel=1e-12, abs=0), (what, k)
            elif k not in ("elapsed_s", "time_s", "certify_s", "roadmap", "plan", "deform",
                           "refine", "optimize", "duration_s"):
                assert y == x, (what, k)
    statement = timed["run"]["statement"]
    assert f"({one['run']['best_cost'] / D:.8g})" in statement, statement


@pytest.mark.parametrize("fmt", ["csv", "json", "npz", "joint-trajectory"])
def test_export_round_trips_in_seconds(runs, fmt, tmp_path):
    rd = runs[D]["rd"]
    ext = {"joint-trajectory": "trajectory.yaml"}.get(fmt, fmt)
    out = tmp_path / f"p.{ext}"
    said = _bb("export", rd, "--format", fmt, "--samples", "2001", "--out", out)
    assert "max task error" in said and "rad/s²" in said
    ref = tmp_path / "ref.npz"
    _bb("export", rd, "--format", "npz", "--samples", "2001", "--out", ref)
    data = dict(np.load(ref))
    assert data["t"][-1] == pytest.approx(D, rel=1e-15)
    best = runs[D]["run"]["best_cost"]
    assert float(data["cost"]) == pytest.approx(best, rel=1e-12)
    assert np.trapezoid(data["cost_rate"], data["t"]) == pytest.approx(best, rel=1e-4)
    # velocities are the derivative of the positions in seconds
    assert np.allclose(np.gradient(data["q"], data["t"], axis=0)[5:-5], data["qdot"][5:-5],
                       rtol=0, atol=1e-3 * np.abs(data["qdot"]).max())
    if fmt == "csv":
        with open(out) as f:
            header = f.readline().strip().split(",")
        assert header[0] == "t [s]" and header[1] == "joint1 [rad]"
        assert "joint1 velocity [rad/s]" in header and "joint3 acceleration [rad/s^2]" in header
        table = np.loadtxt(out, delimiter=",", skiprows=1)
        assert table.shape == (2001, 1 + 9 + 3)
        assert np.array_equal(table, np.column_stack([data[k] for k in (
            "t", "q", "qdot", "qddot", "x", "cost_rate")]))  # every sample, every column
    elif fmt == "json":
        js = json.loads(out.read_text())
        assert set(js) == set(data)
        for k, v in data.items():
            assert np.array_equal(np.array(js[k]), v), k
        assert js["duration_s"] == D
    elif fmt == "npz":
        back = dict(np.load(out))
        assert set(back) == set(data)
        for k, v in data.items():
            assert np.array_equal(back[k], v), k
    elif fmt == "joint-trajectory":
        msg = yaml.safe_load(out.read_text())
        assert list(msg) == ["header", "joint_names", "points"]
        assert msg["joint_names"] == ["joint1", "joint2", "joint3"]
        p = msg["points"]
        assert len(p) == 2001
        assert set(p[0]) == {"positions", "velocities", "accelerations", "effort",
                             "time_from_start"}
        stamps = [pt["time_from_start"] for pt in p]
        assert all(isinstance(s["sec"], int) and isinstance(s["nanosec"], int)
                   and 0 <= s["nanosec"] < 10**9 for s in stamps)
        ns = np.array([s["sec"] * 10**9 + s["nanosec"] for s in stamps])
        assert np.all(np.diff(ns) > 0) and ns[-1] == round(D * 1e9)
        assert np.array_equal(np.array([pt["positions"] for pt in p]), data["q"])
        assert np.array_equal(np.array([pt["velocities"] for pt in p]), data["qdot"])
        assert np.array_equal(np.array([pt["accelerations"] for pt in p]), data["qddot"])
        assert np.array_equal(ns, np.rint(data["t"] * 1e9).astype(np.int64))  # to the ns


def test_export_by_period_wraps_on_request_and_reports_the_task_error(runs, tmp_path):
    rd = runs[D]["rd"]
    out = tmp_path / "p.json"
    said = _bb("export", rd, "--format", "joint-trajectory", "--period", "0.3", "--angles",
               "wrap", "--out", out)
    msg = json.loads(out.read_text())  # .json: the same message as JSON
    sec = [pt["time_from_start"]["sec"] + 1e-9 * pt["time_from_start"]["nanosec"]
           for pt in msg["points"]]
    assert sec == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4, 2.5], abs=1e-9)
    q = np.array([pt["positions"] for pt in msg["points"]])
    assert q.min() >= -np.pi and q.max() < np.pi
    error = float(said.split("max task error ")[1].split()[0])
    assert error < 1e-6  # the wrapped angles still put the end effector on the task


@pytest.mark.parametrize("args, field", [
    (["--period", "0.1", "--samples", "10"], "--period"),
    (["--period", "-1"], "--period"),
    (["--angles", "fold"], "--angles"),
    (["--format", "joint-trajectory", "--out", "p.csv"], "--out"),
    (["--format", "npz", "--out", "p.json"], "--out"),
])
def test_export_option_errors(runs, args, field):
    res = CliRunner().invoke(app, ["export", str(runs[D]["rd"]), *args])
    assert res.exit_code == 2 and field in res.output, res.output


def test_a_period_ends_exactly_at_the_end():
    from pipeline.store.export import export_times

    task = parse_task({**TASK, "path": {**TASK["path"], "duration": 4.0}})
    for period, n in ((1.0, 5), (0.333333333, 13), (0.3, 15), (5.0, 2)):
        t = export_times(task, None, period) * task.duration
        assert len(t) == n and t[0] == 0.0 and t[-1] == 4.0, (period, t[-3:])
        assert np.all(np.diff(t) > 0.01 * min(period, 4.0))  # no near-duplicate last sample


def test_the_readme_shows_what_bb_export_prints(runs, tmp_path):
    """The README's export sample is bb export's output as it is now (its numbers aside): a
    line bb added or reworded since shows up here."""
    import re
    from pathlib import Path

    def shape(text: str) -> list[str]:
        return [re.sub(r"[-+]?\d[\d.,e+-]*", "#", ln.replace("runs/task1", "RUN"))
                for ln in text.strip().splitlines()]

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    sample = readme.split("$ bb export runs/task1 --format joint-trajectory --period 0.5")[1]
    sample = sample.split("\n", 1)[1].split("\n$ ")[0]
    out = tmp_path / "path-rank1.trajectory.yaml"
    said = _bb("export", runs[D]["rd"], "--format", "joint-trajectory", "--period", "0.5",
               "--out", out)
    said = said.replace(str(out), "RUN/path-rank1.trajectory.yaml")
    assert shape(sample) == shape(said)


def test_bb_plot_animation_draws_both_paths_in_the_tasks_time(runs, tmp_path, monkeypatch):
    """``bb plot RUN --figure animation`` end to end (a few frames): bb's best beside the
    multi-start's, their costs for the task's duration, a GIF and a PNG frame."""
    from PIL import Image

    from bbcli import animation as anim

    drawn, animate = {}, anim.animation

    def few_frames(task, paths, crossings, out, **_):
        drawn.update(task=task, paths=paths)
        return animate(task, paths, crossings, out, frames=4, fps=10)

    monkeypatch.setattr(anim, "animation", few_frames)
    said = _bb("plot", runs[D]["rd"], "--figure", "animation", "--out", tmp_path)
    assert "animation.gif" in said and "animation-frame.png" in said
    assert Image.open(tmp_path / "animation.gif").n_frames == 4
    assert (tmp_path / "animation-frame.png").stat().st_size > 1000
    bb_best, ms_best = drawn["paths"]
    assert drawn["task"].duration == D and ms_best["label"].startswith("multi-start best")
    assert bb_best["cost"] == pytest.approx(runs[D]["run"]["best_cost"], rel=1e-12)
    assert ms_best["cost"] == pytest.approx(runs[D]["multistart"]["best_cost"], rel=1e-12)
