"""What the grid models share: the `OccupancyFlowModel` base (feature config, example inputs), the
conversion of `ModelInputs` to image tensors on the output grid, U-Net encoder/decoder stages and the
output heads.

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
from torch.nn import functional as F

from ofmpnet.config import TaskConfig
from ofmpnet.features import (
    HISTORY_OCCUPANCY_CHANNELS,
    OUTPUT_CHANNELS,
    ROAD_MAP_CHANNELS,
    FeatureConfig,
    ModelInputs,
)

# Channels of one frame of `grid_sequence`: occupancy, history flow (dx, dy), road map.
FRAME_CHANNELS = len(HISTORY_OCCUPANCY_CHANNELS) + 2 + len(ROAD_MAP_CHANNELS)

Block = Callable[[int, int], nn.Module]


class OccupancyFlowModel(nn.Module):
    """Base of every model: holds the `FeatureConfig` it was built for and makes matching inputs."""

    def __init__(self, feature_config: FeatureConfig) -> None:
        super().__init__()
        self.feature_config = feature_config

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


def conv_bn_relu(in_channels: int, out_channels: int, kernel_size: int = 3) -> nn.Sequential:
    """Conv (no bias: batch norm follows), batch norm, ReLU; spatial size kept."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, padding=kernel_size // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class DoubleConv(nn.Sequential):
    """The plain U-Net block: two 3x3 conv-BN-ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(conv_bn_relu(in_channels, out_channels), conv_bn_relu(out_channels, out_channels))


class UNetEncoder(nn.Module):
    """Levels of `block`s, each after a 2x max-pool but the first: features at scales 1, 1/2, 1/4, ..."""

    def __init__(self, in_channels: int, widths: Sequence[int], block: Block = DoubleConv) -> None:
        super().__init__()
        ins = [in_channels, *widths[:-1]]
        self.levels = nn.ModuleList(block(i, o) for i, o in zip(ins, widths))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = []
        for index, level in enumerate(self.levels):
            x = level(x if index == 0 else F.max_pool2d(x, 2))
            features.append(x)
        return features


class AttentionGate(nn.Module):
    """Attention U-Net's additive gate: weighs a skip connection by a map computed from it and the
    decoder's upsampled features (the gating signal)."""

    def __init__(self, gate_channels: int, skip_channels: int, inner_channels: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(nn.Conv2d(gate_channels, inner_channels, 1), nn.BatchNorm2d(inner_channels))
        self.skip = nn.Sequential(nn.Conv2d(skip_channels, inner_channels, 1), nn.BatchNorm2d(inner_channels))
        self.weight = nn.Sequential(
            nn.ReLU(inplace=True), nn.Conv2d(inner_channels, 1, 1), nn.BatchNorm2d(1), nn.Sigmoid()
        )

    def forward(self, gate: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return skip * self.weight(self.gate(gate) + self.skip(skip))


class DecoderStage(nn.Module):
    """2x bilinear upsampling and a conv to `out_channels`, the skip (attention-gated if `gated`)
    concatenated, then `block`."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, block: Block, gated: bool) -> None:
        super().__init__()
        self.up = conv_bn_relu(in_channels, out_channels)
        self.gate = AttentionGate(out_channels, skip_channels, max(out_channels // 2, 1)) if gated else None
        self.block = block(skip_channels + out_channels, out_channels)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.up(F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False))
        if self.gate is not None:
            skip = self.gate(x, skip)
        return self.block(torch.cat([skip, x], dim=1))


class UNetDecoder(nn.Module):
    """Decoder of a `UNetEncoder` of the same `widths`: from the deepest level up to scale 1."""

    def __init__(self, widths: Sequence[int], block: Block = DoubleConv, gated: bool = False) -> None:
        super().__init__()
        self.stages = nn.ModuleList(
            DecoderStage(widths[i + 1], widths[i], widths[i], block, gated) for i in reversed(range(len(widths) - 1))
        )

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        x = features[-1]
        for stage, skip in zip(self.stages, reversed(features[:-1])):
            x = stage(x, skip)
        return x


def to_waypoints(x: torch.Tensor, num_waypoints: int) -> torch.Tensor:
    """[B, K * C, H, W] (waypoint-major) -> [B, K, C, H, W]."""
    return x.unflatten(1, (num_waypoints, -1))


class JointHead(nn.Module):
    """One 1x1 conv to all K x 4 output channels."""

    def __init__(self, in_channels: int, num_waypoints: int) -> None:
        super().__init__()
        self.num_waypoints = num_waypoints
        self.conv = nn.Conv2d(in_channels, num_waypoints * len(OUTPUT_CHANNELS), 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return to_waypoints(self.conv(x), self.num_waypoints)


class SeparateHeads(nn.Module):
    """Two conv heads, one for the occupancy logits and one for the flow, so that neither's features are
    shaped by the other's loss (BCE and L1 differ in scale by orders of magnitude)."""

    def __init__(self, in_channels: int, num_waypoints: int, hidden_channels: int) -> None:
        super().__init__()
        self.num_waypoints = num_waypoints

        def head() -> nn.Sequential:
            return nn.Sequential(
                conv_bn_relu(in_channels, hidden_channels), nn.Conv2d(hidden_channels, 2 * num_waypoints, 1)
            )

        self.occupancy = head()
        self.flow = head()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        occupancy = to_waypoints(self.occupancy(x), self.num_waypoints)
        flow = to_waypoints(self.flow(x), self.num_waypoints)
        return torch.cat([occupancy, flow], dim=2)


def make_head(separate: bool, in_channels: int, num_waypoints: int) -> nn.Module:
    """`SeparateHeads` (hidden width = `in_channels`) or a `JointHead`."""
    return SeparateHeads(in_channels, num_waypoints, in_channels) if separate else JointHead(in_channels, num_waypoints)


def small_feature_config() -> FeatureConfig:
    """Input sizes of the `small` preset: a 128x128 output grid (same resolution, SDC at the same relative
    place) in a 256x256 history input grid."""
    return FeatureConfig(
        task=TaskConfig(grid_height_cells=128, grid_width_cells=128, sdc_y_in_grid=96, sdc_x_in_grid=64),
        input_height_cells=256,
        input_width_cells=256,
    )


def feature_config_for(preset: str) -> FeatureConfig:
    """The `FeatureConfig` of a registry preset: Waymo's challenge grid, or the small one."""
    if preset == "paper":
        return FeatureConfig()
    if preset == "small":
        return small_feature_config()
    raise ValueError(f"unknown preset {preset!r}")


def build(model: Callable[..., nn.Module], presets: dict[str, dict], preset: str, overrides: dict) -> nn.Module:
    """A registry builder's body: `model(feature_config=<preset's>, **presets[preset], **overrides)`."""
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(presets)}")
    return model(**{"feature_config": feature_config_for(preset), **presets[preset], **overrides})
