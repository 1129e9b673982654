"""Experiment configs of `ofmpnet train`: YAML files (with `extends`) plus `key=value` overrides, checked
against typed sections so that a misspelt key is an error, not a silently ignored setting.

    config = load_run_config("small/ofmpnet_swin_t", ["data.batch_size=2", "trainer.max_steps=50"])

A config is a YAML path or a built-in name (`ofmpnet.configs`: a path wins). A file may name a base with
`extends: <path relative to it, or a built-in name>`; its keys are merged over the base's, section
by section. Data paths are record files or globs; `data.root` names a folder in WOMD's layout, whose
`tf_example/training/*` and `tf_example/validation/*` are the default train and validation sets.

Every field has a type and, where a value can be absurd, bounds that no sensible run needs to exceed (each
section's docstring lists them). A wrong type, a value out of bounds or an unknown key is a `FieldError`
(a `ConfigError`) that names the file (or the override) that set it, the field's dotted path (`optimizer.lr`)
and what it must be.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import re
import typing
from pathlib import Path
from typing import Any

import torch
import yaml

from ofmpnet import configs, models
from ofmpnet.data.errors import OfmpnetDataError
from ofmpnet.data.io import expand_paths
from ofmpnet.data.womd import split_glob
from ofmpnet.errors import ConfigError
from ofmpnet.losses import LossConfig
from ofmpnet.metrics import METRIC_NAMES
from ofmpnet.models.base import PRESETS
from ofmpnet.samples import BUILD_ON, builds_on_device
from ofmpnet.task import FieldError, check_fields, config_from_mapping, one_of, within

_MONITOR = "vehicles_flow_warped_occupancy_auc"
PRECISIONS = ("auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true", "64-true")
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")
MAX_TIME = datetime.timedelta(days=365)
_MAX_TIME_WORDS = "a duration of at most 365 days: seconds, 90s, 30m, 2h, 1d or DD:HH:MM:SS"
_NO_BOUND = {-1: "no bound"}
BATCH_SIZE_SCOPES = ("per_device", "global")


class _Section:
    """Base of the run config's sections: checked when built, and again by `RunConfig.validate` (flags may
    change a section after loading)."""

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """Raises `FieldError` for the first field whose type or bounds refuse its value."""
        check_fields(self)


@dataclasses.dataclass
class ModelSection(_Section):
    """Which registered model, at which preset, with which constructor overrides (the model checks those)."""

    name: str = "ofmpnet_swin_t"
    preset: str = one_of(PRESETS, default="paper")
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)

    def check(self) -> None:
        super().check()
        known = models.list_models()
        if self.name not in known:
            raise FieldError("name", "a registered model: " + ", ".join(known), self.name)
        if not all(isinstance(key, str) for key in self.overrides):
            raise FieldError("overrides", "a mapping of the model's option names", self.overrides)


@dataclasses.dataclass
class DataSection(_Section):
    """Where the scenes are and how they are batched. Paths may be globs; `train`/`val` override `root`.

    `batch_size_scope`: "per_device" (the default), `batch_size` and `val_batch_size` are each process's
    batch; "global", they are the batch of all processes together, divided by the world size (which must
    divide them), so that a recipe's batch holds on any number of devices (the as-written configs' 18, the
    paper's 6 V100s of 3, ofmpnet.tex:388).

    Bounds: batches of 1 to 1024 scenes, 0 to 256 loader workers, a shuffle buffer of at most 4096 raw
    scenes (~1 MB each), 1 to 10^8 validation scenes per rank.
    """

    root: str | None = None
    train: list[str] | None = None
    val: list[str] | None = None
    batch_size: int = within(1, 1024, default=4)
    val_batch_size: int | None = within(1, 1024, default=None)  # default: batch_size
    batch_size_scope: str = one_of(BATCH_SIZE_SCOPES, default="per_device")
    num_workers: int = within(0, 256, default=4)
    shuffle_buffer: int = within(0, 4096, default=64)
    # at most this many validation scenes per rank (None: all)
    val_scenes: int | None = within(1, 10**8, default=None)
    pin_memory: bool = True
    cache: str | None = None  # folder of built samples (`SampleCache`), for CPUs that cannot keep up; off by default
    # where samples are built (`samples.BUILD_ON`): "worker"; "device", the workers only parse and the training
    # step's device builds each batch; "auto", device on a GPU unless `cache` is set
    build_on: str = one_of(BUILD_ON, default="auto")

    def check(self) -> None:
        super().check()
        if self.build_on == "device" and self.cache is not None:
            raise FieldError("build_on", "worker or auto where data.cache is set (the cache holds samples that the "
                                         "workers built)", self.build_on)

    def builds_on_device(self, accelerator: str) -> bool:
        """Whether this run's samples are built on the training device (`accelerator`: Lightning's, resolved)."""
        gpu = accelerator in ("gpu", "cuda")
        return self.cache is None and builds_on_device(self.build_on, "cuda" if gpu else "cpu")

    def device_batch_size(self, world_size: int, validation: bool = False) -> int:
        """The training (or `validation`) batch of one process among `world_size`: the configured batch, or
        under the "global" scope that divided by `world_size`; a `FieldError` where it does not divide."""
        field = "val_batch_size" if validation and self.val_batch_size is not None else "batch_size"
        size = getattr(self, field)
        if self.batch_size_scope == "per_device":
            return size
        if size % world_size:
            raise FieldError(field, f"divisible by the world size {world_size} (batch_size_scope: global shares "
                                    f"it among the processes; per_device would not)", size)
        return size // world_size

    def train_paths(self) -> list[str]:
        return self._paths(self.train, "training")

    def val_paths(self) -> list[str]:
        return self._paths(self.val, "validation")

    def _paths(self, given: list[str] | None, split: str) -> list[str]:
        if given is not None:
            return list(given)
        if self.root is None:
            return []
        return [split_glob(self.root, split)]


OPTIMIZERS = {"nadam": torch.optim.NAdam, "adam": torch.optim.Adam, "adamw": torch.optim.AdamW}
SCHEDULES = ("step", "cosine", "linear")  # `training.schedule`


@dataclasses.dataclass
class OptimizerSection(_Section):
    """The original code's recipe by default (OFMPNet tools/train.py:138-139): NAdam at 1e-4, halved every
    3 epochs (`schedule: step`). The paper states Adam. `schedule: cosine` or `linear` warms up over
    `warmup_steps` and decays to `lr * lr_floor` where the run's budget (max_steps, max_epochs or max_time)
    ends (`training.schedule`).

    Bounds: a learning rate in (0, 10], weight decay in [0, 10], a step of 1 to 10^6 epochs, gamma in (0, 1],
    0 to 10^9 warm-up steps, a floor in [0, 1].
    """

    name: str = one_of(OPTIMIZERS, default="nadam")
    lr: float = within(0, 10, low_open=True, default=1e-4)
    weight_decay: float = within(0, 10, default=0.0)
    schedule: str = one_of(SCHEDULES, default="step")
    lr_step_epochs: int = within(1, 10**6, default=3)
    lr_gamma: float = within(0, 1, low_open=True, default=0.5)
    warmup_steps: int = within(0, 10**9, default=0)
    lr_floor: float = within(0, 1, default=0.01)

    def check(self) -> None:
        super().check()
        if self.warmup_steps and self.schedule == "step":
            raise FieldError("warmup_steps", "0 with schedule: step (a warm-up belongs to the budget schedules, "
                                             "cosine and linear)", self.warmup_steps)


@dataclasses.dataclass
class TrainerSection(_Section):
    """Run length, hardware and bookkeeping. `precision: auto` is bf16-mixed on GPUs that support it and on
    CPUs where bf16 is measured faster at start (`training.cpu_bf16_is_faster`), else 32-true. `max_time` takes
    seconds, "90s", "30m", "2h" or Lightning's "DD:HH:MM:SS".

    Bounds: 1 to 10^6 epochs and 1 to 10^9 steps (-1: no bound), at most 365 days, 1 to 1024 devices a node
    (a count, "auto" or ids like "0,1"), 1 to 10^4 nodes, a clipping norm in [0, 10^6], step intervals of 1
    to 10^9 steps (validation: or a fraction of an epoch in (0, 1]), 0 to 100 images, an EMA decay in (0, 1).
    """

    max_epochs: int = within(1, 10**6, special=_NO_BOUND, default=15)
    max_steps: int = within(1, 10**9, special=_NO_BOUND, default=-1)
    max_time: str | int | float | None = None
    accelerator: str = one_of(ACCELERATORS, default="auto")
    devices: int | str = "auto"
    num_nodes: int = within(1, 10**4, default=1)
    precision: str = one_of(PRECISIONS, default="auto")
    gradient_clip_val: float | None = within(0, 1e6, default=5.0)
    # a moving average of the weights with this decay (`training.schedule.ema_average`), validated, saved and
    # loaded by evaluate and predict; None: none
    ema_decay: float | None = within(0, 1, low_open=True, default=None)
    log_every_n_steps: int = within(1, 10**9, default=50)
    val_every_n_epochs: int = within(1, 10**6, default=1)
    val_check_interval: int | float | None = None  # steps (int, across epochs) or fraction of an epoch
    checkpoint_every_n_steps: int = within(1, 10**9, default=500)
    on_nonfinite_loss: str = one_of(("raise", "skip"), default="raise")  # raise, or skip the step (and count it)
    monitor: str = one_of(METRIC_NAMES, default=_MONITOR)  # a challenge metric
    num_images: int = within(0, 100, default=2)  # validation scenes rendered to TensorBoard at each validation
    sync_batchnorm: bool = True  # under DDP, so BatchNorm sees the global batch
    deterministic: bool = False
    progress_bar: bool = True

    def check(self) -> None:
        super().check()
        max_time_delta(self.max_time)
        devices = self.devices
        if not (
            1 <= devices <= 1024
            if isinstance(devices, int)
            else devices == "auto" or re.fullmatch(r"\d+(,\d+)*,?", devices.replace(" ", ""))
        ):
            raise FieldError("devices", "a count in [1, 1024], auto or device ids like '0,1'", devices)
        if self.ema_decay is not None and self.ema_decay >= 1:
            raise FieldError("ema_decay", "a decay in (0, 1) or null (1 would never move the average)", self.ema_decay)
        if self.ema_decay is not None and self.precision in ("bf16-true", "16-true"):
            raise FieldError("ema_decay", f"null with precision {self.precision}: a half-precision average cannot "
                                          f"take steps of (1 - decay) of a weight's change", self.ema_decay)
        interval = self.val_check_interval
        if not (interval is None or (1 <= interval <= 10**9 if isinstance(interval, int) else 0 < interval <= 1)):
            raise FieldError(
                "val_check_interval",
                "a step count in [1, 1000000000], a fraction of an epoch in (0, 1] or null",
                interval,
            )


@dataclasses.dataclass
class RunConfig(_Section):
    """One experiment: everything `ofmpnet train` needs, saved beside its outputs and in its checkpoints.
    The seed is in [0, 2^32 - 1] (numpy's seeds)."""

    name: str = "run"
    out_dir: str = "runs"
    seed: int = within(0, 2**32 - 1, default=0)
    model: ModelSection = dataclasses.field(default_factory=ModelSection)
    data: DataSection = dataclasses.field(default_factory=DataSection)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optimizer: OptimizerSection = dataclasses.field(default_factory=OptimizerSection)
    trainer: TrainerSection = dataclasses.field(default_factory=TrainerSection)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> None:
        """Checks every section again (flags may have changed them since loading) and that every data path
        matches files, before any work starts."""
        sections = {
            "": self,
            "model": self.model,
            "data": self.data,
            "optimizer": self.optimizer,
            "trainer": self.trainer,
        }
        for name, section in sections.items():
            try:
                section.check()
            except FieldError as error:
                raise error.located(None, name) from None
        bounded = self.trainer.max_steps > 0 or self.trainer.max_epochs > 0 or self.trainer.max_time is not None
        if self.optimizer.schedule != "step" and not bounded:
            raise ConfigError(f"optimizer.schedule={self.optimizer.schedule} decays over the run's budget: give "
                              f"trainer.max_steps, max_epochs or max_time")
        for split, paths in (("train", self.data.train_paths()), ("val", self.data.val_paths())):
            if not paths:
                raise ConfigError(f"data.{split}: no paths (set data.root or data.{split})")
            try:
                expand_paths(paths)
            except OfmpnetDataError as error:
                raise ConfigError(f"data.{split}: {error}") from error


def load_run_config(path: str | os.PathLike, overrides: typing.Sequence[str] = ()) -> RunConfig:
    """The RunConfig of a YAML file or built-in config name (following `extends`), with `key=value` overrides
    (dotted keys, YAML values: `trainer.max_steps=100`, `data.train=[a/*, b/*]`). Errors name the file or
    override at fault."""
    path = configs.find(path)
    raw, origins = _read_yaml(path, seen=())
    for override in overrides:
        key, sep, value = override.partition("=")
        key, setter = key.strip(), f"{path} (override {override})"
        if not sep or not key:
            raise ConfigError(f"{setter}: not key=value")
        # YAML 1.1 reads 1:00:00:00 as a base-60 integer; a duration like that stays text.
        try:
            parsed = value if re.fullmatch(r"\d+(:\d\d)+", value.strip()) else yaml.safe_load(value)
        except yaml.YAMLError as error:
            raise ConfigError(f"{setter}: the value is not valid YAML: {error}") from error
        _set_dotted(raw, key, parsed, setter)
        _claim(origins, key, parsed, setter)

    def source(field: str) -> str:
        """The file (or override) that set `field` or, failing that, its nearest section."""
        parts = field.split(".")
        return next(
            (origins[".".join(parts[:end])] for end in range(len(parts), 0, -1) if ".".join(parts[:end]) in origins),
            str(path),
        )

    return config_from_mapping(RunConfig, raw, source)


# A `key=value` override: a dotted key of identifiers, then `=`. `epoch=3-step=9.ckpt` matches too, so a word
# that names an existing file is not an override (`is_override`).
_OVERRIDE = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*=.*", re.DOTALL)


def is_override(word: str) -> bool:
    """Whether a command-line word is a `key=value` config override rather than a path (an existing file, or a
    word whose part before `=` is not a dotted key)."""
    return bool(_OVERRIDE.fullmatch(word)) and not os.path.exists(word)


def run_config_from_dict(raw: dict[str, Any], source: str = "config") -> RunConfig:
    """A RunConfig from its dict form (`RunConfig.to_dict`, or a checkpoint's hyper-parameters), checked;
    errors name `source`."""
    return config_from_mapping(RunConfig, raw, lambda _: source)


def max_time_delta(value: str | int | float | None) -> datetime.timedelta | None:
    """`trainer.max_time` as a timedelta (None: no bound); `FieldError` for anything but a duration in
    (0, 365 days]."""
    if value is None:
        return None
    text = str(value).strip()
    seconds = None
    if match := re.fullmatch(r"(\d+(?:\.\d+)?)\s*([smhd]?)", text):
        seconds = float(match.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}[match.group(2)]
    elif match := re.fullmatch(r"(\d+):(\d\d):(\d\d):(\d\d)", text):
        days, hours, minutes, rest = map(int, match.groups())
        seconds = ((days * 24 + hours) * 60 + minutes) * 60 + rest
    if seconds is None or not 0 < seconds <= MAX_TIME.total_seconds():
        raise FieldError("max_time", _MAX_TIME_WORDS, value)
    return datetime.timedelta(seconds=seconds)


def _read_yaml(
    path: Path, seen: tuple[Path, ...], via: tuple[Path, str] | None = None
) -> tuple[dict[str, Any], dict[str, str]]:
    """A config file's mapping merged over its bases', and the file that set each section and key (by
    dotted path). `via`: the file that extends this one, and how it names it."""
    resolved = path.resolve()
    if resolved in seen:
        raise ConfigError(f"{path}: `extends` loops back to itself")
    which = f"{via[0]} extends {via[1]!r}, which" if via else None
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError) as error:
        reason = (error.strerror or error) if isinstance(error, OSError) else "is not UTF-8 text"
        raise ConfigError(
            f"{which} cannot be read: {reason}" if which else f"cannot read config {path}: {reason}"
        ) from error
    except yaml.YAMLError as error:
        raise ConfigError(
            f"{which} is not valid YAML: {error}" if which else f"{path}: not valid YAML: {error}"
        ) from error
    if not isinstance(data, dict):
        raise ConfigError(
            f"{which} holds no mapping at the top level" if which else f"{path}: expected a mapping at the top level"
        )
    base = data.pop("extends", None)
    origins: dict[str, str] = {}
    for key, value in data.items():
        _claim(origins, str(key), value, str(path))
    if base is None:
        return data, origins
    if not isinstance(base, str):
        raise FieldError("extends", "the path of a config, relative to this one, or a built-in name", base, str(path))
    base_data, base_origins = _read_yaml(configs.resolve_base(base, path), seen + (resolved,), (path, base))
    return _merge(base_data, data), {**base_origins, **origins}


def _claim(origins: dict[str, str], key: str, value: Any, source: str) -> None:
    """Records `source` as the setter of dotted `key` and of everything under it."""
    origins[key] = source
    if isinstance(value, dict):
        for child, inner in value.items():
            _claim(origins, f"{key}.{child}", inner, source)


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """`top` over `base`, recursively for mappings (a model's `overrides` included)."""
    merged = dict(base)
    for key, value in top.items():
        both_mappings = isinstance(value, dict) and isinstance(merged.get(key), dict)
        merged[key] = _merge(merged[key], value) if both_mappings else value
    return merged


def _set_dotted(raw: dict[str, Any], key: str, value: Any, setter: str) -> None:
    """Sets dotted `key` of `raw` to `value`, making the sections on the way; `setter` names the override."""
    *parents, last = key.split(".")
    node = raw
    for depth, part in enumerate(parents, 1):
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{setter}: '{'.'.join(parents[:depth])}' is not a section")
    node[last] = value
