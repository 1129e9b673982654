"""Output heads: features [B, C, H, W] -> [B, K, 4 N, H, W] (`model_inputs.OUTPUT_CHANNELS` per waypoint for each
of N classes, class-major). `JointHead` (one 1x1 conv), `SeparateHeads` (occupancy and flow heads), `make_head`
choosing between the two, and OFPNet's per-output-channel `ChannelHeads`; `to_waypoints` unflattens
waypoint-major channels, `join_classes` interleaves per-class occupancy and flow pairs."""

from __future__ import annotations

import torch
from torch import nn

from ofmpnet.model_inputs import OUTPUT_CHANNELS
from ofmpnet.models.layers.unet import conv_bn_relu


def to_waypoints(x: torch.Tensor, num_waypoints: int) -> torch.Tensor:
    """[B, K * C, H, W] (waypoint-major) -> [B, K, C, H, W]."""
    return x.unflatten(1, (num_waypoints, -1))


def join_classes(occupancy: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Occupancy logits and flow [B, K, 2 N, H, W] each, class-major pairs -> the output [B, K, 4 N, H, W]: class
    c's (observed, occluded, dx, dy) at channels 4c..4c+3 (for one class, the two side by side)."""
    pairs = torch.cat([occupancy.unflatten(2, (-1, 2)), flow.unflatten(2, (-1, 2))], dim=3)
    return pairs.flatten(2, 3)


class JointHead(nn.Module):
    """One 1x1 conv to all K x 4 N output channels."""

    def __init__(self, in_channels: int, num_waypoints: int, num_classes: int = 1) -> None:
        super().__init__()
        self.num_waypoints = num_waypoints
        self.conv = nn.Conv2d(in_channels, num_waypoints * len(OUTPUT_CHANNELS) * num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return to_waypoints(self.conv(x), self.num_waypoints)


class SeparateHeads(nn.Module):
    """Two conv heads, one for the occupancy logits and one for the flow (of each of `num_classes`), so that
    neither's features are shaped by the other's loss (BCE and L1 differ in scale by orders of magnitude)."""

    def __init__(self, in_channels: int, num_waypoints: int, hidden_channels: int, num_classes: int = 1) -> None:
        super().__init__()
        self.num_waypoints = num_waypoints

        def head() -> nn.Sequential:
            return nn.Sequential(
                conv_bn_relu(in_channels, hidden_channels),
                nn.Conv2d(hidden_channels, 2 * num_classes * num_waypoints, 1),
            )

        self.occupancy = head()
        self.flow = head()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        occupancy = to_waypoints(self.occupancy(x), self.num_waypoints)
        flow = to_waypoints(self.flow(x), self.num_waypoints)
        return join_classes(occupancy, flow)


def make_head(separate: bool, in_channels: int, num_waypoints: int, num_classes: int = 1) -> nn.Module:
    """`SeparateHeads` (hidden width = `in_channels`) or a `JointHead`, for `num_classes` classes."""
    if separate:
        return SeparateHeads(in_channels, num_waypoints, in_channels, num_classes)
    return JointHead(in_channels, num_waypoints, num_classes)


class ChannelHeads(nn.Module):
    """OFPNet's `sepHead` layout (unet_head.py `R2AttU_sepHead`): a shared 3x3 conv-BN-ReLU to 4 K N channels,
    then one head per output channel (observed, occluded, flow dx, flow dy), each a 1x1 conv-BN-ReLU and a
    1x1 conv to the K waypoints of each of the N classes. `sliced`: head c sees only its own K N of the shared
    channels (OFPNet's `sliced_head=True`, the setting its submit.py ran), else all 4 K N (its class default)."""

    def __init__(self, in_channels: int, num_waypoints: int, sliced: bool = True, num_classes: int = 1) -> None:
        super().__init__()
        self.sliced = sliced
        self.num_waypoints = num_waypoints
        per_channel = num_waypoints * num_classes
        shared = len(OUTPUT_CHANNELS) * per_channel
        self.shared = conv_bn_relu(in_channels, shared)
        head_in = per_channel if sliced else shared
        self.heads = nn.ModuleDict({
            name: nn.Sequential(conv_bn_relu(head_in, per_channel, 1), nn.Conv2d(per_channel, per_channel, 1))
            for name in OUTPUT_CHANNELS
        })

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.shared(x)
        parts = x.chunk(len(self.heads), dim=1) if self.sliced else [x] * len(self.heads)
        channels = torch.stack([head(part) for head, part in zip(self.heads.values(), parts)], dim=2)
        return to_waypoints(channels, self.num_waypoints).flatten(2, 3)  # [B, K, N, 4, H, W] -> [B, K, 4 N, H, W]
