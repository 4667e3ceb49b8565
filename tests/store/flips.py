"""Byte-flip campaigns on artifacts, judged in a subprocess (for tests/store/test_corruption.py).

A flip is (file, offset, xor mask).  The worker (:func:`serve`, a separate interpreter: HDF5
runs in C, and a crash inside it must not take pytest along) flips one byte of a copy at a
time and judges the copy as ``bb status`` and ``bb run`` do (``artifacts.examine``, the core
of ``runner.freshness``):

* detected: refused with a reason (stale: ``bb run`` recomputes it);
* harmless: accepted, and every dataset and attribute decodes bit-identical to the
  original (:func:`decoded`, written independently of the digest's code);
* undetected: accepted with other content, or not decodable after all;
* error: a reader raised something other than an ArtifactError;
* crash / hang: the worker died or went silent during the flip (it is restarted after it).

Only h5py, numpy and the store are imported here, so the worker starts quickly.
"""

from __future__ import annotations

import gc
import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
STALL_S = 60.0  # a flip the worker is silent on this long is a hang


def _decoded(v: Any) -> Any:
    if isinstance(v, str | bytes):
        return (type(v).__name__, v)
    a = np.asarray(v)
    if a.dtype.kind == "O":
        return ("objects", a.shape, tuple(_decoded(x) for x in a.ravel()))
    return (a.dtype.str, str(a.dtype.descr), a.shape, a.tobytes())


def decoded(path: Path) -> dict[str, Any]:
    """Every object of an HDF5 file: its kind, values and attributes."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        items: list[tuple[str, Any]] = [("/", f)]
        f.visititems(lambda name, obj: items.append((name, obj)))
        for name, obj in items:
            attrs = {k: _decoded(obj.attrs[k]) for k in obj.attrs}
            data = _decoded(obj[()]) if isinstance(obj, h5py.Dataset) else None
            out[name] = (type(obj).__name__, data, attrs)
    return out


def flips_for(size: int, n: int, seed: int) -> list[tuple[int, int]]:
    """About n (offset, xor mask) pairs: n // 2 at seeded random offsets, and a sweep of
    every k-th byte across the whole file with the other half (random nonzero masks)."""
    rng = np.random.default_rng(seed)
    half = max(n // 2, 1)
    offsets = [*rng.integers(0, size, half), *range(0, size, max(size // half, 1))]
    masks = rng.integers(1, 256, len(offsets))
    return [(int(o), int(m)) for o, m in zip(offsets, masks, strict=True)]


# -- the worker ----------------------------------------------------------------------------------


def _judge(path: Path, cls: type, prov: Any, original: dict[str, Any]) -> tuple[str, str]:
    from pipeline.store import artifacts

    try:
        _, reason = artifacts.examine(path, prov, cls)
    except Exception as exc:  # noqa: BLE001 - the thing under test
        return "error", f"{type(exc).__name__}: {exc}"
    if reason is not None:
        return "detected", reason
    try:
        same = decoded(path) == original
    except Exception as exc:  # noqa: BLE001
        return "undetected", f"accepted, but does not decode: {type(exc).__name__}: {exc}"
    return ("harmless", "") if same else ("undetected", "accepted with other content")


def serve() -> None:
    """Read one JSON job from stdin (files: [[path, stage, record class]], flips: [[file
    index, offset, mask]], scratch: a directory); print a start line before each flip and
    its outcome after, flushed, so the parent knows which flip a crash or hang hit."""
    from pipeline.store import artifacts
    from pipeline.store import records as R

    job = json.loads(sys.stdin.read())
    scratch = Path(job["scratch"])
    setup: dict[int, tuple] = {}
    for i, (k, offset, mask) in enumerate(job["flips"]):
        if k not in setup:
            path, stage, cls = job["files"][k]
            info = artifacts.open_info(path, stage)
            prov = artifacts.Provenance(stage, info.task_hash, info.params_hash,
                                        info.upstream_hash, info.code_hash)
            setup = {k: (Path(path).read_bytes(), getattr(R, cls), prov, decoded(Path(path)),
                         scratch / Path(path).name)}
        raw, cls, prov, original, copy = setup[k]
        print(json.dumps({"start": i}), flush=True)
        b = bytearray(raw)
        b[offset] ^= mask
        copy.write_bytes(b)
        outcome, detail = _judge(copy, cls, prov, original)
        gc.collect()  # a crash while HDF5 objects are freed belongs to this flip too
        print(json.dumps({"i": i, "outcome": outcome, "detail": detail[:300]}), flush=True)


def _pump(stream: Any, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)
    out.put("")  # end of output


def campaign(files: list[tuple[Path, str, str]], flips: list[tuple[int, int, int]],
             scratch: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """The outcome of every flip (file index, offset, mask) of ``files`` ((path, stage,
    record class name)), in order, and the incidents of the workers between flips (a
    nonzero exit status after a flip's outcome, e.g. a crash while cleaning up)."""
    results: list[dict[str, Any]] = []
    incidents: list[str] = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = "from tests.store.flips import serve; serve()"
    while len(results) < len(flips):
        todo = flips[len(results):]
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        proc.stdin.write(json.dumps({"files": [[str(p), s, c] for p, s, c in files],
                                     "flips": todo, "scratch": str(scratch)}))
        proc.stdin.close()
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
        started, before = None, len(results)
        while True:
            try:
                line = lines.get(timeout=STALL_S)
                hung = False
            except queue.Empty:
                line, hung = "", True
                proc.kill()
            if not line:  # the worker ended, died or stalled
                status = proc.wait()
                if started is not None:
                    k, offset, mask = todo[started]
                    results.append({"file": k, "offset": offset, "mask": mask,
                                    "outcome": "hang" if hung else "crash",
                                    "detail": f"worker exit status {status}"})
                elif len(results) == before:  # died before its first flip
                    raise RuntimeError(f"the flip worker failed (exit status {status})")
                elif status != 0:
                    incidents.append(f"worker exit status {status} after flip "
                                     f"{len(results) - 1}: {results[-1]}")
                break
            msg = json.loads(line)
            if "start" in msg:
                started = msg["start"]
                continue
            k, offset, mask = todo[msg["i"]]
            results.append({"file": k, "offset": offset, "mask": mask,
                            "outcome": msg["outcome"], "detail": msg["detail"]})
            started = None
    return results, incidents
