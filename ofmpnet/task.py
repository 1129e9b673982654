"""`TaskConfig`: Waymo's `OccupancyFlowTaskConfig` as a frozen dataclass, loadable from textproto or YAML."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from google.protobuf import text_format

from ofmpnet.errors import ConfigError
from ofmpnet.protos import occupancy_flow_metrics_pb2


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The 12 fields of `OccupancyFlowTaskConfig`, with Waymo's defaults (the challenge config)."""

    num_past_steps: int = 10
    num_future_steps: int = 80
    num_waypoints: int = 8
    cumulative_waypoints: bool = False
    normalize_sdc_yaw: bool = True
    grid_height_cells: int = 256
    grid_width_cells: int = 256
    sdc_y_in_grid: int = 192
    sdc_x_in_grid: int = 128
    # A proto float: Waymo's code sees float32(3.2), and so do we.
    pixels_per_meter: float = float(np.float32(3.2))
    agent_points_per_side_length: int = 48
    agent_points_per_side_width: int = 16

    def __post_init__(self) -> None:
        object.__setattr__(self, "pixels_per_meter", float(np.float32(self.pixels_per_meter)))
        positive = (
            "num_future_steps", "num_waypoints", "grid_height_cells", "grid_width_cells",
            "agent_points_per_side_length", "agent_points_per_side_width",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_past_steps < 0:
            raise ConfigError(f"num_past_steps must be >= 0, got {self.num_past_steps}")
        if self.num_future_steps % self.num_waypoints:
            raise ConfigError(
                f"num_future_steps={self.num_future_steps} must be a multiple of num_waypoints={self.num_waypoints}"
            )
        if not self.pixels_per_meter > 0:
            raise ConfigError(f"pixels_per_meter must be > 0, got {self.pixels_per_meter}")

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
    def from_dict(cls, values: dict[str, Any], source: str = "<dict>") -> TaskConfig:
        unknown = sorted(set(values) - set(cls.fields()))
        if unknown:
            raise ConfigError(f"{source}: unknown task config field(s) {unknown}")
        return cls(**values)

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
        return cls.from_proto(message)

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> TaskConfig:
        """Reads a YAML mapping of the config fields, bare or under a `task:` key (as configs/challenge.yaml)."""
        try:
            data = yaml.safe_load(_read_text(path)) or {}
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: invalid YAML: {error}") from error
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of task config fields")
        if isinstance(data.get("task"), dict):
            data = data["task"]
        return cls.from_dict(data, source=str(path))

    @classmethod
    def load(cls, path: str | os.PathLike) -> TaskConfig:
        """Reads a config by extension: `.yaml`/`.yml` as YAML, anything else as textproto."""
        if Path(path).suffix.lower() in (".yaml", ".yml"):
            return cls.from_yaml(path)
        return cls.from_textproto(path)


def _read_text(path: str | os.PathLike) -> str:
    try:
        return Path(path).read_text()
    except OSError as error:
        raise ConfigError(f"cannot read task config {path}: {error.strerror}") from error
