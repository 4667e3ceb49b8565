"""Randomised end-to-end verification: generated tasks of every shape, each run through
``bb run`` (with the certificate) and checked against the task, its boundary condition, the
certified bound and an independent multi-start.

A task is a pure function of (family, seed), so any failure reproduces from the two numbers
(``python -m benchmarks.verify --family open-free --seed 17``).  Families:

* ``open-free``    the paper arm, an open path of 3–6 random waypoints, free ends
* ``open-fixed``   the same paths, start and end configurations fixed (random IK solutions)
* ``closed-free``  a closed loop (periodic spline), free ends
* ``closed-periodic`` the same loops, periodic ends
* ``on-circle``    an open path starting and/or ending exactly on a coregular circle
* ``other-arm``    random non-degenerate link lengths, diagonal or full weight matrices,
                   free or fixed ends

Paths with more than ``MAX_CROSSINGS`` crossings, tangencies or points out of reach are
redrawn (the next sub-seed), so every family spans 0–8 crossings.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FAMILIES = ("open-free", "open-fixed", "closed-free", "closed-periodic", "on-circle",
            "other-arm")
MAX_CROSSINGS = 8
PAPER_LINKS = np.array([6, 5, 4]) / 15
CERTIFY_BUDGET_S = 1e5  # no wall-clock limit in practice: params.certify.max_levels decides
CERTIFY_CELLS = 10**12  # nor a cell budget: the campaign of record ran without one


def _annulus(links: np.ndarray) -> tuple[float, float]:
    from pipeline.roadmap.structure import sheets

    s = sheets(links)
    return s[0].r_lo, s[-1].r_hi


def _coregular_radii(links: np.ndarray) -> list[float]:
    from pipeline.roadmap.structure import coregular_values

    return [c.radius for c in coregular_values(links)]


def _random_links(rng: np.random.Generator) -> np.ndarray:
    """Link lengths summing to 1 whose coregular radii are distinct and away from 0."""
    while True:
        links = rng.dirichlet([4, 4, 4])
        radii = sorted({abs(links[0] + a * links[1] + b * links[2])
                        for a in (-1, 1) for b in (-1, 1)})
        if len(radii) == 4 and min(radii) > 0.05 and min(np.diff(radii)) > 0.05:
            return np.round(links, 4)


def _random_weights(rng: np.random.Generator) -> Any:
    kind = rng.integers(3)
    if kind == 0:
        return "transmission"
    if kind == 1:
        return [float(x) for x in np.round(rng.uniform(0.05, 1.0, 3), 4)]
    A = rng.normal(size=(3, 3))
    W = A @ A.T / 3 + 0.1 * np.eye(3)
    return [[float(x) for x in row] for row in np.round(W, 4)]


def _open_waypoints(rng: np.random.Generator, lo: float, hi: float) -> list[list[float]]:
    n = int(rng.integers(3, 7))
    r = rng.uniform(lo + 0.03 * (hi - lo), hi - 0.03 * (hi - lo), n)
    theta = np.cumsum(rng.uniform(0.2, 1.2, n) * rng.choice([-1, 1]))
    return [[float(a), float(b)] for a, b in np.round(np.c_[r * np.cos(theta),
                                                              r * np.sin(theta)], 4)]


def _closed_waypoints(rng: np.random.Generator, lo: float, hi: float) -> list[list[float]]:
    n = int(rng.integers(6, 10))
    rc = rng.uniform(lo, hi)
    phi = rng.uniform(0, 2 * np.pi)
    centre = rc * np.array([np.cos(phi), np.sin(phi)])
    size = rng.uniform(0.03, 0.45) * (hi - lo)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 2 * np.pi)
    rad = size * rng.uniform(0.6, 1.4, n)
    pts = centre + np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    pts = np.round(pts, 4)
    return [[float(a), float(b)] for a, b in pts] + [[float(pts[0, 0]), float(pts[0, 1])]]


def _random_ik(links: np.ndarray, W: Any, x: np.ndarray, rng: np.random.Generator
               ) -> list[float]:
    """A configuration reaching x (Newton from a random start), rounded then re-projected."""
    from pipeline.kinematics.selfmotion import newton_project
    from pipeline.model.robots import PlanarArm, transmission_weights

    Wm = (transmission_weights(links) if W == "transmission"
          else np.diag(W) if np.ndim(W) == 1 else np.array(W))
    arm = PlanarArm(links, Wm)
    for _ in range(50):
        q0 = rng.uniform(-np.pi, np.pi, 3)
        q, err = newton_project(arm, x[None], q0[None])
        if err[0] < 1e-12:
            return [float(v) for v in q[0]]
    raise RuntimeError("no IK solution found")


def generate(family: str, seed: int, max_crossings: int = MAX_CROSSINGS) -> dict[str, Any]:
    """The task (as a YAML-ready dict) of ``family`` number ``seed``: redrawn with the next
    sub-seed until it loads and crosses at most ``max_crossings`` coregular circles."""
    from pipeline.model.errors import InputError
    from pipeline.model.task import parse_task
    from pipeline.roadmap.structure import analyse

    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")
    for sub in range(1000):
        rng = np.random.default_rng([FAMILIES.index(family), seed, sub])
        raw = _draw(family, rng, seed)
        try:
            task = parse_task(raw, source=f"{family}-{seed}")
            st = analyse(task.path, np.asarray(task.robot.links))
        except InputError:
            continue
        crossings = sum(1 for c in st.crossings if c.direction != 0)
        if crossings <= max_crossings:
            raw["description"] = f"generated: {family} seed {seed} (sub-seed {sub}), " \
                                 f"{crossings} crossings"
            # the certificate stops at its level limit, not at a wall-clock budget, so a
            # verdict depends on (family, seed) alone and not on how loaded the machine is
            raw["params"] = {"certify": {"time_budget_s": CERTIFY_BUDGET_S,
                                         "cell_budget": CERTIFY_CELLS}}
            return raw
    raise RuntimeError(f"no valid task for {family} seed {seed}")


def _draw(family: str, rng: np.random.Generator, seed: int) -> dict[str, Any]:
    links = PAPER_LINKS
    robot: Any = "paper-3r"
    weights: Any = "transmission"
    if family == "other-arm":
        links, weights = _random_links(rng), _random_weights(rng)
        robot = {"links": [float(v) for v in links], "weights": weights}
    lo, hi = _annulus(links)
    raw: dict[str, Any] = {"name": f"{family}-{seed}", "robot": robot}
    if family.startswith("closed"):
        raw["path"] = {"waypoints": _closed_waypoints(rng, lo, hi), "spline": "periodic"}
        raw["boundary"] = "periodic" if family == "closed-periodic" else "free"
        return raw
    wps = _open_waypoints(rng, lo, hi)
    if family == "on-circle":
        radii = _coregular_radii(links)
        for end in ([0], [-1], [0, -1])[int(rng.integers(3))]:
            r = float(rng.choice(radii[1:]))
            a = math.atan2(wps[end][1], wps[end][0])
            wps[end] = [r * math.cos(a), r * math.sin(a)]
    raw["path"] = {"waypoints": wps}
    fixed = family == "open-fixed" or (family == "other-arm" and rng.random() < 0.4)
    if fixed:
        x0, x1 = np.array(wps[0]), np.array(wps[-1])
        raw["boundary"] = {"type": "fixed", "start": _random_ik(links, weights, x0, rng),
                           "end": _random_ik(links, weights, x1, rng)}
    return raw


# -- running and checking one task -----------------------------------------------------------


@dataclass
class Outcome:
    """What one generated task gave and how it was judged."""

    family: str
    seed: int
    crossings: int = 0
    classes: int = 0
    boundary: str = "free"
    verdict: str = "error"  # optimal | repaired | within-gap | gave-up | beaten | wrong | error
    reason: str = ""
    best_cost: float = math.nan
    lower_bound: float = math.nan
    gap: float = math.nan
    multistart_best: float = math.nan
    task_error: float = math.nan
    boundary_error: float = math.nan
    repair_rounds: int = 0
    seconds: float = 0.0
    problems: list[str] = field(default_factory=list)


TASK_TOL = 1e-6  # largest |x(t) − f(q(t))| of the best path on a dense mesh
BC_TOL = 1e-7  # largest end-condition error (rad; velocity: relative)
COST_TOL = 2e-6  # relative: both paths are node-doubled to 1e-6; a multi-start path
# cheaper by more than that beats bb


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def boundary_error(task, q: np.ndarray, qdot: np.ndarray) -> float:
    """How far a sampled path is from meeting the task's boundary condition."""
    b = task.boundary
    if b.kind == "fixed":
        return float(max(np.abs(_wrap(q[0] - np.array(b.start))).max(),
                         np.abs(_wrap(q[-1] - np.array(b.end))).max()))
    if b.kind == "periodic":
        speed = max(float(np.abs(qdot).max()), 1e-12)
        return float(max(np.abs(_wrap(q[-1] - q[0])).max(),
                         np.abs(qdot[-1] - qdot[0]).max() / speed))
    return 0.0


def run_one(family: str, seed: int, workdir: Path, *, starts: int = 20,
            max_crossings: int = MAX_CROSSINGS) -> Outcome:
    """Generate, run ``bb run`` (serial, with the certificate) and a ``starts``-start
    multi-start, and judge the result."""
    import yaml

    from pipeline.model.errors import InputError
    from pipeline.store import analysis, runner, stages

    out = Outcome(family, seed)
    t0 = time.perf_counter()
    try:
        raw = generate(family, seed, max_crossings)
        b = raw.get("boundary", "free")
        out.boundary = b if isinstance(b, str) else "fixed"
        rd = Path(workdir) / f"{family}-{seed}"
        rd.mkdir(parents=True, exist_ok=True)
        task_file = rd.parent / f"{family}-{seed}.yaml"
        task_file.write_text(yaml.safe_dump(raw, sort_keys=False))
        task, rd = stages.resolve_target(task_file, rd)
        for name in runner.STAGES:
            res = runner.run_stage(name, task, rd, jobs=1, executor="serial")
        opt = res.summary
        out.classes = int(opt["homotopy_classes"])
        road = stages.load_solution_space(task, rd)
        out.crossings = sum(1 for c in road.structure.crossings if c.direction != 0)
        cert = runner.run_stage("certify", task, rd).summary
        out.best_cost, out.lower_bound, out.gap = (cert["best_cost"], cert["lower_bound"],
                                                   cert["gap"])
        out.repair_rounds = int(cert["repair_rounds"])
        if math.isfinite(cert["best_cost"]):
            p = analysis.ranked_path(task, rd, 1, 4001)
            out.task_error = float(np.linalg.norm(p["x"] - task.path.x(p["t"]), axis=1).max())
            out.boundary_error = boundary_error(task, p["q"], p["qdot"])
        try:
            runner.run_stage("multistart", task, rd, starts=starts, jobs=1, executor="serial")
            out.multistart_best = polished_multistart_best(task, rd, starts)
        except Exception as exc:  # a refusal is information, not a failure of bb
            out.problems.append(f"multistart: {exc}")
        _judge(out, cert)
    except InputError as exc:  # bb refused, in one line: honest, but no answer
        out.verdict, out.reason = "gave-up", f"refused: {exc}"
    except Exception as exc:
        out.verdict = "error"
        out.reason = f"{type(exc).__name__}: {exc}"
        out.problems.append(traceback.format_exc(limit=4))
    out.seconds = round(time.perf_counter() - t0, 2)
    return out


def polished_multistart_best(task, rd: Path, starts: int) -> float:
    """The multi-start's cheapest optimum, deformed again with Step 3's node-doubling check
    (multi-start optima are not node-doubled, and a spline on too few nodes cuts corners:
    up to ~1e-4 cheaper than the converged path), so it compares with bb's polished best."""
    from pipeline.deform.segments import deform_params
    from pipeline.deform.spline import Problem
    from pipeline.search.optimize import deform_and_measure
    from pipeline.store import records, stages

    optima = records.load(rd, "multistart", starts=starts)[1].optima.paths.deformed()
    ok = [o for o in optima.values() if o.task_error <= 1e-9]
    if not ok:
        return math.inf
    best = min(ok, key=lambda o: o.cost)
    space = stages.load_solution_space(task, rd)
    params = deform_params(task.params.deform)
    d = deform_and_measure(task, space, [(("check",), Problem(best.t, best.q, {},
                                                              task.boundary.kind),
                                          best.cost,
                                          list(range(len(space.structure.subtasks))))],
                           params)[0]
    polished = d.cost if d.task_error <= params.task_tol else math.inf
    return float(polished if math.isfinite(polished) else best.cost)


def _judge(out: Outcome, cert: dict) -> None:
    """Sort an outcome into one verdict; a claim the checks contradict is ``wrong``."""
    feasible = (math.isfinite(out.best_cost) and out.task_error <= TASK_TOL
                and out.boundary_error <= BC_TOL)
    if cert["certified"] and not feasible:
        out.verdict, out.reason = "wrong", (
            f"certified, but the best path misses the task ({out.task_error:.2e}) or its "
            f"boundary condition ({out.boundary_error:.2e})")
        return
    if cert["certified"] and out.multistart_best < out.lower_bound * (1 - 1e-9):
        out.verdict, out.reason = "wrong", (
            f"a multi-start path ({out.multistart_best:.8g}) costs less than the certified "
            f"bound ({out.lower_bound:.8g})")
        return
    if out.multistart_best < out.best_cost * (1 - COST_TOL):
        # bb's path is not the best known; if certified, its claim (within the gap of the
        # optimum) still holds, since the cheaper path is above the certified bound
        excess = out.best_cost / out.multistart_best - 1
        out.verdict = "within-gap" if cert["certified"] else "beaten"
        out.reason = (f"multi-start {out.multistart_best:.8g} < bb {out.best_cost:.8g} "
                      f"(bb {100 * excess:.2g} % above it"
                      + (f", inside the certified gap {100 * out.gap:.3g} %)"
                         if cert["certified"] else ", not certified)"))
        return
    if not feasible:
        out.verdict, out.reason = "gave-up", cert["statement"]
        return
    if cert["certified"]:
        out.verdict = "repaired" if cert["best_source"] == "repair" else "optimal"
        out.reason = cert["statement"]
        return
    last = cert["repair"][-1]["reason"] if cert["repair"] else ""
    out.verdict, out.reason = "gave-up", f"{cert['statement']} ({last})"


def as_row(o: Outcome) -> dict[str, Any]:
    return asdict(o)
