"""UNeXt's blocks (Valanarasu & Patel, 2022) on [B, C, H, W] maps: `ChannelLayerNorm`, the zero-filled
channel-group `shift_groups`, the tokenised `ShiftedMLPBlock`, the encoder's `TokenStage` (overlapping
patch embedding and a shifted-MLP block) and the additive-skip decoder stage `UpAdd`."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from ofmpnet.models.layers.resize import bilinear
from ofmpnet.models.layers.swin import DropPath
from ofmpnet.models.layers.unet import conv_bn_relu


class ChannelLayerNorm(nn.LayerNorm):
    """LayerNorm over the channels of [B, C, H, W] (the token norm of UNeXt, without flattening)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def shift_groups(x: torch.Tensor, dim: int, shift_size: int) -> torch.Tensor:
    """UNeXt's shift: channels split into `shift_size` groups, group i moved by i - shift_size // 2 cells
    along spatial `dim` of [B, C, H, W], zero-filled (no wrap-around)."""
    pad = shift_size // 2
    length = x.shape[dim]
    shifted = []
    for group, offset in zip(x.chunk(shift_size, dim=1), range(-pad, pad + 1)):
        step = min(abs(offset), length)
        kept = group.narrow(dim, max(-offset, 0), length - step)
        zeros = group.new_zeros(group.narrow(dim, 0, step).shape)
        shifted.append(torch.cat([zeros, kept] if offset > 0 else [kept, zeros], dim=dim))
    return torch.cat(shifted, dim=1)


class ShiftedMLPBlock(nn.Module):
    """UNeXt's tokenised MLP block, x + DropPath(MLP(LN(x))): width shift, token FC, depthwise conv, GELU,
    dropout, height shift, token FC, dropout. The FCs act on each cell's channels, as 1x1 convs. Dropout and
    drop path sit where OFPNet unext.py's `shiftmlp` and `shiftedBlock` have them."""

    def __init__(
        self, dim: int, mlp_ratio: float = 1.0, shift_size: int = 5, dropout: float = 0.0, drop_path: float = 0.0
    ) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.shift_size = shift_size
        self.norm = ChannelLayerNorm(dim)
        self.fc1 = nn.Conv2d(dim, hidden, 1)
        self.dwconv = nn.Conv2d(hidden, hidden, 3, padding=1, groups=hidden)
        self.fc2 = nn.Conv2d(hidden, dim, 1)
        self.dropout = nn.Dropout(dropout)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.fc1(shift_groups(self.norm(x), 3, self.shift_size))
        y = self.dropout(F.gelu(self.dwconv(y)))
        return x + self.drop_path(self.dropout(self.fc2(shift_groups(y, 2, self.shift_size))))


class TokenStage(nn.Module):
    """Encoder token stage: overlapping patch embedding (3x3 conv, stride 2, LN), shifted-MLP block, LN."""

    def __init__(self, in_channels: int, dim: int, dropout: float = 0.0, drop_path: float = 0.0) -> None:
        super().__init__()
        self.embed = nn.Sequential(nn.Conv2d(in_channels, dim, 3, stride=2, padding=1), ChannelLayerNorm(dim))
        self.block = ShiftedMLPBlock(dim, dropout=dropout, drop_path=drop_path)
        self.norm = ChannelLayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.block(self.embed(x)))


class UpAdd(nn.Module):
    """UNeXt decoder stage: conv-BN-ReLU, 2x bilinear upsampling, the skip added; then, on the token
    stages, a shifted-MLP block and LN."""

    def __init__(
        self, in_channels: int, out_channels: int, tokenised: bool, dropout: float = 0.0, drop_path: float = 0.0
    ) -> None:
        super().__init__()
        self.conv = conv_bn_relu(in_channels, out_channels)
        self.tokens = (
            nn.Sequential(ShiftedMLPBlock(out_channels, dropout=dropout, drop_path=drop_path),
                          ChannelLayerNorm(out_channels))
            if tokenised else None
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = bilinear(self.conv(x), skip.shape[-2:]) + skip
        return x if self.tokens is None else self.tokens(x)
