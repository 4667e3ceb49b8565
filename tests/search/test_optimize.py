"""Step 5: bounds stay below the paths they bound, the search is complete, results do not
depend on the executor, and an interrupted run resumes to the same result."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from pipeline.deform.segments import deform_params
from pipeline.model.task import load_task
from pipeline.roadmap import combinatorics as roadmap
from pipeline.search.optimize import (
    Deformed,
    OptimizeResult,
    block_minima,
    cheapest_rank_vectors,
    optimize,
    restricted_cost,
)
from pipeline.store import artifacts, records, runner, stages
from pipeline.store.executors import DaskExecutor, ProcessExecutor, SerialExecutor
from tests.conftest import ROOT, optimized, refined, solution_space


@pytest.mark.parametrize("name", ["task1", "task2"])
def test_every_bound_is_below_every_deformed_path_it_bounds(name):
    task, space = solution_space(name)
    _, best, _ = refined(name)
    res = optimized(name)
    complete = res.complete()
    assert complete
    lt, W = space.layer_times, task.robot.W
    lbs = {o[2]: o for o in res.order}
    for d in complete:
        route = d.key[1:]
        assert d.in_class and d.task_error <= task.params.deform.task_tol
        # the sub-task bound: each restriction costs at least its class optimum
        for k, e in enumerate(route):
            assert restricted_cost(d, lt[k], lt[k + 1], W) >= best[(k, e)] * (1 - 1e-6)
        # block bounds: each block restriction costs at least the block optimum
        for (k0, *nums), c in res.block_bounds.items():
            if tuple(route[k0:k0 + len(nums)]) == tuple(nums):
                assert restricted_cost(d, lt[k0], lt[k0 + len(nums)], W) >= c * (1 - 1e-6)
        if route in lbs:
            assert lbs[route][0] <= d.cost * (1 + 1e-9)  # the search bound
            assert lbs[route][1] <= lbs[route][0] * (1 + 1e-12)  # tighter, never looser
    assert res.bound_checks["violations"] == 0 and res.bound_checks["checked"] > 0


@pytest.mark.parametrize("name", ["task1", "task2"])
def test_search_deforms_every_class_its_bound_cannot_exclude(name):
    _, space = solution_space(name)
    res = optimized(name)
    best = res.best
    assert best is not None and best.in_class and best.converged
    deformed = {k[1:] for k in res.deformed if k[0] == "class"}
    for r in roadmap.enumerate_routes(res.search_graph):
        lb = sum(res.search_graph.edges[e]["lb"] for e in r)
        nums = sum((res.search_graph.edges[e]["numbers"] for e in r), ())
        if lb < best.cost:
            assert nums in deformed
    costs = [d.cost for d in res.complete()]
    assert costs == sorted(costs) and best.cost == costs[0]
    assert res.first_upper_bound >= best.cost
    assert res.promising <= space.homotopy_classes


def _run(executor):
    task, space = solution_space("task2")
    _, best, net = refined("task2")
    try:
        with threadpool_limits(1):  # as the stages run (a multi-threaded BLAS rounds apart)
            return optimize(task, space, net, best, deform_params(task.params.deform),
                            task.params.optimize, executor=executor)
    finally:
        executor.close()


def test_serial_processes_and_dask_give_identical_results():
    pytest.importorskip("distributed")
    results = [_run(SerialExecutor()), _run(ProcessExecutor(2)), _run(DaskExecutor(None, 2))]
    ref = results[0]
    assert any(k[0] == "block" and k[1] > 0 for k in ref.deformed)  # further block starts
    for other in results[1:]:
        assert sorted(other.deformed) == sorted(ref.deformed)
        assert other.best.key == ref.best.key and other.best.cost == ref.best.cost
        assert np.array_equal(other.best.q, ref.best.q)
        assert other.upper_bounds == ref.upper_bounds
        assert other.block_bounds == ref.block_bounds
        assert other.block_optima == ref.block_optima


def _deformed(key, cost, measured, task_error=0.0):
    return Deformed(key, np.zeros(2), np.zeros((2, 3)), cost, 2 * cost, task_error, 0.0, True,
                    measured)


def test_block_bound_is_the_least_optimum_over_its_starts():
    done = {d.key: d for d in [
        _deformed(("class", 1, 2, 3), 9.0, (1, 2, 3)),
        _deformed(("block", 0, 4, 1, 2), 2.0, (1, 2)),
        _deformed(("block", 1, 4, 1, 2), 1.5, (1, 2)),  # a second start, cheaper basin
        _deformed(("block", 2, 4, 1, 2), 1.0, (1, 2), task_error=1.0),  # off the task
        _deformed(("block", 0, 4, 3, 3), 1.9, (3, 3)),
        _deformed(("block", 1, 4, 3, 3), 1.9 * (1 + 1e-9), (3, 3)),  # the same optimum
        _deformed(("block", 1, 4, 2, 2), 1.2, (3, 3)),  # left its class for (3, 3)
        _deformed(("block", 0, 4, 2, 2), 0.7, (2, 1)),  # left for (2, 1), which has none
        _deformed(("block", 0, 6, 5, 5), 3.0, (5, -1)),  # ended in no class
    ]}
    bound, found = block_minima(done, task_tol=1e-9)
    assert bound == {(4, 1, 2): 1.5, (4, 3, 3): 1.2}
    assert [c for _, c in found[(4, 1, 2)]] == [2.0, 1.5]
    assert [k for k, _ in found[(4, 3, 3)]] == [("block", 0, 4, 3, 3), ("block", 1, 4, 3, 3),
                                                ("block", 1, 4, 2, 2)]
    res = OptimizeResult(0, 0.0, 0, True, done, [], None, {}, 0, True, [], bound, 0.0,
                         block_optima=found)
    several = res.blocks_with_several_optima()
    assert [(bk, costs) for _, bk, costs in several] == [
        ((4, 3, 3), [1.9, 1.9 * (1 + 1e-9), 1.2]), ((4, 1, 2), [2.0, 1.5])]
    assert several[0][0] == pytest.approx((1.9 * (1 + 1e-9) - 1.2) / 1.2)


def test_cheapest_rank_vectors_are_the_cheapest_combinations_in_order():
    rng = np.random.default_rng(3)
    costs = [sorted(rng.uniform(0, 1, n)) for n in (3, 1, 4, 2)]
    brute = sorted((sum(c[i] for c, i in zip(costs, r, strict=True)), r)
                   for r in itertools.product(*[range(len(c)) for c in costs]))
    want = [r for _, r in brute if any(r)]
    assert cheapest_rank_vectors(costs, 7) == want[:7]
    assert cheapest_rank_vectors(costs, 100) == want
    assert cheapest_rank_vectors([[1.0], [2.0]], 5) == []
    assert cheapest_rank_vectors([[1.0], []], 5) == []


def test_block_bounds_are_the_least_optimum_found_and_further_starts_follow_the_rule():
    task, space = solution_space("task2")
    res = optimized("task2")
    for bk, found in res.block_optima.items():
        assert res.block_bounds[bk] == min(c for _, c in found)
    starts = {k[2:]: k[1] for k in res.deformed if k[0] == "block"}
    extra = [k for k in res.deformed if k[0] == "block" and k[1] > 0]
    assert extra
    for k in extra:
        assert ("block", 0, *k[2:]) in res.deformed  # only after the first start
        first = res.deformed[("block", 0, *k[2:])]
        assert first.in_class  # and only where the first one found an optimum of the class
    assert max(starts.values()) < task.params.optimize.block_starts


def test_optimize_summary_reports_block_classes_with_several_optima(tmp_path):
    task, space = solution_space("task2")
    res = optimized("task2")
    s = stages.optimize_summary(task, space, res, {}, 1.0)
    json.dumps(s)
    assert s["block_extra_starts"] == sum(1 for k in res.deformed
                                          if k[0] == "block" and k[1] > 0) > 0
    assert s["blocks_with_several_optima"] == len(res.blocks_with_several_optima())
    assert len(s["several_optima_widest"]) == min(20, s["blocks_with_several_optima"])
    assert s["feasible_classes"] is None  # free ends
    assert s["unbuildable_reasons"] == []


@pytest.mark.parametrize("stop_when", ["first block", "first further start"])
def test_interrupted_optimize_resumes_in_process_to_the_same_result(stop_when):
    """In-process twin of the killed-CLI test below: the checkpoint passes through the
    artifact's flat arrays, and the resumed run's schedule of further block starts is
    rebuilt from checkpointed first starts."""
    task, space = solution_space("task2")
    _, best, net = refined("task2")
    whole = optimized("task2")
    saved: dict = {}

    class Stop(Exception):
        pass

    def checkpoint(done):
        keys = [k for k in done if k[0] == "block" and (stop_when == "first block" or k[1])]
        if keys:
            table = records.DeformedTable.of_deformed(list(done.values()))
            saved.update(table.deformed())
            raise Stop

    args = (task, space, net, best, deform_params(task.params.deform),
            task.params.optimize)
    with pytest.raises(Stop):
        optimize(*args, checkpoint=checkpoint)
    res = optimize(*args, done=saved)
    assert res.resumed == len(saved) > 0
    assert sorted(res.deformed) == sorted(whole.deformed)
    assert res.block_bounds == whole.block_bounds
    assert res.upper_bounds == whole.upper_bounds
    assert res.best.key == whole.best.key and res.best.cost == whole.best.cost
    assert np.array_equal(res.best.q, whole.best.q)


def _prepared_run_dir(tmp: Path) -> Path:
    """task2 through Step 4 in a fresh run directory."""
    task = load_task(ROOT / "tasks" / "task2.yaml")
    _, rd = stages.resolve_target(ROOT / "tasks" / "task2.yaml", tmp)
    for stage in runner.STAGES[:-1]:
        runner.run_stage(stage, task, rd, jobs=1)
    return rd


# Fault injection for the killed run, from the test side (the library has no hook): the
# checkpoint writer is wrapped so the process ends abruptly, like a kill, right after its
# N-th checkpoint is in place.
KILL_AFTER_CHECKPOINTS = """
import os, sys
from pipeline.store import artifacts
from bbcli.app import main
write, written, limit = artifacts.write_artifact, [0], int(sys.argv[1])
def killing_write(path, *args, **kwargs):
    write(path, *args, **kwargs)
    if path.name.endswith(".checkpoint.h5"):
        written[0] += 1
        if written[0] >= limit:
            os._exit(137)
artifacts.write_artifact = killing_write
sys.argv = ["bb", *sys.argv[2:]]
main()
"""


def _optimize(rd: Path, kill_after: int = 0, **env) -> subprocess.CompletedProcess:
    args = ["optimize", str(rd), "--jobs", "1", "--json"]
    cmd = ([sys.executable, "-c", KILL_AFTER_CHECKPOINTS, str(kill_after), *args] if kill_after
           else [sys.executable, "-m", "bbcli", *args])
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **env}, timeout=600)


@pytest.mark.slow
def test_killed_optimize_resumes_to_the_uninterrupted_result(tmp_path):
    a = _prepared_run_dir(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b)
    whole = _optimize(a)
    assert whole.returncode == 0, whole.stderr
    killed = _optimize(b, kill_after=3, BB_CHECKPOINT_EVERY_S="0")
    assert killed.returncode == 137, killed.stderr  # ended abruptly after its third checkpoint
    assert not (b / "optimal.h5").exists()
    assert stages.checkpoint_path(b).exists()
    resumed = _optimize(b)
    assert resumed.returncode == 0, resumed.stderr
    assert not stages.checkpoint_path(b).exists()
    _, da = records.load(a, "optimize")
    info, db = records.load(b, "optimize")
    assert info.summary["resumed_deformations"] >= 3
    for key in ("nodes_t", "nodes_q", "q", "cost_rate"):
        assert np.array_equal(getattr(da.best, key), getattr(db.best, key))
    assert np.array_equal(da.ranking.cost, db.ranking.cost)
    keys = [da.deformed.key(i) for i in range(len(da.deformed))]
    assert keys == [db.deformed.key(i) for i in range(len(db.deformed))]


def test_damaged_checkpoint_is_ignored_not_fatal(tmp_path):
    """A truncated or foreign checkpoint is no checkpoint (the run starts afresh); a
    checkpoint of other inputs is not reused."""
    task = load_task(ROOT / "tasks" / "task1.yaml")
    prov = artifacts.provenance("optimize", task.hash(), task.stage_params("optimize"), "u")
    path = stages.checkpoint_path(tmp_path)
    assert stages.load_checkpoint(tmp_path, prov) == {}  # missing
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + b"0" * 100)  # truncated
    assert stages.load_checkpoint(tmp_path, prov) == {}
    d = Deformed(("class", 0), np.linspace(0, 1, 3), np.zeros((3, 3)), 1.0, 2.0, 0.0, 0.0,
                 True, (0,))
    artifacts.write_artifact(path, prov, params={}, summary={},
                             record=records.CheckpointFile(
                                 records.DeformedTable.of_deformed([d])), elapsed_s=0.0)
    got = stages.load_checkpoint(tmp_path, prov)
    assert list(got) == [("class", 0)] and got[("class", 0)].cost == 1.0
    other = artifacts.provenance("optimize", task.hash(), task.stage_params("optimize"), "v")
    assert stages.load_checkpoint(tmp_path, other) == {}
