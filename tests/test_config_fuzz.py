"""Fuzzing: run configs and task configs with leaves retyped, dropped, joined by unknown keys at every depth
or set to absurd values end in a valid config (and, for run configs, a built `OccupancyFlowModule`) or in an
`OfmpnetError` that names the file and the field. Any other exception fails."""

from __future__ import annotations

import copy
import math
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet import configs
from ofmpnet.commands.demo import DEFAULT_CONFIG
from ofmpnet.errors import OfmpnetError
from ofmpnet.run_config import load_run_config, run_config_from_dict
from ofmpnet.task import TaskConfig

pytestmark = pytest.mark.usefixtures("one_thread")

FUZZ = settings(max_examples=150)
REPO = Path(__file__).resolve().parents[1]
DEMO = configs.find(DEFAULT_CONFIG)  # the config `make demo` trains: small/ofmpnet_swin_t over small
DEMO_CONFIG = load_run_config(DEMO).to_dict()  # every field of every section, defaults included
TASK_CONFIG = TaskConfig().__dict__

ABSURD_NUMBERS = (
    0,
    -1,
    -7,
    10**6,
    10**9 + 1,
    2**63,
    10**30,
    -(10**30),
    1e-300,
    1e300,
    math.nan,
    math.inf,
    -math.inf,
    0.5,
    -0.0,
)
ABSURD_TEXTS = ("", " ", "nan", "-1", "1e400", "eight", "x" * 500, "../../..", "0,1,", "auto")


def values() -> st.SearchStrategy[Any]:
    """Values of any YAML type: scalars, absurd numbers and texts, small lists and mappings."""
    scalar = st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(10**12), 10**12),
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from(ABSURD_NUMBERS),
        st.sampled_from(ABSURD_TEXTS),
        st.text(alphabet="abcxyz_019.-", max_size=6),
    )
    return st.one_of(
        scalar, st.lists(scalar, max_size=3), st.dictionaries(st.sampled_from(("key_a", "key_b")), scalar, max_size=2)
    )


def places(tree: dict[str, Any], prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    """(key path, value) of every key of a nested mapping, sections and leaves."""
    for key, value in tree.items():
        yield (*prefix, key), value
        if isinstance(value, dict):
            yield from places(value, (*prefix, key))


@st.composite
def mutated(draw: st.DrawFn, tree: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """`tree` with 1 to 3 random edits, and the dotted paths they touched."""
    tree = copy.deepcopy(tree)
    touched = []
    for _ in range(draw(st.integers(1, 3))):
        listing = list(places(tree))
        mappings = [()] + [path for path, value in listing if isinstance(value, dict)]
        kind = draw(st.sampled_from(("retype", "absurd", "drop", "unknown")))
        if kind == "unknown" or not listing:
            path = (*draw(st.sampled_from(mappings)), "unknown_" + draw(st.text(alphabet="abz", max_size=3)))
        else:
            path = draw(st.sampled_from([path for path, _ in listing]))
        parent = tree
        for key in path[:-1]:
            parent = parent[key]
        if kind == "drop" and path[-1] in parent:
            del parent[path[-1]]
        elif kind == "absurd":
            parent[path[-1]] = draw(st.sampled_from(ABSURD_NUMBERS + ABSURD_TEXTS))
        else:
            parent[path[-1]] = draw(values())
        touched.append(".".join(path))
        if isinstance(parent.get(path[-1]), dict):  # a mapping put in: its keys are new, as a model's options
            touched += [f"{touched[-1]}.{key}" for key in parent[path[-1]]]
    return tree, touched


def write_yaml(path: Path, tree: dict[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(tree, sort_keys=False))
    return path


def names_a_field(message: str, touched: list[str], last_key_is_enough: bool = False) -> bool:
    """Whether the message names one of the touched fields: its dotted path or, where the field is judged by
    something that sees its own key only (a model option; a task field checked against another), its key."""
    return any(path in message or (last_key_is_enough and path.rsplit(".", 1)[-1] in message) for path in touched)


def load_and_build(path: Path, touched: list[str], named_file: Path) -> str:
    """Loads a run config and builds its module: 'valid', or 'load error' for an OfmpnetError that names
    `named_file` and a touched field, or 'model error' for one from the model that names the model and the
    touched option (the module is built from a dict: no file)."""
    from ofmpnet.training import OccupancyFlowModule  # Lightning loads only here

    try:
        run = load_run_config(path)
    except OfmpnetError as error:
        assert str(named_file) in str(error), (str(error), touched)
        assert names_a_field(str(error), touched), (str(error), touched)
        return "load error"
    assert run_config_from_dict(run.to_dict()) == run
    try:
        OccupancyFlowModule(run.to_dict())
    except OfmpnetError as error:  # the model judges its own options: it names the model and the option
        assert "model" in str(error) and names_a_field(str(error), touched, last_key_is_enough=True), str(error)
        return "model error"
    return "valid"


@FUZZ
@given(mutated(DEMO_CONFIG))
def test_mutated_demo_run_configs_load_and_build_or_name_file_and_field(case):
    tree, touched = case
    with tempfile.TemporaryDirectory() as folder:
        path = write_yaml(Path(folder) / "run.yaml", tree)
        load_and_build(path, touched, path)


BASE = yaml.safe_load((DEMO.parent / yaml.safe_load(DEMO.read_text())["extends"]).read_text())
CHILD = {**yaml.safe_load(DEMO.read_text()), "extends": "base.yaml"}  # the demo's config over a copy of its base


@FUZZ
@given(st.booleans(), st.data())
def test_mutated_extends_chains_name_the_file_that_holds_the_mistake(mutate_base, data):
    tree, touched = data.draw(mutated(BASE if mutate_base else CHILD))
    with tempfile.TemporaryDirectory() as folder:
        base, child = Path(folder) / "base.yaml", Path(folder) / "child.yaml"
        write_yaml(base, tree if mutate_base else BASE)
        write_yaml(child, CHILD if mutate_base else tree)
        load_and_build(child, touched, base if mutate_base else child)


def load_task(path: Path, fields: list[str]) -> str:
    """Loads a task config: 'valid', or 'error' for an OfmpnetError that names the file and one of `fields`
    (num_future_steps is judged against num_waypoints: either may be the one that was changed, so a field's
    key is enough)."""
    try:
        TaskConfig.load(path)
    except OfmpnetError as error:
        assert str(path) in str(error) and names_a_field(str(error), fields, last_key_is_enough=True), str(error)
        return "error"
    return "valid"


@FUZZ
@given(mutated(TASK_CONFIG), st.booleans())
def test_mutated_task_configs_load_or_name_file_and_field(case, under_task_key):
    tree, touched = case
    with tempfile.TemporaryDirectory() as folder:
        path = write_yaml(Path(folder) / "task.yaml", {"task": tree} if under_task_key else tree)
        load_task(path, [f"task.{field}" for field in touched] if under_task_key else touched)


@FUZZ
@given(
    st.dictionaries(
        st.sampled_from([*TASK_CONFIG, "unknown_field"]),
        st.one_of(
            st.sampled_from(ABSURD_NUMBERS), st.integers(-(2**40), 2**40), st.sampled_from(("true", "eight", '"text"'))
        ),
        min_size=1,
        max_size=4,
    )
)
def test_absurd_task_textprotos_load_or_name_file_and_field(fields):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "task.textproto"
        path.write_text("".join(f"{name}: {value}\n" for name, value in fields.items()))
        load_task(path, list(fields))
