"""Coregular values, W-sheets, crossings and connection constraints (Sections 4, 7.1)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.kinematics.selfmotion import numeric_manifolds
from pipeline.model.errors import InputError
from pipeline.model.robots import PAPER_LINKS, PlanarArm
from pipeline.model.task import TaskPath, load_task
from pipeline.roadmap.structure import (
    analyse,
    bounding_values,
    coincident_radii,
    connection_constraint,
    coregular_values,
    grashof_manifolds,
    sheet_of,
    sheets,
    singular_configuration,
)
from tests.conftest import task_file

PAPER = np.array(PAPER_LINKS)
OTHER_LINKS = [np.array([0.45, 0.35, 0.20]), np.array([0.20, 0.35, 0.45]),
               np.array([0.60, 0.25, 0.15])]


def test_paper_coregular_radii_and_sheets():
    radii = [c.radius for c in coregular_values(PAPER)]
    assert np.allclose(radii, [1 / 5, 1 / 3, 7 / 15], atol=1e-15)
    sh = sheets(PAPER)
    assert [s.manifolds for s in sh] == [2, 1, 2, 1]  # W-sheets 1..4 of Fig. 10
    assert sh[0].r_lo == 0.0 and sh[-1].r_hi == pytest.approx(1.0)


def test_singular_configurations_are_singular_and_on_their_circle():
    arm = PlanarArm(PAPER)
    for c in coregular_values(PAPER):
        for theta in (-2.0, 0.3, 1.7):
            q = singular_configuration(c, theta)
            x = arm.fk(q)
            assert np.linalg.norm(x) == pytest.approx(c.radius, abs=1e-14)
            assert np.arctan2(x[1], x[0]) == pytest.approx(theta, abs=1e-12)
            assert arm.manipulability(q) < 1e-12


def test_paper_singular_configurations_match_section_71():
    # q = [q1, π, 0] at 1/5, [q1, π, π] at 1/3, [q1, 0, π] at 7/15 (mod 2π).
    expected = [(np.pi, 0.0), (np.pi, np.pi), (0.0, np.pi)]
    for c, (q2, q3) in zip(coregular_values(PAPER), expected, strict=True):
        q = singular_configuration(c, 0.4)
        assert np.allclose(np.cos(q[1:]), np.cos([q2, q3]), atol=1e-12)


@pytest.mark.parametrize("links", [PAPER, *OTHER_LINKS], ids=["paper", "a", "b", "c"])
def test_manifold_counts_agree_with_numerical_tracing(links):
    """Grashof counts against sampling + Newton IK + tracing + component counting."""
    arm = PlanarArm(links)
    rng = np.random.default_rng(7)
    for sh in sheets(links):
        r = 0.5 * (sh.r_lo + sh.r_hi)
        x = r * np.array([np.cos(0.7), np.sin(0.7)])
        found = numeric_manifolds(arm, x, rng, samples=48)
        assert len(found) == sh.manifolds == grashof_manifolds(r, links), (links, r)


@pytest.mark.parametrize("links", [[0.5, 0.3, 0.2], [0.2, 0.5, 0.3], [0.3, 0.2, 0.5]])
def test_a_coregular_radius_at_the_origin_bounds_the_innermost_sheet(links):
    """l1 = l2 + l3 (and its permutations): the origin is singular, not a crossing.  Sheets
    from r = 0, counts confirmed by tracing near r = 0 and mid-sheet, and a path that passes
    through the base is refused."""
    links = np.array(links)
    arm = PlanarArm(links)
    rng = np.random.default_rng(3)
    cv = coregular_values(links)
    sh = sheets(links)
    assert sh[0].r_lo == 0.0 and all(c.radius > 0.1 for c in cv)
    for s in sh:
        for r in s.r_lo + (s.r_hi - s.r_lo) * np.array([0.02, 0.5] if s.index else [0.02]):
            x = r * np.array([np.cos(-2.1), np.sin(-2.1)])
            assert len(numeric_manifolds(arm, x, rng, samples=48)) == s.manifolds, (links, r)
        if bounding_values(s, cv):
            connection_constraint(links, s, bounding_values(s, cv))
    with pytest.raises(InputError, match="passes through the base"):
        analyse(TaskPath(np.array([[0.3, 0.1], [1e-7, 0.0], [-0.3, 0.1]])), links)


def test_counts_alternate_across_coregular_radii():
    for links in [PAPER, *OTHER_LINKS]:
        counts = [s.manifolds for s in sheets(links)]
        assert all(a != b for a, b in zip(counts[:-1], counts[1:], strict=True)), counts


def test_paper_connection_constraints_match_section_72():
    sh = sheets(PAPER)
    cv = coregular_values(PAPER)
    text = [connection_constraint(PAPER, s, bounding_values(s, cv)) for s in sh]
    # inside 1/5: base, joint 2 and end effector collinear (link 1 pointing away)
    assert (text[0].vertex, text[0].orientation) == (0, 1)
    assert (text[1].vertex, text[1].orientation) == (1, -1)  # 1/5..1/3: q2 = π
    assert (text[2].vertex, text[2].orientation) == (2, -1)  # 1/3..7/15: q3 = π
    assert (text[3].vertex, text[3].orientation) == (0, -1)  # outside 7/15: link 1 toward x
    assert text[1].describe() == "q2 = π" and text[2].describe() == "q3 = π"


@pytest.mark.parametrize("links", OTHER_LINKS, ids=["a", "b", "c"])
def test_general_rule_finds_a_constraint_for_every_sheet(links):
    cv = coregular_values(links)
    for s in sheets(links):
        if bounding_values(s, cv):
            connection_constraint(links, s, bounding_values(s, cv))


def test_opposite_sides_connect_the_sheets_no_vertex_merge_can():
    """[0.65, 0.76, 0.59] on 0.7 < r < 0.82 (and [7, 7.01, 4], the Kazerounian wrist made
    generic, on 4.01 < r < 10.01): no two adjacent sides keep one orientation at both circles,
    links 1 and 3 do (antiparallel at both)."""
    for links, lo in (([0.65, 0.76, 0.59], 0.7), ([7, 7.01, 4], 4.01)):
        links = np.array(links)
        cv = coregular_values(links)
        sheet = next(s for s in sheets(links) if abs(s.r_lo - lo) < 1e-9)
        c = connection_constraint(links, sheet, bounding_values(sheet, cv))
        assert (c.vertex, c.orientation) == (4, -1)
        assert c.describe() == "link 1 ∥ link 3 (opposite direction)"


def test_a_sheet_without_connection_paths_is_an_input_error(monkeypatch):
    """No candidate valid (forced here: none of 3,000 random arms has such a sheet now)."""
    from pipeline.roadmap import structure

    monkeypatch.setattr(structure, "_triangle_valid", lambda *a: False)
    links = np.array([0.65, 0.76, 0.59])
    cv = coregular_values(links)
    sheet = next(s for s in sheets(links) if abs(s.r_lo - 0.7) < 1e-9)
    with pytest.raises(InputError) as info:
        connection_constraint(links, sheet, bounding_values(sheet, cv))
    assert info.value.field == "robot.links" and "no reduced mechanism" in info.value.message
    assert "0.7 < r < 0.82" in info.value.message


def test_every_sheet_of_random_arms_has_connection_paths_that_reach_its_circles():
    """300 random generic arms: every sheet on a coregular circle gets a reduced mechanism whose
    two closed-form solutions meet the task, hold the constraint, are mirror images (opposite
    triangle orientations) and close in on the singular configuration at each circle."""
    from pipeline.kinematics.selfmotion import torus_distance
    from pipeline.roadmap import homotopy

    rng = np.random.default_rng(11)
    used, arms = set(), 0
    while arms < 300:
        links = rng.uniform(0.2, 1.0, 3)
        try:
            cv = coregular_values(links)
        except InputError:
            continue
        arms += 1
        arm = PlanarArm(links, np.eye(3))
        for sheet in sheets(links):
            bounding = bounding_values(sheet, cv)
            if not bounding:
                continue
            c = connection_constraint(links, sheet, bounding)
            used.add(c.vertex)
            width = sheet.r_hi - sheet.r_lo
            r = sheet.r_lo + width * np.array([1e-10, 0.3, 0.7, 1 - 1e-10])
            theta = rng.uniform(-np.pi, np.pi, r.size)
            x = np.stack([r * np.cos(theta), r * np.sin(theta)], -1)
            q0, q1 = (homotopy.connection_configurations(arm, c, x, k) for k in (0, 1))
            for q in (q0, q1):
                assert np.abs(arm.fk(q) - x).max() < 1e-9
                g = np.abs(homotopy.constraint_value(arm, c, q[1:3]))
                assert g.max() < 1e-12  # (square-root conditioned at the ends)
                assert homotopy.constraint_alignment(arm, c, q[1:3]).min() > 1 - 1e-12
            assert (homotopy.triangle_orientation(arm, c, q0[1:3]) > 0).all()
            assert (homotopy.triangle_orientation(arm, c, q1[1:3]) < 0).all()
            for i, radius in ((0, sheet.r_lo), (3, sheet.r_hi)):
                ends = [v for v in bounding if abs(v.radius - radius) < 1e-12]
                if ends:
                    q_s = singular_configuration(ends[0], theta[i])
                    assert torus_distance(arm, q0[i], q_s) < 1e-3
                    assert torus_distance(arm, q1[i], q_s) < 1e-3
    assert 4 in used  # the opposite pair is needed, not only available


def _across(d: float) -> TaskPath:
    """A short path across the circle r = d."""
    return TaskPath(np.array([[0.8 * d, 0.1 * d], [1.0 * d, 0.3 * d], [1.2 * d, 0.2 * d]]))


def test_a_double_radius_is_one_double_crossing_and_a_triple_one_is_refused():
    """[0.4, 0.3, 0.3] has two coregular radii at 0.4 (l2 = l3): a path across r = 0.4 meets
    them as one double crossing (both values, w the same on both sides); a path that ends on
    it is refused, and so is one across the triple radius of [2, 2, 2]."""
    links = np.array([0.4, 0.3, 0.3])
    cv = coregular_values(links)
    assert [round(c.radius, 12) for c in cv] == [0.2, 0.4, 0.4]
    sh = sheets(links)
    assert [s.manifolds for s in sh] == [2, 1, 1]
    assert np.allclose([(s.r_lo, s.r_hi) for s in sh], [(0.0, 0.2), (0.2, 0.4), (0.4, 1.0)])
    st = analyse(_across(0.4), links)
    (c,) = st.crossings
    assert c.double and {c.coregular, c.partner} == {1, 2} and c.direction == 1
    assert [s.type_name for s in st.subtasks] == ["S1", "T1"]
    assert st.subtasks[0].end_anchor in (1, 2) and st.subtasks[1].start_anchor in (1, 2)
    ends_on = TaskPath(np.array([[0.3, 0.1], [0.35, 0.2], [0.4, 0.0]]))
    with pytest.raises(InputError, match="path.waypoints: the path ends on r = 0.4, where "
                       "these links put two coregular radii"):
        analyse(ends_on, links)
    with pytest.raises(InputError, match="three coregular radii at r = 2 .* meets it at t="):
        analyse(_across(2.0), np.array([2.0, 2.0, 2.0]))
    st = analyse(TaskPath(np.array([[0.15, 0.05], [0.25, 0.1], [0.33, 0.1]])), links)
    assert [c.radius for c in st.crossings] == pytest.approx([0.2])
    assert not st.crossings[0].double


def test_the_kazerounian_wrist_crosses_its_double_radius_twice():
    """docs/double-bifurcation-design.md §2: links [7, 7, 4] on the benchmark's wrist circle
    cross r = 10 and the double r = 4 twice each, S1 C2 C2 C2 T1 with w 1 2 2 2 1.  The
    outer sheet's connection paths keep link 1 ∥ link 3 (v4−) and end at the anchor B, the
    inner sheet's keep joint 2, base and end effector collinear (v0−) and end at A; v3
    (q3 = π), whose merged side vanishes at r = 4, is rejected."""
    from pipeline.roadmap.structure import ConnectionConstraint

    task = load_task(task_file("examples/kazerounian"))
    links = np.array(task.robot.links, float)
    st = analyse(task.path, links)
    assert [c.radius for c in st.crossings] == pytest.approx([10, 4, 4, 10])
    assert [c.double for c in st.crossings] == [False, True, True, False]
    assert [s.type_name for s in st.subtasks] == ["S1", "C2", "C2", "C2", "T1"]
    a, b = (k for k, c in enumerate(st.coregular) if c.signs in ((1, -1, 1), (-1, 1, 1)))
    assert st.coregular[a].signs == (1, -1, 1)  # A: l1 − l2 + l3; B: −l1 + l2 + l3
    outer, inner = ConnectionConstraint(4, -1), ConnectionConstraint(0, -1)
    assert [s.constraint for s in st.subtasks[1:4]] == [outer, inner, outer]
    assert (st.subtasks[1].end_anchor, st.subtasks[2].start_anchor, st.subtasks[2].end_anchor,
            st.subtasks[3].start_anchor) == (b, a, a, b)
    inner_sheet = sheets(links)[0]
    with pytest.raises(InputError, match="no reduced mechanism"):  # {A, B}: only v3, rejected
        connection_constraint(links, inner_sheet, (st.coregular[a], st.coregular[b]))


@pytest.mark.parametrize("links", [[7, 7, 4], [4, 4, 7], [0.4, 0.3, 0.3], [0.3, 0.4, 0.4],
                                   [1, 2, 1], [2, 1, 2]])
def test_every_sheet_beside_a_double_radius_has_point_ended_connection_paths(links):
    """Each sheet that a double radius bounds gets a reduced mechanism for its anchor (and
    the far value): its triangle is proper inside the sheet and keeps a merged side at the
    end radii, so every connection path ends at the anchor's singular configuration."""
    from pipeline.roadmap.structure import _triangle_sides, sheet_bounding

    links = np.array(links, float)
    cv = coregular_values(links)
    (d,) = coincident_radii(cv)
    for sheet in sheets(links):
        if d not in (sheet.r_lo, sheet.r_hi) or not any(
                r in (sheet.r_lo, sheet.r_hi) for r in [c.radius for c in cv]):
            continue
        bounding = sheet_bounding(links, sheet, cv)
        assert sum(abs(c.radius - d) < 1e-9 for c in bounding) == 1  # the anchor only
        c = connection_constraint(links, sheet, bounding)
        merged = _triangle_sides(links, c.vertex, c.orientation,
                                 np.array([v.radius for v in bounding]))[0]
        assert np.all(merged > 1e-6)


def test_crossings_are_exact_roots_of_the_radius():
    task = load_task(task_file("general"))
    st = analyse(task.path, task.robot.links)
    assert len(st.crossings) == 12
    for c in st.crossings:
        assert task.path.radius(c.t) == pytest.approx(c.radius, abs=1e-13)
    assert [s.type_name for s in st.subtasks] == (
        ["S1"] + ["C2", "C1"] * 5 + ["C2", "T1"])


def test_crossings_found_between_dense_extrema():
    """A wiggly path crossing the same circle many times: every crossing found, in order."""
    t = np.linspace(0, 1, 15)
    r = 7 / 15 + 0.05 * np.where(np.arange(15) % 2 == 0, 1, -1)
    wp = np.stack([r * np.cos(t), r * np.sin(t)], axis=1)
    path = TaskPath(wp)
    st = analyse(path, PAPER)
    dense = np.linspace(0, 1, 200001)
    sign = np.sign(path.radius(dense) - 7 / 15)
    expected = int(np.count_nonzero(sign[1:] != sign[:-1]))
    assert len(st.crossings) == expected >= 14
    assert all(a.t < b.t for a, b in zip(st.crossings[:-1], st.crossings[1:], strict=True))


@pytest.mark.parametrize("name,types", [
    ("task1", ["S1", "T2"]), ("task2", ["S1", "C2", "T1"]), ("task3", ["C1"]),
])
def test_shipped_task_structures(name, types):
    task = load_task(task_file(name))
    st = analyse(task.path, task.robot.links)
    assert [s.type_name for s in st.subtasks] == types


@pytest.mark.parametrize("links", [[2, 2, 2], [0.5, 0.5, 0.5]])
def test_the_refusal_of_a_triple_radius_suggests_links_that_work(links):
    """A suggestion in an error must work: on the same path, the suggested links are planned."""
    import re

    links = np.array(links, float)
    (d,) = coincident_radii(coregular_values(links))
    with pytest.raises(InputError) as info:
        analyse(_across(d), links)
    assert "keep the path off" in info.value.message
    m = re.search(r"e\.g\. links \[([^\]]+)\]", info.value.message)
    assert m, info.value.message
    suggested = np.array([float(v) for v in m.group(1).split(",")])
    assert np.abs(suggested / links - 1).max() <= 0.05
    assert not coincident_radii(coregular_values(suggested))
    st = analyse(_across(d), suggested)  # the same path, now planned
    assert st.crossings
    cv = coregular_values(suggested)
    for sheet in sheets(suggested):  # and every sheet of the suggestion can be labelled
        if bounding_values(sheet, cv):
            connection_constraint(suggested, sheet, bounding_values(sheet, cv))


@pytest.mark.parametrize("links,below,above", [([7, 7, 4], 2, 2), ([2, 2, 2], 2, 1),
                                               ([0.4, 0.3, 0.3], 1, 1), ([1, 2, 1], 1, 1)])
def test_counts_beside_a_coinciding_radius_by_numerical_tracing(links, below, above):
    """Degenerate link sets, counted without the Grashof rule just below and just above the
    coinciding radius (the count need not alternate there: [7, 7, 4] keeps two manifolds, its
    two bifurcations at r = 4 reconnecting them): sampling + Newton IK + tracing, as above."""
    links = np.array(links, float)
    arm = PlanarArm(links, np.eye(3))  # (the count does not depend on W; the trace step does)
    (d,) = coincident_radii(coregular_values(links))
    counts = []
    for r in (d * (1 - 1e-2), d * (1 + 1e-2)):
        x = r * np.array([np.cos(0.4), np.sin(0.4)])
        counts.append(len(numeric_manifolds(arm, x, np.random.default_rng(5), samples=48)))
        assert counts[-1] == sheet_of(r, sheets(links)).manifolds
    assert counts == [below, above]


def test_a_suggestion_is_checked_against_the_path_it_is_for():
    """The line x = 2 is tangent to the triple radius r = 2 of [2, 2, 2]: the error gives the
    t and a nearby arm that plans this very path.  At a double radius a tangent path is
    refused like at any coregular circle (x = 4 for [7, 7, 4]), and the line x = 3.965,
    which crosses r = 4 twice, is two double crossings."""
    import re

    path = TaskPath(np.array([[2.0, -1.0], [2.0, 0.0], [2.0, 1.0]]))
    with pytest.raises(InputError) as info:
        analyse(path, np.array([2.0, 2.0, 2.0]))
    assert "touches it near t=0.5" in info.value.message
    m = re.search(r"e\.g\. links \[([^\]]+)\]", info.value.message)
    analyse(path, np.array([float(v) for v in m.group(1).split(",")]))  # planned
    links = np.array([7.0, 7.0, 4.0])
    path = TaskPath(np.array([[4.0, -2.0], [4.0, 0.0], [4.0, 2.0]]))  # tangent to r = 4
    with pytest.raises(InputError, match="path.waypoints: the path touches the coregular "
                       "circle r=4 tangentially .* near t=0.5000"):
        analyse(path, links)
    path = TaskPath(np.array([[3.965, -2.0], [3.965, 0.0], [3.965, 2.0]]))
    st = analyse(path, links)
    assert [c.double for c in st.crossings] == [True, True]
    assert [s.type_name for s in st.subtasks] == ["S2", "C2", "T2"]
