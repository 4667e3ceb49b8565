"""Progress: counted phases reach the listener, the terminal draws bars with counts and time
left, and nothing is drawn under --json or without a terminal."""

from __future__ import annotations

import io

import pytest
import yaml
from rich.console import Console

from bbcli.progress import progress_bar
from pipeline.model.task import parse_task
from pipeline.store import runner

TASK = """
name: progress
robot: paper-3r
path: {waypoints: [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]]}
"""


def _terminal() -> tuple[Console, io.StringIO]:
    buf = io.StringIO()
    return Console(file=buf, force_terminal=True, width=100), buf


def test_a_counted_phase_is_a_bar_with_counts_and_time_left():
    con, buf = _terminal()
    with progress_bar(True, con) as say:
        say("placing guide configurations")
        for i in range(1, 8):
            say("deforming 7 initial paths (batches)", done=i, total=7)
        say("[3/5 deform] done in 1.5 s", finished=True)
    out = buf.getvalue()
    assert "deforming 7 initial paths" in out and "7/7" in out and "left" in out
    assert "✓" in out and "[3/5 deform] done in 1.5 s" in out


def test_no_bar_under_json_or_without_a_terminal():
    con, buf = _terminal()
    with progress_bar(False, con) as say:  # --json
        say("deforming", done=1, total=2)
        say("done", finished=True)
    assert buf.getvalue() == ""
    buf = io.StringIO()
    with progress_bar(True, Console(file=buf, force_terminal=False)) as say:  # a pipe
        say("deforming", done=1, total=2)
    assert buf.getvalue() == ""


def test_the_dp_counts_its_time_steps(tmp_path):
    heard = []

    def listen(message, *, done=None, total=None, finished=False):
        heard.append((message, done, total))

    task = parse_task(yaml.safe_load(TASK))
    runner.run_stage("dp", task, tmp_path, steps=6, phi=12, progress=listen)
    counts = [(d, t) for _m, d, t in heard if d is not None]
    assert counts == [(k, 6) for k in range(1, 7)]


@pytest.mark.parametrize("args", [["dp", "--steps", "6", "--phi", "12"], ["roadmap"]])
def test_the_commands_draw_a_bar_on_a_terminal_and_none_under_json(args, tmp_path,
                                                                   monkeypatch):
    """Through the CLI: stderr a terminal, the bar is drawn, unless --json is given."""
    import json

    from typer.testing import CliRunner

    from bbcli import app as cli

    task = tmp_path / "progress.yaml"
    task.write_text(TASK)
    drawn = {}
    for as_json in (False, True):
        con, buf = _terminal()
        monkeypatch.setattr(cli, "err_console", con)
        res = CliRunner().invoke(cli.app, [args[0], str(task), "--run-dir", str(tmp_path / "r"),
                                           *args[1:], *(["--json"] if as_json else [])])
        assert res.exit_code == 0, res.output
        drawn[as_json] = buf.getvalue()
        if as_json:
            json.loads(res.stdout)  # stdout is the JSON object alone
    assert "elapsed" in drawn[False]
    assert drawn[True] == ""
