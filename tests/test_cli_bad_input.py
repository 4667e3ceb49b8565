"""Bad task files through the ``bb`` command line (issue #14, part A): exit code 2, one line
``error: …`` on stderr, no traceback, and nothing written — no run directory, no task.yaml.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bbcli.app import app

HEAD = ("name: door\nrobot: paper-3r\npath:\n"
        "  waypoints: [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]\n")
LAUGHS = "".join(
    f"{chr(97 + i)}: &{chr(97 + i)} [{', '.join(['*' + chr(96 + i)] * 9) if i else 'lol'}]\n"
    for i in range(9))
BAD = {  # the probe cases that ended in tracebacks, hangs or a written run directory
    "1e400": HEAD.replace("0.10]", "1e400]", 1),
    "coordinate-1e300": HEAD.replace("0.55", "1.0e300", 1),
    "times-1e-300": HEAD + "  times: [0, 1.0e-300, 1]\n",
    "non-utf8": HEAD + "description: caf\xe9\n",  # written as Latin-1 below
    "deep-nesting": HEAD + "description: " + "[" * 5000 + "]" * 5000 + "\n",
    "billion-laughs": LAUGHS + HEAD + "seed: *i\n",
    "duplicate-key": HEAD + "name: other\n",
    "step-nan": HEAD + "params: {roadmap: {step: .nan}}\n",
    "samples-2e9": HEAD + "params: {optimize: {samples: 2000000000}}\n",
    "nearly-singular-W": HEAD.replace("paper-3r", "{links: [6/15, 5/15, 4/15], weights: "
                                      "[[1, 1, 0], [1, 1.000000000001, 0], [0, 0, 1]]}"),
    "out-of-reach": HEAD.replace("0.55", "1.5", 1),  # refused by the geometry check
    # an end 5e-6 inside the reach: its self-motion is too small to seed (was a traceback)
    "end-on-the-rim": ("name: rim\nrobot: paper-3r\npath:\n  waypoints: "
                       "[[0.6999733461449199, 0.006108574848861754], "
                       "[0.999956923254556, 0.008726491865696443]]\n"),
}


def _runner() -> CliRunner:
    try:
        return CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        return CliRunner()  # stdout and stderr are separate already


def _one_line_error(result) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    err = result.stderr.strip()
    assert err.startswith("error:") and "\n" not in err, repr(err)
    assert "Traceback" not in result.output and not result.stdout.strip()
    assert len(err) < 400
    return err


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_task_file_is_one_line_and_writes_nothing(tmp_path, monkeypatch, case):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "task.yaml"
    f.write_bytes(BAD[case].encode("latin-1" if case == "non-utf8" else "utf-8"))
    result = _runner().invoke(app, ["run", str(f), "--run-dir", str(tmp_path / "rd")])
    _one_line_error(result)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]  # no rd, no runs/
    result = _runner().invoke(app, ["roadmap", str(f)])  # the default run directory
    _one_line_error(result)
    assert not (tmp_path / "runs").exists()


def test_status_on_a_new_run_directory_creates_none(tmp_path):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    new = tmp_path / "new"
    result = _runner().invoke(app, ["status", str(f), "--run-dir", str(new)])
    assert result.exit_code == 1 and "missing" in result.stdout, result.output
    assert not new.exists()


def test_run_dir_naming_a_file_is_one_line(tmp_path):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    result = _runner().invoke(app, ["roadmap", str(f), "--run-dir", str(f)])
    assert "--run-dir" in _one_line_error(result)
    assert f.read_text() == HEAD


def test_status_only_reads_an_existing_run_directory(tmp_path):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    rd = tmp_path / "rd"
    rd.mkdir()
    result = _runner().invoke(app, ["status", str(f), "--run-dir", str(rd)])
    assert result.exit_code == 1 and "roadmap" in result.stdout, result.output
    assert list(rd.iterdir()) == []  # no task.yaml copied by a command that only reads


BAD_OPTIONS = {  # refused by click (range) or by the stage's own check (after the task's)
    "dp --steps 1": ["dp", "--steps", "1"],
    "dp --phi -1": ["dp", "--phi", "-1"],
    "plan --jobs -1": ["plan", "--jobs", "-1"],
    "plan --jobs 100000": ["plan", "--jobs", "100000"],  # was accepted: 100000 processes
    "multistart --starts 0": ["multistart", "--starts", "0"],
    "multistart --starts 1e9": ["multistart", "--starts", "1000000000"],  # a 7 GiB array
    "certify --gap 5": ["certify", "--gap", "5"],
    "certify --time-budget -1": ["certify", "--time-budget", "-1"],
    "export --samples 0": ["export", "--samples", "0"],
    "export --out x.csv --format npz": ["export", "--out", "x.csv", "--format", "npz"],
    "unknown option": ["run", "--bogus"],
}


@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_option_is_one_line_and_writes_nothing(tmp_path, case):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    cmd, *opts = BAD_OPTIONS[case]
    result = _runner().invoke(app, [cmd, str(f), *opts, "--run-dir", str(tmp_path / "rd")])
    err = _one_line_error(result)
    assert opts[0] in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]  # no run directory


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """``bb run --no-certify`` of HEAD, once for the tests that copy it."""
    root = tmp_path_factory.mktemp("finished")
    f = root / "task.yaml"
    f.write_text(HEAD)
    rd = root / "rd"
    assert _runner().invoke(app, ["run", str(f), "--run-dir", str(rd), "--no-certify"]
                            ).exit_code == 0
    return rd


def _copy(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / "rd"))


def test_readers_refuse_results_of_another_task(tmp_path, finished_run):
    """A hand-edited task.yaml: export, compare and plot refuse the old task's results."""
    rd = _copy(finished_run, tmp_path)
    assert _runner().invoke(app, ["export", str(rd)]).exit_code == 0
    (rd / "task.yaml").write_text(HEAD.replace("0.55", "0.56", 1))
    for cmd in (["export", str(rd)], ["compare", str(rd)],
                ["plot", str(rd), "--figure", "cost-rate"]):
        err = _one_line_error(_runner().invoke(app, cmd))
        assert "stale" in err and "task" in err, err


def test_plot_refuses_a_figure_drawn_from_another_tasks_upstream_file(tmp_path, finished_run):
    """Another task's roadmap.h5 copied into a run: bb status calls it stale, and the
    roadmap and solution-space figures drew it with exit 0 (only the stage a figure is
    named after was checked, not the ones it was made from)."""
    rd = _copy(finished_run, tmp_path)
    other = tmp_path / "other.yaml"
    other.write_text(HEAD.replace("door", "other").replace("0.55", "0.56", 1))
    assert _runner().invoke(app, ["roadmap", str(other), "--run-dir",
                                  str(tmp_path / "o")]).exit_code == 0
    shutil.copy(tmp_path / "o" / "roadmap.h5", rd / "roadmap.h5")
    for figure in ("roadmap", "solution-space", "cost-rate"):
        err = _one_line_error(_runner().invoke(app, ["plot", str(rd), "--figure", figure,
                                                     "--out", str(tmp_path / "f")]))
        assert "roadmap.h5" in err and "another task, 'other'" in err, err
    assert not (tmp_path / "f").exists()


def test_a_directory_where_a_file_belongs_says_to_remove_it(tmp_path, finished_run):
    """optimal.h5 or task.yaml replaced by a directory: the advice was 'run bb optimize' /
    'give the task file', and following it failed (no stage can write over a directory)."""
    rd = _copy(finished_run, tmp_path)
    shutil.rmtree(rd / "certificate.h5", ignore_errors=True)
    (rd / "optimal.h5").unlink()
    (rd / "optimal.h5").mkdir()
    err = _one_line_error(_runner().invoke(app, ["export", str(rd)]))
    assert f"rm -r {rd / 'optimal.h5'}" in err and "bb optimize" in err, err
    (rd / "optimal.h5").rmdir()  # following the advice works
    assert _runner().invoke(app, ["optimize", str(rd)]).exit_code == 0
    (rd / "task.yaml").unlink()
    (rd / "task.yaml").mkdir()
    f = tmp_path / "again.yaml"
    f.write_text(HEAD)
    for cmd in (["status", str(rd)], ["run", str(f), "--run-dir", str(rd), "--no-certify"]):
        err = _one_line_error(_runner().invoke(app, cmd))
        assert f"rm -r {rd / 'task.yaml'}" in err, err
    (rd / "task.yaml").rmdir()
    assert _runner().invoke(app, ["run", str(f), "--run-dir", str(rd), "--no-certify"]
                            ).exit_code == 0


def test_export_does_not_replace_a_device_or_pipe(tmp_path, finished_run):
    """`bb export --out /dev/null`, as root, renamed a regular file over the device."""
    import os

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    err = _one_line_error(_runner().invoke(app, ["export", str(finished_run), "--out",
                                                 str(fifo)]))
    assert "device or pipe" in err
    assert fifo.exists() and not fifo.is_file()


def test_grid_dp_work_is_capped(tmp_path):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    err = _one_line_error(_runner().invoke(app, ["dp", str(f), "--steps", "100000000",
                                                 "--phi", "100000", "--run-dir",
                                                 str(tmp_path / "rd")]))
    assert "--steps" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]


def test_empty_run_dir_is_refused_not_the_current_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    for empty in ("", "  "):
        err = _one_line_error(_runner().invoke(app, ["roadmap", str(f), "--run-dir", empty]))
        assert err.startswith("error: --run-dir: is empty")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]


def test_a_task_file_that_is_no_file_says_what_it_is(tmp_path):
    import os
    fifo, loop, broken = tmp_path / "fifo", tmp_path / "loop", tmp_path / "broken"
    os.mkfifo(fifo)
    os.symlink(tmp_path / "loop2", loop)
    os.symlink(loop, tmp_path / "loop2")
    os.symlink(tmp_path / "nowhere", broken)
    for path, words in ((fifo, "not a regular file"), (loop, "loop of symbolic links"),
                        (broken, "broken link"), (tmp_path / "missing.yaml", "no such task")):
        err = _one_line_error(_runner().invoke(app, ["roadmap", str(path), "--run-dir",
                                                     str(tmp_path / "rd")]))
        assert words in err, err
    assert not (tmp_path / "rd").exists()


def test_inspect_on_a_directory_names_its_artifacts(tmp_path):
    (tmp_path / "roadmap.h5").write_bytes(b"")
    err = _one_line_error(_runner().invoke(app, ["inspect", str(tmp_path)]))
    assert "is a directory, not an artifact" in err and "roadmap.h5" in err


def test_another_tasks_artifact_is_named_as_such(tmp_path):
    rd = tmp_path / "rd"
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(HEAD)
    b.write_text(HEAD.replace("door", "other").replace("0.55", "0.56", 1))
    assert _runner().invoke(app, ["roadmap", str(a), "--run-dir", str(rd)]).exit_code == 0
    out = _runner().invoke(app, ["status", str(b), "--run-dir", str(rd)]).stdout
    assert "computed for another task, 'door', not 'other'" in out, out


def test_a_stage_refused_for_a_missing_upstream_writes_nothing(tmp_path):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    err = _one_line_error(_runner().invoke(app, ["plan", str(f), "--run-dir",
                                                 str(tmp_path / "rd")]))
    assert "roadmap.h5: missing" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]


def test_a_run_directory_of_another_task_is_not_taken_over(tmp_path):
    rd = tmp_path / "rd"
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(HEAD)
    b.write_text(HEAD.replace("door", "other"))
    assert _runner().invoke(app, ["roadmap", str(a), "--run-dir", str(rd)]).exit_code == 0
    err = _one_line_error(_runner().invoke(app, ["roadmap", str(b), "--run-dir", str(rd)]))
    assert "holds task 'door', not 'other'" in err
    assert "name: door" in (rd / "task.yaml").read_text()


def test_export_does_not_write_over_the_runs_own_files(tmp_path, finished_run):
    rd = _copy(finished_run, tmp_path)
    for own, fmt in (("task.yaml", "csv"), ("roadmap.h5", "csv"),
                     ("task.yaml", "joint-trajectory")):  # a YAML export: still not there
        before = (rd / own).read_bytes()
        err = _one_line_error(_runner().invoke(app, ["export", str(rd), "--format", fmt,
                                                     "--out", str(rd / own)]))
        assert "--out" in err and "the run's own" in err
        assert (rd / own).read_bytes() == before
    # a stage given a run directory and a new --run-dir: the new one gets the task too
    new = tmp_path / "new"
    assert _runner().invoke(app, ["roadmap", str(rd), "--run-dir", str(new)]).exit_code == 0
    assert (new / "task.yaml").read_bytes() == (rd / "task.yaml").read_bytes()


def test_a_bad_checkpoint_interval_is_one_line_before_any_work(tmp_path, monkeypatch):
    f = tmp_path / "task.yaml"
    f.write_text(HEAD)
    for bad in ("abc", "nan", "-1", "1e400"):
        monkeypatch.setenv("BB_CHECKPOINT_EVERY_S", bad)
        err = _one_line_error(_runner().invoke(app, ["run", str(f), "--run-dir",
                                                     str(tmp_path / "rd")]))
        assert err.startswith("error: BB_CHECKPOINT_EVERY_S: must be a number of seconds")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]
