"""Tests of the per-stage parameters (pipeline/params.py): the rules hold however a record is
built, the deformation settings have one source, and the README tables are the code's."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest

from benchmarks.params_table import with_tables
from pipeline.deform.segments import deform_params
from pipeline.deform.spline import DeformParams
from pipeline.model.errors import InputError
from pipeline.model.params import (
    STAGE_PARAMS,
    CertifyParams,
    DeformSettings,
    DeformStageParams,
    OptimizeParams,
    PlanParams,
    RoadmapParams,
    TaskParams,
    attribute_docs,
    markdown_table,
    parse_params,
)
from pipeline.model.task import parse_task

README = Path(__file__).resolve().parents[2] / "README.md"
MINIMAL = {"name": "minimal", "robot": "paper-3r",
           "path": {"waypoints": [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]}}

# (stage, field, a bad value, a word of the message): one row per rule
BAD = [
    ("roadmap", "step", 0.0, "positive"),
    ("roadmap", "step", -0.1, "positive"),
    ("roadmap", "step", 1e-12, "at least 0.001"),  # would trace for days
    ("roadmap", "newton_tol", 1e-16, "at least 1e-15"),  # below double precision
    ("roadmap", "singular_step", 1e-9, "at least 1e-6"),
    ("plan", "task_tol", 1e-15, "at least 1e-14"),
    ("deform", "task_tol", 1e-20, "at least 1e-16"),
    ("deform", "point_tol", 1e-13, "at least 1e-12"),  # below what Newton projection holds
    ("deform", "gtol", 1e-300, "at least 1e-15"),
    ("deform", "trace_step", 1e-5, "at least 0.0001"),
    ("plan", "guide_step", 1e-5, "at least 0.0001"),
    ("roadmap", "connection_samples", 0, "positive"),
    ("roadmap", "newton_tol", -1e-12, "positive"),
    ("plan", "samples_per_node", 2, "at least 3"),
    ("plan", "batch", 0, "positive"),
    ("plan", "meet_tol", -1.0, "positive"),
    ("deform", "mesh_factor", 19, "at least 20"),
    ("deform", "solver", "bfgs", "newton or lbfgsb"),
    ("deform", "cost_tol", -1e-6, "zero or positive"),
    ("deform", "span", 0.0, "positive"),
    ("deform", "same_path", 0.0, "positive"),
    ("deform", "nodes_per_unit_time", -60, "positive"),
    ("refine", "parity", "both", "auto, even or odd"),
    ("refine", "velocity_tol", 0.0, "positive"),
    ("optimize", "block_levels", -1, "zero or positive"),
    ("optimize", "block_starts", 0, "positive"),
    ("optimize", "item_size", 0, "positive"),
    ("optimize", "seed_steps", -1, "zero or positive"),
    ("optimize", "seed_phi", 4, "at least 8"),
    ("certify", "gap", 0.0, "between 0 and 1"),
    ("certify", "gap", 1.0, "between 0 and 1"),
    ("certify", "repair_rounds", -1, "zero or positive"),
    ("certify", "max_levels", 0, "positive"),
    ("certify", "time_budget_s", -5.0, "positive"),
]

# (stage, field, a value of the wrong type, the type asked for)
WRONG_TYPE = [
    ("roadmap", "step", "small", "float"),
    ("roadmap", "step", True, "float"),
    ("roadmap", "connection_samples", 10.5, "int"),
    ("optimize", "ranking", True, "int"),
    ("refine", "direct", 1, "bool"),
    ("deform", "solver", 3, "str"),
]


def _one_line(err: InputError, field: str, word: str) -> None:
    assert err.field == field, str(err)
    assert word in err.message, str(err)
    assert "\n" not in str(err) and str(err) == f"{field}: {err.message}"
    assert err.exit_code == 2


@pytest.mark.parametrize(("stage", "name", "value", "word"), BAD + WRONG_TYPE)
def test_a_bad_value_is_refused_however_the_record_is_built(stage, name, value, word):
    cls = STAGE_PARAMS[stage]
    field = f"params.{stage}.{name}"
    with pytest.raises(InputError) as direct:
        cls(**{name: value})
    _one_line(direct.value, field, word)
    with pytest.raises(InputError) as replaced:  # how the CLI applies its options
        dataclasses.replace(cls(), **{name: value})
    _one_line(replaced.value, field, word)
    raw = copy.deepcopy(MINIMAL)
    raw["params"] = {stage: {name: value}}
    with pytest.raises(InputError) as parsed:
        parse_task(raw)
    _one_line(parsed.value, field, word)


def test_every_rule_is_exercised():
    """Every field with a rule has a row in BAD (a new rule needs a test)."""
    ruled = {(stage, f.name) for stage, cls in STAGE_PARAMS.items()
             for f in dataclasses.fields(cls) if f.metadata.get("rules")}
    tested = {(stage, name) for stage, name, _, _ in BAD}
    assert tested <= ruled
    untested = ruled - tested
    # the remaining ones share a rule (positive) with a tested field of the same record
    for stage, name in untested:
        rules = dataclasses.fields(STAGE_PARAMS[stage])
        rule = next(f.metadata["rules"] for f in rules if f.name == name)
        tested_rules = [f.metadata["rules"] for f in rules
                        if (stage, f.name) in tested and f.metadata.get("rules")]
        assert rule in tested_rules, (stage, name)
        with pytest.raises(InputError, match=f"params.{stage}.{name}"):
            STAGE_PARAMS[stage](**{name: 0})


def test_documented_zero_values_are_accepted():
    assert CertifyParams(repair_rounds=0).repair_rounds == 0  # "0: never"
    assert OptimizeParams(block_levels=0).block_levels == 0  # the paper's bounds only
    assert DeformStageParams(cost_tol=0.0).cost_tol == 0.0  # no doubling check
    assert DeformParams(cost_tol=0.0).cost_tol == 0.0


def test_ints_are_accepted_for_floats_and_stored_as_floats():
    p = parse_params({"deform": {"nodes_per_unit_time": 40}, "certify": {"time_budget_s": 5}})
    assert p.deform.nodes_per_unit_time == 40.0 and type(p.deform.nodes_per_unit_time) is float
    assert type(dataclasses.replace(p.certify, gap=1 / 4).gap) is float
    assert type(CertifyParams(time_budget_s=7).time_budget_s) is float


def test_task_params_is_a_typed_record():
    p = parse_params({"plan": {"steps": 100}})
    assert isinstance(p, TaskParams)
    assert p.plan == PlanParams(steps=100) and p.roadmap == RoadmapParams()
    assert [f.name for f in dataclasses.fields(TaskParams)] == list(STAGE_PARAMS)
    for stage, cls in STAGE_PARAMS.items():
        assert type(p.of(stage)) is cls


def test_deformation_settings_have_one_source():
    """The ten settings a task sets for one deformation are declared once (DeformSettings);
    the stage's record and the algorithm's inherit them, and the mapping carries each."""
    shared = [f.name for f in dataclasses.fields(DeformSettings)]
    assert len(shared) == 10
    for cls in (DeformStageParams, DeformParams):
        assert issubclass(cls, DeformSettings)
        own = set(vars(cls).get("__annotations__", {}))
        assert not own & set(shared), f"{cls.__name__} redeclares {own & set(shared)}"
    assert deform_params(DeformStageParams()) == DeformParams()
    changed = {"span": 1.5, "trace_step": 0.03, "task_tol": 1e-8, "point_tol": 1e-6,
               "mesh_factor": 25,
               "max_rounds": 7, "gtol": 1e-7, "solver": "lbfgsb", "branch_margin": 2e-3,
               "cost_tol": 1e-5}
    assert set(changed) == set(shared)
    d = deform_params(DeformStageParams(**changed))
    assert {n: getattr(d, n) for n in shared} == changed


def test_every_parameter_has_a_docstring():
    for cls in STAGE_PARAMS.values():
        docs = attribute_docs(cls)
        assert set(docs) == {f.name for f in dataclasses.fields(cls)}, cls.__name__
        assert all(d.strip() for d in docs.values())


def test_markdown_table_rows():
    table = markdown_table(CertifyParams).splitlines()
    assert table[0] == "| name | default | allowed | meaning |"
    assert len(table) == 2 + len(dataclasses.fields(CertifyParams))
    row = next(r for r in table if r.startswith("| `gap` "))
    assert row.startswith("| `gap` | 0.005 | > 0, < 1 | Stop once")
    assert next(r for r in table if r.startswith("| `groups` ")).startswith(
        "| `groups` | 16 | > 0, ≤ 10000 | ")  # the upper limit is documented
    s_box = next(r for r in table if r.startswith("| `s_box` "))
    assert s_box.count(" | ") == 3  # the |sin q| bars are escaped, the row keeps 4 cells
    assert "| `endpoint_tol` | 1e-9 |" in markdown_table(RoadmapParams)
    assert "| `solver` | `newton` |" in markdown_table(DeformStageParams)


def test_readme_tables_are_generated_from_the_code():
    text = README.read_text()
    assert with_tables(text) == text, "run: python -m benchmarks.params_table"
    for stage in STAGE_PARAMS:
        assert f"<!-- params:{stage} -->" in text


def test_a_changed_default_shows_in_the_generated_table(monkeypatch):
    """The check can fail: a default that differs from the README's is caught."""
    text = README.read_text()
    field = next(f for f in dataclasses.fields(RoadmapParams) if f.name == "step")
    monkeypatch.setattr(field, "default", 0.004)
    assert with_tables(text) != text
