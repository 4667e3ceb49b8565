"""One deformation of a complete general.yaml path (≥ 200 nodes) and its planner time.

The complete initial path is the instantaneous resolution (q̇_N = 0, eq. 2) from a start
configuration over the whole task (what the multi-start method of Section 7.3 deforms).  Its
nodes at the 12 coregular instants are held on the bifurcation branches it crosses there.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.deform.spline import DeformParams, NodeBranch, deform
from pipeline.kinematics.jointpath import hermite
from pipeline.kinematics.planner import qdot, resolve
from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.task import load_task
from pipeline.roadmap.characterize import characterize
from pipeline.roadmap.classify import locate


def run(task_file: str = "tasks/general.yaml", nodes: int = 241) -> dict:
    task = load_task(task_file)
    space = characterize(task, task.params.roadmap)
    robot, path = task.robot, task.path
    q0 = analytic_configurations(robot.links, path.x(0.0), np.array([0.5]))[0, 0]
    t0 = time.perf_counter()
    res = resolve(robot, path, q0, 0.0, 1.0, steps=2000, singular_threshold=0.0)
    plan_s = time.perf_counter() - t0
    t, q = res.t[0], res.q[0]
    v = qdot(robot, path, q, t)
    crossings = space.layer_times[1:-1]
    ts = np.unique(np.concatenate([np.linspace(0, 1, nodes - len(crossings)), crossings]))
    qs = hermite(t, q, v)(ts)
    branches = {}
    for layer, tc in enumerate(crossings, start=1):
        i = int(np.argmin(np.abs(ts - tc)))
        node, _, _ = locate(robot, space, layer, qs[i], 1e-2)
        branches[i] = NodeBranch(space.nodes[(layer, max(node, 0))])
    t0 = time.perf_counter()
    out = deform(robot, path, ts, qs, branches=branches, params=DeformParams())
    deform_s = time.perf_counter() - t0
    return {"nodes_initial": int(len(ts)), "nodes_final": int(len(out.t)),
            "initial_cost": float(
                np.trapezoid(0.5 * np.einsum("ni,ij,nj->n", v, robot.W, v), t)),
            "deformed_cost": out.cost, "deform_s": deform_s, "planner_s": plan_s,
            "ratio_deform_to_planner": deform_s / plan_s, "target_s": 2.0,
            "converged": bool(out.converged), "eq14": out.task_error}


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
