"""``make bench``: speed figures of the pipeline, written to results/bench.json and bench.md.

Each figure is the median of a few repetitions of the real command in a fresh run directory
(so caching never helps), next to a calibration workload timed in the same run: the ratio
figure / calibration is comparable across machines of different speed, the seconds are not.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import scaling

ROOT = Path(__file__).resolve().parents[1]


def calibration_seconds(repeats: int = 5) -> float:
    """A fixed numpy workload of the same flavour as the pipeline (small batched linear algebra)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2000, 2, 3))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(200):
            m = a @ a.swapaxes(-1, -2)
            np.linalg.inv(m)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_command(args: list[str], repeats: int, setup: list[list[str]] = ()) -> tuple[float, dict]:
    """Median wall time of ``bb ARGS --json`` in fresh run directories, and its last summary.

    ``setup`` commands (upstream stages) run first in the same directory, untimed.
    """
    walls, summary = [], {}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            for pre in setup:
                subprocess.run([sys.executable, "-m", "bbcli", *pre, "--run-dir", tmp],
                               cwd=ROOT, capture_output=True, text=True, check=True)
            cmd = [sys.executable, "-m", "bbcli", *args, "--run-dir", tmp, "--json"]
            t0 = time.perf_counter()
            out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
            walls.append(time.perf_counter() - t0)
            summary = json.loads(out.stdout)
    return statistics.median(walls), summary


def bb_json(run_dir: str | Path, *cmd: str) -> tuple[float, dict]:
    """Wall time and JSON summary of ``bb CMD --run-dir RUN_DIR --json`` (no repetitions;
    :func:`benchmarks.scaling.timed` without a time limit)."""
    wall, summary = scaling.timed([*cmd, "--run-dir", str(run_dir)], None)
    assert summary is not None  # only a time limit returns none
    return wall, summary


def _certificate_row(summary: dict, wall: float) -> dict:
    keys = ("best_cost", "lower_bound", "gap", "gap_met", "tube_contains_only_best",
            "levels", "steps", "elapsed_s", "stop_reason")
    return {**{k: summary[k] for k in keys}, "wall_s": wall, "target_s": 60.0,
            "target_gap": 0.005}


KAZEROUNIAN = "tasks/examples/kazerounian.yaml"


def kazerounian_head_to_head(out: Path) -> dict:
    """Issue #11's benchmark: the Kazerounian and Wang 4R circle (180 waypoints, wrist links
    [7, 7, 4] across their double coregular radius) by ``bb run`` (certified) and by the grid
    DP at the benchmark's own 1440 redundancy samples, side by side in one run, and a figure
    of both paths in the solution space."""
    from pipeline.certify.bound import chord_cost
    from pipeline.model.task import load_task
    from pipeline.store import analysis, records

    with tempfile.TemporaryDirectory() as tmp:
        bb_wall, run = bb_json(tmp, "run", KAZEROUNIAN)
        dp_wall, dp = bb_json(tmp, "dp", KAZEROUNIAN, "--steps", "180", "--phi", "1440")
        task = load_task(ROOT / KAZEROUNIAN)
        _, rec = records.load_file(Path(tmp) / "dp-180x1440.h5", "dp")
        at_dp = analysis.ranked_path(task, Path(tmp), 1, rec.path.t)
        bb_on_grid = chord_cost(at_dp["t"], at_dp["q"], task.robot.W, task.path.drift)
        subprocess.run([sys.executable, "-m", "bbcli", "plot", tmp, "--figure",
                        "solution-space", "--out", str(out / "kazerounian")], cwd=ROOT,
                       capture_output=True, check=True)
    cert = run["certificate"]
    return {"task": KAZEROUNIAN, "bb_command": f"bb run {KAZEROUNIAN}", "bb_s": bb_wall,
            "bb_cost": run["best_cost"], "bb_cost_on_dp_grid": bb_on_grid,
            "homotopy_classes": run["homotopy_classes"], "lower_bound": cert["lower_bound"],
            "gap": cert["gap"], "certified": cert["certified"],
            "dp_command": f"bb dp {KAZEROUNIAN} --steps 180 --phi 1440", "dp_s": dp_wall,
            "dp_cost": dp["best_cost"], "figure": "kazerounian/solution-space.png"}


def main() -> None:
    from benchmarks.integrators import compare

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results", type=Path)
    ap.add_argument("--repeats", default=3, type=int)
    ap.add_argument("--scaling-timeout", default=600.0, type=float,
                    help="seconds per command of the scaling curve")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    calib = calibration_seconds()
    results: dict = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "calibration_s": calib},
        "benchmarks": {},
    }
    bench = results["benchmarks"]
    general = "tasks/general.yaml"
    wall, summary = time_command(["roadmap", general], args.repeats)
    bench["roadmap_general"] = {"command": f"bb roadmap {general}", "wall_s": wall,
                                "stage_s": summary["elapsed_s"], "target_s": 5.0,
                                "homotopy_classes": summary["homotopy_classes"]}
    for jobs in ("1", None):
        extra = ["--jobs", jobs] if jobs else []
        wall, summary = time_command(["plan", general, *extra], max(1, args.repeats - 1),
                                     setup=[["roadmap", general]])
        name = "plan_general_serial" if jobs else "plan_general"
        bench[name] = {"command": f"bb plan {general}" + (" --jobs 1" if jobs else ""),
                       "wall_s": wall, "stage_s": summary["elapsed_s"], "target_s": 30.0,
                       "coverage": summary["coverage"], "paths": summary["paths"],
                       "failed": summary["failed"]}
    wall, summary = time_command(["deform", general], 1,
                                 setup=[["roadmap", general], ["plan", general]])
    bench["deform_general"] = {"command": f"bb deform {general}", "wall_s": wall,
                               "stage_s": summary["elapsed_s"], "target_s": float("nan"),
                               "segments": summary["segments"],
                               "classes_covered": summary["classes_covered"]}
    # Steps 1-5 end to end from nothing, then Step 5 again serially and on all cores (same
    # run directory, --force), for the speed-up of --executor processes over serial.
    with tempfile.TemporaryDirectory() as tmp:
        def bb(*cmd: str) -> tuple[float, dict]:
            return bb_json(tmp, *cmd)

        # bb run from nothing, certificate included (the issue #13 figure), then the
        # certificate alone again on the same artifacts
        wall, summary = bb("run", general)
        bench["run_general"] = {"command": f"bb run {general}", "wall_s": wall,
                                "stage_s": summary["elapsed_s"], "target_s": 120.0,
                                "stage_times": summary["stage_times"],
                                "homotopy_classes": summary["homotopy_classes"],
                                "promising_classes": summary["promising_classes"],
                                "deformed_classes": summary["deformed_classes"],
                                "block_deformations": summary["block_deformations"],
                                "needed_with_subtask_bounds":
                                    summary["stages"]["optimize"]["needed_with_subtask_bounds"],
                                "bound_checks": summary["stages"]["optimize"]["bound_checks"],
                                "best_cost": summary["best_cost"],
                                "gap": summary["certificate"]["gap"],
                                "certified": summary["certificate"]["certified"],
                                "upper_bound_seed":
                                    summary["stages"]["optimize"].get("upper_bound_seed")}
        with tempfile.TemporaryDirectory() as quick_dir:  # bb run --quick from nothing
            q_wall, q = bb_json(quick_dir, "run", general, "--quick")
        bench["run_general_quick"] = {
            "command": f"bb run {general} --quick", "wall_s": q_wall, "stage_s": q["elapsed_s"],
            "target_s": 15.0, "stage_times": q["stage_times"], "quick": q["quick"],
            "best_cost": q["best_cost"], "best_class": q["best_class"],
            "gap": q["certificate"]["gap"], "certified": q["certificate"]["certified"],
            "same_class_as_run": q["best_class"] == summary["best_class"],
            "cost_rel_diff_to_run": abs(q["best_cost"] - summary["best_cost"])
            / summary["best_cost"]}
        cert_wall, cert = bb("certify", general, "--force")
        certificates = {"general": _certificate_row(cert, cert_wall)}
        ms_wall, ms = bb("multistart", general, "--starts", "1000")
        dp_wall, dp = bb("dp", general, "--steps", "50", "--phi", "1440")
        results["tasks"] = {"general": {
            "bb_s": bench["run_general"]["wall_s"], "bb_cost": summary["best_cost"],
            "bb_gap": summary["certificate"]["gap"], "certify_s": cert_wall,
            "multistart1000_s": ms_wall, "multistart1000_cost": ms["best_cost"],
            "multistart1000_distinct_optima": ms["distinct_optima"],
            "dp_s": dp_wall, "dp_cost": dp["best_cost"], "dp_grid": "50 x 2*1440"}}
        for name, extra in (("optimize_general_serial", ["--executor", "serial"]),
                            ("optimize_general", [])):
            wall, summary = bb("optimize", general, "--force", *extra)
            bench[name] = {"command": f"bb optimize {general} --force " + " ".join(extra),
                           "wall_s": wall, "stage_s": summary["elapsed_s"],
                           "target_s": float("nan"), "best_cost": summary["best_cost"]}
    for name in ("task1", "task2", "task3"):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-m", "bbcli", "run", f"tasks/{name}.yaml",
                            "--run-dir", tmp, "--no-certify"], cwd=ROOT, capture_output=True,
                           check=True)
            t0 = time.perf_counter()
            out = subprocess.run([sys.executable, "-m", "bbcli", "certify", tmp, "--json"],
                                 cwd=ROOT, capture_output=True, text=True, check=True)
            certificates[name] = _certificate_row(json.loads(out.stdout),
                                                  time.perf_counter() - t0)
    results["certify"] = dict(sorted(certificates.items()))
    for b in bench.values():
        b["ratio_to_calibration"] = b["wall_s"] / calib
    results["kazerounian"] = kazerounian_head_to_head(args.out)
    results["limited"] = limited_tasks()
    results["scaling"] = scaling.run(args.out, args.scaling_timeout)
    results["integrators"] = compare(general)
    from benchmarks.deform_bench import run as deform_one

    results["deform_complete_path"] = deform_one(general)
    speedup = bench["plan_general_serial"]["stage_s"] / bench["plan_general"]["stage_s"]
    results["plan_parallel_speedup"] = speedup
    opt_speedup = bench["optimize_general_serial"]["stage_s"] / bench["optimize_general"]["stage_s"]
    results["optimize_parallel_speedup"] = opt_speedup
    (args.out / "bench.json").write_text(json.dumps(results, indent=2))
    lines = ["# Benchmarks", "", f"Calibration workload: {calib:.3f} s "
             f"(Python {platform.python_version()}, {os.cpu_count()} CPUs)", "",
             "| benchmark | command | wall time [s] | stage time [s] | target [s] | "
             "wall / calibration |", "|---|---|---|---|---|---|"]
    for name, b in bench.items():
        target = "—" if b["target_s"] != b["target_s"] else f"{b['target_s']:.0f}"
        lines.append(f"| {name} | `{b['command']}` | {b['wall_s']:.2f} | {b['stage_s']:.2f} | "
                     f"{target} | {b['ratio_to_calibration']:.1f} |")
    r = bench["run_general"]
    same = bench["optimize_general"]["best_cost"] == bench["optimize_general_serial"]["best_cost"]
    lines += ["", f"`bb plan` speed-up of all cores over `--jobs 1`: {speedup:.2f}×; "
              f"`bb optimize` speed-up of `--executor processes` over `serial`: "
              f"{opt_speedup:.2f}× (identical best cost: {same})",
              "", "## bb against the baselines (general.yaml, same run)", "",
              "| method | wall time [s] | best cost |", "|---|---|---|",
              f"| bb run (all five stages and the certificate, from nothing) | "
              f"{results['tasks']['general']['bb_s']:.1f} | "
              f"{results['tasks']['general']['bb_cost']:.6f}, certified within "
              f"{100 * results['tasks']['general']['bb_gap']:.3f} % |",
              f"| bb run --quick (Step 1, the grid DP seed polished in its class, its "
              f"certificate; from nothing) | {bench['run_general_quick']['wall_s']:.1f} | "
              f"{bench['run_general_quick']['best_cost']:.6f}, "
              + ("certified within "
                 f"{100 * bench['run_general_quick']['gap']:.3f} %, Steps 2-5 not run"
                 if bench["run_general_quick"]["quick"] else
                 "the quick certificate missed the gap: the five steps ran")
              + f"; same class as bb run: {bench['run_general_quick']['same_class_as_run']}, "
              f"cost {bench['run_general_quick']['cost_rel_diff_to_run']:.1e} apart |",
              f"| bb certify alone (on bb's artifacts) | "
              f"{results['tasks']['general']['certify_s']:.1f} | the bound |",
              f"| multi-start, 1000 starts | {results['tasks']['general']['multistart1000_s']:.1f}"
              f" | {results['tasks']['general']['multistart1000_cost']:.6f} |",
              f"| DP, 50 steps × 2·1440 states | {results['tasks']['general']['dp_s']:.1f} | "
              f"{results['tasks']['general']['dp_cost']:.6f} |",
              "", "## `bb certify`: certified lower bound (target: gap ≤ 0.5 % in ≤ 60 s)", "",
              "| task | best cost | lower bound | gap | time [s] (wall) | levels, steps | "
              "tube holds only the best basin |", "|---|---|---|---|---|---|---|",
              *[f"| {n} | {c['best_cost']:.6f} | {c['lower_bound']:.6f} | "
                f"{100 * c['gap']:.3f} % | {c['elapsed_s']:.1f} ({c['wall_s']:.1f}) | "
                f"{c['levels']}, {c['steps']} | {c['tube_contains_only_best']} |"
                for n, c in results["certify"].items()],
              "", f"## `bb run {general}` from nothing", "",
              "| stage | " + " | ".join(r["stage_times"]) + " | total (wall) |",
              "|---|" + "---|" * (len(r["stage_times"]) + 1),
              "| time [s] | " + " | ".join(f"{v:.1f}" for v in r["stage_times"].values())
              + f" | {r['wall_s']:.1f} |", "",
              f"{r['homotopy_classes']:,} classes, {r['promising_classes']:,} promising (sub-task "
              f"bound ≤ first upper bound), {r['deformed_classes']} complete classes deformed "
              f"+ {r['block_deformations']} block deformations for tighter bounds (sub-task "
              f"bounds alone: ≥ {r['needed_with_subtask_bounds']:,}); best cost "
              f"{r['best_cost']:.6f}; bound checks: {r['bound_checks']['violations']} "
              f"violations in {r['bound_checks']['checked']}.", "",
              *_kazerounian_lines(results["kazerounian"]),
              *_limited_lines(results["limited"]),
              *scaling.lines(results["scaling"]),
              "## Integrator for eq. (2): fixed-step RK4 + Newton projection vs solve_ivp", "",
              "| integrator | wall time [s] | task error before projection | after |",
              "|---|---|---|---|"]
    ig = results["integrators"]
    lines.append(f"| RK4 + projection, {ig['rk4_projection']['steps']} steps, batched | "
                 f"{ig['rk4_projection']['wall_s']:.2f} | (projected every step) | "
                 f"{ig['rk4_projection']['task_error_after_projection']:.1e} |")
    s = ig["solve_ivp_dop853"]
    lines.append(f"| solve_ivp DOP853 rtol {s['rtol']:g}, per path | {s['wall_s']:.2f} | "
                 f"{s['task_error_before_projection']:.1e} | "
                 f"{s['task_error_after_projection']:.1e} |")
    d = results["deform_complete_path"]
    lines += ["", "## One deformation of a complete general.yaml path", "",
              f"{d['nodes_initial']} initial nodes ({d['nodes_final']} after the node-doubling "
              f"check), cost {d['initial_cost']:.2f} -> {d['deformed_cost']:.2f}: "
              f"{d['deform_s']:.2f} s (target < 2 s); the instantaneous planner made the same "
              f"path in {d['planner_s']:.2f} s: ratio {d['ratio_deform_to_planner']:.1f} "
              "(the paper reports about 250)."]
    (args.out / "bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


LIMITED_PAIRS = (("tasks/examples/sweep.yaml", "tasks/examples/sweep-limited.yaml"),
                 ("tasks/general.yaml", "tasks/examples/general-limited.yaml"))
LIMITED_STARTS = 1000


def limited_tasks() -> list[dict]:
    """Issue #12's table: each limited task beside the same path without limits — bb run
    (certified), classes, pruning and gap — and, on the limited one, the grid DP and a
    1000-start multi-start that honour the limits, in one sitting."""
    rows = []
    for pair in LIMITED_PAIRS:
        for task in pair:
            limited = task != pair[0]
            with tempfile.TemporaryDirectory() as tmp:
                wall, run = bb_json(tmp, "run", task)
                opt = run["stages"]["optimize"]
                row = {"task": task, "limited": limited, "bb_s": wall,
                       "classes": run["homotopy_classes"],
                       "unlimited_classes": opt.get("unlimited_classes",
                                                    run["homotopy_classes"]),
                       "promising": run["promising_classes"],
                       "deformed": run["deformed_classes"],
                       "blocks": run["block_deformations"], "best_cost": run["best_cost"],
                       "class": (opt.get("best_unlimited_class") if limited else
                                 run["best_class"]),
                       "gap": run["certificate"]["gap"],
                       "certified": run["certificate"]["certified"]}
                if limited:
                    row["dp_s"], dp = bb_json(tmp, "dp", task, "--steps", "100", "--phi",
                                              "720")
                    row["dp_cost"] = dp["best_cost"]
                    row["multistart_s"], ms = bb_json(tmp, "multistart", task, "--starts",
                                                      str(LIMITED_STARTS))
                    row["multistart_cost"] = ms["best_cost"]
                rows.append(row)
    return rows


def _limited_lines(rows: list[dict]) -> list[str]:
    lines = ["## Joint limits: limited tasks beside the same paths without limits", "",
             "`bb run TASK` (with the certificate); on the limited tasks also `bb dp RUN "
             "--steps 100 --phi 720` and `bb multistart RUN --starts "
             f"{LIMITED_STARTS}`, both inside the limits.", "",
             "| task | classes (unlimited) | promising | deformed | best cost | class | gap | "
             "bb [s] | DP 100×2·720 | multi-start |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cls = " ".join(r["class"]) if r["class"] else "—"
        base = (f"| `{r['task']}` | {r['classes']:,}"
                + (f" ({r['unlimited_classes']:,})" if r["limited"] else "")
                + f" | {r['promising']:,} | {r['deformed']} (+{r['blocks']}) | "
                f"{r['best_cost']:.7f} | {cls} | {100 * r['gap']:.3f} % "
                f"({'certified' if r['certified'] else 'NOT certified'}) | {r['bb_s']:.1f} |")
        if r["limited"]:
            ms = r["multistart_cost"]
            base += (f" {r['dp_cost']:.6f} in {r['dp_s']:.1f} s | "
                     + ("none inside" if ms is None else f"{ms:.6f}") +
                     f" in {r['multistart_s']:.1f} s |")
        else:
            base += " — | — |"
        lines.append(base)
    return lines + [""]


def _kazerounian_lines(k: dict) -> list[str]:
    return [
        "## Kazerounian and Wang's 4R benchmark: bb against the grid DP on its own grid", "",
        "Links 7, 7, 4 and a 1.5 tool, the circle of centre (6, 4) and radius 4 at the constant "
        "orientation −1.0472 rad, 180 waypoints, periodic spline, free ends, the squared "
        "joint-velocity norm with unit weights (the benchmark's obstacle-distance term is a "
        "different objective and is left out).  Its DP samples one redundancy parameter 1440 "
        "times; ours samples the absolute angle φ3 of the wrist's third link 1440 times on "
        "each of the two elbow branches (2,880 states per step, Δφ3 = 0.25°), at the 180 "
        "waypoint times.", "",
        "| method | command | wall time [s] | cost | certified |", "|---|---|---|---|---|",
        f"| bb (all five stages + certificate) | `{k['bb_command']}` | {k['bb_s']:.1f} | "
        f"{k['bb_cost']:.7f} (continuous); {k['bb_cost_on_dp_grid']:.7f} on the DP's 180 "
        f"steps | within {100 * k['gap']:.3f} % of the bound {k['lower_bound']:.7f} "
        f"({k['certified']}) |",
        f"| grid DP, 180 × 2·1440 | `{k['dp_command']}` | {k['dp_s']:.1f} | "
        f"{k['dp_cost']:.7f} (discrete, on its 180 steps) | no (a grid value) |", "",
        f"{k['homotopy_classes']} homotopy classes.  Both paths in the solution space: "
        f"`results/{k['figure']}`.", ""]


if __name__ == "__main__":
    main()
