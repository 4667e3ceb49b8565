"""Figures of a run directory (matplotlib, Agg): each function writes PNG and PDF."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.kinematics.selfmotion import analytic_configurations  # noqa: E402
from pipeline.model import units  # noqa: E402
from pipeline.model.errors import InputError  # noqa: E402
from pipeline.model.task import Task  # noqa: E402
from pipeline.store import (
    analysis,  # noqa: E402
    artifacts,
    records,
    runner,
    stages,
)

FIGURES = ("cost-rate", "arm", "pruning", "solution-space", "solution-space-3d", "roadmap",
           "certificate", "animation")


def _save(fig, out: Path) -> list[Path]:
    """PNG and PDF of ``fig``, each written to a temporary name and renamed into place (a
    failed write leaves no half a figure)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    try:
        for p in paths:
            tmp = p.with_name(f".{p.stem}.tmp{p.suffix}")
            try:
                fig.savefig(tmp, dpi=150, bbox_inches="tight", format=p.suffix[1:])
                tmp.replace(p)
            finally:
                tmp.unlink(missing_ok=True)
    finally:
        plt.close(fig)
    return paths


def _multistart_best(task: Task, rd: Path):
    """The best multi-start path of the largest multistart-N.h5 in the run directory."""
    files = sorted(rd.glob("multistart-*.h5"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        return None
    info, rec = records.load_file(files[-1], "multistart")
    paths = rec.optima.paths
    if not len(paths):
        return None
    best = paths.deformed()[paths.key(0)]
    return {"label": f"multi-start best ({info.summary['starts']} starts)",
            **stages.sampled_path(task, best.spline(), (0.0, 1.0), 2001),
            "cost": units.cost(best.cost, task.duration)}


def _dp_best(task: Task, rd: Path):
    """The grid DP's best path of the finest dp-STEPSxPHI.h5 in the run directory."""
    def size(p: Path) -> int:
        steps, phi = p.stem.split("-")[1].split("x")
        return int(steps) * int(phi)

    files = sorted(rd.glob("dp-*x*.h5"), key=size)
    if not files:
        return None
    info, rec = records.load_file(files[-1], "dp")
    steps, phi = files[-1].stem.split("-")[1].split("x")
    return {"label": f"grid DP best ({steps} steps × 2·{phi} states, discrete)",
            "t": rec.path.t, "q": rec.path.q,
            "cost": units.cost(info.summary["best_cost"], task.duration)}


def _bb_best(task: Task, rd: Path):
    """The best path, over normalised t, with its cost for the task's duration (as every
    figure quotes costs)."""
    d = analysis.ranked_path(task, rd, 1, 2001)
    return {"label": "bb best", **d, "cost": units.cost(d["cost"], task.duration)}


def cost_rate(task: Task, rd: Path, out: Path) -> list[Path]:
    """Fig. 15: the cost rate ½ q̇ᵀWq̇ of the best bb path (and the best multi-start path)."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    D = task.duration
    for path, style in ((_bb_best(task, rd), "-"), (_multistart_best(task, rd), "--")):
        if path is None:
            continue
        ax.plot(path["t"] * D, path["cost_rate"] / D**2, style,
                label=f"{path['label']}: G = {path['cost']:.4f}")
    for tc in records.load(rd, "roadmap")[1].structure.crossing_t:
        ax.axvline(tc * D, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel(f"time [s] (the task takes {D:g} s)")
    ax.set_ylabel("cost rate ½ q̇ᵀ W q̇  [per s]")
    ax.set_title(f"{task.name}: cost rate along the path (grey: coregular crossings)")
    ax.legend()
    return _save(fig, out)


def arm(task: Task, rd: Path, out: Path, frames: int = 13) -> list[Path]:
    """Fig. 14: stroboscopic pictures of the arm on the best bb and multi-start paths."""
    paths = [p for p in (_bb_best(task, rd), _multistart_best(task, rd)) if p is not None]
    fig, axes = plt.subplots(1, len(paths), figsize=(5.5 * len(paths), 5), squeeze=False)
    from bbcli.animation import arm_points, tool_path

    xs = tool_path(task, np.linspace(0, 1, 400))  # a pose task: its tool path, four links
    for ax, p in zip(axes[0], paths, strict=True):
        idx = np.linspace(0, len(p["t"]) - 1, frames).astype(int)
        cmap = plt.get_cmap("viridis")
        for n, pts in enumerate(arm_points(task, p["q"][idx], p["t"][idx])):
            ax.plot(pts[:, 0], pts[:, 1], "-o", color=cmap(n / max(frames - 1, 1)), ms=2.5,
                    lw=1.2, alpha=0.85)
        ax.plot(xs[:, 0], xs[:, 1], "k--", lw=1, label="task path")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{p['label']}\nG = {p['cost']:.4f} (colour: time from 0 to "
                     f"{task.duration:g} s)")
        ax.legend(loc="lower left")
    return _save(fig, out)


def pruning(task: Task, rd: Path, out: Path) -> list[Path]:
    """The search: lower bounds of the classes it took, in order, against the upper bound."""
    rec = records.load(rd, "optimize")[1]
    s = rec.search
    per_s = 1.0 / task.duration  # costs are stored for t ∈ [0, 1]
    fig, ax = plt.subplots(figsize=(8, 4))
    n = np.arange(1, len(s.lower_bound) + 1)
    ax.plot(n, s.subtask_lower_bound * per_s, ".", ms=3, color="0.6",
            label="sub-task bound (the paper's)")
    ax.plot(n, s.lower_bound * per_s, ".", ms=4, label="block-tightened bound (used)")
    d = rec.deformed
    done = {d.key(i)[1:]: float(d.cost[i]) * per_s for i in range(len(d))
            if d.kind[i] == "class"}
    got = [(i + 1, done[tuple(int(e) for e in c)]) for i, c in enumerate(s.class_)
           if tuple(int(e) for e in c) in done]
    if got:
        ax.plot(*zip(*got, strict=True), "x", ms=4, color="C4",
                label="cost of the deformed class")
    ranked = len(rec.ranking)
    first, stop = s.first_upper_bound * per_s, s.stop_bound * per_s
    ax.axhline(first, color="C3", ls=":", label=f"first upper bound {first:.4f}")
    seeded = float(s.upper_bounds[0]) * per_s if len(s.upper_bounds) else first
    if seeded < first:  # the grid DP's path (params.optimize.seed_steps) was cheaper
        ax.axhline(seeded, color="C3", ls="-.", label=f"with the DP seed {seeded:.4f}")
    if rec.best is not None:
        ax.axhline(rec.best.cost * per_s, color="C2",
                   label=f"best cost {rec.best.cost * per_s:.4f}")
    ax.axhline(stop, color="C1", ls="--", label=f"next bound (search stops) {stop:.4f}")
    ax.set_xlabel("classes in the order of the search")
    ax.set_ylabel("cost G")
    ax.set_title(f"{task.name}: ordered search ({len(n)} classes taken, "
                 f"{ranked} ranked)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, out)


def solution_space(task: Task, rd: Path, out: Path, times: int = 240) -> list[Path]:
    """Figs. 11–13 (top view): the self-motion set over t, as the absolute angle φ3 of link 3
    of every solution (both elbow branches), with the best path drawn in (and the best
    multi-start and grid-DP paths when their artifacts are in the run directory).  With joint
    limits: :func:`limited_solution_space`."""
    if task.limits is not None:
        return limited_solution_space(task, rd, out, times)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ts = np.linspace(0, 1, times)
    phi = np.linspace(-np.pi, np.pi, 721)
    feasible = np.array([~np.isnan(analytic_configurations(task.robot.links, task.path.x(t),
                                                           phi)[:, 0, 0]) for t in ts])
    ax.imshow(feasible.T, origin="lower", aspect="auto", extent=(0, 1, -np.pi, np.pi),
              cmap="Greys", vmin=0, vmax=3, interpolation="nearest")
    space = records.load(rd, "roadmap")[1]

    def wrapped_line(t, phi3, **kw):
        ph = np.angle(np.exp(1j * phi3))
        jumps = np.flatnonzero(np.abs(np.diff(ph)) > np.pi) + 1
        for n, seg in enumerate(np.split(np.arange(len(ph)), jumps)):
            ax.plot(t[seg], ph[seg], **(kw if n == 0 else {k: v for k, v in kw.items()
                                                           if k != "label"}))

    # coregular self-motions (the bb-nodes at crossing instants) and connection paths
    crossings = space.structure.crossing_t
    for node in space.nodes.rows():
        if 0 < int(node["layer"]) < len(crossings) + 1:
            ax.plot(np.full(len(node["q"]), float(node["t"])),
                    np.angle(np.exp(1j * node["q"].sum(axis=1))), ".", ms=1.5, color="C0")
    for i, sol in enumerate(space.connections.rows()):
        wrapped_line(sol["t"], sol["q"].sum(axis=1), color="C3", lw=1,
                     label="connection paths" if i == 0 else None)
    ms = _multistart_best(task, rd)
    if ms is not None:
        wrapped_line(ms["t"], ms["q"].sum(axis=1), color="C1", lw=1.5, ls="--",
                     label=f"{ms['label']} (G = {ms['cost']:.4f})")
    dp = _dp_best(task, rd)
    if dp is not None:
        wrapped_line(dp["t"], dp["q"].sum(axis=1), color="C2", lw=1.5, ls=":", marker=".",
                     ms=3, label=f"{dp['label']} (G = {dp['cost']:.4f})")
    best = _bb_best(task, rd)
    wrapped_line(best["t"], best["q"].sum(axis=1), color="k", lw=2,
                 label=f"bb best path (G = {best['cost']:.4f})")
    ax.plot([], [], "s", color="0.75", label="reachable φ3 (two elbow solutions each)")
    ax.plot([], [], ".", color="C0", label="coregular self-motions (bb-nodes)")
    for tc in crossings:
        ax.axvline(tc, color="0.5", lw=0.6)
    ax.set_xlabel("normalised time t = time / duration (vertical lines: coregular crossings, "
                  "where the bb-node self-motions sit)")
    ax.set_ylabel("absolute angle of link 3, φ3 [rad]")
    ax.set_ylim(-np.pi, np.pi)
    ax.set_title(f"{task.name}: RIK solution space, top view (white: holes of the self-motion "
                 "set)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return _save(fig, out)


def limited_solution_space(task: Task, rd: Path, out: Path, times: int = 240) -> list[Path]:
    """The self-motion set over t with the holes the joint limits cut: one panel per elbow
    branch (φ3 of link 3 against t), grey where a configuration is inside the limits, red
    where it exists but a limit forbids it, white where none exists; the limit events as
    vertical lines, and the best paths (bb's, and the multi-start's and grid DP's when their
    artifacts are there) on the panel of the branch they are on."""
    from pipeline.roadmap.holes import analyse_limits

    ts = np.linspace(0, 1, times)
    phi = np.linspace(-np.pi, np.pi, 721)
    lim = task.limits
    Q = np.array([analytic_configurations(task.robot.links, task.path.x(t), phi) for t in ts])
    reach = ~np.isnan(Q[..., 0])  # (T, Φ, 2)
    inside = np.zeros_like(reach)
    tq = np.broadcast_to(ts[:, None, None], reach.shape)
    inside[reach] = lim.inside(Q[reach], tq[reach])
    image = np.where(inside, 1, np.where(reach, 2, 0))  # 0 none, 1 inside, 2 forbidden
    cmap = matplotlib.colors.ListedColormap(["white", "0.72", "#f4a6a6"])
    fig, axes = plt.subplots(2, 1, figsize=(12, 6.5), sharex=True)
    s = analyse_limits(task.robot.links, lim, task.path)
    paths = [p for p in (_multistart_best(task, rd), _dp_best(task, rd)) if p is not None]
    styles = [dict(color="C1", lw=1.5, ls="--"), dict(color="C2", lw=1.5, ls=":")]
    best = _bb_best(task, rd)
    for b, ax in enumerate(axes):
        ax.imshow(image[:, :, b].T, origin="lower", aspect="auto", extent=(0, 1, -np.pi, np.pi),
                  cmap=cmap, vmin=0, vmax=2, interpolation="nearest")
        for e in s.events:
            ax.axvline(e.t, color="C0", lw=0.6)
        for p, st in zip(paths, styles, strict=False):
            _branch_line(ax, p, b, label=f"{p['label']} (G = {p['cost']:.4f})", **st)
        _branch_line(ax, best, b, label=f"bb best path (G = {best['cost']:.4f})", color="k",
                     lw=2)
        ax.set_ylim(-np.pi, np.pi)
        ax.set_ylabel(f"φ3 [rad], elbow {'q2 ≥ 0' if b == 0 else 'q2 < 0'}")
    axes[0].plot([], [], "s", color="0.72", label="inside the joint limits")
    axes[0].plot([], [], "s", color="#f4a6a6", label="cut out by a joint limit (a hole)")
    axes[0].plot([], [], "-", color="C0", lw=0.6, label="limit events")
    handles, labels = axes[0].get_legend_handles_labels()
    seen = dict(zip(labels, handles, strict=True))
    axes[0].legend(seen.values(), seen.keys(), loc="upper left", bbox_to_anchor=(1.01, 1.0),
                   fontsize=8)
    joints = ", ".join(lim.text(j) for j in lim.joints)
    axes[0].set_title(f"{task.name}: RIK solution space with joint limits ({joints})",
                      fontsize=10)
    axes[1].set_xlabel("normalised time t = time / duration")
    fig.tight_layout()
    return _save(fig, out)


def _branch_line(ax, p: dict, branch: int, **kw) -> None:
    """A path's φ3 on the panel of one elbow branch: only where it is on that branch."""
    ph = np.angle(np.exp(1j * p["q"].sum(axis=1)))
    on = (np.sin(p["q"][:, 1]) >= 0) == (branch == 0)
    ph = np.where(on, ph, np.nan)
    ph[1:][np.abs(np.diff(ph)) > np.pi] = np.nan  # no line across the ±π seam
    ax.plot(p["t"], ph, **kw)


def solution_space_3d(task: Task, rd: Path, out: Path, times: int = 80) -> list[Path]:
    """Figs. 11–13 (3-D): the self-motion set over t on a cylinder (angle φ3 of link 3 around,
    t along the axis); holes are where no solution exists; the best path drawn in."""
    fig = plt.figure(figsize=(9, 5))
    ax = fig.add_subplot(projection="3d")
    ts = np.linspace(0, 1, times)
    phi = np.linspace(-np.pi, np.pi, 361)
    for t in ts:
        ok = ~np.isnan(analytic_configurations(task.robot.links, task.path.x(t), phi)[:, 0, 0])
        ax.scatter(np.full(ok.sum(), t), np.cos(phi[ok]), np.sin(phi[ok]), s=0.3, c="0.6",
                   alpha=0.4, depthshade=False)
    best = _bb_best(task, rd)
    ph = best["q"].sum(axis=1)
    ax.plot(best["t"], np.cos(ph), np.sin(ph), "k-", lw=2,
            label=f"bb best path (G = {best['cost']:.4f})")
    ax.set_xlabel("t")
    ax.set_ylabel("cos φ3")
    ax.set_zlabel("sin φ3")
    ax.view_init(elev=20, azim=-60)
    ax.set_title(f"{task.name}: RIK solution space (φ3 around the cylinder; gaps: holes)")
    ax.legend(loc="upper left")
    return _save(fig, out)


def roadmap(task: Task, rd: Path, out: Path) -> list[Path]:
    """Figs. 5 and 8: the bb-roadmap, layers left to right, edges coloured by the sub-task
    homotopy optimal cost (Step 3), the best class drawn thick."""
    e = records.load(rd, "roadmap")[1].bb_roadmap
    best = stages.best_costs(records.load(rd, "deform")[1])
    best_class = None
    if artifacts.stage_path(rd, "optimize").exists():
        opt = records.load(rd, "optimize")[1].best
        best_class = None if opt is None else [int(x) for x in opt.class_]
    K = int(e.subtask.max()) + 1
    us, vs = e.u[:, -1], e.v[:, -1]  # (layer, index) -> index
    n_nodes = {}
    for k, u, v in zip(e.subtask, us, vs, strict=True):
        n_nodes[k] = max(n_nodes.get(k, 0), int(u) + 1)
        n_nodes[k + 1] = max(n_nodes.get(k + 1, 0), int(v) + 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * K), 4))
    costs = np.array([best.get((int(k), int(n)), np.inf)
                      for k, n in zip(e.subtask, e.number, strict=True)])
    finite = costs[np.isfinite(costs)]
    norm = matplotlib.colors.LogNorm(vmin=max(finite.min(), 1e-6), vmax=finite.max())
    cmap = plt.get_cmap("plasma")
    count: dict = {}

    def y(layer: int, i: int) -> float:
        return i - (n_nodes[layer] - 1) / 2

    for k, n, u, v, c in zip(e.subtask, e.number, us, vs, costs, strict=True):
        key = (int(k), int(u), int(v))
        m = count.get(key, 0)
        count[key] = m + 1
        bend = 0.12 * (m - 2)  # spread parallel edges
        xs = np.linspace(k, k + 1, 30)
        ys = np.interp(xs, [k, k + 1], [y(k, int(u)), y(k + 1, int(v))]) + bend * np.sin(
            np.pi * (xs - k))
        thick = best_class is not None and best_class[int(k)] == int(n)
        ax.plot(xs, ys, color="k" if thick else cmap(norm(c)) if np.isfinite(c) else "0.8",
                lw=3 if thick else 0.8, zorder=3 if thick else 1)
    for layer, n in n_nodes.items():
        for i in range(n):
            ax.plot(layer, y(layer, i), "o", color="white", mec="k", ms=7, zorder=4)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="sub-task homotopy optimal cost (log)")
    ax.set_xticks(range(K + 1))
    ax.set_xlabel("layer (coregular instant; 0 and last: task ends)")
    ax.set_yticks([])
    ax.set_title(f"{task.name}: bb-roadmap ({len(costs)} sub-task classes; thick: best class)")
    return _save(fig, out)


def certificate(task: Task, rd: Path, out: Path) -> list[Path]:
    """The certificate: the gap level by level, and the tube — where a path cheaper than the
    best one could still be — around the best path (absolute angle of link 3 over t)."""
    info, rec = records.load(rd, "certify")
    s, lv, tube, grid = info.summary, rec.levels, rec.tube, rec.grid
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [1, 2]})
    gap = (s["best_cost"] - lv.certified) / s["best_cost"]
    ok = gap > 0
    ax.semilogy(lv.elapsed_s[ok], 100 * gap[ok], "o-")
    for x, y, kind, steps in zip(lv.elapsed_s[ok], 100 * gap[ok], np.asarray(lv.kind)[ok],
                                 lv.steps[ok], strict=True):
        ax.annotate(f"{kind[0]}{steps}", (x, y), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.axhline(100 * s["gap_target"], color="C3", ls=":", label="target")
    ax.set_xlabel("compute time [s]  (levels: i initial, s cells split, t time grid refined; "
                  "steps)")
    ax.set_ylabel("gap (best − bound)/best [%]")
    low, high = (units.cost(s[k], task.duration) for k in ("lower_bound", "best_cost"))
    ax.set_title(f"bound {low:.6g} ≤ G* ≤ {high:.6g}", fontsize=10)
    ax.legend(fontsize=8)
    t = grid.t[tube.time_index]
    centre = 0.5 * (tube.start + tube.end)
    through = tube.come_m + tube.go_m - np.abs(tube.come_g + tube.go_g)
    slack = np.clip((s["best_cost"] - through) / s["best_cost"], 0, None)
    sc = bx.scatter(t, np.angle(np.exp(1j * centre[:, 2])), c=100 * slack, s=2, cmap="viridis",
                    vmin=0, vmax=max(100 * s["gap"], 1e-3), rasterized=True)
    fig.colorbar(sc, ax=bx, label="room below the best cost [%]")
    best = _bb_best(task, rd)
    phi3 = np.angle(np.exp(1j * best["q"].sum(axis=1)))
    jumps = np.flatnonzero(np.abs(np.diff(phi3)) > np.pi)
    for seg_t, seg_p in zip(np.split(best["t"], jumps + 1), np.split(phi3, jumps + 1),
                            strict=True):
        bx.plot(seg_t, seg_p, color="C3", lw=1)
    bx.plot([], [], color="C3", label="bb best path")
    bx.set_xlabel("normalised time t = time / duration")
    bx.set_ylabel("absolute angle of link 3 [rad]")
    verdict = {True: "only the best path's basin", False: "more than the best path's basin",
               None: ""}[s["tube_contains_only_best"]]
    bx.set_title(f"{task.name}: the tube (every cheaper path stays inside) — {verdict}",
                 fontsize=10)
    bx.legend(fontsize=8, loc="upper right")
    return _save(fig, out)


def animation(task: Task, rd: Path, out: Path) -> list[Path]:
    """The arm following the task (bbcli.animation): GIF, MP4 with ffmpeg, a PNG frame."""
    from bbcli.animation import animation as animate

    paths = [p for p in (_bb_best(task, rd), _multistart_best(task, rd)) if p is not None]
    return animate(task, paths, records.load(rd, "roadmap")[1].structure.crossing_t, out)


def plot(task: Task, rd: Path, figure: str, out_dir: Path | None = None) -> list[Path]:
    fns = {"cost-rate": cost_rate, "arm": arm, "pruning": pruning,
           "solution-space": solution_space, "solution-space-3d": solution_space_3d,
           "roadmap": roadmap, "certificate": certificate, "animation": animation}
    if figure not in fns:
        raise InputError("--figure", f"must be one of {', '.join(FIGURES)}, got {figure!r}")
    need = ("roadmap" if figure.startswith("solution-space") else "deform"
            if figure == "roadmap" else "certify" if figure == "certificate" else "optimize")
    if not artifacts.stage_path(rd, need).exists():
        raise InputError(str(artifacts.stage_path(rd, need)),
                         f"missing: the {figure} figure needs `bb {need}` first (or `bb run`)")
    if figure.startswith("solution-space") and not artifacts.stage_path(rd, "optimize").exists():
        raise InputError(str(artifacts.stage_path(rd, "optimize")),
                         "missing: the solution-space figure draws the best path; run `bb run`")
    # every figure but the roadmap draws Step 5's results: they must be this task's
    runner.require_fresh("deform" if figure == "roadmap" else "optimize", task, rd)
    if figure == "certificate":
        analysis.require_current_certificate(rd)
    return fns[figure](task, rd, (out_dir or rd / "figures") / figure)
