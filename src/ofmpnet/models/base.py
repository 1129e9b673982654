"""What every model shares: the `OccupancyFlowModel` base (feature config, example inputs), the input
adapters that bring `ModelInputs` onto the output grid as image tensors, and the preset machinery of the
registered builders (`feature_config_for`, `build`). Reusable blocks live in `ofmpnet.models.layers`.

Input design (every conv model here): the history input grid is wider than the output grid, centred on
the same point at the same resolution, so the output grid is its centre crop (`output_window`). The
models see that crop: each history frame's two occupancy channels, the history flow and the road map
(`grid_sequence`, or `grid_stack` with the frames stacked into channels). Agents about to enter the
grid are left to the agent encoder of the models that have one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

from ofmpnet.model_inputs import (
    HISTORY_OCCUPANCY_CHANNELS,
    ROAD_MAP_CHANNELS,
    VEHICLES_ONLY,
    FeatureConfig,
    ModelInputs,
    check_output_classes,
)
from ofmpnet.task import TaskConfig

# Channels of one frame of `grid_sequence`: occupancy, history flow (dx, dy), road map.
FRAME_CHANNELS = len(HISTORY_OCCUPANCY_CHANNELS) + 2 + len(ROAD_MAP_CHANNELS)


class OccupancyFlowModel(nn.Module):
    """Base of every model: holds the `FeatureConfig` it was built for and the `output_classes` it predicts
    (agent types of `data.scene.AGENT_TYPES`, vehicles first: its output is [B, K, 4 x classes, H, W], class-major,
    `model_inputs.OUTPUT_CHANNELS`), and makes matching inputs."""

    def __init__(self, feature_config: FeatureConfig, output_classes: Sequence[str] = VEHICLES_ONLY) -> None:
        super().__init__()
        self.feature_config = feature_config
        self.output_classes = check_output_classes(output_classes)

    @property
    def num_waypoints(self) -> int:
        return self.feature_config.task.num_waypoints

    @property
    def output_size(self) -> tuple[int, int]:
        task = self.feature_config.task
        return task.grid_height_cells, task.grid_width_cells

    def example_inputs(self, batch_size: int, generator: torch.Generator | None = None) -> ModelInputs:
        """A random valid batch of this model's input sizes, on the device of its parameters."""
        inputs = ModelInputs.random(self.feature_config, batch_size, generator=generator)
        parameter = next(self.parameters(), None)
        return inputs if parameter is None else inputs.to(parameter.device)


def output_window(config: FeatureConfig) -> tuple[slice, slice]:
    """Rows and columns of the input grid that make the output grid: its centred region."""
    height, width = config.task.grid_height_cells, config.task.grid_width_cells
    top = (config.input_height_cells - height) // 2
    left = (config.input_width_cells - width) // 2
    if top < 0 or left < 0:
        raise ValueError(f"input grid {config.input_height_cells}x{config.input_width_cells} is smaller than "
                         f"the output grid {height}x{width}")
    return slice(top, top + height), slice(left, left + width)


def crop_to_output(grid: torch.Tensor, config: FeatureConfig) -> torch.Tensor:
    """The output-grid window of an input-grid tensor [..., Hin, Win]."""
    rows, cols = output_window(config)
    return grid[..., rows, cols]


def grid_sequence(inputs: ModelInputs, config: FeatureConfig) -> torch.Tensor:
    """[B, T, FRAME_CHANNELS, H, W]: per history frame its occupancy, then the (static) history flow and
    road map, on the output grid; for models that encode every frame with shared weights."""
    occupancy = crop_to_output(inputs.history_occupancy, config).transpose(1, 2)  # [B, T, 2, H, W]
    static = torch.cat([crop_to_output(inputs.history_flow, config), inputs.road_map], dim=1)
    static = static.unsqueeze(1).expand(-1, occupancy.shape[1], -1, -1, -1)
    return torch.cat([occupancy, static], dim=2)


def grid_stack(inputs: ModelInputs, config: FeatureConfig) -> torch.Tensor:
    """[B, 2 T + 2 + road channels, H, W]: every history frame's occupancy stacked into channels, then the
    history flow and the road map, on the output grid; for single-image models."""
    occupancy = crop_to_output(inputs.history_occupancy, config).flatten(1, 2)
    return torch.cat([occupancy, crop_to_output(inputs.history_flow, config), inputs.road_map], dim=1)


def stacked_channels(config: FeatureConfig) -> int:
    """Channels of `grid_stack`."""
    return len(HISTORY_OCCUPANCY_CHANNELS) * config.num_history_steps + 2 + len(ROAD_MAP_CHANNELS)


def small_feature_config() -> FeatureConfig:
    """Input sizes of the `small` preset: a 128x128 output grid (same resolution, SDC at the same relative
    place) in a 256x256 history input grid."""
    return FeatureConfig(
        task=TaskConfig(grid_height_cells=128, grid_width_cells=128, sdc_y_in_grid=96, sdc_x_in_grid=64),
        input_height_cells=256,
        input_width_cells=256,
    )


# The model sizes: each preset's input and output grids (every family gives its widths per preset too).
FEATURE_CONFIGS: dict[str, Callable[[], FeatureConfig]] = {"paper": FeatureConfig, "small": small_feature_config}
PRESETS = tuple(FEATURE_CONFIGS)


def feature_config_for(preset: str) -> FeatureConfig:
    """The `FeatureConfig` of a preset: Waymo's challenge grid ("paper"), or the small one."""
    return FEATURE_CONFIGS[preset]()


def build(model: Callable[..., nn.Module], presets: dict[str, dict], preset: str, overrides: dict) -> nn.Module:
    """A registry builder's body: `model(feature_config=<preset's>, **presets[preset], **overrides)`."""
    return model(**{"feature_config": feature_config_for(preset), **presets[preset], **overrides})
