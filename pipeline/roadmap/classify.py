"""The measured homotopy class of a sub-task joint path (Section 4.2, steps 1–4).

A path over sub-task k is classified by three measurements: the bb-node its start lies on
(nearest self-motion path of layer k, modulo 2π), the bb-node its end lies on (layer k + 1),
and its net signed crossings h_A, h_B of the sub-task's connection paths.  Together they
select at most one edge of the bb-roadmap (Tables 1–2); a combination that is no edge (for
instance a full self-motion cycle, |h| = 2) belongs to no class of the simplified roadmap.

Planar 3R only (:class:`~pipeline.model.robots.PlanarThreeR`): the crossings are measured
against Step 1's connection paths (:mod:`pipeline.roadmap.homotopy`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.kinematics.selfmotion import nearest_on_many
from pipeline.model.robots import PlanarThreeR
from pipeline.roadmap import homotopy
from pipeline.roadmap.characterize import SolutionSpace


@dataclass
class SegmentClass:
    """Measured class of one sub-task path."""

    subtask: int
    start_node: int  # physical index in layer k (−1: not on any bb-node)
    end_node: int
    start_psi: float
    end_psi: float
    h_A: int  # noqa: N815 - the paper's symbols
    h_B: int  # noqa: N815
    edge: int | None  # edge number within the sub-task roadmap, None when no edge matches
    label: str  # the edge's node sequence, or a description of the mismatch
    events: list[homotopy.CrossingEvent] = field(default_factory=list)
    start_distance: float = 0.0
    end_distance: float = 0.0


def locate(robot: PlanarThreeR, space: SolutionSpace, layer: int, q: np.ndarray,
           tol: float) -> tuple[int, float, float]:
    """(node index, ψ on it, distance) of the bb-node of ``layer`` nearest to q, or index −1."""
    best = (-1, 0.0, np.inf)
    for i, node in enumerate(space.layer_nodes(layer)):
        psi, d = nearest_on_many(robot, node, np.asarray(q, dtype=float)[None])
        if d[0] < best[2]:
            best = (i, float(psi[0]), float(d[0]))
    return best if best[2] <= tol else (-1, best[1], best[2])


def classify(robot: PlanarThreeR, space: SolutionSpace, k: int, t: np.ndarray, q: np.ndarray,
             *, q_of_t=None, node_tol: float = 1e-6) -> SegmentClass:
    """Classify the joint path (t, q) over sub-task k."""
    s = space.structure.subtasks[k]
    i0, psi0, d0 = locate(robot, space, k, q[0], node_tol)
    i1, psi1, d1 = locate(robot, space, k + 1, q[-1], node_tol)
    events: list[homotopy.CrossingEvent] = []
    h_A = h_B = 0
    if s.kind == "C":
        events = homotopy.find_crossings(robot, s.constraint, t, q, q_of_t)
        h = homotopy.net_crossings(events)
        a = space.labels[k].a_solution
        h_A, h_B = h[a], h[1 - a]
    edge, label = None, ""
    if i0 < 0 or i1 < 0:
        label = (f"endpoint not on a bb-node (distances {d0:.2e}, {d1:.2e})")
    else:
        for _, v, key, data in space.graph.out_edges((k, i0), keys=True, data=True):
            if v == (k + 1, i1) and data["h_A"] == h_A and data["h_B"] == h_B:
                edge, label = key[1], data["label"]
                break
        else:
            label = f"no class with nodes ({i0}, {i1}) and h = ({h_A}, {h_B})"
    return SegmentClass(k, i0, i1, psi0, psi1, h_A, h_B, edge, label, events, d0, d1)
