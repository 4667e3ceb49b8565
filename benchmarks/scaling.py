"""``make bench``'s scaling curve (issue #13): time against the number of coregular crossings.

The tasks are generated, reproducibly, from ``tasks/general.yaml``'s waypoints (one per
W-sheet: 4 3 2 3 4 3 2 1 2 3 4 3 4): n crossings take its first n + 1 waypoints, and beyond
12 the path goes round a second time (the 24-crossing task is the general path twice,
``tasks/examples/general-twice.yaml``).  For each, in one sitting: ``bb run`` with the
certificate, the 1000-start multi-start, and the grid DP (50 steps per 12 crossings, 2·1440
states per step).  Every command runs under a time limit; one that exceeds it is recorded as
such (its whole process group is stopped), never as a time it did not take.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from benchmarks.procs import run_session

ROOT = Path(__file__).resolve().parents[1]
CROSSINGS = (0, 2, 4, 8, 12, 16, 24)
STARTS = 1000
PHI = 1440


def waypoints(n: int) -> list[list[float]]:
    """The waypoints of the n-crossing task: the general path's first n + 1 (n ≤ 12), or
    the whole path and the first n − 11 of a second round (its last waypoint and the first
    are both in the outer sheet, so the seam adds no crossing); 0: the outer sheet's seam."""
    g = yaml.safe_load((ROOT / "tasks" / "general.yaml").read_text())["path"]["waypoints"]
    if n > 24:
        raise ValueError(f"at most 24 crossings (the general path twice), got {n}")
    chosen = [g[-1], g[0]] if n == 0 else g[:n + 1] if n <= 12 else (g + g)[:n + 2]
    return [list(p) for p in chosen]  # copies: a repeated list would be a YAML alias


def task(n: int) -> dict:
    """The n-crossing task as a task file's mapping."""
    return {"name": f"crossings-{n}", "robot": "paper-3r",
            "description": f"tasks/general.yaml's path cut or repeated to {n} coregular "
                           "crossings (benchmarks/scaling.py)",
            "path": {"waypoints": waypoints(n)}}


def write_task(n: int, folder: Path) -> Path:
    path = folder / f"crossings-{n}.yaml"
    path.write_text(yaml.safe_dump(task(n), sort_keys=False, default_flow_style=None))
    return path


def dp_steps(n: int) -> int:
    """DP time steps: 50 for up to 12 crossings (the side-by-side table's grid), then 50 per
    12 crossings, so the steps per sub-task stay about the same."""
    return int(50 * max(1.0, n / 12))


def timed(args: list[str], timeout_s: float | None) -> tuple[float, dict | None]:
    """Wall time and JSON output of ``bb ARGS --json``; (limit, None) past ``timeout_s``.

    The command runs in its own session, and on a time-out its whole process group is
    killed, so no pool worker outlives it (:func:`benchmarks.procs.run_session`)."""
    cmd = [sys.executable, "-m", "bbcli", *args, "--json"]
    t0 = time.perf_counter()
    try:
        out = run_session(cmd, ROOT, timeout_s)
    except subprocess.TimeoutExpired:
        return float(timeout_s), None
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({out.returncode}): "
                           f"{out.stderr.strip()[-400:]}")
    return wall, json.loads(out.stdout)


def _size_mb(folder: Path) -> float:
    return sum(f.stat().st_size for f in folder.glob("*.h5")) / 1e6


METHODS = ("bb", "quick", "multistart", "dp")


def measure(n: int, timeout_s: float, starts: int = STARTS,
            methods: tuple[str, ...] = METHODS) -> dict:
    """One row of the scaling table (``methods``: which commands run; the others' cells say
    "not run")."""
    with tempfile.TemporaryDirectory() as tmp:
        rd = Path(tmp) / "run"
        task_file = write_task(n, Path(tmp))
        wall, run = (timed(["run", str(task_file), "--run-dir", str(rd)], timeout_s)
                     if "bb" in methods else (None, None))
        row: dict = {"crossings": n, "bb_s": wall, "bb_timed_out": run is None and wall is not None,
                     "artifacts_mb": _size_mb(rd) if rd.exists() else None}
        if run is not None:
            cert = run["certificate"]
            row.update(classes=run["homotopy_classes"], best_cost=run["best_cost"],
                       stage_times=run["stage_times"], gap=cert["gap"],
                       certified=cert["certified"], promising=run["promising_classes"],
                       deformed=run["deformed_classes"], blocks=run["block_deformations"])
        else:
            row["classes"] = None
        if "quick" in methods:  # from nothing too, in a run directory of its own
            quick_rd = Path(tmp) / "quick"
            row["quick_s"], q = timed(["run", str(task_file), "--run-dir", str(quick_rd),
                                       "--quick"], timeout_s)
            row["quick_mb"] = _size_mb(quick_rd)
            row["quick_cost"] = None if q is None else q["best_cost"]
            if q is not None:  # settled: its certificate met the gap (else the five steps ran)
                row.update(quick_settled=q["quick"], quick_gap=q["certificate"]["gap"],
                           quick_class=q["best_class"], quick_same_class=run is not None
                           and q["best_class"] == run["best_class"])
        steps = dp_steps(n)
        row["dp_grid"] = f"{steps} x 2*{PHI}"
        row["multistart_starts"] = starts
        if "dp" in methods:
            row["dp_s"], dp = timed(["dp", str(task_file), "--run-dir", str(rd), "--steps",
                                     str(steps), "--phi", str(PHI)], timeout_s)
            row["dp_cost"] = None if dp is None else dp["best_cost"]
        if "multistart" in methods:
            row["multistart_s"], ms = timed(["multistart", str(task_file), "--run-dir",
                                             str(rd), "--starts", str(starts)], timeout_s)
            row["multistart_cost"] = None if ms is None else ms["best_cost"]
    return row


def _ran(r: dict, key: str) -> bool:
    return r.get(key) is not None


def growth(rows: list[dict], key: str) -> float | None:
    """Least-squares slope of log(time) against log(1 + crossings), over the rows that
    finished: 1 is linear growth, 2 quadratic."""
    pts = [(np.log1p(r["crossings"]), np.log(r[key])) for r in rows
           if _ran(r, key) and not _timed_out(r, key)]
    if len(pts) < 3:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def _timed_out(r: dict, key: str) -> bool:
    other = {"bb_s": r.get("bb_timed_out"), "dp_s": r.get("dp_cost") is None,
             "multistart_s": r.get("multistart_cost") is None,
             "quick_s": r.get("quick_cost") is None}
    return bool(other[key])


def run(out: Path, timeout_s: float, crossings: tuple[int, ...] = CROSSINGS,
        starts: int = STARTS, methods: tuple[str, ...] = METHODS) -> dict:
    """Every row, the growth exponents, and the figure ``out/scaling.png``."""
    rows = []
    for n in crossings:
        rows.append(measure(n, timeout_s, starts, methods))
        print(f"scaling: {n} crossings: " + ", ".join(
            f"{k} {rows[-1][k]:.1f} s" for k in ("bb_s", "quick_s", "multistart_s", "dp_s")
            if _ran(rows[-1], k)), flush=True)
    result = {"timeout_s": timeout_s, "rows": rows,
              "growth": {k: growth(rows, k) for k in ("bb_s", "quick_s", "multistart_s",
                                                      "dp_s")}}
    figure(result, out / "scaling.png")
    return result


def figure(result: dict, path: Path) -> None:
    """Wall time against crossings, log scale; a time-out is drawn at the limit, hollow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    rows = result["rows"]
    starts = rows[0]["multistart_starts"] if rows else STARTS
    for key, label, colour in (("bb_s", "bb run (certified)", "C0"),
                               ("quick_s", "bb run --quick", "C3"),
                               ("multistart_s", f"multi-start, {starts} starts", "C1"),
                               ("dp_s", "grid DP", "C2")):
        mine = [r for r in rows if _ran(r, key)]
        if not mine:
            continue
        x = [r["crossings"] for r in mine]
        y = [r[key] for r in mine]
        out = [_timed_out(r, key) for r in mine]
        ax.plot(x, y, "-", color=colour, label=label)
        done = np.array([not o for o in out])
        xs, ys = np.array(x, float), np.array(y, float)
        ax.plot(xs[done], ys[done], "o", color=colour)
        ax.plot(xs[~done], ys[~done], "o", mfc="none", color=colour)
    ax.axhline(result["timeout_s"], color="grey", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("coregular crossings")
    ax.set_ylabel("wall time [s] (2 cores)")
    ax.set_title("Time against crossings (hollow: stopped at the time limit)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def lines(result: dict) -> list[str]:
    """The scaling table in Markdown."""
    def t(r: dict, key: str) -> str:
        if not _ran(r, key):
            return "not run"
        return f"> {r[key]:.0f} (stopped)" if _timed_out(r, key) else f"{r[key]:.1f}"

    def c(v: float | None) -> str:
        return "—" if v is None else f"{v:.6f}"

    def mb(v: float | None) -> str:
        return "—" if v is None else f"{v:.1f}"

    g = result["growth"]
    out = ["## Scaling: time against coregular crossings", "",
           "`python -m benchmarks.scaling` (part of `make bench`); tasks generated from "
           "`tasks/general.yaml`'s waypoints (`benchmarks/scaling.py`), time limit "
           f"{result['timeout_s']:.0f} s per command.", "",
           "| crossings | classes | bb run [s] | bb best cost | gap | artifacts [MB] | "
           "bb run --quick [s] | its cost, gap | multi-start [s] | its cost | DP grid | DP [s] "
           "| DP cost |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        gap = ("—" if r.get("gap") is None else
               f"{100 * r['gap']:.3f} %" + ("" if r["certified"] else " (NOT certified)"))
        classes = "—" if r["classes"] is None else f"{r['classes']:,}"
        out.append(f"| {r['crossings']} | {classes} | {t(r, 'bb_s')} | "
                   f"{c(r.get('best_cost'))} | {gap} | {mb(r['artifacts_mb'])} | "
                   f"{t(r, 'quick_s')} | {_quick_text(r)} | "
                   f"{t(r, 'multistart_s')} | {c(r.get('multistart_cost'))} | {r['dp_grid']} | "
                   f"{t(r, 'dp_s')} | {c(r.get('dp_cost'))} |")

    def e(v: float | None) -> str:
        return "—" if v is None else f"{v:.2f}"

    out += ["", "Growth exponent p of time ∝ (1 + crossings)^p (least squares over the finished "
            f"rows; 1 is linear): bb {e(g['bb_s'])}, bb --quick {e(g.get('quick_s'))}, "
            f"multi-start {e(g['multistart_s'])}, DP {e(g['dp_s'])}.  `bb run --quick` "
            "settled means its certificate met the gap and Steps 2-5 did not run; \"same\" "
            "means its class is bb run's.  Figure: `results/scaling.png`.", ""]
    return out


def _quick_text(r: dict) -> str:
    """The quick run's cost and gap, whether it settled the task and its class agreement."""
    if r.get("quick_cost") is None:
        return "—"
    how = ("settled" if r["quick_settled"] else "five steps ran") + (
        ", same class" if r.get("quick_same_class") else "")
    return f"{r['quick_cost']:.6f}, {100 * r['quick_gap']:.3f} % ({how})"


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results", type=Path)
    ap.add_argument("--timeout", default=600.0, type=float, help="seconds per command")
    ap.add_argument("--crossings", default=",".join(map(str, CROSSINGS)))
    ap.add_argument("--starts", default=STARTS, type=int)
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"which of {', '.join(METHODS)} to time (default: all)")
    args = ap.parse_args()
    methods = tuple(m for m in args.methods.split(",") if m)
    if not methods or set(methods) - set(METHODS):
        ap.error(f"--methods: a comma-separated subset of {', '.join(METHODS)}, got "
                 f"{args.methods!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    result = run(args.out, args.timeout, tuple(int(c) for c in args.crossings.split(",")),
                 args.starts, methods)
    (args.out / "scaling.json").write_text(json.dumps(result, indent=2))
    (args.out / "scaling.md").write_text("\n".join(lines(result)) + "\n")
    print("\n".join(lines(result)))


if __name__ == "__main__":
    main()
