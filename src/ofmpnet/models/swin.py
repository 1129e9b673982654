"""OFMPNet with a Swin-T encoder: `ofmpnet_swin_t` (3D-conv pyramid decoder), `ofmpnet_lstm` (the paper's
"LSTM" row: ConvLSTMs rolled out over the waypoints in the decoder) and `ofmpnet_ca_lstm` (the "CA-LSTM" row:
that and an LSTM-based cross-attention). docs/fidelity.md gives the source of every part.

Pipeline, for K waypoints:

1. `SwinEncoder`: the history occupancy (both channels, all T steps stacked) on the wide input grid,
   plus the road map (on the output grid, padded into place), patch-embedded and run through Swin
   stages; the history flow has its own stage-one branch, added after stage one. Each stage's features
   are cropped to the output grid's window: skips at strides 4 (flow, stage one), 8 and the 16-stride
   tokens. `history_flow_features` picks the flow's channels: "dxdy_speed" (default, ours: dx/16, dy/16,
   log(1 + speed)) or "dxdy" (the paper's two-channel flow, dx/16 and dy/16).
2. Flow-guided deformable attention over the tokens; its K offset groups, one per waypoint, give each
   waypoint's queries a motion embedding.
3. The `TrajectoryEncoder`'s agent tokens are attended by each waypoint's visual tokens
   (`WaypointCrossAttention`, K blocks batched); `recurrent_cross_attention=True` runs an LSTM over the
   waypoints inside the cross-attention. The override `trajectory_encoder="lstm"` (no registered row)
   encodes each agent's history with STrajNet's LSTM (`TrajEncoderLSTM`) instead of temporal attention.
   Dropout (`dropout`, 0.1 at paper size as the paper states) sits where the original's trajectory and
   cross-attention layers have theirs.
4. `PyramidDecoder`: per-waypoint blocks at strides 16 and 8 (3x3 convs, or, `recurrent=True`, ConvLSTMs
   rolled out over the waypoints) with the stride-8 and stride-4 skips, waypoint-mixing 3D convs (not when
   recurrent: the LSTMs carry time), separate occupancy and flow branches, sub-pixel output to stride 1.

Fixes over the original: keys and values of the deformable attention come from the deformed samples;
cross-attention LayerNorms use eps 1e-5 (not 1e3); agent validity comes from the valid flags; the
pedestrian/cyclist history is encoded too; no Python loops over agents or waypoints (except the
recurrences of the LSTM variants). Beyond it, optional (the small Swin-T config turns all three on):
`present_skip=True` feeds the current occupancy, at full resolution, to every waypoint's observed-occupancy
logits through a zero-initialised 3x3 conv; `extrapolated_skip=True` adds to that conv's input the
constant-velocity prediction of every waypoint (`ModelInputs.constant_velocity`), and its flow, spread
around its boxes, to the output flow, so that the network starts as the constant-velocity prediction
and learns its residual (`layers.present.PresentSkip`); `lane_flow_prior=True` gives the cells that the
spread flow leaves out the flow of driving their lane's way at a learned speed per waypoint;
`follow_lanes=True` makes that constant-velocity prediction the lane-following one (`FeatureConfig.follow_lanes`),
and `speed_factors` gives the present skip its occupancy spread over those multiples of the current speeds too
(`FeatureConfig.speed_factors`). `occluded_temperature` divides the vehicles' occluded-occupancy logits by
itself when the model predicts (eval mode) and not while it trains: a calibration with no parameters (the small
Swin-T config's 2 was chosen on world seeds 101-103, docs/ablation.md).

This file holds the architecture and its registered builders. The generic blocks (Swin stages, attention,
deformable attention, trajectory encoder, ConvLSTM, present skip) are in `layers`; `SwinEncoder` (wired to
`ModelInputs` and the output window) and `PyramidDecoder` with its per-waypoint parts (`WaypointConv`,
`WaypointLSTM`, `TemporalMix`, `SkipProjection`, `OutputBranch`) are this model's own and stay here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ofmpnet.model_inputs import (
    HISTORY_OCCUPANCY_CHANNELS,
    ROAD_MAP_CHANNELS,
    VEHICLES_ONLY,
    FeatureConfig,
    ModelInputs,
    vehicle_output,
)
from ofmpnet.models.base import OccupancyFlowModel, build, output_window
from ofmpnet.models.layers.attention import WaypointCrossAttention
from ofmpnet.models.layers.convlstm import ConvLSTM
from ofmpnet.models.layers.deformable import FlowGuidedDeformableAttention
from ofmpnet.models.layers.heads import join_classes
from ofmpnet.models.layers.present import FLOW_SPREAD_CELLS, PresentSkip
from ofmpnet.models.layers.resize import bilinear
from ofmpnet.models.layers.swin import PatchEmbed, SwinStage
from ofmpnet.models.layers.trajectory import TrajectoryEncoder
from ofmpnet.models.registry import register_model

HISTORY_FLOW_FEATURES = ("dxdy_speed", "dxdy")


class SwinEncoder(nn.Module):
    """ModelInputs -> [flow skip (stride p), stage skips (strides p, 2p, ...), tokens (stride p 2^(S-1))],
    channels first, each cropped to the output grid's window of the input grid.

    `flow_features` picks the history flow's channels: "dxdy_speed" (ours, `_flow_features`: dx/16, dy/16
    and log(1 + speed)) or "dxdy" (the paper's two-channel flow: dx/16, dy/16)."""

    def __init__(
        self, config: FeatureConfig, embed_dim: int, depths: Sequence[int], num_heads: Sequence[int], window: int,
        patch_size: int = 4, mlp_ratio: float = 4.0, drop_path: float = 0.1, flow_features: str = "dxdy_speed",
    ) -> None:
        super().__init__()
        if flow_features not in HISTORY_FLOW_FEATURES:
            raise ValueError(f"history flow features must be one of {', '.join(HISTORY_FLOW_FEATURES)}, "
                             f"not {flow_features!r}")
        if len(depths) != len(num_heads) or len(depths) < 2:
            raise ValueError("depths and num_heads need one entry per stage, at least two stages")
        stride = patch_size * 2 ** (len(depths) - 1)
        rows, cols = output_window(config)
        sizes = (config.input_height_cells, config.input_width_cells, rows.start, cols.start,
                 config.task.grid_height_cells, config.task.grid_width_cells)
        if any(size % stride for size in sizes):
            raise ValueError(f"input grid, output grid and its offset {sizes} must be multiples of the stride {stride}")
        self.patch_size = patch_size
        self.window_cells = (rows.start, cols.start, rows.stop - rows.start, cols.stop - cols.start)
        grid = (config.input_height_cells // patch_size, config.input_width_cells // patch_size)
        rates = torch.linspace(0, drop_path, sum(depths)).tolist()
        occupancy_channels = len(HISTORY_OCCUPANCY_CHANNELS) * config.num_history_steps
        self.occupancy_embed = PatchEmbed(occupancy_channels, embed_dim, patch_size)
        self.map_embed = PatchEmbed(len(ROAD_MAP_CHANNELS), embed_dim, patch_size)
        self.flow_speed = flow_features == "dxdy_speed"
        self.flow_embed = PatchEmbed(3 if self.flow_speed else 2, embed_dim, patch_size)
        self.flow_norm = nn.LayerNorm(embed_dim)
        self.flow_stage = SwinStage(embed_dim, depths[0], num_heads[0], grid, window, mlp_ratio, rates[: depths[0]])
        self.norm = nn.LayerNorm(embed_dim)
        self.stages = nn.ModuleList()
        for i, (depth, heads) in enumerate(zip(depths, num_heads)):
            resolution = (grid[0] >> i, grid[1] >> i)
            drop = rates[sum(depths[:i]): sum(depths[: i + 1])]
            last = i == len(depths) - 1
            self.stages.append(SwinStage(embed_dim << i, depth, heads, resolution, window, mlp_ratio, drop, not last))
        self.channels = [embed_dim] + [embed_dim << i for i in range(len(depths))]

    def _crop(self, x: torch.Tensor, stride: int) -> torch.Tensor:
        """[B, h, w, C] at `stride` cells -> [B, C, h', w'] over the output grid's window."""
        top, left, height, width = (size // stride for size in self.window_cells)
        return x[:, top: top + height, left: left + width].permute(0, 3, 1, 2).contiguous()

    def forward(self, inputs: ModelInputs) -> list[torch.Tensor]:
        p = self.patch_size
        x = self.occupancy_embed(inputs.history_occupancy.flatten(1, 2))
        top, left, _, _ = (size // p for size in self.window_cells)
        road = self.map_embed(inputs.road_map)  # [B, H/p, W/p, C], padded into the input grid
        road = F.pad(road, (0, 0, left, x.shape[2] - left - road.shape[2], top, x.shape[1] - top - road.shape[1]))
        x = self.norm(x + road)
        history_flow = inputs.history_flow
        features = _flow_features(history_flow) if self.flow_speed else history_flow / _FLOW_SCALE_CELLS
        flow, flow_skip = self.flow_stage(self.flow_norm(self.flow_embed(features)))
        skips = [self._crop(flow_skip, p)]
        for i, stage in enumerate(self.stages):
            x, skip = stage(x)
            if i == 0:
                x = x + flow
            skips.append(self._crop(skip, p << i))
        return skips


_FLOW_SCALE_CELLS = 16.0  # a typical vehicle displacement over one second, in grid cells


def _flow_features(flow: torch.Tensor) -> torch.Tensor:
    """[B, 2, H, W] flow in cells -> [B, 3, H, W]: (dx, dy) / 16 and log(1 + |flow|).

    The patch embedding's LayerNorm is blind to a patch's overall scale, so (dx, dy) alone would keep
    only the direction of motion; the log magnitude is not proportional to it and keeps the speed.
    """
    # Elementwise, not a norm over dim 1: far faster on CPU (benchmarks/kernels.py), and ONNX has no hypot.
    speed = (flow[:, :1].square() + flow[:, 1:].square()).sqrt()
    return torch.cat((flow / _FLOW_SCALE_CELLS, torch.log1p(speed)), dim=1)


def _conv(in_channels: int, out_channels: int) -> nn.Sequential:
    """3x3 conv and ELU, size kept."""
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.ELU())


class WaypointConv(nn.Module):
    """A 2D module applied to every waypoint's map at once: [B, K, C, H, W] -> [B, K, C', H', W']."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.module(x.flatten(0, 1)).unflatten(0, x.shape[:2])


class TemporalMix(nn.Module):
    """Residual 3D conv across waypoints: x + ELU(Conv3d over (K, H, W) with kernel (k, 1, 1)).

    Computed as the equal 2D conv of kernel (k, 1) over [B, C, K, H*W] with the Conv3d's own weights (so
    checkpoints load unchanged): CPU torch runs that in oneDNN, where the 3D conv of kernel (k, 1, 1) takes a
    slow fallback (benchmarks/kernels.py times both)."""

    def __init__(self, channels: int, kernel: int = 3) -> None:
        super().__init__()
        self.conv = nn.Conv3d(channels, channels, (kernel, 1, 1), padding=(kernel // 2, 0, 0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, k, c, h, w = x.shape
        # contiguous, not reshape: from a channels_last input reshape's layout gives batch-dependent rounding
        mixed = F.conv2d(x.transpose(1, 2).contiguous().view(b, c, k, h * w), self.conv.weight.squeeze(-1),
                         self.conv.bias, padding=(self.conv.padding[0], 0))
        return x + F.elu(mixed).view(b, c, k, h, w).transpose(1, 2)


class SkipProjection(nn.Module):
    """A waypoint-independent skip [B, C, H, W] -> per-waypoint features [B, K, C', H, W]: ELU of one
    1x1 conv to K x C' channels. Equal to the original's 3D conv (kernel K x 1 x 1, 'same') over the skip
    repeated K times (a per-waypoint linear map), at 1/K of its cost."""

    def __init__(self, in_channels: int, out_channels: int, num_waypoints: int) -> None:
        super().__init__()
        self.num_waypoints = num_waypoints
        self.conv = nn.Conv2d(in_channels, num_waypoints * out_channels, 1)

    def forward(self, skip: torch.Tensor) -> torch.Tensor:
        return F.elu(self.conv(skip)).unflatten(1, (self.num_waypoints, -1))


def _upsample(x: torch.Tensor) -> torch.Tensor:
    """[B, K, C, H, W] -> [B, K, C, 2H, 2W], bilinear."""
    return bilinear(x.flatten(0, 1), scale_factor=2).unflatten(0, x.shape[:2])


class OutputBranch(nn.Module):
    """Stride 4 -> 1 for two output channels of each of `num_classes` classes: 2x upsampling, a 3x3 conv, and a
    3x3 conv to 2 x 4 channels a class shuffled into 2x2 sub-pixels (the full-resolution map is never
    convolved)."""

    def __init__(self, in_channels: int, channels: int, num_classes: int = 1) -> None:
        super().__init__()
        self.conv = WaypointConv(_conv(in_channels, channels))
        self.out = WaypointConv(
            nn.Sequential(nn.Conv2d(channels, 2 * 4 * num_classes, 3, padding=1), nn.PixelShuffle(2))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.conv(_upsample(x)))


class WaypointLSTM(nn.Module):
    """A ConvLSTM (3x3 gates) rolled forward over the waypoints: [B, K, C, H, W] -> its hidden states
    [B, K, C', H, W]; waypoint k's output depends on the inputs of waypoints 0..k only."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.lstm = ConvLSTM(in_channels, out_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lstm(x)[0]


def _waypoint_block(in_channels: int, out_channels: int, recurrent: bool) -> nn.Module:
    """A decoder block of the figure's "Shared conv-2D / LSTM": a per-waypoint 3x3 conv and ELU, or, recurrent,
    a ConvLSTM over the waypoints."""
    return WaypointLSTM(in_channels, out_channels) if recurrent else WaypointConv(_conv(in_channels, out_channels))


class PyramidDecoder(nn.Module):
    """Per-waypoint tokens [B, K, C, h, w] at stride 16 and the encoder's skips -> [B, K, 4 N, 16h, 16w] for
    `num_classes` N (class-major, `layers.heads.join_classes`).

    A block at stride 16 (`first`); upsampling, the stride-8 skip (per-waypoint projection), a 3D conv across
    waypoints and a block at stride 8 (`conv_8`); upsampling, the stride-4 skip, a 3D conv across waypoints and
    a 3x3 conv at stride 4. At stride 4 the flow branch adds the flow skip; occupancy and flow each end in an
    `OutputBranch`. The two blocks are the figure's "Shared conv-2D / LSTM" (3x3 conv and ELU per waypoint)
    or, `recurrent`, ConvLSTMs rolled out over the waypoints (`WaypointLSTM`); then the LSTMs carry time and
    the two 3D convs are left out.
    """

    def __init__(
        self, dim: int, skip_channels: Sequence[int], channels: Sequence[int], num_waypoints: int, recurrent: bool,
        num_classes: int = 1,
    ) -> None:
        super().__init__()
        flow_skip, skip_4, skip_8 = skip_channels
        c16, c8, c4, c2 = channels
        self.first = _waypoint_block(dim, c16, recurrent)
        self.skip_8 = SkipProjection(skip_8, c16, num_waypoints)
        self.skip_4 = SkipProjection(skip_4, c8, num_waypoints)
        self.mix_8 = None if recurrent else TemporalMix(c16)
        self.mix_4 = None if recurrent else TemporalMix(c8)
        self.conv_8 = _waypoint_block(c16, c8, recurrent)
        self.conv_4 = WaypointConv(_conv(c8, c4))
        self.flow_skip = SkipProjection(flow_skip, c4, num_waypoints)
        self.occupancy = OutputBranch(c4, c2, num_classes)
        self.flow = OutputBranch(c4, c2, num_classes)

    def forward(self, x: torch.Tensor, skips: Sequence[torch.Tensor]) -> torch.Tensor:
        flow_skip, skip_4, skip_8 = skips
        x = self.first(x)
        for skip, project, mix, conv in ((skip_8, self.skip_8, self.mix_8, self.conv_8),
                                         (skip_4, self.skip_4, self.mix_4, self.conv_4)):
            x = _upsample(x) + project(skip)
            x = conv(x if mix is None else mix(x))
        return join_classes(self.occupancy(x), self.flow(x + self.flow_skip(flow_skip)))


class OFMPNetSwin(OccupancyFlowModel):
    """OFMPNet: Swin encoder, flow-guided deformable attention, agent cross-attention per waypoint,
    pyramid decoder (module docstring). Returns [B, K, 4 N, H, W] for its N `output_classes`; the present
    and extrapolated skips act on the vehicles' channels (0..3) alone."""

    def __init__(
        self, feature_config: FeatureConfig, embed_dim: int = 96, depths: Sequence[int] = (2, 2, 2),
        num_heads: Sequence[int] = (3, 6, 12), window: int = 8, patch_size: int = 4, mlp_ratio: float = 4.0,
        drop_path: float = 0.1, deform_heads: int = 8, traj_heads: int = 6, traj_temporal_dim: int = 128,
        traj_temporal_heads: int = 4, cross_attn_dim: int = 128, cross_attn_heads: int = 4,
        cross_attn_hidden: int = 512, cross_attn_eps: float = 1e-5,
        decoder_channels: Sequence[int] = (192, 128, 96, 48),
        recurrent: bool = False, present_skip: bool = False, extrapolated_skip: bool = False, dropout: float = 0.1,
        trajectory_encoder: str = "attention", recurrent_cross_attention: bool = False,
        flow_spread_cells: int = FLOW_SPREAD_CELLS, history_flow_features: str = "dxdy_speed",
        output_classes: Sequence[str] = VEHICLES_ONLY, lane_flow_prior: bool = False, follow_lanes: bool = False,
        speed_factors: Sequence[float] = (1.0,), occluded_temperature: float = 1.0,
    ) -> None:
        if not (math.isfinite(occluded_temperature) and occluded_temperature > 0):
            raise ValueError(f"occluded_temperature must be a finite number above 0, not {occluded_temperature}")
        if follow_lanes:
            feature_config = dataclasses.replace(feature_config, follow_lanes=True)
        if tuple(speed_factors) != (1.0,):
            feature_config = dataclasses.replace(feature_config, speed_factors=speed_factors)  # checked there
        if (follow_lanes or feature_config.speed_factors != (1.0,)) and not extrapolated_skip:
            raise ValueError("follow_lanes and speed_factors shape the extrapolation that extrapolated_skip starts "
                             "from: they need extrapolated_skip=True")
        super().__init__(feature_config, output_classes)
        if len(depths) != 3:
            raise ValueError("the decoder takes skips at strides 4 and 8 and tokens at 16: three stages")
        if extrapolated_skip and not present_skip:
            raise ValueError("extrapolated_skip feeds the present skip: it needs present_skip=True")
        if flow_spread_cells != FLOW_SPREAD_CELLS and not extrapolated_skip:
            raise ValueError("flow_spread_cells spreads the flow that extrapolated_skip adds: it needs "
                             "extrapolated_skip=True")
        if lane_flow_prior and not extrapolated_skip:
            raise ValueError("lane_flow_prior fills the cells that extrapolated_skip's flow leaves out: it needs "
                             "extrapolated_skip=True")
        k = self.num_waypoints
        self.encoder = SwinEncoder(
            feature_config, embed_dim, depths, num_heads, window, patch_size, mlp_ratio, drop_path,
            history_flow_features,
        )
        flow_channels, skip_4, skip_8, dim = self.encoder.channels
        rows, cols = output_window(feature_config)
        stride = patch_size * 4
        resolution = ((rows.stop - rows.start) // stride, (cols.stop - cols.start) // stride)
        self.deformable = FlowGuidedDeformableAttention(dim, resolution, deform_heads, num_groups=k)
        self.motion_embed = nn.Conv2d(2, dim, 1)
        self.trajectory = TrajectoryEncoder(
            dim, traj_heads, feature_config.num_history_steps, mlp_ratio=mlp_ratio, temporal_dim=traj_temporal_dim,
            temporal_heads=traj_temporal_heads, num_observed=feature_config.num_observed_agents,
            temporal=trajectory_encoder, dropout=dropout,
        )
        self.cross_attention = WaypointCrossAttention(
            k, dim, dim, cross_attn_dim, cross_attn_heads, cross_attn_hidden, cross_attn_eps, dropout,
            recurrent_cross_attention,
        )
        self.decoder = PyramidDecoder(dim, (flow_channels, skip_4, skip_8), decoder_channels, k, recurrent,
                                      len(self.output_classes))
        # Without the extrapolation, zero at the start: the network begins as it would without the skip.
        self.present = (PresentSkip(feature_config, extrapolated_skip, flow_spread_cells, lane_flow_prior)
                        if present_skip else None)
        self.occluded_temperature = float(occluded_temperature)

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        *skips, tokens = self.encoder(inputs)
        b, c, h, w = tokens.shape
        attended, offsets = self.deformable(tokens)
        tokens = tokens + attended
        motion = self.motion_embed(offsets.flatten(0, 1)).unflatten(0, offsets.shape[:2])  # [B, K, C, h, w]
        queries = (tokens[:, None] + motion).flatten(3).transpose(2, 3)  # [B, K, h*w, C]
        agents, agent_mask = self.trajectory(inputs.agents, inputs.agent_types, inputs.agent_valid)
        queries = self.cross_attention(queries, agents, agent_mask)
        output = self.decoder(queries.transpose(2, 3).unflatten(3, (h, w)), skips)
        if self.present is not None:
            output = self._with_present(output, inputs)
        return output if self.training else divide_occluded_logits(output, self.occluded_temperature)

    def _with_present(self, output: torch.Tensor, inputs: ModelInputs) -> torch.Tensor:
        """The decoder's output with the present skip's logits and flow added to the vehicles' channels."""
        logits, flow = self.present(inputs)
        vehicles = vehicle_output(output)
        flow = vehicles[:, :, 2:] if flow is None else vehicles[:, :, 2:] + flow
        skipped = torch.cat([vehicles[:, :, :1] + logits[:, :, None], vehicles[:, :, 1:2], flow], dim=2)
        if len(self.output_classes) == 1:
            return skipped
        return torch.cat([skipped, output[:, :, vehicles.shape[2]:]], dim=2)  # the other classes' as decoded


def divide_occluded_logits(output: torch.Tensor, temperature: float) -> torch.Tensor:
    """A model output [B, K, 4 N, H, W] with the vehicles' occluded-occupancy logits (channel 1) divided by
    `temperature`: `OFMPNetSwin(occluded_temperature=...)` when it predicts, and tools/occluded_temperature.py."""
    if temperature == 1.0:
        return output
    return torch.cat([output[:, :, :1], output[:, :, 1:2] / temperature, output[:, :, 2:]], dim=2)


_PRESETS = {
    "paper": {},
    "small": {
        "embed_dim": 32, "num_heads": (1, 2, 4), "drop_path": 0.0, "dropout": 0.0, "traj_heads": 4,
        "traj_temporal_dim": 32,
        "traj_temporal_heads": 2, "cross_attn_dim": 64, "cross_attn_heads": 2, "cross_attn_hidden": 128,
        "decoder_channels": (64, 48, 32, 16),
    },
}


@register_model
def ofmpnet_swin_t(preset: str = "paper", **overrides) -> OFMPNetSwin:
    """OFMPNet, Swin-T encoder (patch 4, embed 96, depths 2-2-2, heads 3-6-12, window 8), 3D-conv pyramid
    decoder."""
    return build(OFMPNetSwin, _PRESETS, preset, {"recurrent": False, **overrides})


@register_model
def ofmpnet_lstm(preset: str = "paper", **overrides) -> OFMPNetSwin:
    """The paper's "LSTM" row: `ofmpnet_swin_t` whose decoder blocks at strides 16 and 8 are ConvLSTMs rolled
    out over the waypoints (the figure's "Shared conv-2D / LSTM"), without the waypoint-mixing 3D convs."""
    return build(OFMPNetSwin, _PRESETS, preset, {"recurrent": True, **overrides})


@register_model
def ofmpnet_ca_lstm(preset: str = "paper", **overrides) -> OFMPNetSwin:
    """The paper's "CA-LSTM" row: `ofmpnet_lstm` with an LSTM-based cross-attention (an LSTM over the
    waypoints inside it)."""
    return build(OFMPNetSwin, _PRESETS, preset, {"recurrent": True, "recurrent_cross_attention": True, **overrides})
