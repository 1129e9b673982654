"""`TaskConfig`: Waymo's `OccupancyFlowTaskConfig` as a frozen dataclass, loadable from textproto or YAML.

Also the field checks that every config shares (this is the lowest module that holds a config; the run
config and the loss config build on it): a field's type comes from its annotation and its bounds from
`within` / `one_of`; `check_fields` refuses a value outside them with a `FieldError` that names the field,
what it must be and what it holds, and `config_from_mapping` builds a dataclass from a YAML mapping, naming
the file and the dotted path of whatever is wrong.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import re
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml
from google.protobuf import text_format

from ofmpnet import configs
from ofmpnet.errors import ConfigError
from ofmpnet.protos import occupancy_flow_metrics_pb2

T = TypeVar("T")


class FieldError(ConfigError):
    """A config field whose value has the wrong type or lies outside its bounds. `field` is its dotted path
    (`optimizer.lr`), `source` the file (with the override) that set it, once known."""

    def __init__(self, field: str, expected: str, value: Any, source: str | None = None) -> None:
        self.field, self.expected, self.value, self.source = field, expected, value, source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}field '{field}' must be {expected}, got {describe_value(value)}")

    def located(self, source: str | None, section: str) -> FieldError:
        """The same error with the file that set the field and its section's dotted path in front."""
        return FieldError(f"{section}.{self.field}" if section else self.field, self.expected, self.value, source)


@dataclasses.dataclass(frozen=True)
class Bounds:
    """What a field may hold beyond its type: a number in [low, high] (`low_open`: (low, high]; NaN never),
    `special` numbers besides, each with its meaning (-1: "no bound"), or a string among `choices`."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    special: tuple[tuple[int, str], ...] = ()
    choices: tuple[str, ...] = ()

    def allows(self, value: Any) -> bool:
        """Whether `value` (of the field's type) lies within these bounds (numeric ones bound numbers only)."""
        if self.choices:
            return value in self.choices
        if not _is_number(value) or any(value == number for number, _ in self.special):
            return True
        above = value > self.low if self.low_open else value >= self.low
        return bool(above and value <= self.high)

    def describe(self, kind: str) -> str:
        """`kind` ("an integer") in words with these bounds: "-1 (no bound) or an integer in [1, 1000]"."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        opening = "(" if self.low_open else "["
        words = f"{kind} in {opening}{_number(self.low)}, {_number(self.high)}]"
        return " or ".join([*(f"{number} ({meaning})" for number, meaning in self.special), words])


def within(
    low: float, high: float, *, default: Any, low_open: bool = False, special: dict[int, str] | None = None
) -> Any:
    """A dataclass field holding a number in [low, high] (`low_open`: (low, high]) or one of `special`."""
    bounds = Bounds(low, high, low_open, tuple((special or {}).items()))
    return dataclasses.field(default=default, metadata={"bounds": bounds})


def one_of(choices: Iterable[str], *, default: str) -> Any:
    """A dataclass field holding one of `choices`."""
    return dataclasses.field(default=default, metadata={"bounds": Bounds(choices=tuple(choices))})


def check_fields(config: Any) -> None:
    """Raises `FieldError` for the first field of dataclass `config` whose value its type or its bounds
    refuse (numbers are finite wherever bounded)."""
    hints = _hints(type(config))
    for field in dataclasses.fields(config):
        value, hint = getattr(config, field.name), hints[field.name]
        bounds = field.metadata.get("bounds")
        if not _matches(value, hint) or (bounds is not None and value is not None and not bounds.allows(value)):
            raise FieldError(field.name, expected_words(hint, bounds), value)


def config_from_mapping(cls: type[T], raw: Any, source: Callable[[str], str], section: str = "") -> T:
    """A `cls` dataclass from a YAML mapping, nested dataclasses from nested mappings. An unknown key lists
    the known ones; a wrong type or value is a `FieldError`. `source(dotted path)` says which file set it."""
    hints = _hints(cls)
    names = [field.name for field in dataclasses.fields(cls)]
    if not isinstance(raw, dict):
        expected = f"a mapping of its keys ({', '.join(sorted(names))})"
        raise FieldError(section or "<top level>", expected, raw, source(section))
    unknown = sorted(str(key) for key in raw if key not in names)
    if unknown:
        paths = [_join(section, key) for key in unknown]
        known = f" of {section}" if section else ""
        raise ConfigError(
            f"{source(paths[0])}: unknown key(s) {', '.join(repr(path) for path in paths)}; "
            f"the keys{known} are: {', '.join(sorted(names))}"
        )
    values = {}
    for name, value in raw.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = config_from_mapping(hint, value, source, _join(section, name))
        else:
            values[name] = _as_field_type(value, hint)
    try:
        return cls(**values)
    except FieldError as error:  # from cls's own checks: its fields were read from this mapping
        raise error.located(source(_join(section, error.field)), section) from None


def expected_words(hint: Any, bounds: Bounds | None = None) -> str:
    """A field's type (and bounds) in words: "an integer in [1, 1024] or null"."""
    words = []
    for option in _options(hint):
        kind = (
            f"a {option.__name__}"
            if dataclasses.is_dataclass(option)
            else _KIND_WORDS[typing.get_origin(option) or option]
        )
        applies = bounds is not None and (option is str if bounds.choices else option in (int, float))
        words.append(bounds.describe(kind) if applies else kind)
    return " or ".join(words)


def describe_value(value: Any) -> str:
    """A value as a message shows it, with its kind in words: "'eight' (a string)"."""
    if value is None:
        return "null"
    kind = next((words for kind, words in _VALUE_WORDS if isinstance(value, kind)), type(value).__name__)
    text = repr(value)
    return f"{text if len(text) <= 60 else text[:57] + '...'} ({kind})"


_KIND_WORDS = {
    int: "an integer",
    float: "a number",
    str: "a string",
    bool: "true or false",
    type(None): "null",
    list: "a list of strings",
    dict: "a mapping",
}
_VALUE_WORDS = (
    (bool, "a boolean"),
    (int, "an integer"),
    (float, "a number"),
    (str, "a string"),
    (list, "a list"),
    (dict, "a mapping"),
)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _options(hint: Any) -> tuple[Any, ...]:
    """The types of a union (`int | None` -> int, NoneType), or the hint alone."""
    return typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _matches(value: Any, hint: Any) -> bool:
    """Whether `value` is of the field type `hint` (an int counts as a float)."""
    for option in _options(hint):
        origin = typing.get_origin(option) or option
        if option is type(None):
            matched = value is None
        elif origin is list:
            matched = isinstance(value, list) and all(isinstance(item, str) for item in value)
        elif origin in (int, float):
            matched = _is_number(value) and (origin is float or isinstance(value, int))
        else:
            matched = isinstance(value, origin)
        if matched:
            return True
    return False


def _as_field_type(value: Any, hint: Any) -> Any:
    """A YAML value as the field's type reads it: an int where only a float fits becomes a float, a string
    like 1e-4 (YAML 1.1 has no such float) a float, a single path where a list of paths fits a list of one,
    and so each value of a mapping where a typed mapping fits; anything else as it is, for `check_fields` to
    judge."""
    mapping = next((option for option in _options(hint) if typing.get_origin(option) is dict), None)
    if mapping is not None and isinstance(value, dict):
        return {key: _as_field_type(item, typing.get_args(mapping)[1]) for key, item in value.items()}
    options = [typing.get_origin(option) or option for option in _options(hint)]
    if float in options and int not in options:
        if _is_number(value):
            return float(value)
        if str not in options and isinstance(value, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", value):
            return float(value)
    if list in options and isinstance(value, str):
        return [value]
    return value


def _join(section: str, key: str) -> str:
    return f"{section}.{key}" if section else key


def _number(value: float | None) -> str:
    return f"{value:g}" if isinstance(value, float) and not value.is_integer() else f"{int(value)}"


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The 12 fields of `OccupancyFlowTaskConfig`, with Waymo's defaults (the challenge config).

    Bounds, far beyond any sensible task (Waymo's is 10 past steps, 80 future ones, 8 waypoints and 256 x 256
    cells of 1/3.2 m): at most 100 past and 1000 future steps (a multiple of the waypoints); at most 2048
    cells a side (4.2 M cells, 268 MB of float32 flow for 8 waypoints of one scene), with the SDC's cell at
    most 4096 cells from the grid's corner (it may lie outside the grid); at most 100 pixels a metre; at most
    256 agent points a side.
    """

    num_past_steps: int = within(0, 100, default=10)
    num_future_steps: int = within(1, 1000, default=80)
    num_waypoints: int = within(1, 1000, default=8)
    cumulative_waypoints: bool = False
    normalize_sdc_yaw: bool = True
    grid_height_cells: int = within(1, 2048, default=256)
    grid_width_cells: int = within(1, 2048, default=256)
    sdc_y_in_grid: int = within(-4096, 4096, default=192)
    sdc_x_in_grid: int = within(-4096, 4096, default=128)
    # A proto float: Waymo's code sees float32(3.2), and so do we.
    pixels_per_meter: float = within(0, 100, low_open=True, default=float(np.float32(3.2)))
    agent_points_per_side_length: int = within(1, 256, default=48)
    agent_points_per_side_width: int = within(1, 256, default=16)

    def __post_init__(self) -> None:
        check_fields(self)
        object.__setattr__(self, "pixels_per_meter", float(np.float32(self.pixels_per_meter)))
        if self.num_future_steps % self.num_waypoints:
            raise FieldError(
                "num_future_steps", f"a multiple of num_waypoints={self.num_waypoints}", self.num_future_steps
            )

    @property
    def waypoint_size(self) -> int:
        """Steps between two waypoints (10 for the challenge: one waypoint a second)."""
        return self.num_future_steps // self.num_waypoints

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def differing_fields(self, other: TaskConfig) -> list[str]:
        """The names of the fields whose values differ between this config and `other`, in field order."""
        return [name for name in self.fields() if getattr(self, name) != getattr(other, name)]

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "<dict>", section: str = "") -> TaskConfig:
        """The config of a mapping of its fields, checked; errors name `source` and the field's dotted path
        (under `section`)."""
        return config_from_mapping(cls, values, lambda _: source, section)

    @classmethod
    def from_proto(cls, message: occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig) -> TaskConfig:
        return cls(**{name: getattr(message, name) for name in cls.fields()})

    def to_proto(self) -> occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig:
        return occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig(**dataclasses.asdict(self))

    @classmethod
    def from_textproto(cls, path: str | os.PathLike) -> TaskConfig:
        """Reads Waymo's textproto format, e.g. the challenge's `config.textproto`."""
        text = _read_text(path)
        message = occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig()
        try:
            text_format.Parse(text, message)
        except text_format.ParseError as error:
            raise ConfigError(f"{path}: not an OccupancyFlowTaskConfig textproto: {error}") from error
        try:
            return cls.from_proto(message)
        except FieldError as error:
            raise error.located(str(path), "") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> TaskConfig:
        """Reads a YAML mapping of the config fields, bare or as the one key `task:` (as the built-in `challenge`)."""
        try:
            data = yaml.safe_load(_read_text(path)) or {}
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: invalid YAML: {error}") from error
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of task config fields")
        if "task" not in data:
            return cls.from_dict(data, source=str(path))
        if len(data) > 1:
            others = sorted(str(key) for key in data if key != "task")
            raise ConfigError(f"{path}: unknown key(s) {', '.join(map(repr, others))} beside 'task'")
        return cls.from_dict(data["task"], source=str(path), section="task")

    @classmethod
    def load(cls, path: str | os.PathLike) -> TaskConfig:
        """Reads a config file or built-in name (`challenge`; `ofmpnet.configs`) by extension: `.yaml`/`.yml`
        as YAML, anything else as textproto."""
        path = configs.find(path, what="task config")
        if path.suffix.lower() in (".yaml", ".yml"):
            return cls.from_yaml(path)
        return cls.from_textproto(path)


def _read_text(path: str | os.PathLike) -> str:
    try:
        return Path(path).read_text()
    except OSError as error:
        raise ConfigError(f"cannot read task config {path}: {error.strerror}") from error
