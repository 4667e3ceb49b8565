"""Faults of the machine, not of the input (issue #14 part C): every one ends in one line
``error: <what>: <what to do>`` on stderr and its documented exit code (README, "Errors and
exit codes"), never a traceback or a crash, and leaves no half-written file.

Read-only directories: ``chmod`` when the tests run unprivileged; as root (who ignores the
mode bits) ``chattr +i`` on ext4-like file systems, else those tests skip; the same refusals
are also simulated (monkeypatched errno) so they are tested everywhere.  A full disk is
simulated for real with ``RLIMIT_FSIZE`` in a subprocess (writes fail with EFBIG) and by a
monkeypatched ENOSPC.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bbcli import app as cli
from pipeline.model.errors import ArtifactError, EnvironmentFault, InputError
from pipeline.store import analysis, environment, h5image, runner, stages

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "tasks" / "task3.yaml"  # its roadmap takes about a second
RUNNER = CliRunner()


def bb(*args: str | Path):
    return RUNNER.invoke(cli.app, [str(a) for a in args])


def stderr_of(result) -> str:
    try:
        return result.stderr
    except ValueError:  # click < 8.2 mixes the streams
        return result.output


def one_line(result, code: int, *words: str) -> str:
    """``result`` exited with ``code`` and printed exactly one ``error:`` line holding
    ``words``, and no traceback."""
    err = stderr_of(result).strip()
    assert result.exit_code == code, (result.exit_code, err, result.exception)
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    assert err.startswith("error: ") and "\n" not in err, repr(err)
    assert "Traceback" not in result.output
    for w in words:
        assert w in err, err
    return err


def entries(d: Path) -> list[str]:
    """Everything in ``d``, hidden files (temporaries, the lock) included."""
    return sorted(p.name for p in d.iterdir()) if d.exists() else []


@pytest.fixture(scope="module")
def fresh_run(tmp_path_factory) -> Path:
    """A task3 run directory with a fresh roadmap.h5 (computed once)."""
    d = tmp_path_factory.mktemp("env") / "task3"
    task, rd = stages.resolve_target(TASK, d)
    runner.run_stage("roadmap", task, rd)
    return rd


@pytest.fixture
def no_compute(monkeypatch) -> list[str]:
    """Every stage's computation replaced by one that records its call and fails the test
    if it returns: these faults must be reported before any work."""
    called: list[str] = []
    for name, stage in runner.REGISTRY.items():
        def compute(ctx, name=name):
            called.append(name)
            raise AssertionError(f"{name} computed although the run directory is unwritable")
        monkeypatch.setitem(runner.REGISTRY, name, dataclasses.replace(stage, compute=compute))
    return called


def _immutable(path: Path, on: bool) -> bool:
    flag = "+i" if on else "-i"
    if shutil.which("chattr") is None:
        return False
    return subprocess.run(["chattr", flag, str(path)], capture_output=True).returncode == 0


@pytest.fixture
def read_only():
    """Make directories read-only for this process; undone afterwards."""
    made: list[tuple[Path, str]] = []

    def make(d: Path) -> Path:
        if os.geteuid() != 0:
            d.chmod(0o555)
            made.append((d, "chmod"))
        elif _immutable(d, True):
            made.append((d, "chattr"))
        else:
            pytest.skip("root ignores mode bits and chattr +i is not available here: the "
                        "monkeypatched read-only tests cover this")
        probe = d / ".probe"
        try:
            probe.touch()
        except OSError:
            return d
        probe.unlink()
        pytest.skip(f"could not make {d} read-only for this process")

    yield make
    for d, how in made:
        if how == "chmod":
            d.chmod(0o755)
        else:
            _immutable(d, False)


# -- the words: errno -> advice -------------------------------------------------------------


@pytest.mark.parametrize("code, words", [
    (errno.EACCES, "permission denied"), (errno.EROFS, "read-only file system"),
    (errno.ENOSPC, "no space left"), (errno.EDQUOT, "quota"), (errno.EFBIG, "ulimit -f"),
    (errno.ENOENT, "no such file or directory"),
    (errno.ENOTDIR, "a file where a directory belongs"),
    (errno.EIO, "input/output error"), (errno.ECONNRESET, "ECONNRESET"),
])
def test_every_errno_gets_one_line_with_advice(code, words):
    exc = environment.fault(OSError(code, os.strerror(code), "/some/dir/roadmap.h5"))
    assert isinstance(exc, EnvironmentFault) and exc.exit_code == 3
    text = str(exc)
    assert text.startswith("/some/dir/roadmap.h5: ") and words in text and "\n" not in text


def test_h5py_errors_are_read_for_their_errno_and_file():
    msg = ("Unable to synchronously create file (unable to open file: name = "
           "'/ro/.roadmap.h5.0123456789abcdef0123456789abcdef.tmp', errno = 28, error message "
           "= 'No space left on device', flags = 15, o_flags = c2)")
    exc = environment.fault(OSError(msg))
    assert isinstance(exc, EnvironmentFault)
    assert str(exc).startswith("/ro/roadmap.h5: no space left")  # the temporary's target


def test_an_hdf5_error_without_errno_is_a_damaged_file():
    exc = environment.fault(OSError("Unable to synchronously open file (file signature not "
                                    "found)"))
    assert isinstance(exc, ArtifactError) and exc.exit_code == 2
    assert "recompute" in str(exc)


def test_temporaries_are_shown_as_the_file_they_become():
    assert environment.shown_path("d/.optimal.h5." + "ab" * 16 + ".tmp") == "d/optimal.h5"
    assert environment.shown_path("d/.path-rank1.csv.tmp") == "d/path-rank1.csv"
    assert environment.shown_path("d/task.yaml.tmp") == "d/task.yaml.tmp"


# -- wrong kinds of path -------------------------------------------------------------------


def test_run_dir_naming_a_file_is_refused_and_the_file_untouched(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    one_line(bb("roadmap", TASK, "--run-dir", f), 2, "--run-dir", "is a file")
    assert f.read_text() == "mine" and entries(tmp_path) == ["notes.txt"]


def test_run_dir_below_a_file(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    one_line(bb("roadmap", TASK, "--run-dir", f / "run"), 3, "a file where a directory belongs")
    assert entries(tmp_path) == ["notes.txt"]


def test_run_dir_under_a_system_directory_that_cannot_hold_one():
    one_line(bb("roadmap", TASK, "--run-dir", f"/proc/bb-test-{os.getpid()}/run"), 3,
             f"/proc/bb-test-{os.getpid()}")


@pytest.mark.parametrize("what", ["artifact", "foreign", "junk"])
def test_an_h5_file_where_a_run_directory_belongs(tmp_path, fresh_run, what):
    import h5py

    f = tmp_path / "x.h5"
    if what == "artifact":
        f = fresh_run / "roadmap.h5"
    elif what == "foreign":
        with h5py.File(f, "w") as h:
            h["data"] = np.arange(3)
    else:
        f.write_bytes(b"\x89HDF not really" * 10)
    before = entries(f.parent)
    for cmd in ("status", "plan", "run", "export"):
        one_line(bb(cmd, f), 2, str(f), "run directory")
    one_line(bb("roadmap", TASK, "--run-dir", f), 2, "--run-dir", "is a file")
    assert entries(f.parent) == before


# -- read-only directories --------------------------------------------------------------------


def _copy_run(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest)
    return dest


READ_ONLY_COMMANDS = [
    ("roadmap", "--force"), ("plan",), ("multistart", "--starts", "3"),
    ("dp", "--steps", "5", "--phi", "5"), ("run",),
]


@pytest.mark.parametrize("args", READ_ONLY_COMMANDS, ids=lambda a: a[0])
def test_read_only_run_dir_fails_before_any_work(tmp_path, fresh_run, read_only, no_compute,
                                                 args):
    rd = read_only(_copy_run(fresh_run, tmp_path / "run"))
    before = entries(rd)
    one_line(bb(args[0], rd, *args[1:]), 3, str(rd))
    assert no_compute == [] and entries(rd) == before


@pytest.mark.parametrize("args", READ_ONLY_COMMANDS, ids=lambda a: a[0])
def test_read_only_run_dir_simulated(tmp_path, fresh_run, monkeypatch, no_compute, args):
    """The same with EROFS from the probe's mkstemp (works as root and everywhere)."""
    rd = _copy_run(fresh_run, tmp_path / "run")
    before = entries(rd)

    def refuse(*a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(environment.tempfile, "mkstemp", refuse)
    one_line(bb(args[0], rd, *args[1:]), 3, str(rd), "read-only file system")
    assert no_compute == [] and entries(rd) == before


def test_status_of_a_read_only_run_dir_still_works(tmp_path, fresh_run, read_only):
    rd = read_only(_copy_run(fresh_run, tmp_path / "run"))
    res = bb("status", rd)
    assert res.exit_code == 1 and "roadmap   fresh" in res.output, res.output
    assert stderr_of(res).strip() == ""


def test_plot_into_a_read_only_directory(tmp_path, fresh_run, read_only):
    out = tmp_path / "figs"
    out.mkdir()
    read_only(out)
    one_line(bb("plot", fresh_run, "--figure", "solution-space", "--out", out / "sub"), 3,
             f"{out / 'sub'}: ")  # the directory given (figs, where it would be made, is read-only)
    assert entries(out) == []


def test_plot_refused_creates_no_figures_directory(tmp_path, fresh_run):
    rd = _copy_run(fresh_run, tmp_path / "run")
    one_line(bb("plot", rd, "--figure", "arm"), 2, "optimal.h5", "missing")
    assert not (rd / "figures").exists()


def test_export_out_under_an_unwritable_directory(tmp_path, fresh_run, no_compute,
                                                  monkeypatch):
    """The output's directory is probed before the path is sampled (ranked_path must not
    run): read-only (simulated) and missing."""
    rd = _copy_run(fresh_run, tmp_path / "run")
    (rd / "optimal.h5").write_bytes(b"")  # exists: the probe comes before reading it
    monkeypatch.setattr(analysis, "ranked_path", lambda *a: pytest.fail("sampled the path"))
    one_line(bb("export", rd, "--out", tmp_path / "missing" / "p.csv"), 3,
             str(tmp_path / "missing"), "no such file or directory")
    monkeypatch.setattr(environment.tempfile, "mkstemp",
                        lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "denied")))
    one_line(bb("export", rd, "--out", tmp_path / "p.csv"), 3, str(tmp_path),
             "permission denied")
    assert not (tmp_path / "p.csv").exists()


def test_export_into_a_read_only_directory(tmp_path, fresh_run, read_only, monkeypatch):
    rd = _copy_run(fresh_run, tmp_path / "run")
    (rd / "optimal.h5").write_bytes(b"")
    monkeypatch.setattr(analysis, "ranked_path", lambda *a: pytest.fail("sampled the path"))
    out = tmp_path / "out"
    out.mkdir()
    read_only(out)
    one_line(bb("export", rd, "--out", out / "p.csv"), 3, str(out))


# -- a full disk ----------------------------------------------------------------------------


def _run_limited(args: list[str], limit: int,
                 ignore_sigxfsz: bool) -> subprocess.CompletedProcess:
    """``bb ARGS`` in a subprocess whose files may not grow beyond ``limit`` bytes."""
    def limit_files() -> None:
        if ignore_sigxfsz:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "bbcli", *args], capture_output=True,
                          text=True, env=env, preexec_fn=limit_files, timeout=300)


def test_file_size_limit_during_the_write_is_one_line_and_leaves_nothing(tmp_path):
    """roadmap.h5 is about 240 kB; 64 kB pass the probe and the task copy.  On main this
    ended in a segmentation fault with the temporary file left behind."""
    rd = tmp_path / "run"
    r = _run_limited(["roadmap", str(TASK), "--run-dir", str(rd)], 64 * 1024, True)
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    err = r.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert f"{rd / 'roadmap.h5'}: file too large" in err
    assert entries(rd) == ["task.yaml"]  # no artifact, no temporary, no lock


def test_file_size_limit_at_the_start_is_found_by_the_probe(tmp_path):
    """SIGXFSZ left at its default here: bb ignores it itself (else the kernel would kill it
    at the first write past the limit)."""
    rd = tmp_path / "run"
    r = _run_limited(["dp", str(TASK), "--run-dir", str(rd), "--steps", "5", "--phi", "5"],
                     1024, False)
    assert r.returncode == 3, r.stderr[-2000:]
    assert r.stderr.strip() == f"error: {rd}: file too large for this system's file size " \
        "limit (ulimit -f): raise the limit, then rerun (finished stages are kept)"
    assert not rd.exists()  # the probe comes before the run directory is made


def test_export_past_a_file_size_limit_removes_its_temporary(tmp_path):
    """write_export under RLIMIT_FSIZE in a subprocess, every format."""
    code = f"""
import errno, resource, signal, numpy as np
from pathlib import Path
from pipeline.store.export import write_export
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
n = 3000
data = dict(t=np.linspace(0, 1, n), q=np.ones((n, 3)), qdot=np.ones((n, 3)),
            qddot=np.ones((n, 3)), x=np.ones((n, 2)), cost_rate=np.ones(n), task="t", rank=1,
            cost=1.0, labels=["a"])
for fmt in ("csv", "json", "npz", "joint-trajectory"):
    out = Path({str(tmp_path)!r}) / f"p.{{fmt}}"
    try:
        write_export(data, out, fmt)
    except OSError as exc:
        assert exc.errno == errno.EFBIG and exc.filename == str(out), exc
    else:
        raise SystemExit(f"{{fmt}}: no error")
print(sorted(p.name for p in Path({str(tmp_path)!r}).iterdir()))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]"


def test_disk_full_while_writing_an_artifact(tmp_path, monkeypatch):
    """ENOSPC half way through the artifact's write: one line, the temporary removed."""
    seen: list[Path] = []

    def half_then_full(path: Path, data: bytes) -> None:
        path.write_bytes(data[:len(data) // 2])
        seen.append(path)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(h5image, "write_new", half_then_full)
    rd = tmp_path / "run"
    one_line(bb("roadmap", TASK, "--run-dir", rd), 3, f"{rd / 'roadmap.h5'}: no space left")
    assert seen and not seen[0].exists()
    assert entries(rd) == ["task.yaml"]


def test_disk_full_before_the_work(tmp_path, monkeypatch, no_compute):
    """ENOSPC on the probe's write: reported before anything is computed."""
    real_write = os.write

    def full(fd: int, data) -> int:
        if fd > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full)
    rd = tmp_path / "run"
    one_line(bb("roadmap", TASK, "--run-dir", rd), 3, f"{rd}: no space left")
    assert no_compute == [] and not rd.exists()  # refused before anything is made


# -- the console script's own safety net ---------------------------------------------------------


def test_main_turns_a_stray_oserror_into_one_line(monkeypatch, capsys):
    def app() -> None:
        raise PermissionError(errno.EACCES, "Permission denied", "/etc/bb")

    monkeypatch.setattr(cli, "app", app)
    with pytest.raises(SystemExit) as exc:
        cli.main()
    assert exc.value.code == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: /etc/bb: permission denied") and "\n" not in err


def test_a_directory_where_no_file_can_be_made_is_not_called_missing(tmp_path, monkeypatch):
    """/proc/1 exists, but creating a file in it says ENOENT: the error must not read as if
    the directory were missing."""
    def no_files(*_a, **_k):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory")

    monkeypatch.setattr(environment.tempfile, "mkstemp", no_files)
    with pytest.raises(EnvironmentFault, match="files cannot be created in this directory"):
        environment.require_creatable(tmp_path)
    with pytest.raises(EnvironmentFault, match="no such file or directory: check the path"):
        environment.require_writable(tmp_path / "gone")


# -- a Dask scheduler that is not there ----------------------------------------------------------


def test_unreachable_dask_scheduler_is_one_line(tmp_path, fresh_run, monkeypatch):
    """Nothing listens on the port: one line naming --scheduler, exit 3 (it was a 95-line
    traceback, then an "HDF5 file: unreadable" message: a TimeoutError is an OSError)."""
    pytest.importorskip("distributed")
    from pipeline.store import executors

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 1.0)
    rd = _copy_run(fresh_run, tmp_path / "run")
    one_line(bb("plan", rd, "--force", "--executor", "dask", "--scheduler",
                "tcp://127.0.0.1:9"), 3, "--scheduler tcp://127.0.0.1:9: no Dask scheduler "
             "answered within 1 s")
    one_line(bb("plan", rd, "--force", "--executor", "dask", "--scheduler", "nonsense://x"),
             2, "--scheduler: 'nonsense://x': transport 'nonsense' is not one bb connects")


@pytest.mark.parametrize("address", ["tcp://10.0.0.5", "10.0.0.5:port", "tcp://:8786",
                                     "tcp://h:70000", "http://h:80", "tls://h:8786"])
def test_a_malformed_scheduler_address_is_refused_before_any_work(tmp_path, address):
    """Checked with the other options: a typo used to surface only when the first stage that
    needed the cluster ran, after `bb run` had recomputed the stages before it."""
    pytest.importorskip("distributed")
    new = tmp_path / "new"
    one_line(bb("run", TASK, "--run-dir", str(new), "--executor", "dask",
                "--scheduler", address), 2, f"--scheduler: {address!r}")
    assert not new.exists()


def test_a_scheduler_address_without_scheme_is_tcp():
    from pipeline.store.executors import check_scheduler_address

    assert check_scheduler_address("10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert check_scheduler_address("ws://[::1]:8786") == "ws://[::1]:8786"
    for unsupported in ("tls://h:8786", "ucx://h:8786"):  # Dask tracebacks, not errors
        with pytest.raises(InputError, match="not one bb connects with"):
            check_scheduler_address(unsupported)


def test_an_oserror_without_errno_or_file_is_not_called_a_damaged_file():
    err = environment.fault(TimeoutError("Timed out trying to connect after 30 s"))
    assert isinstance(err, EnvironmentFault) and "Timed out" in str(err)
    assert isinstance(environment.fault(OSError("Unable to open file (truncated file)")),
                      ArtifactError)


def test_a_run_without_a_complete_path_says_so_on_export(tmp_path, monkeypatch):
    """Step 5 built no complete path (bb run --no-certify ends with "best none"): export and
    plot said "--rank must be between 1 and 0"."""
    import types

    empty = types.SimpleNamespace(ranking=[])
    monkeypatch.setattr(analysis.R, "load", lambda *_a: (None, empty))
    monkeypatch.setattr(analysis, "repaired_best", lambda _rd: None)
    with pytest.raises(Exception, match="optimal.h5: holds no complete path") as info:
        analysis.ranked_path(None, tmp_path, 1)
    assert info.value.exit_code == 2


@pytest.mark.parametrize("reply, words", [(None, "sent no Dask handshake"),
                                          (b"HTTP/1.1 400 Bad Request\r\n\r\n",
                                           "not a Dask handshake")])
def test_a_listener_that_is_not_a_dask_scheduler_is_refused(reply, words):
    """A dashboard port, a web server or a silent listener: Dask's client waited forever
    (or read 'HTTP/1.1' as a frame length and died of a 3 EiB allocation)."""
    import socket
    import threading

    from pipeline.store.executors import probe_scheduler

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    held = []

    def serve():
        conn, _ = server.accept()
        held.append(conn)
        if reply:
            conn.sendall(reply)

    threading.Thread(target=serve, daemon=True).start()
    try:
        with pytest.raises(EnvironmentFault, match=words) as info:
            probe_scheduler(f"tcp://127.0.0.1:{port}", timeout=0.5)
        assert "8786" in str(info.value) and info.value.exit_code == 3
    finally:
        for c in held:
            c.close()
        server.close()
    probe_scheduler(f"tcp://127.0.0.1:{port}", timeout=0.5)  # nothing there: the client's


def test_a_certificate_made_under_another_time_budget_stays_fresh(fresh_run):
    """`bb certify --time-budget 30` was stale for `bb status` at once ("params.certify
    changed") and recomputed by the next `bb run`; --gap still makes another certificate."""
    task = stages.load_task(fresh_run / "task.yaml")
    stage = runner.REGISTRY["certify"]

    def key(**options):
        ctx = runner.Context(task, fresh_run, False, None, None, "processes", None, options)
        return runner.provenance(stage, ctx).params_hash

    assert key(time_budget=30.0) == key()
    assert key(gap=0.01) != key()
