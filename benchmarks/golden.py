"""``make golden``: did a change of code change a result?  Record or check the headline
results of every shipped task against ``benchmarks/golden.json``.

Each task runs from nothing through the command line (``bb run TASK --json``, serial, with
the certificate and no wall-clock budget for it, so the result does not depend on the
machine's load), so the check does not depend on how ``pipeline/`` is laid out inside.
Everything numeric in the JSON is compared (best cost and class, bounds, class counts,
pruning figures, the certificate's bound and gap) except what measures time; floats must
agree to ``--rtol`` (default 1e-12), everything else exactly.

    python -m benchmarks.golden --record          # write benchmarks/golden.json
    python -m benchmarks.golden                   # check; exit 1 and list every difference
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).with_name("golden.json")
TIMING_WORDS = ("time", "elapsed", "seconds")  # keys of wall-clock figures contain one,
TIMING_SUFFIX = "_s"  # or end in this
UNLIMITED_S = 1e5  # the certificate's time budget in the golden runs (see ``pinned``)


def _is_timing(key: str) -> bool:
    return any(w in key for w in TIMING_WORDS) or key.endswith(TIMING_SUFFIX)


def headline(obj: Any) -> Any:
    """The JSON without wall-clock figures (they change every run)."""
    if isinstance(obj, dict):
        return {k: headline(v) for k, v in obj.items() if not _is_timing(k)}
    if isinstance(obj, list):
        return [headline(v) for v in obj]
    return obj


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def differences(old: Any, new: Any, rtol: float, where: str = "") -> list[str]:
    """Every place where ``new`` differs from ``old`` (floats to ``rtol``)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = [f"{where}.{k}: missing" for k in old if k not in new]
        out += [f"{where}.{k}: new" for k in new if k not in old]
        for k in old.keys() & new.keys():
            out += differences(old[k], new[k], rtol, f"{where}.{k}")
        return out
    if isinstance(old, list) and isinstance(new, list):
        if len(old) != len(new):
            return [f"{where}: length {len(old)} -> {len(new)}"]
        return [d for i, (a, b) in enumerate(zip(old, new, strict=True))
                for d in differences(a, b, rtol, f"{where}[{i}]")]
    if _missing(old) and _missing(new):  # NaN (recorded before --json became strict) = null
        return []
    if isinstance(old, float) or isinstance(new, float):
        if isinstance(old, (int, float)) and isinstance(new, (int, float)):
            if math.isclose(old, new, rel_tol=rtol, abs_tol=rtol) or old == new:
                return []
        return [f"{where}: {old!r} -> {new!r}"]
    return [] if old == new else [f"{where}: {old!r} -> {new!r}"]


def pinned(task: Path, tmp: Path) -> Path:
    """The task with the certificate's wall-clock budget lifted: where a certificate stops
    then depends on its level limit alone, not on how loaded the machine is (under load a
    60 s budget can stop a level early and change the repair rounds that follow)."""
    raw = yaml.safe_load(task.read_text())
    raw.setdefault("params", {}).setdefault("certify", {})["time_budget_s"] = UNLIMITED_S
    out = tmp / task.name
    out.write_text(yaml.safe_dump(raw, sort_keys=False))
    return out


def run_task(task: Path) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "bbcli", "run", str(pinned(task, Path(tmp))),
               "--run-dir", str(Path(tmp) / "run"), "--jobs", "1", "--json"]
        out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
    return headline(json.loads(out.stdout))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", action="store_true", help="write the golden file")
    ap.add_argument("--rtol", type=float, default=1e-12)
    ap.add_argument("--tasks", nargs="*", type=Path,
                    default=sorted((ROOT / "tasks").glob("*.yaml")))
    a = ap.parse_args(argv)
    results = {}
    for t in a.tasks:
        print(f"== {t.name}", flush=True)
        results[t.stem] = run_task(t)
    if a.record:
        GOLDEN.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(results)} tasks in {GOLDEN.relative_to(ROOT)}")
        return 0
    golden = json.loads(GOLDEN.read_text())
    found = [f"{name}{d}" for name in results
             for d in differences(golden.get(name, {}), results[name], a.rtol)]
    # a key the recording does not have is a new figure, not a changed result: listed, and
    # recorded by the next --record, but no failure
    added = [d for d in found if d.endswith(": new")]
    bad = [d for d in found if not d.endswith(": new")]
    if added:
        print("new figures (not in the recording, not compared):\n  " + "\n  ".join(added))
    print("\n".join(bad) if bad else f"{len(results)} tasks: every recorded result as "
          f"recorded (rtol {a.rtol:g})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
