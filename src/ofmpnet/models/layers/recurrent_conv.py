"""Recurrent residual convolution (Alom et al., 2018, R2U-Net): `RecurrentConv`, one conv-BN-ReLU applied
recurrently, and `RRCNNBlock`, two of them around a residual connection (R2AttU's U-Net block). Unlike
OFPNet's unet_nest.py version, the recurrence is real: each step convolves x + h (see `models.unets`)."""

from __future__ import annotations

import torch
from torch import nn

from ofmpnet.models.layers.unet import conv_bn_relu


class RecurrentConv(nn.Module):
    """Alom et al.'s recurrent conv layer: h = f(x), then `steps` times h = f(x + h), one shared f."""

    def __init__(self, channels: int, steps: int) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"recurrent steps must be >= 1, got {steps}")
        self.steps = steps
        self.conv = conv_bn_relu(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv(x)
        for _ in range(self.steps):
            h = self.conv(x + h)
        return h


class RRCNNBlock(nn.Module):
    """Recurrent residual block: a 1x1 conv to `out_channels`, then two recurrent convs added back."""

    def __init__(self, in_channels: int, out_channels: int, steps: int = 2) -> None:
        super().__init__()
        self.project = nn.Conv2d(in_channels, out_channels, 1)
        self.recurrent = nn.Sequential(RecurrentConv(out_channels, steps), RecurrentConv(out_channels, steps))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.project(x)
        return x + self.recurrent(x)
