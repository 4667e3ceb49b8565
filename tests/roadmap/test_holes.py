"""Step 1 with joint limits (issue #12): the limited self-motion set, its limit events and the
class count of the roadmap of arcs, against a brute-force enumeration on a finer grid."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics.selfmotion import analytic_configurations
from pipeline.model.task import parse_task
from pipeline.roadmap.holes import count_classes, fiber, limited_structure, overlap

PAPER = [6 / 15, 5 / 15, 4 / 15]
SWEEP = [[0.55, 0.1], [0.2, 0.45], [-0.3, 0.35], [-0.5, -0.1]]


def _task(limits, waypoints=SWEEP, **extra):
    return parse_task({"name": "t", "robot": {"links": PAPER, "limits": limits},
                       "path": {"waypoints": waypoints}, **extra})


def brute_force_classes(task, *, samples: int = 1500, steps: int = 3000,
                        boundary: str = "free") -> int:
    """Sequences of components over a uniform fine (t, φ3) grid: components of every time
    slice, joined slice to slice where they share a feasible grid node; no event location,
    no bisection.  With arcs only, the routes through the slices are the classes."""
    links, lim, path = task.robot.links, task.limits, task.path
    times = np.linspace(0, 1, steps + 1)
    first = prev = fiber(links, lim, path.x(0.0), 0.0, samples)
    assert not prev.closed.any()
    v = np.eye(prev.count, dtype=object) if boundary == "periodic" else \
        np.ones((1, prev.count), dtype=object)
    for t in times[1:]:
        f = fiber(links, lim, path.x(float(t)), float(t), samples)
        assert not f.closed.any()
        v = v @ (overlap(prev, f) > 0).astype(object)
        prev = f
    if boundary == "periodic":
        back = overlap(prev, first) > 0
        return int(sum(v[a, b] for a in range(first.count) for b in np.flatnonzero(back[:, a])))
    return int(v.sum())


@pytest.mark.parametrize("limits", [
    [None, ["-5/6 pi", "5/6 pi"], ["-5/6 pi", "5/6 pi"]],
    [[-1, 2], [-2, 2], [-2, 2]],
    [None, [-2.2, 2.2], [-1.2, 1.9]],
    [[-0.4, 2.6], [-2.5, 2.5], [-2.5, 2.5]],
])
def test_class_count_matches_brute_force_enumeration(limits):
    task = _task(limits)
    s = limited_structure(task.robot.links, task.limits, task.path)
    assert s.regime == "arcs"
    assert count_classes(s) == brute_force_classes(task) > 0


def test_a_closed_path_counts_arcs_that_come_back_to_themselves():
    loop = [[0.5, 0.0], [0.1, 0.45], [-0.4, 0.1], [0.05, -0.4], [0.5, 0.0]]
    task = _task([None, ["-5/6 pi", "5/6 pi"], ["-2/3 pi", "2/3 pi"]], loop)
    s = limited_structure(task.robot.links, task.limits, task.path)
    assert s.regime == "arcs"
    n = count_classes(s, boundary="periodic")
    assert n == brute_force_classes(task, boundary="periodic")
    assert n <= count_classes(s)  # each closed route is one of the free routes


def test_a_fixed_start_keeps_the_routes_from_its_own_arc():
    task = _task([None, ["-5/6 pi", "5/6 pi"], ["-5/6 pi", "5/6 pi"]])
    s = limited_structure(task.robot.links, task.limits, task.path)
    free = count_classes(s)
    starts = s.chain[0]  # the fiber at t = 0
    per_arc = []
    for c in range(starts.count):
        b, i = np.argwhere(starts.label == c)[starts.size[c] // 2]
        q = analytic_configurations(task.robot.links, task.path.x(0.0),
                                    np.array([2 * np.pi * i / s.samples]))[0, b]
        per_arc.append(count_classes(s, boundary="fixed", start=q))
    assert sum(per_arc) == free and all(n > 0 for n in per_arc)


def test_limits_that_touch_nothing_leave_the_unlimited_problem():
    near = [[0.7, 0.2], [0.5, 0.5], [0.2, 0.7]]  # near the outer boundary: q2, q3 stay small
    task = _task([None, [-2.5, 2.5], [-2.5, 2.5]], near)
    s = limited_structure(task.robot.links, task.limits, task.path)
    assert s.regime == "unbound" and s.min_slack > 0
    tight = _task([None, [-2.5, 2.5], [-0.3, 0.3]], near)
    assert limited_structure(tight.robot.links, tight.limits, tight.path).regime != "unbound"


def test_events_are_located_to_the_tolerance_and_name_the_limit():
    task = _task([None, ["-5/6 pi", "5/6 pi"], ["-5/6 pi", "5/6 pi"]])
    s = limited_structure(task.robot.links, task.limits, task.path, t_tol=1e-7)
    assert [e.kind for e in s.events] == ["split", "merge"]
    for e in s.events:
        assert e.after.t - e.before.t <= 1e-7
        assert e.joint in (1, 2)
        # the event is real: the fibers a little way either side differ in arc count
        lo = fiber(task.robot.links, task.limits, task.path.x(e.t - 1e-3), e.t - 1e-3, 1024)
        hi = fiber(task.robot.links, task.limits, task.path.x(e.t + 1e-3), e.t + 1e-3, 1024)
        assert lo.count != hi.count


def test_a_whole_circle_inside_the_limits_is_reported_as_mixed():
    task = _task([None, [0.1, 2.8], None])  # elbow-up only: some manifolds stay whole
    s = limited_structure(task.robot.links, task.limits, task.path)
    assert s.regime == "mixed" and s.closed_at is not None
