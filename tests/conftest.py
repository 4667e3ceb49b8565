"""Shared fixtures: the paper arm, shipped tasks and their Step-1 results (computed once)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.model.robots import paper_arm
from pipeline.model.task import load_task
from pipeline.roadmap.characterize import characterize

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
        _SPACES[name] = (task, characterize(task, task.params.roadmap))
    return _SPACES[name]


_NETWORKS: dict[str, object] = {}


def network(name: str):
    """Step 2 of a shipped task (serial), computed once per test session."""
    if name not in _NETWORKS:
        from pipeline.plan.initial_paths import plan_network

        task, space = solution_space(name)
        _NETWORKS[name] = plan_network(task, space, task.params.plan)
    return _NETWORKS[name]


_SEGMENTS: dict[str, object] = {}


def segments(name: str):
    """Step 3 of a shipped task (serial), computed once per test session."""
    if name not in _SEGMENTS:
        from pipeline.deform.segments import deform_segments
        from pipeline.store.stages import network_record, path_records

        task, space = solution_space(name)
        recs = path_records(network_record(network(name)))  # as Step 3 gets them
        _SEGMENTS[name] = (recs, deform_segments(task, space, recs, task.params.deform))
    return _SEGMENTS[name]


_REFINED: dict[str, object] = {}


def refined(name: str):
    """Step 4 of a shipped task (serial): (segment dicts, best costs, RefinedNetwork)."""
    if name not in _REFINED:
        from pipeline.refine.network import refine_network
        from pipeline.store.stages import (
            network_record,
            node_samples,
            segment_dicts,
            segments_record,
        )

        task, space = solution_space(name)
        _, segs = segments(name)
        seg_dicts = segment_dicts(segments_record(segs))  # as Step 4 gets them
        samples = node_samples(network_record(network(name)))
        net = refine_network(task, space, seg_dicts, segs.best, samples, task.params.plan,
                             task.params.refine)
        _REFINED[name] = (seg_dicts, segs.best, net)
    return _REFINED[name]


_OPTIMIZED: dict[str, object] = {}


def optimized(name: str):
    """Step 5 of a shipped task (serial)."""
    if name not in _OPTIMIZED:
        from pipeline.deform.segments import deform_params
        from pipeline.search.optimize import optimize

        task, space = solution_space(name)
        _, best, net = refined(name)
        _OPTIMIZED[name] = optimize(task, space, net, best,
                                    deform_params(task.params.deform),
                                    task.params.optimize)
    return _OPTIMIZED[name]


def certified_run(task_file: Path, run_dir: Path):
    """``bb run`` of a task from nothing (serial, the certificate without a wall-clock budget),
    asserted certified within 0.5 %: (task, run directory, certificate summary, best path)."""
    from pipeline.store import analysis, runner, stages

    task, rd = stages.resolve_target(task_file, run_dir)
    for name in runner.STAGES:
        runner.run_stage(name, task, rd, jobs=1, executor="serial")
    cert = runner.run_stage("certify", task, rd, time_budget=1e5).summary
    best = analysis.ranked_path(task, rd, 1, 2001)
    assert cert["certified"], cert["statement"]
    assert cert["lower_bound"] <= best["cost"] <= cert["lower_bound"] / (1 - 0.005)
    return task, rd, cert, best
