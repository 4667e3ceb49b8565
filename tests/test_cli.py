"""End-to-end tests of the ``bb`` command line (bbcli/app.py) with typer's CliRunner.

Everything runs in one temporary directory per module holding a copy of ``tasks/``; the
task3 roadmap (about 1 s) is computed once and reused.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import typer
import yaml
from typer.testing import CliRunner

from bbcli.app import app
from pipeline import __version__
from pipeline.store.runner import STAGES

TASKS = Path(__file__).resolve().parent.parent / "tasks"
MINIMAL_YAML = """\
name: minimal
robot: paper-3r
path:
  waypoints: [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]
"""
ROADMAP_KEYS = {"crossings", "sheets", "subtasks", "homotopy_classes", "elapsed_s", "cached"}


def _runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        return CliRunner()  # stdout and stderr are separate already


RUNNER = _runner()


def bb(*args: str):
    return RUNNER.invoke(app, list(args))


def stderr_of(result) -> str:
    try:
        return result.stderr
    except ValueError:  # mixed streams
        return result.output


def one_line_error(result, *words: str) -> str:
    """The result failed with exit code 2 and exactly one line on stderr containing ``words``."""
    assert result.exit_code == 2, result.output
    err = stderr_of(result).strip()
    assert err and "\n" not in err, repr(err)
    assert err.startswith("error:"), err
    assert "Traceback" not in result.output
    for word in words:
        assert word in err, err
    return err


def artifacts_in(run_dir: Path) -> list[str]:
    """Files in a run directory other than the task copy (artifacts, temporaries)."""
    if not run_dir.exists():
        return []
    return sorted(p.name for p in run_dir.iterdir() if p.name != "task.yaml")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    shutil.copytree(TASKS, d / "tasks")
    (d / "minimal.yaml").write_text(MINIMAL_YAML)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(d)
        first = bb("roadmap", "tasks/task3.yaml", "--json")
        second = bb("roadmap", "tasks/task3.yaml", "--json")
        text = bb("roadmap", "tasks/task3.yaml")
    return SimpleNamespace(dir=d, first=first, second=second, text=text,
                           run_dir=d / "runs" / "task3")


@pytest.fixture(autouse=True)
def _in_work_dir(request, monkeypatch):
    if "work" in request.fixturenames:
        monkeypatch.chdir(request.getfixturevalue("work").dir)


# -- version and help ------------------------------------------------------------------------


def test_version():
    res = bb("--version")
    assert res.exit_code == 0
    assert res.stdout.strip() == f"bb {__version__}"


def test_no_arguments_shows_help():
    res = bb()
    assert "roadmap" in res.output and "Usage" in res.output


def _commands() -> list[str]:
    return sorted(typer.main.get_command(app).commands)


def test_help_has_examples():
    res = bb("--help")
    assert res.exit_code == 0
    assert "Example" in res.stdout
    commands = _commands()
    assert {"roadmap", "run", "status", "inspect"} <= set(commands)
    for name in commands:
        assert name in res.stdout


@pytest.mark.parametrize("command", _commands())
def test_subcommand_help_has_example(command):
    res = bb(command, "--help")
    assert res.exit_code == 0, res.output
    assert "Example" in res.stdout
    assert f"bb {command}" in res.stdout
    # the example is the help's last paragraph (before the option tables)
    text = typer.main.get_command(app).commands[command].help
    assert text.strip().split("\n\n")[-1].lstrip().startswith("Example:  bb ")


def _words(text: str) -> list[str]:
    """The words of a help screen, without its box drawing (a wrapped help reflows them)."""
    return [w for w in text.replace("│", " ").split() if w.strip("─╭╮╰╯")]


@pytest.mark.parametrize("width", [60, 100, 160])
@pytest.mark.parametrize("command", [None, *_commands()])
def test_help_reflows_whole_paragraphs_at_any_width(command, width, monkeypatch):
    """Every word of the docstring is shown (markdown eats nothing), flags show no ``<bool>``,
    and each paragraph is wrapped by the terminal's width, not at the docstring's line
    breaks: no line of a paragraph but its last stops short of the width by a word."""
    monkeypatch.setenv("COLUMNS", str(width))
    monkeypatch.setenv("TERM", "dumb")
    res = bb(*([command] if command else []), "--help")
    assert res.exit_code == 0
    assert "<bool>" not in res.stdout
    group = typer.main.get_command(app)
    doc = (group.commands[command] if command else group).help
    shown = " ".join(_words(res.stdout))
    for para in doc.strip().split("\n\n"):
        assert " ".join(para.replace("`", "").split()) in shown, para[:60]
    lines = res.stdout.splitlines()
    head = lines[:next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("╭"))]
    for line, after in zip(head, head[1:], strict=False):
        nxt = after.split()
        if line.strip() and nxt:  # the next line continues this paragraph
            assert len(line.rstrip()) + 1 + len(nxt[0]) > width - 2, (line, after)


@pytest.mark.parametrize("width", [60, 80, 100])
@pytest.mark.parametrize("command", [None, *_commands()])
def test_help_cuts_no_word_short(command, width, monkeypatch):
    """No option name or help word is cut off with an ellipsis where its column is too narrow
    (``trajectory_msgs/JointTrajec…`` in bb export's help at 80 columns, ``--no-certi…`` at
    60): a word wider than its column folds onto the next line."""
    monkeypatch.setenv("COLUMNS", str(width))
    monkeypatch.setenv("TERM", "dumb")
    res = bb(*([command] if command else []), "--help")
    assert res.exit_code == 0
    cmd = typer.main.get_command(app)
    cmd = cmd.commands[command] if command else cmd
    written = (cmd.help or "") + "".join(getattr(p, "help", None) or "" for p in cmd.params)
    assert res.stdout.count("…") == written.count("…"), res.stdout


def test_plot_help_names_every_figure():
    from bbcli.plots import FIGURES

    option = next(p for p in typer.main.get_command(app).commands["plot"].params
                  if p.name == "figure")
    listed = {w.strip(",;()") for w in option.help.split()}
    assert set(FIGURES) <= listed, set(FIGURES) - listed


# -- roadmap ---------------------------------------------------------------------------------


def test_roadmap_json(work):
    res = work.first
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # the whole output is one JSON object
    assert isinstance(summary, dict)
    assert ROADMAP_KEYS <= set(summary)
    assert summary["cached"] is False
    assert summary["homotopy_classes"] == 10
    assert summary["subtasks"] == ["C1"]
    assert summary["sheets"] == [1]
    assert isinstance(summary["elapsed_s"], float) and summary["elapsed_s"] > 0
    crossings = summary["crossings"]
    assert isinstance(crossings, list) and len(crossings) == 2
    for c in crossings:
        assert set(c) == {"t", "radius", "singular"}
        assert c["radius"] == pytest.approx(7 / 15, abs=1e-12)
        assert c["singular"] == 1  # one singular configuration (2 at a double crossing)
    assert [c["t"] for c in crossings] == [0.0, 1.0]
    assert (work.run_dir / "roadmap.h5").is_file()
    assert (work.run_dir / "task.yaml").read_text() == (TASKS / "task3.yaml").read_text()
    assert artifacts_in(work.run_dir) == ["roadmap.h5"]  # no temporaries left


def test_roadmap_is_cached(work):
    res = work.second
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["cached"] is True
    first = json.loads(work.first.stdout)
    assert {k: v for k, v in summary.items() if k != "cached"} == \
        {k: v for k, v in first.items() if k != "cached"}


def test_roadmap_text_says_reused(work):
    res = work.text
    assert res.exit_code == 0, res.output
    assert "reused" in res.stdout
    assert "7/15" in res.stdout
    assert "homotopy classes 10" in res.stdout


def test_roadmap_of_run_directory(work):
    res = bb("roadmap", "runs/task3", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["cached"] is True


# -- status ----------------------------------------------------------------------------------


def test_status_lists_every_stage(work):
    res = bb("status", "runs/task3")
    assert res.exit_code == 1  # later stages are missing
    lines = res.stdout.splitlines()
    for stage in STAGES:
        assert any(line.split()[:1] == [stage] for line in lines), res.stdout
    roadmap_line = next(line for line in lines if line.split()[:1] == ["roadmap"])
    assert roadmap_line.split()[1] == "fresh"

    res = bb("status", "tasks/task3.yaml", "--json")
    assert res.exit_code == 1
    out = json.loads(res.stdout)
    states = {row["stage"]: row["state"] for row in out["stages"]}
    assert list(states) == [*STAGES, "certify"]  # the certificate too: bb run makes it
    assert states["roadmap"] == "fresh"
    assert all(states[s] in ("stale", "missing") for s in [*STAGES[1:], "certify"])


def test_status_missing_roadmap(work):
    res = bb("status", "tasks/task2.yaml", "--run-dir", "empty_run", "--json")
    assert res.exit_code == 1
    rows = json.loads(res.stdout)["stages"]
    assert rows[0]["stage"] == "roadmap" and rows[0]["state"] == "missing"
    assert "roadmap.h5" in rows[0]["reason"]
    assert artifacts_in(work.dir / "empty_run") == []


def test_status_of_directory_without_task(work):
    (work.dir / "not_a_run").mkdir(exist_ok=True)
    one_line_error(bb("status", "not_a_run"), "task.yaml")


def test_changed_parameter_is_stale_then_recomputed(work):
    run_dir = work.dir / "param_run"
    shutil.copytree(work.run_dir, run_dir)
    raw = yaml.safe_load((TASKS / "task3.yaml").read_text())
    raw["params"] = {"roadmap": {"step": 0.006}}
    changed = work.dir / "task3_step.yaml"
    changed.write_text(yaml.safe_dump(raw))
    # unchanged copy: fresh
    res = bb("status", "param_run", "--json")
    assert json.loads(res.stdout)["stages"][0]["state"] == "fresh"
    # the run directory's task now has another step: stale, because of params
    shutil.copyfile(changed, run_dir / "task.yaml")
    res = bb("status", "param_run")
    assert res.exit_code == 1
    line = next(li for li in res.stdout.splitlines() if li.split()[:1] == ["roadmap"])
    assert line.split()[1] == "stale"
    assert "params" in line
    res = bb("status", "param_run", "--json")
    row = json.loads(res.stdout)["stages"][0]
    assert row["state"] == "stale" and "params" in row["reason"]
    # recomputed, then fresh again
    res = bb("roadmap", "task3_step.yaml", "--run-dir", "param_run", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["cached"] is False
    assert summary["homotopy_classes"] == 10
    res = bb("status", "param_run", "--json")
    assert json.loads(res.stdout)["stages"][0]["state"] == "fresh"
    res = bb("inspect", "param_run/roadmap.h5", "--json")
    assert json.loads(res.stdout)["params"]["step"] == 0.006
    # the original run directory is untouched and still fresh
    res = bb("status", "tasks/task3.yaml", "--json")
    assert json.loads(res.stdout)["stages"][0]["state"] == "fresh"


# -- inspect ---------------------------------------------------------------------------------


def test_inspect_json(work):
    res = bb("inspect", "runs/task3/roadmap.h5", "--json")
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["stage"] == "roadmap"
    assert info["schema_version"] == 4  # issue #13's layout with a digest (#14), lobe maps (#11)
    assert info["bb_version"] == __version__
    assert len(info["input_hash"]) == 64
    assert info["params"]["step"] == 0.005
    assert info["summary"]["homotopy_classes"] == 10
    assert info["summary"]["subtasks"] == ["C1"]


def test_inspect_text(work):
    res = bb("inspect", "runs/task3/roadmap.h5")
    assert res.exit_code == 0, res.output
    assert "roadmap artifact" in res.stdout
    assert "homotopy_classes: 10" in res.stdout


def test_inspect_non_artifact(work):
    (work.dir / "notes.txt").write_text("hello\n")
    res = bb("inspect", "notes.txt")
    one_line_error(res, "notes.txt", "HDF5")
    assert res.stdout == ""
    one_line_error(bb("inspect", "tasks/task3.yaml", "--json"), "task3.yaml")
    one_line_error(bb("inspect", "nothing.h5"), "nothing.h5", "no such file")
    if Path("/dev/null").exists():  # a device is there, but is no artifact
        one_line_error(bb("inspect", "/dev/null"), "/dev/null", "not a regular file")


# -- bad task files --------------------------------------------------------------------------


def test_unknown_key_fails_cleanly(work):
    (work.dir / "badkey.yaml").write_text(MINIMAL_YAML.replace("minimal", "badkey")
                                          + "colour: red\n")
    res = bb("roadmap", "badkey.yaml")
    one_line_error(res, "colour", "unknown key")
    assert res.stdout == ""
    assert not (work.dir / "runs" / "badkey").exists()


def test_out_of_reach_fails_cleanly(work):
    (work.dir / "far.yaml").write_text(
        "name: far\nrobot: paper-3r\npath:\n  waypoints: [[0.9, 0.0], [0.8, 0.7]]\n")
    res = bb("roadmap", "far.yaml", "--run-dir", "far_run", "--json")
    one_line_error(res, "path.waypoints", "workspace")
    assert res.stdout == ""
    assert artifacts_in(work.dir / "far_run") == []
    res = bb("roadmap", "far.yaml")  # default run directory
    one_line_error(res, "path.waypoints")
    assert artifacts_in(work.dir / "runs" / "far") == []


def test_a_path_across_three_coinciding_coregular_radii_is_a_one_line_error(work):
    """Links [2, 2, 2] (three coregular radii at r = 2) on a path across r = 2: refused before
    anything is written, saying where and what works instead; the grid DP, which needs no
    sheet structure, solves it.  Two coinciding radii (l1 = l2 of [7, 7, 4] at r = 4) are a
    double crossing that Step 1 labels, and the roadmap says so."""
    (work.dir / "thrice.yaml").write_text(
        "name: thrice\nrobot: {links: [2, 2, 2]}\npath:\n"
        "  waypoints: [[1.5, 0.25], [3.0, 0.5]]\n")
    res = bb("roadmap", "thrice.yaml", "--run-dir", "thrice_run")
    one_line_error(res, "error: robot.links:", "three coregular radii at r = 2",
                   "meets it at t=", "keep the path off r = 2", "e.g. links [")
    assert artifacts_in(work.dir / "thrice_run") == []
    res = bb("dp", "thrice.yaml", "--run-dir", "thrice_run", "--steps", "12", "--phi", "90",
             "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["best_cost"] > 0
    assert artifacts_in(work.dir / "thrice_run") == ["dp-12x90.h5"]
    (work.dir / "twice.yaml").write_text(
        "name: twice\nrobot: {links: [7, 7, 4]}\npath:\n"
        "  waypoints: [[3.0, 0.5], [6.0, 1.0]]\n")
    res = bb("roadmap", "twice.yaml", "--run-dir", "twice_run")
    assert res.exit_code == 0, res.output
    assert "r = 4 (4.0000)   (double: two coregular values" in res.stdout
    assert "sub-tasks        S2 T2" in res.stdout


def test_a_task_seed_is_refused(work):
    """bb makes no random choice: a seed key would suggest otherwise."""
    (work.dir / "seeded.yaml").write_text(MINIMAL_YAML + "seed: 3\n")
    one_line_error(bb("status", "seeded.yaml"), "error: seed:", "no random choice")


def test_error_text_is_not_eaten_as_markup(work):
    """Messages with [brackets] (field indices, '[x, y]') are printed verbatim."""
    (work.dir / "nowp.yaml").write_text("name: nowp\nrobot: paper-3r\npath: {spline: natural}\n")
    one_line_error(bb("roadmap", "nowp.yaml"), "path.waypoints", "[x, y]")
    (work.dir / "wp3.yaml").write_text(
        "name: wp3\nrobot: paper-3r\npath:\n  waypoints: [[0.55, 0.1], [0.3, 0.35, 0.0]]\n")
    one_line_error(bb("roadmap", "wp3.yaml"), "path.waypoints[1]", "2 entries")


def test_missing_and_invalid_task_files(work):
    one_line_error(bb("roadmap", "nope.yaml"), "nope.yaml", "no such task file")
    (work.dir / "broken.yaml").write_text("name: x\npath: [unclosed\n")
    one_line_error(bb("status", "broken.yaml"), "broken.yaml", "YAML")


# -- the smallest task end to end ------------------------------------------------------------


def test_minimal_task_end_to_end(work):
    res = bb("roadmap", "minimal.yaml", "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["cached"] is False
    assert summary["subtasks"] == ["S1", "C2", "T1"]
    assert summary["sheets"] == [1, 2, 1]
    assert [round(c["radius"], 12) for c in summary["crossings"]] == \
        [round(7 / 15, 12), round(1 / 3, 12)]
    assert all(0 < c["t"] < 1 for c in summary["crossings"])
    assert summary["homotopy_classes"] == 6  # same structure as Fig. 6
    run_dir = work.dir / "runs" / "minimal"
    assert artifacts_in(run_dir) == ["roadmap.h5"]
    res = bb("inspect", str(run_dir / "roadmap.h5"), "--json")
    assert res.exit_code == 0
    assert json.loads(res.stdout)["summary"]["homotopy_classes"] == 6


@pytest.mark.slow
def test_run_all_stages_then_everything_is_cached(tmp_path):
    """`bb run` on the smallest shipped task: all five steps, then a second run reuses all."""
    runner = CliRunner()
    task = Path(__file__).resolve().parents[1] / "tasks" / "task1.yaml"
    args = ["run", str(task), "--run-dir", str(tmp_path), "--json", "--jobs", "1",
            "--no-certify"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    out = json.loads(first.stdout)
    for key in ("homotopy_classes", "promising_classes", "deformed_classes", "best_cost",
                "best_class", "max_task_error", "stage_times", "elapsed_s"):
        assert key in out, key
    stages_ = out["stages"]
    assert set(stages_) == {"roadmap", "plan", "deform", "refine", "optimize"}
    assert stages_["plan"]["coverage"] == 1.0
    assert stages_["deform"]["classes_covered"] == stages_["deform"]["classes_total"] == 4
    assert stages_["deform"]["jumped"] == 0
    assert out["homotopy_classes"] == 2 and out["best_cost"] > 0
    assert out["best_class"] == stages_["optimize"]["best_class"]
    assert len(out["best_class"]) == 2  # one edge label per sub-task
    assert out["max_task_error"] <= 1e-9
    assert not any(s["cached"] for s in stages_.values())
    assert set(out["stage_times"]) == set(stages_)
    second = json.loads(runner.invoke(app, args).stdout)
    assert all(s["cached"] for s in second["stages"].values())
    assert second["best_cost"] == out["best_cost"]
    status = runner.invoke(app, ["status", str(tmp_path)])
    assert status.exit_code == 0, status.stdout
    assert "roadmap   fresh" in status.stdout and "optimize  fresh" in status.stdout
    assert "certify   missing" in status.stdout  # listed, though --no-certify made none
    # export: the sampled best path integrates to the best cost and lies on the task
    from pipeline.model.task import load_task

    for fmt in ("csv", "json", "npz"):
        res = runner.invoke(app, ["export", str(tmp_path), "--format", fmt, "--samples", "4001"])
        assert res.exit_code == 0, res.output
    data = np.load(tmp_path / "path-rank1.npz")
    csv = np.loadtxt(tmp_path / "path-rank1.csv", delimiter=",", skiprows=1)  # header row
    js = json.loads((tmp_path / "path-rank1.json").read_text())
    assert csv.shape == (4001, 13) and np.allclose(csv[:, 1:4], data["q"], rtol=0, atol=1e-15)
    assert js["cost"] == out["best_cost"] == float(data["cost"])
    assert np.trapezoid(data["cost_rate"], data["t"]) == pytest.approx(out["best_cost"],
                                                                       rel=1e-5)
    path = load_task(task).path
    assert np.abs(data["x"] - path.x(data["t"])).max() < 1e-4  # spline between nodes
    bad = runner.invoke(app, ["export", str(tmp_path), "--rank", "99"])
    assert bad.exit_code == 2 and "--rank" in bad.output
    ms = runner.invoke(app, ["multistart", str(tmp_path), "--starts", "4", "--json",
                             "--jobs", "1"])
    assert ms.exit_code == 0, ms.output
    m = json.loads(ms.stdout)
    assert m["starts"] == 4 and m["distinct_optima"] >= 1
    assert m["best_cost"] >= out["best_cost"] * (1 - 1e-6)
    assert (tmp_path / "multistart-4.h5").exists()
    figs = runner.invoke(app, ["plot", str(tmp_path)])
    assert figs.exit_code == 0, figs.output
    for name in ("cost-rate", "arm", "pruning", "solution-space", "solution-space-3d",
                 "roadmap"):
        for ext in ("png", "pdf"):
            assert (tmp_path / "figures" / f"{name}.{ext}").stat().st_size > 1000
    bad = runner.invoke(app, ["plot", str(tmp_path), "--figure", "nope"])
    assert bad.exit_code == 2 and "--figure" in bad.output
    # the certificate: a bound below the best cost, the gap it was asked for, cached
    bad = runner.invoke(app, ["certify", str(tmp_path), "--gap", "5"])
    assert bad.exit_code == 2 and "--gap" in bad.output and len(bad.output.splitlines()) == 1
    assert not (tmp_path / "certificate.h5").exists()
    cert = runner.invoke(app, ["certify", str(tmp_path), "--json"])
    assert cert.exit_code == 0, cert.output
    c = json.loads(cert.stdout)
    for key in ("best_cost", "lower_bound", "gap", "tube_contains_only_best", "elapsed_s"):
        assert key in c, key
    assert c["best_cost"] == out["best_cost"]
    assert 0 < c["lower_bound"] <= c["best_cost"] and c["gap"] <= 0.005
    assert c["gap"] == pytest.approx((c["best_cost"] - c["lower_bound"]) / c["best_cost"])
    again = json.loads(runner.invoke(app, ["certify", str(tmp_path), "--json"]).stdout)
    assert again["cached"] is True and again["lower_bound"] == c["lower_bound"]
    text = runner.invoke(app, ["certify", str(tmp_path)])
    assert "lower bound" in text.stdout and "gap" in text.stdout
    fig = runner.invoke(app, ["plot", str(tmp_path), "--figure", "certificate"])
    assert fig.exit_code == 0, fig.output
    assert (tmp_path / "figures" / "certificate.png").stat().st_size > 1000
    # bb run certifies by default (here: the cached certificate) and says what it backs
    run = json.loads(runner.invoke(app, ["run", str(tmp_path), "--json"]).stdout)
    assert run["certificate"]["lower_bound"] == c["lower_bound"]
    assert run["certified"] is True and run["statement"].startswith("certified: ")
    assert "certain" not in json.dumps(run)  # claims rest on the certificate, not Step 5
    assert all("heuristic_exact" in r for r in run["stages"]["optimize"]["ranking"])


def test_bad_executor_is_one_line_error(tmp_path):
    task = Path(__file__).resolve().parents[1] / "tasks" / "task1.yaml"
    res = CliRunner().invoke(app, ["plan", str(task), "--run-dir", str(tmp_path),
                                   "--executor", "gpu"])
    assert res.exit_code == 2
    assert "--executor" in res.output and "serial, processes, dask" in res.output
    res = CliRunner().invoke(app, ["plan", str(task), "--run-dir", str(tmp_path),
                                   "--scheduler", "tcp://127.0.0.1:1"])
    assert res.exit_code == 2 and "--executor dask" in res.output
    assert not (tmp_path / "network.h5").exists()


def test_dp_command_is_cached_and_reports_its_grid(tmp_path):
    task = Path(__file__).resolve().parents[1] / "tasks" / "task1.yaml"
    args = ["dp", str(task), "--run-dir", str(tmp_path), "--steps", "10", "--phi", "36",
            "--json"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    s = json.loads(first.stdout)
    assert s["steps"] == 10 and s["phi_samples"] == 36 and s["states_per_step"] == 72
    assert s["best_cost"] > 0 and s["cached"] is False
    assert (tmp_path / "dp-10x36.h5").exists()
    again = json.loads(CliRunner().invoke(app, args).stdout)
    assert again["cached"] is True and again["best_cost"] == s["best_cost"]


@pytest.mark.parametrize("waypoints", [
    [[0.75, 0.0], [0.95, 0.35], [0.4, 0.30]],  # leaves the reachable workspace
    [["7/15", -0.1], ["7/15", 0.0], ["7/15", 0.1]],  # runs along a coregular circle
])
def test_a_path_refused_for_its_geometry_writes_nothing(tmp_path, waypoints):
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump({"name": "bad", "robot": "paper-3r",
                                 "path": {"waypoints": waypoints}}))
    res = CliRunner().invoke(app, ["run", str(f), "--run-dir", str(tmp_path / "rd")])
    assert res.exit_code == 2 and res.output.startswith("error: path")
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "rd").exists()


def test_json_output_is_strict_json(capsys):
    """NaN (a repair round that deformed nothing) and inf (no path) print as null."""
    from bbcli.app import print_json

    print_json({"a": float("nan"), "b": [1.5, float("inf")], "c": {"d": -float("inf")}})
    out = capsys.readouterr().out
    assert json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON {c}")) == {
        "a": None, "b": [1.5, None], "c": {"d": None}}


def test_bb_run_quick_certifies_the_grid_dp_path_and_exports_it(tmp_path):
    """`bb run --quick` on task2: Step 1, then the quick path and its certificate
    (quick.h5) settle it, Steps 2-5 are not run; `bb quick` alone reuses it, `bb export`
    writes its path (rank 1 only), and the reported class is Step 5's (benchmarks/golden)."""
    rd = tmp_path / "run"
    res = bb("run", str(TASKS / "task2.yaml"), "--run-dir", str(rd), "--quick", "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    golden = json.loads((TASKS.parent / "benchmarks" / "golden.json").read_text())["task2"]
    assert s["quick"] is True and s["certified"] is True
    assert s["best_class"] == golden["best_class"]
    assert s["best_cost"] == pytest.approx(golden["best_cost"], rel=1e-6)
    assert set(s["stage_times"]) == {"roadmap", "quick"} and s["promising_classes"] is None
    assert s["certificate"]["lower_bound"] <= s["best_cost"]
    assert s["certificate"]["best_source"] == "quick"
    assert (rd / "quick.h5").is_file() and not (rd / "optimal.h5").exists()
    again = bb("quick", str(rd), "--json")
    assert again.exit_code == 0 and json.loads(again.stdout)["cached"] is True
    out = tmp_path / "p.csv"
    exp = bb("export", str(rd), "--out", str(out))
    assert exp.exit_code == 0, exp.output
    assert out.is_file() and f"cost {s['best_cost']:.8g}" in exp.stdout
    one_line_error(bb("export", str(rd), "--rank", "2", "--out", str(out)), "--rank",
                   "quick")
    one_line_error(bb("run", str(TASKS / "task2.yaml"), "--run-dir", str(rd), "--quick",
                      "--no-certify"), "--quick", "--no-certify")
