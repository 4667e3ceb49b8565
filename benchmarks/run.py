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


def time_command(args: list[str], repeats: int) -> tuple[float, dict]:
    """Median wall time of ``bb ARGS --json`` in fresh run directories, and its last summary."""
    walls, summary = [], {}
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "bbcli", *args, "--run-dir", tmp, "--json"]
            t0 = time.perf_counter()
            out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
            walls.append(time.perf_counter() - t0)
            summary = json.loads(out.stdout)
    return statistics.median(walls), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="results", type=Path)
    ap.add_argument("--repeats", default=3, type=int)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    calib = calibration_seconds()
    results: dict = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "calibration_s": calib},
        "benchmarks": {},
    }
    wall, summary = time_command(["roadmap", "tasks/general.yaml"], args.repeats)
    results["benchmarks"]["roadmap_general"] = {
        "command": "bb roadmap tasks/general.yaml",
        "wall_s": wall, "stage_s": summary["elapsed_s"], "target_s": 5.0,
        "ratio_to_calibration": wall / calib,
        "homotopy_classes": summary["homotopy_classes"],
    }
    (args.out / "bench.json").write_text(json.dumps(results, indent=2))
    lines = ["# Benchmarks", "", f"Calibration workload: {calib:.3f} s "
             f"(Python {platform.python_version()}, {os.cpu_count()} CPUs)", "",
             "| benchmark | command | wall time [s] | stage time [s] | target [s] | "
             "wall / calibration |", "|---|---|---|---|---|---|"]
    for name, b in results["benchmarks"].items():
        lines.append(f"| {name} | `{b['command']}` | {b['wall_s']:.2f} | {b['stage_s']:.2f} | "
                     f"{b['target_s']:.0f} | {b['ratio_to_calibration']:.1f} |")
    (args.out / "bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
