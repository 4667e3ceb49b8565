"""Fixed-step RK4 + Newton projection versus scipy's solve_ivp for eq. (2).

Both integrate the instantaneous resolution q̇ = J†ẋ over the whole general task from the
same start configurations; reported: wall time and the task error before projection (how far
the integrator drifts off f(q) = x(t)) and after it.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from pipeline.kinematics.planner import qdot, resolve
from pipeline.kinematics.selfmotion import analytic_configurations, newton_project
from pipeline.model.task import load_task


def compare(task_file: str = "tasks/general.yaml", starts: int = 8, steps: int = 2000) -> dict:
    task = load_task(task_file)
    robot, path = task.robot, task.path
    phi = np.linspace(-np.pi, np.pi, 4 * starts, endpoint=False)
    seeds = analytic_configurations(robot.links, path.x(0.0), phi).reshape(-1, 3)
    seeds = seeds[~np.isnan(seeds[:, 0])][:starts]
    out = {}
    t0 = time.perf_counter()
    res = resolve(robot, path, seeds, 0.0, 1.0, steps=steps, singular_threshold=0.0)
    out["rk4_projection"] = {"wall_s": time.perf_counter() - t0, "steps": steps,
                             "paths": len(seeds),
                             "task_error_after_projection": float(res.task_error.max())}
    t0 = time.perf_counter()
    drift, after, nfev = 0.0, 0.0, 0
    grid = np.linspace(0.0, 1.0, steps + 1)
    for q0 in seeds:
        sol = solve_ivp(lambda t, q: qdot(robot, path, q[None], np.array([t]))[0], (0.0, 1.0),
                        q0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=grid)
        nfev += sol.nfev
        q = sol.y.T
        drift = max(drift, float(np.linalg.norm(robot.fk(q) - path.x(sol.t), axis=1).max()))
        qp, err = newton_project(robot, path.x(sol.t), q)
        after = max(after, float(err.max()))
    out["solve_ivp_dop853"] = {"wall_s": time.perf_counter() - t0, "rtol": 1e-10,
                               "atol": 1e-12, "paths": len(seeds), "evaluations": nfev,
                               "task_error_before_projection": drift,
                               "task_error_after_projection": after}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(compare(), indent=2))
