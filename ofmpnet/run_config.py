"""Experiment configs of `ofmpnet train`: YAML files (with `extends`) plus `key=value` overrides, checked
against typed sections so that a misspelt key is an error, not a silently ignored setting.

    config = load_run_config("configs/small/ofmpnet_swin_t.yaml", ["data.batch_size=2", "trainer.max_steps=50"])

A file may name a base with `extends: <path relative to it>`; its keys are merged over the base's, section
by section. Data paths are record files or globs; `data.root` names a folder in WOMD's layout, whose
`tf_example/training/*` and `tf_example/validation/*` are the default train and validation sets.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import re
import types
import typing
from pathlib import Path
from typing import Any

import torch
import yaml

from ofmpnet.data.errors import OfmpnetDataError
from ofmpnet.data.io import expand_paths
from ofmpnet.errors import ConfigError
from ofmpnet.losses import LossConfig
from ofmpnet.metrics import METRIC_BY_KEY

_MONITOR = "vehicles_flow_warped_occupancy_auc"
PRECISIONS = ("auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true", "64-true")


@dataclasses.dataclass
class ModelSection:
    """Which registered model, at which preset, with which constructor overrides."""

    name: str = "ofmpnet_swin_t"
    preset: str = "paper"
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class DataSection:
    """Where the scenes are and how they are batched. Paths may be globs; `train`/`val` override `root`."""

    root: str | None = None
    train: list[str] | None = None
    val: list[str] | None = None
    batch_size: int = 4
    val_batch_size: int | None = None  # default: batch_size
    num_workers: int = 4
    shuffle_buffer: int = 64
    val_scenes: int | None = None  # at most this many validation scenes per rank (None: all)
    pin_memory: bool = True
    cache: str | None = None  # folder of built samples (`SampleCache`), for CPUs that cannot keep up; off by default

    def train_paths(self) -> list[str]:
        return self._paths(self.train, "training")

    def val_paths(self) -> list[str]:
        return self._paths(self.val, "validation")

    def _paths(self, given: list[str] | None, split: str) -> list[str]:
        if given is not None:
            return list(given)
        if self.root is None:
            return []
        return [os.path.join(self.root, "tf_example", split, "*")]


OPTIMIZERS = {"nadam": torch.optim.NAdam, "adam": torch.optim.Adam, "adamw": torch.optim.AdamW}


@dataclasses.dataclass
class OptimizerSection:
    """The original code's recipe by default (OFMPNet tools/train.py:138-139): NAdam at 1e-4, halved every
    3 epochs. The paper states Adam."""

    name: str = "nadam"  # a key of OPTIMIZERS
    lr: float = 1e-4
    weight_decay: float = 0.0
    lr_step_epochs: int = 3
    lr_gamma: float = 0.5


@dataclasses.dataclass
class TrainerSection:
    """Run length, hardware and bookkeeping. `precision: auto` is bf16-mixed on GPUs that support it and on
    CPUs where bf16 is measured faster at start (`train.cpu_bf16_is_faster`), else 32-true. `max_time` takes
    seconds, "90s", "30m", "2h" or Lightning's "DD:HH:MM:SS"."""

    max_epochs: int = 15
    max_steps: int = -1
    max_time: str | int | float | None = None
    accelerator: str = "auto"
    devices: int | str = "auto"
    num_nodes: int = 1
    precision: str = "auto"
    gradient_clip_val: float | None = 5.0
    log_every_n_steps: int = 50
    val_every_n_epochs: int = 1
    val_check_interval: int | float | None = None  # steps (int, across epochs) or fraction of an epoch
    checkpoint_every_n_steps: int = 500
    on_nonfinite_loss: str = "raise"  # raise, or skip the step (and count it)
    monitor: str = _MONITOR
    num_images: int = 2  # validation scenes rendered to TensorBoard at each validation
    sync_batchnorm: bool = True  # under DDP, so BatchNorm sees the global batch
    deterministic: bool = False
    progress_bar: bool = True


@dataclasses.dataclass
class RunConfig:
    """One experiment: everything `ofmpnet train` needs, saved beside its outputs and in its checkpoints."""

    name: str = "run"
    out_dir: str = "runs"
    seed: int = 0
    model: ModelSection = dataclasses.field(default_factory=ModelSection)
    data: DataSection = dataclasses.field(default_factory=DataSection)
    loss: dict[str, Any] = dataclasses.field(default_factory=dict)  # LossConfig fields
    optimizer: OptimizerSection = dataclasses.field(default_factory=OptimizerSection)
    trainer: TrainerSection = dataclasses.field(default_factory=TrainerSection)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name

    def loss_config(self) -> LossConfig:
        return LossConfig(**self.loss)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> None:
        """Checks values and that every data path matches files, before any work starts."""
        try:
            self.loss_config()
        except TypeError as error:
            raise ConfigError(f"loss: {error}") from error
        if self.optimizer.name not in OPTIMIZERS:
            raise ConfigError(f"optimizer.name must be one of {', '.join(OPTIMIZERS)}, not {self.optimizer.name!r}")
        if self.trainer.on_nonfinite_loss not in ("raise", "skip"):
            raise ConfigError(
                f"trainer.on_nonfinite_loss must be raise or skip, not {self.trainer.on_nonfinite_loss!r}"
            )
        if self.trainer.monitor not in METRIC_BY_KEY:
            raise ConfigError(
                f"trainer.monitor must be one of {', '.join(METRIC_BY_KEY)}, not {self.trainer.monitor!r}"
            )
        if self.trainer.precision not in PRECISIONS:
            raise ConfigError(
                f"trainer.precision must be one of {', '.join(PRECISIONS)}, not {self.trainer.precision!r}"
            )
        if self.trainer.accelerator not in ("auto", "cpu", "gpu", "cuda", "mps"):
            raise ConfigError(
                f"trainer.accelerator must be auto, cpu, gpu, cuda or mps, not {self.trainer.accelerator!r}"
            )
        if self.data.batch_size < 1:
            raise ConfigError(f"data.batch_size must be at least 1, not {self.data.batch_size}")
        max_time_delta(self.trainer.max_time)
        for split, paths in (("train", self.data.train_paths()), ("val", self.data.val_paths())):
            if not paths:
                raise ConfigError(f"data.{split}: no paths (set data.root or data.{split})")
            try:
                expand_paths(paths)
            except OfmpnetDataError as error:
                raise ConfigError(f"data.{split}: {error}") from error


def load_run_config(path: str | os.PathLike, overrides: typing.Sequence[str] = ()) -> RunConfig:
    """The RunConfig of a YAML file (following `extends`), with `key=value` overrides (dotted keys, YAML
    values: `trainer.max_steps=100`, `data.train=[a/*, b/*]`)."""
    raw = _read_yaml(Path(path), seen=())
    for override in overrides:
        key, sep, value = override.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {override!r} is not key=value")
        # YAML 1.1 reads 1:00:00:00 as a base-60 integer; a duration like that stays text.
        parsed = value if re.fullmatch(r"\d+(:\d\d)+", value.strip()) else yaml.safe_load(value)
        _set_dotted(raw, key.strip(), parsed)
    return run_config_from_dict(raw)


def run_config_from_dict(raw: dict[str, Any]) -> RunConfig:
    """A RunConfig from its dict form (`RunConfig.to_dict`, or a checkpoint's hyper-parameters), checked."""
    return _build(RunConfig, raw, "config")


def max_time_delta(value: str | int | float | None) -> datetime.timedelta | None:
    """`trainer.max_time` as a timedelta (None: no bound)."""
    if value is None:
        return None
    text = str(value).strip()
    if match := re.fullmatch(r"(\d+(?:\.\d+)?)\s*([smhd]?)", text):
        unit = {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}[match.group(2)]
        return datetime.timedelta(seconds=float(match.group(1)) * unit)
    if match := re.fullmatch(r"(\d+):(\d\d):(\d\d):(\d\d)", text):
        days, hours, minutes, seconds = map(int, match.groups())
        return datetime.timedelta(days=days, hours=hours, minutes=minutes, seconds=seconds)
    raise ConfigError(f"trainer.max_time {value!r}: use seconds, 90s, 30m, 2h, 1d or DD:HH:MM:SS")


def _read_yaml(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    resolved = path.resolve()
    if resolved in seen:
        raise ConfigError(f"{path}: `extends` loops back to itself")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as error:
        raise ConfigError(f"cannot read config {path}: {error.strerror or error}") from error
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML: {error}") from error
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    base = data.pop("extends", None)
    if base is None:
        return data
    return _merge(_read_yaml(path.parent / base, seen + (resolved,)), data)


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """`top` over `base`, recursively for mappings (a model's `overrides` included)."""
    merged = dict(base)
    for key, value in top.items():
        both_mappings = isinstance(value, dict) and isinstance(merged.get(key), dict)
        merged[key] = _merge(merged[key], value) if both_mappings else value
    return merged


def _set_dotted(raw: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    node = raw
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {key}: {part} is not a section")
    node[last] = value


def _build(cls: type, raw: Any, where: str) -> Any:
    """A `cls` dataclass from a mapping, recursively; unknown keys and wrong types name their place."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping, got {raw!r}")
    hints = typing.get_type_hints(cls)
    fields = {field.name for field in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    values = {}
    for name, value in raw.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, value, f"{where}.{name}")
        else:
            values[name] = _coerce(value, hint, f"{where}.{name}")
    return cls(**values)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` checked against a field's type hint (str | None, list[str] | None, int | str, ...); a
    single path where a list is expected becomes a list of one."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    if value is None and type(None) in options:
        return None
    for option in options:
        origin = typing.get_origin(option) or option
        if origin is list:
            if isinstance(value, str):
                return [value]
            if isinstance(value, list) and all(isinstance(item, str) for item in value):
                return value
        elif origin is dict and isinstance(value, dict):
            return value
        elif origin is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        elif origin is float and isinstance(value, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", value):
            return float(value)  # YAML 1.1 reads 1e-4 (no dot) as a string
        elif origin is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        elif origin in (str, bool) and isinstance(value, origin):
            return value
    raise ConfigError(f"{where}: {value!r} is not a {hint}")
