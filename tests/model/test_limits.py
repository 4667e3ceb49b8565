"""Joint limits in the task format (issue #12): parsing, validation, the rows on bb's
coordinates (3R, a URDF joint map, a 4R pose task's last joint) and the circular margin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.model.errors import InputError
from pipeline.model.limits import parse_angle
from pipeline.model.task import parse_task

PAPER = [0.4, 1 / 3, 4 / 15]


def _task(limits, **extra):
    raw = {"name": "t", "robot": {"links": PAPER, "limits": limits},
           "path": {"waypoints": [[0.5, 0.2], [0.3, 0.5]]}}
    raw.update(extra)
    return parse_task(raw)


@pytest.mark.parametrize("text, value", [
    ("-5/6 pi", -5 / 6 * math.pi), ("pi/2", math.pi / 2), ("0.5π", 0.5 * math.pi),
    ("-pi", -math.pi), ("2 * pi / 3", 2 * math.pi / 3), ("1.25", 1.25), ("3/4", 0.75),
    (2, 2.0)])
def test_angles_are_numbers_fractions_or_multiples_of_pi(text, value):
    assert parse_angle(text) == pytest.approx(value, rel=1e-15)


def test_rows_bounds_and_the_circular_margin():
    lim = _task([None, ["-5/6 pi", "5/6 pi"], [-1.5, 2.0]]).limits
    assert lim.joints == (1, 2) and lim.rows.tolist() == [[0, 1, 0], [0, 0, 1]]
    q = np.array([[0.0, 2.7, 0.0], [0.0, 0.0, -1.6], [0.0, 0.1, 0.1],
                  [5.0, 2 * np.pi + 0.1, 0.0]])
    m = lim.margin(q)
    assert m[0, 0] == pytest.approx(5 / 6 * np.pi - 2.7)  # 2.7 is past 5π/6 by 0.082
    assert m[1, 1] == pytest.approx(-0.1)
    assert m[2].tolist() == pytest.approx([5 / 6 * np.pi - 0.1, 1.6])
    assert m[3, 0] == pytest.approx(5 / 6 * np.pi - 0.1)  # mod 2π: a turn away is inside
    assert lim.inside(q).tolist() == [False, False, True, True]
    assert lim.worst(q) == pytest.approx((0.1, 1, 2))  # the larger of 0.082 and 0.1


def test_no_limits_means_none_and_keeps_the_hash():
    free = parse_task({"name": "t", "robot": {"links": PAPER},
                       "path": {"waypoints": [[0.5, 0.2], [0.3, 0.5]]}})
    assert _task([None, None, None]).limits is None
    assert _task(None).limits is None
    assert _task(None).hash() == free.hash()
    assert _task([None, [-2, 2], None]).hash() != free.hash()


@pytest.mark.parametrize("limits, field, words", [
    ([[-1, 1]], "robot.limits", "3 entries"),
    ("wide", "robot.limits", "one entry per joint"),
    ([None, [1, -1], None], "robot.limits[1]", "lo < hi"),
    ([None, [-4, 4], None], "robot.limits[1]", "use null"),
    ([None, [-1], None], "robot.limits[1]", "[lo, hi]"),
    ([None, [-1, "big"], None], "robot.limits[1]", "hi: expected an angle"),
    ([None, [-1, ".inf"], None], "robot.limits[1]", "finite"),
])
def test_bad_limits_name_the_field(limits, field, words):
    with pytest.raises(InputError) as err:
        _task(limits)
    assert err.value.field == field and words in err.value.message


def test_a_fixed_end_outside_the_limits_says_which_joint_and_when():
    from pipeline.model.robots import PlanarArm

    arm = PlanarArm(np.array(PAPER))
    q0, q1 = np.array([0.3, 1.2, 0.9]), np.array([0.9, 0.8, -0.6])
    boundary = {"type": "fixed", "start": q0.tolist(), "end": q1.tolist()}
    path = {"waypoints": [arm.fk(q0).tolist(), arm.fk(q1).tolist()]}
    base = {"name": "t", "path": path, "boundary": boundary}
    ok = parse_task({**base, "robot": {"links": PAPER, "limits": [None, [0, 2], [-1, 1]]}})
    assert ok.limits.inside(np.array([q0, q1])).all()
    with pytest.raises(InputError) as err:
        parse_task({**base, "robot": {"links": PAPER, "limits": [None, [0, 2], [-0.5, 1]]}})
    assert err.value.field == "boundary.end" and "t=1" in err.value.message
    assert "robot.limits[2]" in err.value.message


def test_a_pose_tasks_last_joint_is_a_row_on_the_wrist_coordinates():
    raw = {"name": "p", "robot": {"links": [0.4, 0.35, 0.25, 0.1],
                                  "limits": [None, None, None, [-1, 1]]},
           "path": {"waypoints": [[0.5, 0.2], [0.3, 0.5]], "orientation": 0.7}}
    lim = parse_task(raw).limits
    assert lim.rows.tolist() == [[-1, -1, -1]]
    q = np.array([[0.2, 0.3, 0.1], [0.2, 0.3, -0.9]])  # q4 = 0.7 − Σq = 0.1 and 1.1
    assert lim.inside(q).tolist() == [True, False]
    assert lim.margin(q)[:, 0] == pytest.approx([0.9, -0.1])


def test_a_joint_map_turns_the_robots_limits_into_bbs_angles():
    raw = {"name": "j", "robot": {"links": PAPER, "limits": [[0, 1], None, None],
                                  "joints": {"offsets": [0.5, 0, 0], "signs": [-1, 1, 1]}},
           "path": {"waypoints": [[0.5, 0.2], [0.3, 0.5]]}}
    lim = parse_task(raw).limits
    # θ = −(q − 0.5) ∈ [0, 1] ⇔ q ∈ [−0.5, 0.5]
    assert lim.lo.tolist() == pytest.approx([-0.5]) and lim.hi.tolist() == pytest.approx([0.5])


def test_a_fixed_end_a_whole_turn_away_is_inside_as_it_is_without_limits():
    """Fixed ends hold modulo 2π, and so do the limits: q3 − 2π of an end inside is inside."""
    from pipeline.model.robots import PlanarArm

    arm = PlanarArm(np.array(PAPER))
    q0, q1 = np.array([0.3, 1.2, 0.9]), np.array([0.9, 0.8, -0.6])
    path = {"waypoints": [arm.fk(q0).tolist(), arm.fk(q1).tolist()]}
    shifted = (q1 - np.array([0, 0, 2 * np.pi])).tolist()
    task = parse_task({"name": "t", "path": path, "robot": {"links": PAPER,
                                                            "limits": [None, [0, 2], [-1, 1]]},
                       "boundary": {"type": "fixed", "start": q0.tolist(), "end": shifted}})
    assert task.limits.inside(np.array([task.boundary.end])).all()
