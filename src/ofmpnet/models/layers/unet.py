"""U-Net building blocks: `conv_bn_relu`, the plain `DoubleConv` block, a max-pool `UNetEncoder` and its
`UNetDecoder` (bilinear-upsampling `DecoderStage`s, optionally with Attention U-Net's `AttentionGate` on
the skips). Encoder and decoder take any `Block` (in, out channels -> module) as their per-level block."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ofmpnet.models.layers.resize import bilinear

Block = Callable[[int, int], nn.Module]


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
        # No conv biases: the batch norm after each conv cancels a bias, whose gradient is then zero up to
        # rounding (the model check found one exactly zero).
        self.gate = nn.Sequential(nn.Conv2d(gate_channels, inner_channels, 1, bias=False),
                                  nn.BatchNorm2d(inner_channels))
        self.skip = nn.Sequential(nn.Conv2d(skip_channels, inner_channels, 1, bias=False),
                                  nn.BatchNorm2d(inner_channels))
        self.weight = nn.Sequential(
            nn.ReLU(inplace=True), nn.Conv2d(inner_channels, 1, 1, bias=False), nn.BatchNorm2d(1), nn.Sigmoid()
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
        x = self.up(bilinear(x, skip.shape[-2:]))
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
