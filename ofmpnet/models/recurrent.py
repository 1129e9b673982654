"""ConvLSTM encoder-decoders: `ofmpnet_lstm` and `ofmpnet_ca_lstm` (with cross-attention to the agents).

Every history frame (centre crop of its occupancy, the history flow and the road map, `base.grid_sequence`)
goes through a shared conv encoder; a ConvLSTM runs over the 11 frames at the deepest scale. A second
ConvLSTM cell, started from that state, then rolls out over the waypoints: its input at waypoint k is an
embedding of the state at waypoint k - 1 (occupancy probabilities and flow, pooled to the deep scale),
the current occupancy and history flow for k = 0 and the model's own prediction after that. Each rolled
out state is decoded to full resolution with the current frame's encoder features as skips.

`ofmpnet_ca_lstm` encodes the agents' trajectories (`layers.trajectory.TrajectoryEncoder`) and lets each
cell of the history state attend to the agent tokens before the roll-out, so agents outside the output
grid (approaching agents) and agent kinematics reach the grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ofmpnet.features import FeatureConfig, ModelInputs
from ofmpnet.models.base import (
    FRAME_CHANNELS,
    JointHead,
    OccupancyFlowModel,
    UNetDecoder,
    UNetEncoder,
    build,
    conv_bn_relu,
    crop_to_output,
    grid_sequence,
)
from ofmpnet.models.layers.attention import TransformerBlock
from ofmpnet.models.layers.convlstm import ConvLSTM, ConvLSTMCell
from ofmpnet.models.layers.trajectory import TrajectoryEncoder
from ofmpnet.models.registry import register_model

# The waypoint state fed back into the roll-out: observed and occluded occupancy probability, flow dx, dy.
_STATE_CHANNELS = 4


class AgentCrossAttention(nn.Module):
    """Grid cells [B, C, h, w] (plus a learned position embedding) attend to the agent tokens of a
    `TrajectoryEncoder` in one pre-norm transformer block; returns the updated grid."""

    def __init__(
        self, channels: int, grid_size: tuple[int, int], agent_dim: int, num_heads: int, num_steps: int
    ) -> None:
        super().__init__()
        self.agents = TrajectoryEncoder(agent_dim, num_heads, num_steps)
        self.position = nn.Parameter(torch.zeros(1, channels, *grid_size))
        nn.init.trunc_normal_(self.position, std=0.02)
        self.block = TransformerBlock(channels, num_heads, mlp_ratio=2.0, kv_dim=agent_dim)

    def forward(self, grid: torch.Tensor, inputs: ModelInputs) -> torch.Tensor:
        tokens, valid = self.agents(inputs.agents, inputs.agent_types, inputs.agent_valid)
        cells = (grid + self.position).flatten(2).transpose(1, 2)  # [B, h w, C]
        cells = self.block(cells, tokens, key_valid=valid)
        return cells.transpose(1, 2).reshape(grid.shape)


class ConvLSTMRollout(OccupancyFlowModel):
    """Conv encoder per frame, ConvLSTM over the history at the deepest scale, ConvLSTM roll-out over the
    waypoints fed with its own previous prediction, U-Net decoder per waypoint."""

    def __init__(
        self, feature_config: FeatureConfig, widths: Sequence[int] = (64, 128, 256), cross_attention: bool = False,
        agent_dim: int = 64, num_heads: int = 4,
    ) -> None:
        super().__init__(feature_config)
        deep = widths[-1]
        scale = 2 ** (len(widths) - 1)
        height, width = self.output_size
        self.deep_size = (height // scale, width // scale)  # the encoder's max-pools floor
        self.encoder = UNetEncoder(FRAME_CHANNELS, widths)
        self.history = ConvLSTM(deep, deep)
        self.cross_attention = (
            AgentCrossAttention(deep, self.deep_size, agent_dim, num_heads, feature_config.num_history_steps)
            if cross_attention else None
        )
        self.feedback = conv_bn_relu(_STATE_CHANNELS, deep)
        self.rollout = ConvLSTMCell(deep, deep)
        self.decoder = UNetDecoder(widths)
        self.head = JointHead(widths[0], 1)

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        config = self.feature_config
        frames = grid_sequence(inputs, config)
        batch, steps = frames.shape[:2]
        features = [f.unflatten(0, (batch, steps)) for f in self.encoder(frames.flatten(0, 1))]
        skips = [f[:, -1] for f in features[:-1]]
        h, c = self.history(features[-1])[1]
        if self.cross_attention is not None:
            h = self.cross_attention(h, inputs)
        vehicles_now = crop_to_output(inputs.history_occupancy[:, :1, -1], config)
        flow_now = crop_to_output(inputs.history_flow, config)
        state = torch.cat([vehicles_now, torch.zeros_like(vehicles_now), flow_now], dim=1)
        outputs = []
        for _ in range(self.num_waypoints):
            embedded = self.feedback(F.interpolate(state, size=h.shape[-2:], mode="area"))
            h, c = self.rollout(embedded, (h, c))
            out = self.head(self.decoder([*skips, h]))  # [B, 1, 4, H, W]
            outputs.append(out)
            state = torch.cat([out[:, 0, :2].sigmoid(), out[:, 0, 2:]], dim=1)
        return torch.cat(outputs, dim=1)


_PRESETS = {"paper": {"widths": (64, 128, 256)}, "small": {"widths": (16, 32, 64), "agent_dim": 32}}


@register_model("ofmpnet_lstm")
def ofmpnet_lstm(preset: str = "paper", **overrides) -> ConvLSTMRollout:
    """ConvLSTM over the history frames, then a ConvLSTM roll-out over the waypoints."""
    return build(ConvLSTMRollout, _PRESETS, preset, {"cross_attention": False, **overrides})


@register_model("ofmpnet_ca_lstm")
def ofmpnet_ca_lstm(preset: str = "paper", **overrides) -> ConvLSTMRollout:
    """`ofmpnet_lstm` with cross-attention from the grid to the agent trajectory encoder."""
    return build(ConvLSTMRollout, _PRESETS, preset, {"cross_attention": True, **overrides})
