"""Validation at the door (issue #14, part A): whatever a task file holds, ``load_task`` returns
a valid task or raises one short, one-line InputError, quickly, and a refused task writes
nothing.  The cases are the issue's probe table; the fuzz tests mutate a valid task at random.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.model.errors import InputError
from pipeline.model.params import STAGE_PARAMS, allowed, fraction
from pipeline.model.safe_yaml import MAX_DEPTH, MAX_FILE_BYTES, MAX_VALUES
from pipeline.model.task import MAX_WAYPOINTS, Task, load_task, parse_task
from pipeline.model.values import SHOWN_CHARS, number_text, parse_number, shown
from pipeline.store.stages import resolve_target

HEAD = ("name: door\nrobot: paper-3r\npath:\n"
        "  waypoints: [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]\n")
MINIMAL = {"name": "door", "robot": "paper-3r",
           "path": {"waypoints": [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]}}
LONGEST_MESSAGE = 300


def refused(err: InputError, field: str | None, *words: str) -> None:
    """One line, short, naming ``field`` (None: the file), saying every word."""
    text = str(err)
    assert "\n" not in text and len(text) < LONGEST_MESSAGE, text
    assert err.exit_code == 2
    if field is not None:
        assert err.field == field, text
    for word in words:
        assert word in err.message, text


def load_text(tmp_path: Path, text: str | bytes) -> Task:
    f = tmp_path / "task.yaml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    return load_task(f)


def refused_file(tmp_path: Path, text: str | bytes, field: str | None, *words: str,
                 seconds: float = 5.0) -> InputError:
    start = time.perf_counter()
    with pytest.raises(InputError) as info:
        load_text(tmp_path, text)
    assert time.perf_counter() - start < seconds
    refused(info.value, field, *words)
    return info.value


# -- the file: encoding, size, YAML ----------------------------------------------------------


def test_non_utf8_file_is_one_line_naming_the_file(tmp_path):
    err = refused_file(tmp_path, HEAD.encode() + b"description: caf\xe9\n", None, "UTF-8")
    assert err.field.endswith("task.yaml")


def test_file_size_is_capped_with_the_limit_in_the_message(tmp_path):
    big = HEAD + "description: " + "x" * MAX_FILE_BYTES + "\n"
    refused_file(tmp_path, big, None, f"{MAX_FILE_BYTES:,}-byte limit", seconds=2)


def test_a_million_waypoints_file_is_refused_at_once(tmp_path):
    """The probe's 1e6-waypoint file took 147 s in load_task; the size cap refuses it."""
    lines = "    - [0.5, 0.1234567]\n" * 1_000_000
    refused_file(tmp_path, "name: big\nrobot: paper-3r\npath:\n  waypoints:\n" + lines, None,
                 "limit", seconds=2)


def test_a_million_waypoints_mapping_is_refused_by_the_waypoint_cap():
    raw = copy.deepcopy(MINIMAL)
    raw["path"]["waypoints"] = [[0.5, 0.1]] * 1_000_000  # the cap comes before any look
    start = time.perf_counter()
    with pytest.raises(InputError) as info:
        parse_task(raw)
    assert time.perf_counter() - start < 1
    refused(info.value, "path.waypoints", f"at most {MAX_WAYPOINTS}", "1000000")


@pytest.mark.parametrize(("text", "field"), [
    (HEAD + "name: again\n", "name"),
    (HEAD + "params:\n  roadmap:\n    step: 0.004\n    step: 0.006\n", "params.roadmap.step"),
    (HEAD + "params: {plan: {steps: 10, steps: 20}}\n", "params.plan.steps"),
    (HEAD + "boundary: {type: free, type: periodic}\n", "boundary.type"),
], ids=["top", "nested", "flow", "boundary"])
def test_duplicate_keys_are_refused_naming_the_field(tmp_path, text, field):
    refused_file(tmp_path, text, field, "given twice", "line")


def test_merge_keys_are_refused(tmp_path):
    text = HEAD + "params:\n  roadmap: &r {step: 0.004}\n  plan: {<<: *r}\n"
    refused_file(tmp_path, text, "params.plan", "merge keys")


def _laughs(value_key: str) -> str:
    levels = ["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, 9):
        prev, cur = chr(96 + i), chr(97 + i)
        levels.append(f"{cur}: &{cur} [{', '.join(['*' + prev] * 9)}]")
    return "\n".join(levels) + f"\n{HEAD}{value_key}: *i\n"


@pytest.mark.parametrize("key", ["seed", "description"])
def test_billion_laughs_is_refused_quickly_without_the_expansion(tmp_path, key):
    """9^9 values behind shared aliases: refused while composing, in well under a second,
    and the message does not print them (the probe's took 53 s to a MemoryError)."""
    refused_file(tmp_path, _laughs(key), None, f"more than {MAX_VALUES:,} values", seconds=2)


def test_a_few_aliases_are_fine(tmp_path):
    task = load_text(tmp_path, HEAD + "params:\n  plan: &s {steps: 100}\n  certify: *s\n")
    assert task.params.plan.steps == task.params.certify.steps == 100


def test_an_alias_inside_its_own_collection_is_refused(tmp_path):
    refused_file(tmp_path, HEAD + "description: &d [1, *d]\n", "description", "contains itself")


@pytest.mark.parametrize("text", [
    HEAD + "description: " + "[" * 5000 + "]" * 5000 + "\n",
    HEAD + "description:\n" + "".join("  " * i + "- \n" for i in range(1, 60)),
    HEAD + "description: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n",
], ids=["flow-5000", "block-60", "mapping-5000"])
def test_deep_nesting_is_an_input_error_not_a_recursion_error(tmp_path, text):
    err = refused_file(tmp_path, text, None)
    assert "nest" in err.message, str(err)
    assert MAX_DEPTH < 100


@pytest.mark.parametrize(("text", "word"), [
    (HEAD + "description: 2024-13-45\n", "cannot read"),  # a timestamp that is no date
    (HEAD + "seed: " + "9" * 5000 + "\n", "cannot read"),  # beyond Python's int-digit limit
    (HEAD + "description: [unclosed\n", "not valid YAML at line"),
    (HEAD + "description: !!python/object:os.system {}\n", "not valid YAML"),
], ids=["date", "int-digits", "unclosed", "python-tag"])
def test_scalars_yaml_cannot_build_are_input_errors(tmp_path, text, word):
    refused_file(tmp_path, text, None, word)


# -- numbers: finite and in range ------------------------------------------------------------

WPS = "[[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]]"
ISSUE_CASES = [  # (id, YAML after name/robot, field, words): the probe table of issue #14
    ("1e400", "path:\n  waypoints: [[0.55, 1e400], [0.30, 0.35], [-0.10, 0.25]]",
     "path.waypoints[0][1]", ["finite"]),
    ("coordinate-1e200", "path:\n  waypoints: [[0.55, 1.0e200], [0.30, 0.35], [-0.1, 0.25]]",
     "path.waypoints[0][1]", ["<= 10000"]),
    ("coordinate-1e300", "path:\n  waypoints: [[1.0e300, 0.1], [0.30, 0.35], [-0.1, 0.25]]",
     "path.waypoints[0][0]", ["<= 10000"]),
    ("nan-coordinate", "path:\n  waypoints: [[.nan, 0.1], [0.30, 0.35], [-0.1, 0.25]]",
     "path.waypoints[0][0]", ["finite"]),
    ("times-1e-300", f"path:\n  waypoints: {WPS}\n  times: [0, 1.0e-300, 1]",
     "path.times", ["at least 1e-6 apart", "times[1] - times[0]"]),
    ("times-inf", f"path:\n  waypoints: {WPS}\n  times: [0, .inf, 1]",
     "path.times[1]", ["finite"]),
    ("too-many-waypoints", "path:\n  waypoints: ["
     + ", ".join(f"[0.5, {0.1 + i * 1e-4:.4f}]" for i in range(MAX_WAYPOINTS + 1)) + "]",
     "path.waypoints", [f"at most {MAX_WAYPOINTS}"]),
]
ROBOT_CASES = [  # (id, robot:, field, words)
    ("weights-1e300", "{links: [6/15, 5/15, 4/15], weights: [1.0e300, 1, 1]}",
     "robot.weights", ["largest eigenvalue", "divide W by 1e300"]),
    # inside the old entry limit (1e8) these hung or failed the roadmap: W's scale is refused
    ("weights-1e8", "{links: [6/15, 5/15, 4/15], weights: [1.0e8, 1.0e8, 1.0e8]}",
     "robot.weights", ["from 0.001 to 10", "divide W by 1e8", "optimal path does not change"]),
    ("weights-1e-300", "{links: [6/15, 5/15, 4/15], weights: [1.0e-300, 1.0e-300, 1.0e-300]}",
     "robot.weights", ["multiply W by 1e300"]),
    ("weights-1e-4", "{links: [6/15, 5/15, 4/15], weights: [1.0e-4, 1.0e-4, 1.0e-4]}",
     "robot.weights", ["got 0.0001", "multiply W by 1e4"]),
    ("weights-nan", "{links: [6/15, 5/15, 4/15], weights: [1, .nan, 1]}",
     "robot.weights[1]", ["finite"]),
    ("nearly-singular-W", "{links: [6/15, 5/15, 4/15], weights: [[1, 1, 0], "
     "[1, 1.000000000001, 0], [0, 0, 1]]}", "robot.weights", ["condition number", "1e6"]),
    ("ill-conditioned-diagonal", "{links: [6/15, 5/15, 4/15], weights: [1, 1, 1.0e-9]}",
     "robot.weights", ["condition number"]),
    ("link-1e5", "{links: [0.4, 1.0e5, 0.2]}", "robot.links[1]", [">= 0.001 and <= 1000"]),
    ("link-inf", "{links: [0.4, .inf, 0.2]}", "robot.links[1]", ["finite"]),
    ("long-robot-name", "{links: [0.4, 0.3, 0.2], name: " + "r" * 500 + "}",
     "robot.name", ["at most 100 characters"]),
]
PARAM_CASES = [  # (id, params:, field, words)
    ("step-nan", "{roadmap: {step: .nan}}", "params.roadmap.step", ["finite", "<= 0.1"]),
    ("step-1e-12", "{roadmap: {step: 1e-12}}", "params.roadmap.step", ["at least 0.001"]),
    ("step-1e-4", "{roadmap: {step: 0.0001}}", "params.roadmap.step", ["at least 0.001"]),
    ("gtol-nan", "{deform: {gtol: .nan}}", "params.deform.gtol", ["finite"]),
    ("meet_tol-inf", "{plan: {meet_tol: .inf}}", "params.plan.meet_tol", ["finite", "<= 1"]),
    ("ranking-1e23", "{optimize: {ranking: 1e23}}", "params.optimize.ranking",
     ["at most 10000"]),
    ("samples-2e9", "{optimize: {samples: 2000000000}}", "params.optimize.samples",
     ["at most 1000000"]),
    ("steps-1e9", "{plan: {steps: 1e9}}", "params.plan.steps", ["at most 100000"]),
    ("block_levels--1", "{optimize: {block_levels: -1}}", "params.optimize.block_levels",
     [">= 0"]),
    ("steps-10.5", "{plan: {steps: 10.5}}", "params.plan.steps", ["must be int", "<= 100000"]),
    ("time_budget-1e400", "{certify: {time_budget_s: 1e400}}", "params.certify.time_budget_s",
     ["finite"]),
]


@pytest.mark.parametrize(("body", "field", "words"), [c[1:] for c in ISSUE_CASES],
                         ids=[c[0] for c in ISSUE_CASES])
def test_path_numbers_are_finite_and_in_range(tmp_path, body, field, words):
    refused_file(tmp_path, f"name: door\nrobot: paper-3r\n{body}\n", field, *words)


@pytest.mark.parametrize(("robot", "field", "words"), [c[1:] for c in ROBOT_CASES],
                         ids=[c[0] for c in ROBOT_CASES])
def test_robot_numbers_are_finite_and_in_range(tmp_path, robot, field, words):
    text = HEAD.replace("robot: paper-3r", f"robot: {robot}")
    refused_file(tmp_path, text, field, *words)


@pytest.mark.parametrize(("params", "field", "words"), [c[1:] for c in PARAM_CASES],
                         ids=[c[0] for c in PARAM_CASES])
def test_params_are_refused_at_load_with_the_range(tmp_path, params, field, words):
    refused_file(tmp_path, f"{HEAD}params: {params}\n", field, *words)


def test_seed_of_1e29_is_refused(tmp_path):
    refused_file(tmp_path, HEAD + "seed: 1e29\n", "seed", "delete")


def test_boundary_angles_are_finite_and_bounded():
    raw = copy.deepcopy(MINIMAL)
    raw["boundary"] = {"type": "fixed", "start": [0, 1e9, 0], "end": [0, 0, 0]}
    with pytest.raises(InputError) as info:
        parse_task(raw)
    refused(info.value, "boundary.start[1]", "<= 1000")


@pytest.mark.parametrize("raw", [
    dict(MINIMAL, robot="x" * 100_000),
    dict(MINIMAL, path={**MINIMAL["path"], "spline": "q" * 100_000}),
    {**MINIMAL, "k" * 100_000: 1},
    dict(MINIMAL, params={"roadmap": {"step": "s" * 100_000}}),
    dict(MINIMAL, params={"deform": {"solver": "s" * 100_000}}),
    dict(MINIMAL, boundary={"type": ["t"] * 100_000}),
], ids=["robot", "spline", "key", "number", "choice", "list"])
def test_a_long_bad_value_is_quoted_by_a_short_prefix(raw):
    with pytest.raises(InputError) as info:
        parse_task(raw)
    refused(info.value, None)
    assert "..." in str(info.value)


def test_a_long_name_is_refused_by_its_length():
    with pytest.raises(InputError) as info:
        parse_task(dict(MINIMAL, name="n" * 100_000))
    refused(info.value, "name", "at most 100 characters")


@pytest.mark.parametrize("name", [12, 1.5])
def test_a_name_yaml_reads_as_a_number_says_to_quote_it(name):
    """`name: 12` was told its name must be "letters, digits", which 12 is."""
    with pytest.raises(InputError) as info:
        parse_task(dict(MINIMAL, name=name))
    refused(info.value, "name", "as a number", f"name: '{name}'")


def test_shown_quotes_any_value_in_bounded_time():
    nested: list[Any] = [1] * 9
    for _ in range(30):  # 9**30 leaves if expanded
        nested = [nested] * 9
    start = time.perf_counter()
    for value in (nested, "x" * 10**7, 10**4000, {i: i for i in range(10**5)}, "a\nb"):
        text = shown(value)
        assert len(text) <= SHOWN_CHARS and "\n" not in text
    assert time.perf_counter() - start < 0.5


# -- numbers written the way the README writes them --------------------------------------------


@pytest.mark.parametrize(("params", "stage", "name", "value"), [
    ("{roadmap: {newton_tol: 1e-12}}", "roadmap", "newton_tol", 1e-12),  # YAML: a string
    ("{roadmap: {step: 5e-3}}", "roadmap", "step", 0.005),
    ("{plan: {task_tol: 1e-9}}", "plan", "task_tol", 1e-9),
    ("{plan: {steps: 2e2}}", "plan", "steps", 200),  # a whole number: the int 200
    ("{certify: {gap: 1/100}}", "certify", "gap", 0.01),  # a fraction, as links may be
    ("{optimize: {block_levels: 0}}", "optimize", "block_levels", 0),
    ("{deform: {cost_tol: 0}}", "deform", "cost_tol", 0.0),
])
def test_numbers_as_the_readme_writes_them_are_accepted(tmp_path, params, stage, name, value):
    task = load_text(tmp_path, f"{HEAD}params: {params}\n")
    got = getattr(task.params.of(stage), name)
    assert got == value and type(got) is type(value)


def test_parse_number_is_the_one_parser():
    assert parse_number("1e-12") == 1e-12 and parse_number(" 6/15 ") == 6 / 15
    assert parse_number("1e400") == math.inf and parse_number("-1e400") == -math.inf
    assert math.isnan(parse_number(".nan")) and parse_number(10**400) == math.inf
    for bad in ("1/0", "abc", True, None, [1], "1" * 200, "1e1000000000/3"):
        with pytest.raises(ValueError):
            parse_number(bad)


# -- every stage parameter: finite, with an upper limit in the message ---------------------------

NUMERIC = [(stage, f) for stage, cls in STAGE_PARAMS.items() for f in dataclasses.fields(cls)
           if type(f.default) in (int, float)]


@pytest.mark.parametrize(("stage", "f"), NUMERIC, ids=[f"{s}.{f.name}" for s, f in NUMERIC])
def test_every_numeric_parameter_is_finite_and_bounded_above(stage, f):
    cls = STAGE_PARAMS[stage]
    where = f"params.{stage}.{f.name}"
    top = f.metadata.get("at_most")
    assert top is not None or fraction in f.metadata["rules"], f"{where} has no upper limit"
    for bad in (math.nan, math.inf, -math.inf, "1e400"):
        with pytest.raises(InputError) as info:
            cls(**{f.name: bad})
        refused(info.value, where, "finite", allowed(f))
    if top is None:
        return
    assert getattr(cls(**{f.name: top}), f.name) == top  # the limit itself is allowed
    above = top + 1 if type(f.default) is int else top * 1.5
    with pytest.raises(InputError) as info:
        cls(**{f.name: above})
    refused(info.value, where, f"at most {number_text(top)}", allowed(f))


# -- nothing written on refusal ------------------------------------------------------------------


@pytest.mark.parametrize("body", [
    "params: {roadmap: {step: .nan}}\n",
    "name: twice\n",
    "path: {waypoints: [[1.5, 0.1], [0.3, 0.35]]}\n",  # duplicate path and out of reach
], ids=["bad-param", "duplicate", "duplicate-path"])
def test_a_refused_task_writes_no_run_directory(tmp_path, body):
    f = tmp_path / "t.yaml"
    f.write_text(HEAD + body)
    rd = tmp_path / "rd"
    with pytest.raises(InputError):
        resolve_target(f, rd)
    assert not rd.exists()


def test_a_task_refused_by_its_geometry_writes_nothing(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text("name: far\nrobot: paper-3r\npath: {waypoints: [[1.5, 0.1], [0.3, 0.35]]}\n")
    with pytest.raises(InputError) as info:
        resolve_target(f, tmp_path / "rd")
    refused(info.value, "path.waypoints", "reachable workspace")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.yaml"]


def test_resolve_without_create_makes_nothing(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text(HEAD)
    task, rd = resolve_target(f, tmp_path / "new", create=False)
    assert task.name == "door" and rd == tmp_path / "new" and not rd.exists()
    task, rd = resolve_target(f, tmp_path / "made")
    assert (rd / "task.yaml").read_text() == HEAD


def test_run_dir_naming_a_file_is_an_input_error(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text(HEAD)
    with pytest.raises(InputError) as info:
        resolve_target(f, f)
    refused(info.value, "--run-dir", "is a file")


# -- fuzz: random mutations of a valid task --------------------------------------------------------

VALID = {
    "name": "fuzz", "description": "a valid task to mutate",
    "robot": {"links": ["6/15", 0.3333, 0.2667], "weights": [1.0, 0.36, 0.0711], "name": "arm"},
    "path": {"waypoints": [[0.55, 0.10], [0.30, 0.35], [-0.10, 0.25]], "times": [0, 0.4, 1],
             "spline": "natural"},
    "boundary": "free",
    "params": {"roadmap": {"step": 0.005}, "plan": {"steps": 150}, "deform": {"gtol": 1e-9},
               "optimize": {"ranking": 10, "block_levels": 2}, "certify": {"gap": 0.01}},
}
NASTY = st.sampled_from(["1e400", "-1e400", "1e-12", "6/15", "1/0", ".nan", "nan", "-.inf",
                         "1e23", "x" * 5000, "", "\n", "paper-3r", "periodic", "fixed",
                         "transmission", "a: b", "🦀"])
SCALARS = st.one_of(
    st.none(), st.booleans(), NASTY, st.text(max_size=30),
    st.integers(min_value=-(10**30), max_value=10**30), st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True),
)
JUNK = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.one_of(st.text(max_size=10), NASTY),
                                                  inner, max_size=4)), max_leaves=12)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    """Every location in a nested task: key paths through dicts and lists."""
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, prefix + (i,))
    return out


PLACES = _paths(VALID)[1:]


@st.composite
def mutated_tasks(draw) -> dict:
    raw = copy.deepcopy(VALID)
    for _ in range(draw(st.integers(1, 3))):
        place = draw(st.sampled_from(PLACES))
        *parents, last = place
        holder = raw
        try:
            for p in parents:
                holder = holder[p]
            if not isinstance(holder, dict | list) or (isinstance(holder, list)
                                                        and last >= len(holder)):
                continue
        except (KeyError, IndexError, TypeError):
            continue
        action = draw(st.sampled_from(["replace", "delete", "extra", "grow"]))
        try:
            if action == "replace":
                holder[last] = draw(JUNK)
            elif action == "delete":
                del holder[last]
            elif action == "extra" and isinstance(holder, dict):
                holder[draw(st.one_of(st.text(max_size=12), NASTY))] = draw(JUNK)
            elif action == "grow" and isinstance(holder, list):
                holder.extend(draw(st.lists(JUNK, max_size=3)))
        except (KeyError, IndexError, TypeError):
            continue
    return raw


def _valid(task: Task) -> None:
    assert np.all(np.isfinite(task.path.waypoints)) and np.all(np.isfinite(task.robot.W))
    for stage in STAGE_PARAMS:
        for f in dataclasses.fields(STAGE_PARAMS[stage]):
            v = getattr(task.params.of(stage), f.name)
            assert type(v) is type(f.default)
            if isinstance(v, float):
                assert math.isfinite(v)


FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(mutated_tasks())
def test_fuzz_parse_task_returns_a_task_or_one_short_input_error(raw):
    try:
        task = parse_task(raw)
    except InputError as err:
        refused(err, None)
    else:
        _valid(task)


_FUZZ_DIR = Path(tempfile.mkdtemp(prefix="bb-fuzz-"))


@FUZZ
@given(mutated_tasks(), st.integers(0, 10**6), st.binary(max_size=8))
def test_fuzz_load_task_from_mangled_yaml(raw, where, noise):
    """The mutated task as YAML, with a few random bytes spliced in somewhere."""
    try:
        text = yaml.safe_dump(raw, allow_unicode=True).encode()
    except (yaml.YAMLError, ValueError):
        return
    i = where % (len(text) + 1)
    f = _FUZZ_DIR / "task.yaml"
    f.write_bytes(text[:i] + noise + text[i:])
    try:
        task = load_task(f)
    except InputError as err:
        refused(err, None)
    else:
        _valid(task)


def test_readme_states_the_limits_of_the_code():
    from pipeline.model import safe_yaml, task

    text = " ".join((Path(__file__).resolve().parents[2] / "README.md").read_text().split())
    for phrase in (f"at most {safe_yaml.MAX_FILE_BYTES:,} bytes",
                   f"deeper than {safe_yaml.MAX_DEPTH} levels",
                   f"more than {safe_yaml.MAX_VALUES:,} values",
                   f"At most {task.MAX_WAYPOINTS} waypoints",
                   f"within ±{number_text(task.MAX_COORDINATE)}",
                   f"at least {number_text(task.MIN_TIME_STEP)} apart",
                   f"from {number_text(task.LINK_RANGE[0])} to {number_text(task.LINK_RANGE[1])}",
                   f"largest eigenvalue of W from {number_text(task.W_SCALE[0])} to "
                   f"{number_text(task.W_SCALE[1])}",
                   f"condition number at most {number_text(task.MAX_CONDITION)}",
                   f"within ±{number_text(task.MAX_ANGLE)} rad",
                   f"at most {task.MAX_NAME} characters"):
        assert phrase in text, phrase
