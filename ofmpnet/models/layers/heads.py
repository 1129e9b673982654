"""Output heads: features [B, C, H, W] -> [B, K, 4, H, W] (`features.OUTPUT_CHANNELS` per waypoint).
`JointHead` (one 1x1 conv), `SeparateHeads` (occupancy and flow heads), `make_head` choosing between the
two, and OFPNet's per-output-channel `ChannelHeads`; `to_waypoints` unflattens waypoint-major channels."""

from __future__ import annotations

import torch
from torch import nn

from ofmpnet.features import OUTPUT_CHANNELS
from ofmpnet.models.layers.unet import conv_bn_relu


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



class ChannelHeads(nn.Module):
    """OFPNet's `sepHead` layout (unet_head.py `R2AttU_sepHead`): a shared 3x3 conv-BN-ReLU to 4 K channels,
    then one head per output channel (observed, occluded, flow dx, flow dy), each a 1x1 conv-BN-ReLU and a
    1x1 conv to the K waypoints. `sliced`: head c sees only its own K of the shared channels (OFPNet's
    `sliced_head=True`, the setting its submit.py ran), else all 4 K (its class default)."""

    def __init__(self, in_channels: int, num_waypoints: int, sliced: bool = True) -> None:
        super().__init__()
        self.sliced = sliced
        shared = len(OUTPUT_CHANNELS) * num_waypoints
        self.shared = conv_bn_relu(in_channels, shared)
        head_in = num_waypoints if sliced else shared
        self.heads = nn.ModuleDict({
            name: nn.Sequential(conv_bn_relu(head_in, num_waypoints, 1), nn.Conv2d(num_waypoints, num_waypoints, 1))
            for name in OUTPUT_CHANNELS
        })

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.shared(x)
        parts = x.chunk(len(self.heads), dim=1) if self.sliced else [x] * len(self.heads)
        return torch.stack([head(part) for head, part in zip(self.heads.values(), parts)], dim=2)
