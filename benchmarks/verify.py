"""``make verify``: the randomised verification campaign (see :mod:`benchmarks.campaign`).

Every task runs in its own process (two at a time on this 2-core machine; a stuck task is
ended after ``--timeout`` seconds and counted as an error), and the per-family table goes to
``verify.json`` and ``verify.md`` in ``--out`` (``make verify``: the committed campaign
of record in ``benchmarks/``).

    python -m benchmarks.verify --per-family 34            # the campaign (204 tasks)
    python -m benchmarks.verify --family open-free --seed 17   # one task, to reproduce it
    python -m benchmarks.verify --per-family 34 --resume benchmarks/verify.json  # go on

A campaign that spans sessions resumes from its own ``verify.json``: tasks already judged are
kept (each row names the commit it ran on), the others run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from .campaign import FAMILIES, Outcome, as_row, generate, run_one
from .procs import run_session

ROOT = Path(__file__).resolve().parents[1]
VERDICTS = ("optimal", "repaired", "within-gap", "gave-up", "beaten", "wrong", "error")
CERTIFIED = ("optimal", "repaired", "within-gap")  # bb's certified claim holds


def _commit() -> str:
    """The commit the campaign runs on (with ``+dirty`` when the tree has changes)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def _one_in_subprocess(family: str, seed: int, starts: int, timeout: float) -> dict:
    """One task in its own process; the row names the commit checked out when it started
    (the tree may move on between tasks of a long campaign)."""
    commit = _commit()
    row = _run_child(family, seed, starts, timeout)
    row.setdefault("commit", commit)
    return row


def _run_child(family: str, seed: int, starts: int, timeout: float) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.verify", "--family", family, "--seed", str(seed),
           "--starts", str(starts), "--json"]
    try:
        # its own session: a time-out kills bb's pool workers with it, not just the child
        out = run_session(cmd, ROOT, timeout)
    except subprocess.TimeoutExpired:
        raw = generate(family, seed)  # what the task was, for the report
        b = raw.get("boundary", "free")
        return as_row(Outcome(family, seed, verdict="error",
                              boundary=b if isinstance(b, str) else "fixed",
                              crossings=int(raw["description"].split(", ")[-1].split()[0]),
                              reason=f"timed out after {timeout:.0f} s", seconds=timeout))
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return as_row(Outcome(family, seed, verdict="error",
                              reason=f"exit {out.returncode}: {out.stderr.strip()[-300:]}"))


def table(rows: list[dict]) -> str:
    """Markdown: per family, how many tasks got each verdict, and why the others gave up."""
    by = defaultdict(Counter)
    for r in rows:
        by[r["family"]][r["verdict"]] += 1
    head = "| family | tasks | certified within the gap | " + " | ".join(VERDICTS) + " |"
    lines = [head, "|" + "---|" * (len(VERDICTS) + 3)]
    for f in FAMILIES:
        if by[f]:
            lines.append(f"| {f} | {sum(by[f].values())} | "
                         f"{sum(by[f][v] for v in CERTIFIED)} | "
                         + " | ".join(str(by[f][v]) for v in VERDICTS) + " |")
    total = Counter(r["verdict"] for r in rows)
    lines.append(f"| **all** | {len(rows)} | {sum(total[v] for v in CERTIFIED)} | "
                 + " | ".join(str(total[v]) for v in VERDICTS) + " |")
    notes = [f"- `{r['family']}` seed {r['seed']} ({r['crossings']} crossings, "
             f"{r['boundary']}): **{r['verdict']}**: {r['reason']}"
             for r in rows if r["verdict"] not in ("optimal", "repaired")]
    legend = ("\n\nVerdicts: *optimal* certified, nothing cheaper found; *repaired* certified "
              "after certificate-guided repair found a cheaper path than Step 5; *within-gap* "
              "certified, a polished multi-start path is cheaper than bb's but above the "
              "certified bound (the claim holds, bb's path is not the best known); *gave-up* "
              "not certified, said so; *beaten* not certified and a multi-start path is "
              "cheaper; *wrong* certified but contradicted (a path below the bound, or the best "
              "path off the task or its boundary condition); *error* a crash or a time-out.")
    return "\n".join(lines) + legend + ("\n\nAll but optimal and repaired:\n"
                                        + "\n".join(notes) if notes else "")


def _write(a: argparse.Namespace, rows: list[dict], planned: int, elapsed: float) -> str:
    """verify.json and verify.md in ``a.out`` for the tasks finished so far."""
    rows = sorted(rows, key=lambda r: (FAMILIES.index(r["family"]), r["seed"]))
    commits = sorted({r.get("commit", "unknown") for r in rows})
    summary = {"tasks": len(rows), "planned": planned, "elapsed_s": round(elapsed, 1),
               "commits": commits,
               "verdicts": dict(Counter(r["verdict"] for r in rows)), "rows": rows}
    _write_atomically(a.out / "verify.json", json.dumps(summary, indent=1))
    done = "" if len(rows) == planned else f" (of {planned} planned, still running)"
    md = (f"# Verification campaign\n\n{len(rows)} generated tasks{done}, {elapsed:.0f} s, "
          f"`python -m benchmarks.verify --per-family {a.per_family} --first-seed "
          f"{a.first_seed}` on commit(s) {', '.join(commits)}\n\n" + table(rows) + "\n")
    _write_atomically(a.out / "verify.md", md)
    return md


def _write_atomically(path: Path, text: str) -> None:
    """The campaign of record is committed while it runs: never leave it half written."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _resumed(path: Path | None, jobs: list[tuple[str, int]]) -> tuple[list[dict], float]:
    """Rows of an earlier run of the same campaign that belong to ``jobs``, and its time.

    Timed-out rows are kept (the table must show them until they have an answer); the
    caller runs those tasks again, last, and a rerun's row replaces the time-out."""
    if path is None:
        return [], 0.0
    if not path.is_file():
        raise SystemExit(f"error: --resume: {path} does not exist; drop --resume to start anew")
    old = json.loads(path.read_text())
    wanted = set(jobs)
    rows = [r for r in old["rows"] if (r["family"], r["seed"]) in wanted]
    return rows, float(old.get("elapsed_s", 0.0))


def _timed_out(row: dict) -> bool:
    """A time-out says nothing about the answer (it depends on the machine's load), and
    neither does a task the kernel killed (exit -9: on-circle seed 13 was killed by the OOM
    killer at 23 GB, a tube-count bug fixed since): both run again on resume."""
    return row["verdict"] == "error" and (row["reason"].startswith("timed out")
                                          or row["reason"].startswith("exit -9"))


def _to_run(jobs: list[tuple[str, int]], rows: list[dict],
            again: frozenset[tuple[str, int]] = frozenset()) -> list[tuple[str, int]]:
    """The tasks still to run: those without a row first, then those asked for ``again``
    (``--rerun``: judged by older code than a fix), then those that timed out."""
    have = {(r["family"], r["seed"]): r for r in rows}
    return ([j for j in jobs if j not in have]
            + [j for j in jobs if j in have and j in again]
            + [j for j in jobs if j in have and j not in again and _timed_out(have[j])])


def _task_name(text: str) -> tuple[str, int]:
    family, _, seed = text.rpartition(":")
    if family not in FAMILIES or not seed.isdigit():
        raise argparse.ArgumentTypeError(f"expected FAMILY:SEED with FAMILY one of "
                                         f"{', '.join(FAMILIES)}, got {text!r}")
    return family, int(seed)


def _record(rows: list[dict], row: dict) -> list[dict]:
    """``rows`` with ``row`` in place of any earlier row of the same task."""
    key = (row["family"], row["seed"])
    return [r for r in rows if (r["family"], r["seed"]) != key] + [row]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-family", type=int, default=34)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--family", choices=FAMILIES)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--starts", type=int, default=20, help="multi-start starts per task")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=2400.0,
                    help="seconds before a task counts as stuck (a loaded machine is slow)")
    ap.add_argument("--json", action="store_true", help="(one task) print its outcome row")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    ap.add_argument("--resume", type=Path, metavar="VERIFY.json",
                    help="keep the tasks this earlier verify.json judged; run the rest")
    ap.add_argument("--rerun", type=_task_name, action="append", default=[],
                    metavar="FAMILY:SEED", help="(with --resume) run this judged task again, "
                    "e.g. after fixing what it found; repeat for several")
    a = ap.parse_args(argv)
    if a.seed is not None:
        commit = _commit()  # the code this process imported, before the tree can move on
        with tempfile.TemporaryDirectory() as tmp:
            row = as_row(run_one(a.family or FAMILIES[0], a.seed, Path(tmp), starts=a.starts))
        row["commit"] = commit
        print(json.dumps(row) if a.json else json.dumps(row, indent=1))
        return 0
    families = [a.family] if a.family else list(FAMILIES)
    jobs = [(f, s) for s in range(a.first_seed, a.first_seed + a.per_family) for f in families]
    rows, before = _resumed(a.resume, jobs)
    planned = len(jobs)
    jobs = _to_run(jobs, rows, frozenset(a.rerun))
    start = time.perf_counter() - before
    a.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(a.jobs) as pool:
        futures = [pool.submit(_one_in_subprocess, f, s, a.starts, a.timeout) for f, s in jobs]
        for fut in as_completed(futures):
            r = fut.result()
            rows = _record(rows, r)
            print(f"[{len(rows)}/{planned}] {r['family']} seed {r['seed']}: {r['verdict']} "
                  f"({r['seconds']:.0f} s) {r['reason'][:100]}", flush=True)
            _write(a, rows, planned, time.perf_counter() - start)  # after every task
    print(_write(a, rows, planned, time.perf_counter() - start))
    return 1 if any(r["verdict"] in ("wrong", "error") for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
