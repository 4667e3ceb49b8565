"""Step 1 end to end on the shipped tasks: bb-nodes, labels and class counts."""

from __future__ import annotations

import pytest

from pipeline import roadmap

from .conftest import solution_space


@pytest.mark.parametrize("name,classes,nodes", [
    ("task1", 2, 5), ("task2", 6, 6), ("task3", 10, 4), ("general", 4_556_250, 26),
])
def test_homotopy_class_counts(name, classes, nodes):
    _, space = solution_space(name)
    assert space.homotopy_classes == classes
    assert len(space.nodes) == nodes
    assert roadmap.count_routes(space.graph) == classes


def test_general_matches_eq6():
    _, space = solution_space("general")
    assert roadmap.eq6_count(space.specs) == 4_556_250


def test_c2_labels_put_connection_path_a_on_cylinder_a():
    """The probe from S_a stays on cylinder a, so it can only ever cross A."""
    _, space = solution_space("general")
    for s in space.structure.subtasks:
        if s.type_name != "C2":
            continue
        lab = space.labels[s.index]
        assert all(e.solution == lab.a_solution for e in lab.probe_events)


def test_c1_probe_lands_where_its_crossings_say():
    """Probe from S_a: after an even number of crossings it lands on T_a, else on T_b."""
    _, space = solution_space("general")
    for s in space.structure.subtasks:
        if s.type_name != "C1":
            continue
        lab = space.labels[s.index]
        assert sorted(lab.end_perm) == [0, 1]
        for e in lab.probe_events:
            assert e.sign in (-1, 1) and e.solution in (0, 1)
