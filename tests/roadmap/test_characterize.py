"""Step 1 end to end on the shipped tasks: bb-nodes, labels and class counts."""

from __future__ import annotations

import pytest

from pipeline.roadmap import combinatorics as roadmap
from tests.conftest import solution_space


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


@pytest.mark.parametrize("name", ["task3", pytest.param("general", marks=pytest.mark.slow)])
def test_labels_agree_with_every_measured_path(name):
    """Independent check of the A/B naming and end permutations: every Step 2 path whose
    measured crossings (h_A, h_B) occur in Tables 1-2 lands on the end node the labelled
    table says, so only genuine self-motion cycles (|h| ≥ 2) stay unclassified."""
    from tests.conftest import network

    net = network(name)
    assert net.valid_paths()
    for p in net.paths:
        if p.status == "unclassified":
            m = p.measured
            assert max(abs(m.h_A), abs(m.h_B)) >= 2 or abs(m.h_A) + abs(m.h_B) >= 3, m.label


@pytest.mark.slow
def test_labels_agree_on_a_sheet_connected_by_opposite_sides():
    """[1, 1.2, 0.5] on 0.7 < r < 1.7 is labelled by links 1 ∥ 3 (no vertex merge works there,
    and bb refused this arm before): the same independent check of labels and tables as on
    the shipped tasks, and the class count from the tables equals the graph's."""
    from pipeline.model.task import parse_task
    from pipeline.plan.initial_paths import plan_network
    from pipeline.roadmap.characterize import characterize

    task = parse_task({"name": "opposite", "robot": {"links": [1, 1.2, 0.5],
                                                     "weights": [1, 0.6, 0.3]},
                       "path": {"waypoints": [[0.5, 0.1], [1.2, 0.5], [2.05, 0.3]]}})
    space = characterize(task, task.params.roadmap)
    st = space.structure
    assert [s.type_name for s in st.subtasks] == ["S1", "C2", "T1"]
    assert st.subtasks[1].constraint.vertex == 4
    assert roadmap.count_routes(space.graph) == space.homotopy_classes == 6
    net = plan_network(task, space, task.params.plan)
    assert net.valid_paths()
    for p in net.paths:
        if p.status == "unclassified":
            m = p.measured
            assert max(abs(m.h_A), abs(m.h_B)) >= 2 or abs(m.h_A) + abs(m.h_B) >= 3, m.label
