"""An unrolled self-motion coordinate u for sub-tasks between coregular values.

Inside a C sub-task the connection paths cut every self-motion manifold into strips (Fig. 6,
7).  Going along +n̂ the order is: strip a, A, strip b, B, strip a, … on the single manifold
of a C1 sub-task, and strip, A, strip, A, … on cylinder a of a C2 sub-task (B on cylinder b).
The coordinate u counts connection paths crossed: its integer part says which strip (and how
many wraps), its fractional part where inside the strip.  C1: u ∈ (0, 1) is strip a, u = 1 is
A, (1, 2) strip b, u = 2 is B, (2, 3) strip a one wrap on, and so on; C2: every integer is a
crossing of the cylinder's connection path.  A class of Tables 1–2 is then a required change
of ⌊u⌋ across the sub-task, which lets Step 2 steer initial paths into any class by guide
configurations placed at interpolated u — a robust version of the intermediate point of
Section 5.3.

Planar 3R only (a :class:`~pipeline.model.robots.PlanarThreeR`): the strips are cut by the
connection paths of Step 1's four-bar structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.kinematics.selfmotion import SelfMotionPath, nearest_on, newton_project, trace_batch
from pipeline.model.robots import Manipulator, PlanarThreeR
from pipeline.model.task import TaskPath
from pipeline.roadmap import homotopy
from pipeline.roadmap.structure import Subtask


@dataclass
class StripFrame:
    """Self-motion loops at guide times of one C sub-task, seeded on connection solutions.

    ``loops[c][i]`` is the loop at ``times[i]`` of cylinder ``c`` (C1: one manifold, c = 0),
    traced along +n̂ from connection solution ``seed[c]``; ``psi_other[i]`` (C1 only) is the arc
    length at which that loop meets the other solution.
    """

    subtask: int
    w: int
    times: np.ndarray
    seed: tuple[int, ...]
    loops: list[list[SelfMotionPath]]
    psi_other: np.ndarray | None

    def to_u(self, robot: Manipulator, i: int, c: int, q: np.ndarray) -> float:
        """u of configuration q (on the loop at times[i] of cylinder c), in [0, 2) or [0, 1)."""
        loop = self.loops[c][i]
        psi, _ = nearest_on(robot, loop, q)
        L = loop.length
        if self.w == 2:
            return psi / L
        pb = self.psi_other[i]
        # loop seeded at A: (0, ψ_B) is strip b (u ∈ (1, 2)), (ψ_B, L) is strip a (u ∈ (0, 1))
        if psi <= pb:
            return 1.0 + psi / pb
        return (psi - pb) / (L - pb)

    def to_q(self, i: int, c: int, u: float) -> np.ndarray:
        """Configuration at coordinate u on the loop at times[i] (covering space)."""
        loop = self.loops[c][i]
        L = loop.length
        if self.w == 2:
            return loop.at(u * L)
        turns, r = divmod(u, 2.0)
        pb = self.psi_other[i]
        psi = pb + r * (L - pb) if r < 1.0 else (r - 1.0) * pb
        return loop.at(psi) + turns * loop.shift


def build_frames(robot: PlanarThreeR, path: TaskPath, subtasks: list[Subtask],
                 a_solution: dict[int, int], n_times: int, step: float) -> dict[int, StripFrame]:
    """Strip frames of every C sub-task at ``n_times`` evenly spaced interior times."""
    rows = []  # (subtask, cylinder, time index, x, seed q, other q)
    times = {}
    for s in subtasks:
        if s.kind != "C":
            continue
        ts = s.t0 + (s.t1 - s.t0) * np.arange(1, n_times + 1) / (n_times + 1)
        times[s.index] = ts
        a = a_solution[s.index]
        seeds = (a,) if s.w == 1 else (a, 1 - a)
        for c, sol in enumerate(seeds):
            for i, t in enumerate(ts):
                x = path.x(t)
                q = homotopy.connection_configurations(robot, s.constraint, x[None], sol)[0]
                other = homotopy.connection_configurations(robot, s.constraint, x[None],
                                                           1 - sol)[0]
                rows.append((s.index, c, i, x, q, other))
    if not rows:
        return {}
    xs = np.array([r[3] for r in rows])
    q0, _ = newton_project(robot, xs, np.array([r[4] for r in rows]))
    traced = trace_batch(robot, xs, q0, robot.null_vector(q0), step=step, close=True)
    frames: dict[int, StripFrame] = {}
    by_index = {s.index: s for s in subtasks}
    for (k, c, i, x, _, other), q_seed, (psi, q, tang, err) in zip(rows, q0, traced,
                                                                  strict=True):
        s = by_index[k]
        fr = frames.get(k)
        if fr is None:
            a = a_solution[k]
            fr = StripFrame(k, s.w, times[k], (a,) if s.w == 1 else (a, 1 - a),
                            [[None] * n_times for _ in range(s.w)],  # type: ignore[list-item]
                            np.zeros(n_times) if s.w == 1 else None)
            frames[k] = fr
        tang[-1] = tang[0]
        loop = SelfMotionPath(t=float(times[k][i]), x=x, psi=psi, q=q, tangent=tang,
                              kind="manifold", shift=q[-1] - q_seed, max_error=err)
        fr.loops[c][i] = loop
        if s.w == 1:
            fr.psi_other[i] = nearest_on(robot, loop, other)[0]
    return frames
