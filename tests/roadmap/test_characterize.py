"""Step 1 end to end on the shipped tasks: bb-nodes, labels and class counts."""

from __future__ import annotations

import pytest

from pipeline.roadmap import combinatorics as roadmap

from ..conftest import solution_space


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
    c2 = [s for s in space.structure.subtasks if s.type_name == "C2"]
    assert len(c2) == 6
    for s in c2:
        lab = space.labels[s.index]
        assert all(e.solution == lab.a_solution for e in lab.probe_events)


@pytest.mark.parametrize("name", ["task3", "general"])
def test_labels_agree_with_every_measured_path(name):
    """Independent check of the A/B naming and end permutations: every Step 2 path whose
    measured crossings (h_A, h_B) occur in Tables 1-2 lands on the end node the labelled
    table says, so only genuine self-motion cycles (|h| ≥ 2) stay unclassified."""
    from ..conftest import network

    net = network(name)
    assert net.valid_paths()
    for p in net.paths:
        if p.status == "unclassified":
            m = p.measured
            assert max(abs(m.h_A), abs(m.h_B)) >= 2 or abs(m.h_A) + abs(m.h_B) >= 3, m.label
