"""Model inputs: the one contract between the data and every model in the zoo.

`ModelInputs` is what a model's `forward` takes and `FeatureConfig` fixes its sizes; the channel names say
what each input and output channel holds. Models import this module alone: the builder that makes
ModelInputs from Scenes (`ofmpnet.features.build_inputs`, with Waymo's grids and the constant-velocity
extrapolation) is not loaded with them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Self

import torch

from ofmpnet.data.scene import AGENT_TYPES
from ofmpnet.errors import ConfigError
from ofmpnet.task import TaskConfig

# The drawn channels of `ModelInputs.road_map`: 1 where the feature is, 0 elsewhere.
DRAWN_ROAD_MAP_CHANNELS = (
    "lane_center",
    "road_line",
    "road_edge",
    "crosswalk",
    "stop_sign",
    "light_stop",  # current traffic-light state at its stop point: stop / caution / go / unknown
    "light_caution",
    "light_go",
    "light_unknown",
)
# The direction of travel of the lane centres in a cell: the mean of their unit directions in grid cells
# (column, row; the axes of the flow's dx, dy), so 1 long where the lanes there agree, shorter where they
# cross, 0 where there is no lane.
LANE_DIRECTION_CHANNELS = ("lane_direction_dx", "lane_direction_dy")
ROAD_MAP_CHANNELS = DRAWN_ROAD_MAP_CHANNELS + LANE_DIRECTION_CHANNELS
# Where the lane directions sit in `ModelInputs.road_map`'s channels.
LANE_DIRECTION = slice(len(DRAWN_ROAD_MAP_CHANNELS), len(ROAD_MAP_CHANNELS))
# Per-step features of `ModelInputs.agents`, in order, in the SDC frame.
AGENT_FEATURES = ("x", "y", "velocity_x", "velocity_y", "yaw")
AGENT_TYPE_CHANNELS = ("vehicle", "pedestrian", "cyclist")
# Channels of `ModelInputs.constant_velocity`, per waypoint.
CONSTANT_VELOCITY_CHANNELS = ("occupancy", "flow_dx", "flow_dy", "occupancy_speed_spread")
# Channels of `ModelInputs.history_occupancy`.
HISTORY_OCCUPANCY_CHANNELS = ("vehicles", "pedestrians_and_cyclists")
# Output of every model: [B, K, C x OUTPUT_CHANNELS, H, W] for its C `output_classes`, class-major: class c's
# channels at 4c..4c+3, the vehicles' (the challenge's class, always first) at 0..3.
OUTPUT_CHANNELS = ("observed_occupancy_logit", "occluded_occupancy_logit", "flow_dx", "flow_dy")
# The classes a model predicts by default: the challenge's.
VEHICLES_ONLY = ("vehicles",)


def check_output_classes(classes: Sequence[str]) -> tuple[str, ...]:
    """`classes` as a tuple, checked to name agent types of `data.scene.AGENT_TYPES`, each once, vehicles first (so
    that the output's first channels are always the challenge's); a ConfigError naming `output_classes`
    otherwise."""
    names = tuple(classes) if not isinstance(classes, str) else (classes,)
    unknown = [name for name in names if name not in AGENT_TYPES]
    if unknown or not names or names[0] != "vehicles" or len(set(names)) != len(names):
        raise ConfigError(f"output_classes must list classes of {list(AGENT_TYPES)}, vehicles first, each once; "
                          f"got {list(names)}")
    return names


def class_output(output: torch.Tensor, index: int) -> torch.Tensor:
    """A model's output [B, K, 4 C, H, W] -> class `index`'s [B, K, 4, H, W] (index 0: the vehicles)."""
    channels = len(OUTPUT_CHANNELS)
    return output[:, :, index * channels: (index + 1) * channels]


def vehicle_output(output: torch.Tensor) -> torch.Tensor:
    """The vehicles' [B, K, 4, H, W] of a model's output: what the challenge's metrics, submissions, pictures
    and exported graphs take."""
    return class_output(output, 0)


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Sizes of the model inputs, and what `ModelInputs.constant_velocity` holds. The output grid is the task's;
    the history input grid, centred on the same SDC frame at the same resolution, may be wider so that agents
    about to enter are seen. With `follow_lanes`, the constant-velocity prediction is
    `extrapolation.follow_lanes`' (moving vehicles drive their lane), else the straight one; its
    `occupancy_speed_spread` channel is the mean of its occupancy at the current speeds times each of
    `speed_factors` (`extrapolation.speed_spread_occupancy`; with the default (1.0,), its occupancy)."""

    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    input_height_cells: int = 512
    input_width_cells: int = 512
    num_observed_agents: int = 48
    num_approaching_agents: int = 16
    follow_lanes: bool = False
    speed_factors: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        # One spelling of each setting (a list, or 1 for 1.0, would make another sample-cache folder).
        factors = tuple(float(factor) for factor in self.speed_factors)
        if not factors or not all(math.isfinite(factor) and factor >= 0 for factor in factors):
            raise ValueError(f"speed_factors must be one or more finite numbers of 0 or more, not {list(factors)}")
        object.__setattr__(self, "speed_factors", factors)

    @property
    def num_agents(self) -> int:
        return self.num_observed_agents + self.num_approaching_agents

    @property
    def num_history_steps(self) -> int:
        return self.task.num_past_steps + 1


class TensorFields:
    """Base of the dataclasses of tensors that share a leading batch axis (`ModelInputs`,
    `samples.Targets`): moved, pinned and concatenated field by field; an optional field left None stays None."""

    def map(self, function: Callable[[torch.Tensor], torch.Tensor]) -> Self:
        """The same dataclass with `function` applied to each tensor field."""
        return type(self)(**{field.name: None if (value := getattr(self, field.name)) is None else function(value)
                             for field in dataclasses.fields(self)})

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Self:
        return self.map(lambda tensor: tensor.to(device, non_blocking=non_blocking))

    @classmethod
    def cat(cls, parts: Sequence[Self]) -> Self:
        """The parts joined along their batch axis (a field that the first part leaves None stays None)."""
        return cls(**{field.name: None if getattr(parts[0], field.name) is None
                      else torch.cat([getattr(part, field.name) for part in parts])
                      for field in dataclasses.fields(cls)})


@dataclasses.dataclass
class ModelInputs(TensorFields):
    """A batch of model inputs (all float32 unless noted), B scenes.

    - history_occupancy [B, 2, T, Hin, Win]: occupancy of HISTORY_OCCUPANCY_CHANNELS at the T = 11 history
      steps, on the input grid;
    - history_flow [B, 2, Hin, Win]: backward flow (dx, dy, grid cells) of vehicles from 1 s ago to now;
    - road_map [B, len(ROAD_MAP_CHANNELS), H, W]: on the output grid, the drawn map (0 or 1) and the lanes'
      direction of travel (signed, at most 1 long);
    - agents [B, N, T, len(AGENT_FEATURES)]: trajectories, normalised; N = observed + approaching agents;
    - agent_types [B, N, len(AGENT_TYPE_CHANNELS)]: one-hot;
    - agent_valid [B, N, T] bool: which states exist (padding agents are all False);
    - constant_velocity [B, K, len(CONSTANT_VELOCITY_CHANNELS), H, W]: the constant-velocity prediction on
      the output grid at the K waypoints: its vehicle occupancy (0 or 1), backward flow (grid cells), and
      occupancy spread over speeds (0..1; `FeatureConfig.speed_factors`).
    """

    history_occupancy: torch.Tensor
    history_flow: torch.Tensor
    road_map: torch.Tensor
    agents: torch.Tensor
    agent_types: torch.Tensor
    agent_valid: torch.Tensor
    constant_velocity: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.history_occupancy.shape[0])

    def constant_velocity_parts(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`constant_velocity`'s occupancy [B, K, H, W] and flow [B, K, 2, H, W] (views)."""
        return self.constant_velocity[:, :, 0], self.constant_velocity[:, :, 1:3]

    def speed_spread(self) -> torch.Tensor:
        """`constant_velocity`'s occupancy spread over speeds [B, K, H, W] (a view)."""
        return self.constant_velocity[:, :, CONSTANT_VELOCITY_CHANNELS.index("occupancy_speed_spread")]

    @classmethod
    def random(cls, config: FeatureConfig, batch_size: int, generator: torch.Generator | None = None) -> ModelInputs:
        """A valid random batch (sparse occupancy, a few valid agents), for tests, benchmarks and export."""
        t, n, k = config.num_history_steps, config.num_agents, config.task.num_waypoints
        h_in, w_in = config.input_height_cells, config.input_width_cells
        h, w = config.task.grid_height_cells, config.task.grid_width_cells

        def rand(*shape: int) -> torch.Tensor:
            return torch.rand(shape, generator=generator)

        valid = rand(batch_size, n, 1) < 0.5
        types = torch.nn.functional.one_hot(
            torch.randint(0, len(AGENT_TYPE_CHANNELS), (batch_size, n), generator=generator), len(AGENT_TYPE_CHANNELS)
        ).float()
        inputs = cls(
            history_occupancy=(rand(batch_size, len(HISTORY_OCCUPANCY_CHANNELS), t, h_in, w_in) < 0.05).float(),
            history_flow=(
                torch.randn((batch_size, 2, h_in, w_in), generator=generator) * (rand(batch_size, 1, h_in, w_in) < 0.05)
            ),
            road_map=(rand(batch_size, len(ROAD_MAP_CHANNELS), h, w) < 0.05).float(),
            agents=torch.randn((batch_size, n, t, len(AGENT_FEATURES)), generator=generator),
            agent_types=types,
            agent_valid=valid.expand(batch_size, n, t).clone(),
            constant_velocity=_random_constant_velocity(batch_size, k, h, w, generator),
        )
        # Drawn last, so that the fields above stay what they were before the lane directions existed.
        inputs.road_map[:, LANE_DIRECTION] = _random_lane_directions(inputs.road_map, generator)
        return inputs


def _random_constant_velocity(b: int, k: int, h: int, w: int, generator: torch.Generator | None) -> torch.Tensor:
    """[B, K, 4, H, W]: sparse boxes with random flow on them (none elsewhere), their speed spread the boxes.
    Drawn after the other fields, so that those stay what they were before this field existed."""
    boxes = (torch.rand((b, k, 1, h, w), generator=generator) < 0.05).float()
    return torch.cat([boxes, torch.randn((b, k, 2, h, w), generator=generator) * boxes, boxes], dim=2)


def _random_lane_directions(road_map: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """[B, 2, H, W]: a random direction of travel, at most 1 long, on each lane-centre cell of `road_map`."""
    b, _, h, w = road_map.shape
    lane = road_map[:, ROAD_MAP_CHANNELS.index("lane_center")] > 0
    angle = torch.rand((b, h, w), generator=generator) * (2 * math.pi)
    return torch.stack([angle.cos(), angle.sin()], dim=1) * lane[:, None]
