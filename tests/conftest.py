"""Shared fixtures: the paper arm, shipped tasks and their Step-1 results (computed once)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.characterize import characterize
from pipeline.robots import paper_arm
from pipeline.task import load_task

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "tasks"


@pytest.fixture(scope="session")
def arm():
    return paper_arm()


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(12345)


def task_file(name: str) -> Path:
    return TASKS / f"{name}.yaml"


_SPACES: dict[str, object] = {}


def solution_space(name: str):
    """Step 1 of a shipped task, computed once per test session."""
    if name not in _SPACES:
        task = load_task(task_file(name))
        _SPACES[name] = (task, characterize(task, task.params["roadmap"]))
    return _SPACES[name]


_NETWORKS: dict[str, object] = {}


def network(name: str):
    """Step 2 of a shipped task (serial), computed once per test session."""
    if name not in _NETWORKS:
        from pipeline.initial_paths import plan_network

        task, space = solution_space(name)
        _NETWORKS[name] = plan_network(task, space, task.params["plan"])
    return _NETWORKS[name]


_SEGMENTS: dict[str, object] = {}


def segments(name: str):
    """Step 3 of a shipped task (serial), computed once per test session."""
    if name not in _SEGMENTS:
        from pipeline.segments import PathRecord, deform_segments

        task, space = solution_space(name)
        net = network(name)
        recs = [PathRecord(p.attempt.subtask, p.edge, p.measured.start_node,
                           p.measured.end_node, p.cost, p.t, p.q, p.qdot)
                for p in net.valid_paths()]
        _SEGMENTS[name] = (recs, deform_segments(task, space, recs, task.params["deform"]))
    return _SEGMENTS[name]
