"""Step 1 across a double coregular radius (two values coincide, e.g. l1 = l2; issue #11,
docs/double-bifurcation-design.md): its four edge nodes, their lobes, the 216 classes of the
Kazerounian wrist, the stored roadmap, and Step 2's paths filed in the classes they were
planned for."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.model.task import load_task, parse_task
from pipeline.plan.initial_paths import plan_network
from pipeline.roadmap.characterize import characterize
from pipeline.roadmap.classify import locate
from pipeline.store import runner
from pipeline.store.stages import load_solution_space
from tests.conftest import task_file

_KAZ: list = []


def _kazerounian():
    """Step 1 of the Kazerounian benchmark (wrist links [7, 7, 4]), once per session."""
    if not _KAZ:
        task = load_task(task_file("examples/kazerounian"))
        _KAZ.extend([task, characterize(task, task.params.roadmap)])
    return _KAZ


def test_the_kazerounian_wrist_has_216_classes_and_four_edge_nodes_per_double_crossing():
    """S1 C2 C2 C2 T1: 216 = 1·2·6·6·3·1 classes (§2).  Each double crossing's layer is its four
    edges from one singular configuration to the other, on the task to 1e-10, and each edge's
    midpoint is located on that very edge (the edges are distinct bb-nodes)."""
    task, space = _kazerounian()
    assert space.homotopy_classes == 216
    assert [s.type_name for s in space.structure.subtasks] == ["S1", "C2", "C2", "C2", "T1"]
    assert max(p.max_error for p in space.nodes.values()) <= 1e-10
    robot = task.robot
    for layer in (2, 3):  # the two double crossings
        edges = space.layer_nodes(layer)
        assert len(edges) == 4
        for i, e in enumerate(edges):
            x = task.path.x(space.layer_times[layer])
            assert np.abs(robot.fk(e.q) - x).max() < 1e-10
            node, _, dist = locate(robot, space, layer, e.at(0.5 * e.length), 1e-6)
            assert (node, dist < 1e-8) == (i, True)
    labels = space.labels
    assert [labels[k].start_lobes is not None for k in range(5)] == [False, False, True, True,
                                                                     False]
    assert [labels[k].end_lobes is not None for k in range(5)] == [False, True, True, False,
                                                                   False]
    for k in (1, 2):  # each lobe is two edges
        assert sorted(labels[k].end_lobes) == [0, 0, 1, 1]


def test_the_stored_roadmap_rebuilds_the_same_classes(tmp_path):
    """roadmap.h5 keeps the lobe maps: the loaded solution space has the same labels, the same
    bb-roadmap and the same class count as the computed one."""
    task, space = _kazerounian()
    rd = tmp_path / "kaz"
    runner.run_stage("roadmap", task, rd, jobs=1, executor="serial")
    loaded = load_solution_space(task, rd)
    assert loaded.homotopy_classes == space.homotopy_classes == 216
    for k, lab in space.labels.items():
        got = loaded.labels[k]
        assert (got.a_solution, got.end_perm, got.start_lobes, got.end_lobes) == (
            lab.a_solution, lab.end_perm, lab.start_lobes, lab.end_lobes)
    edges = {(u, v, key, d["label"]) for u, v, key, d in space.graph.edges(keys=True, data=True)}
    assert edges == {(u, v, key, d["label"])
                     for u, v, key, d in loaded.graph.edges(keys=True, data=True)}


DOUBLE_TASKS = [
    pytest.param([0.3, 0.4, 0.4], [[0.27, 0.0], [0.4, 0.12], [0.55, 0.15]], "S2 C2 T1", 12,
                 [True, False], id="0.3-0.4-0.4 (w = 2 at the double radius)"),
    pytest.param([0.4, 0.3, 0.3], [[0.18, 0.0], [0.3, 0.09], [0.44, 0.15]], "S2 C1 T1", 20,
                 [False, True], id="0.4-0.3-0.3 (w = 1 at the double radius)"),
]


@pytest.mark.parametrize("links,waypoints,types,classes,double", DOUBLE_TASKS)
def test_step2_covers_every_class_beside_a_double_crossing_and_files_each_path_as_planned(
        links, waypoints, types, classes, double):
    """A path across a single radius and then the double one: the count of §2 (a C2 next to a
    double end has 6 classes per start node, a C1 10), and Step 2 plans a path in every class,
    each measured (nearest node, connection-path crossings) in the class it was planned for."""
    task = parse_task({"name": "double", "robot": {"links": links},
                       "path": {"waypoints": waypoints}})
    space = characterize(task, task.params.roadmap)
    assert " ".join(s.type_name for s in space.structure.subtasks) == types
    assert [c.double for c in space.structure.crossings] == double
    assert space.homotopy_classes == classes
    net = plan_network(task, space, task.params.plan)
    assert all(c == t for c, t in net.coverage.values()), net.uncovered
    for p in net.valid_paths():
        assert p.measured.edge == p.edge is not None
        assert p.task_error < 1e-9
