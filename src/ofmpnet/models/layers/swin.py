"""Swin Transformer pieces (Liu et al., 2021) for a fixed token grid: patch embedding, shifted-window
attention blocks with relative position bias, patch merging, and a stage of blocks.

Tokens are kept as [B, H, W, C] (channels last) between blocks. Windows are attended with
`scaled_dot_product_attention`, windows folded into the batch, with one additive mask: the relative position
bias plus the shifted-window mask, which is built once per block for its grid (a non-persistent buffer).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ofmpnet.models.layers.attention import Mlp


class DropPath(nn.Module):
    """Stochastic depth: zeroes a residual branch per sample with probability `p` in training."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)


class PatchEmbed(nn.Module):
    """[B, C, H, W] -> [B, H/p, W/p, dim]: a p x p stride-p convolution and a LayerNorm."""

    def __init__(self, in_channels: int, dim: int, patch_size: int = 4) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, patch_size, stride=patch_size)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # In channels_last, oneDNN's strided conv is faster (benchmarks/kernels.py), and its output permuted to
        # [B, H, W, C] is contiguous for the LayerNorm.
        return self.norm(self.proj(x.contiguous(memory_format=torch.channels_last)).permute(0, 2, 3, 1))


class PatchMerging(nn.Module):
    """[B, H, W, C] -> [B, H/2, W/2, 2C]: each 2x2 neighbourhood concatenated, normalised, projected."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(4 * dim)
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, w, c = x.shape
        # [B, H/2, 2 (row), W/2, 2 (col), C] -> neighbourhood-major channels
        x = x.view(b, h // 2, 2, w // 2, 2, c).permute(0, 1, 3, 4, 2, 5).reshape(b, h // 2, w // 2, 4 * c)
        return self.reduction(self.norm(x))


def _relative_position_index(window: int) -> torch.Tensor:
    """[N, N] index into a (2w - 1)^2 bias table, for the N = w^2 tokens of a window."""
    coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")).flatten(1)
    relative = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
    return relative[..., 0] * (2 * window - 1) + relative[..., 1]


def _shift_mask(height: int, width: int, window: int, shift: int) -> torch.Tensor:
    """[nW, N, N] additive mask (0 or -inf) keeping a shifted window's attention within the regions that
    were contiguous before the cyclic shift."""
    region = torch.zeros(height, width)
    bounds = (slice(0, -window), slice(-window, -shift), slice(-shift, None))
    label = 0
    for rows in bounds:
        for cols in bounds:
            region[rows, cols] = label
            label += 1
    windows = (
        region.view(height // window, window, width // window, window).transpose(1, 2).reshape(-1, window * window)
    )
    differs = windows[:, :, None] != windows[:, None, :]
    return torch.zeros(differs.shape).masked_fill_(differs, float("-inf"))


class WindowAttention(nn.Module):
    """Multi-head self-attention within w x w windows of a [B, H, W, C] grid, cyclically shifted by
    `shift` (0 or w/2), with a learned relative position bias per head."""

    def __init__(self, dim: int, num_heads: int, resolution: tuple[int, int], window: int, shift: int) -> None:
        super().__init__()
        self.num_heads, self.window, self.shift = num_heads, window, shift
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, num_heads))
        nn.init.trunc_normal_(self.bias_table, std=0.02)
        self.register_buffer("bias_index", _relative_position_index(window), persistent=False)
        mask = _shift_mask(*resolution, window, shift) if shift else torch.zeros(1, window * window, window * window)
        self.register_buffer("shift_mask", mask[:, None], persistent=False)  # [nW or 1, 1, N, N]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, w, c = x.shape
        win, heads = self.window, self.num_heads
        if self.shift:
            x = torch.roll(x, (-self.shift, -self.shift), dims=(1, 2))
        # [B, nW, N, C]
        windows = x.view(b, h // win, win, w // win, win, c).transpose(2, 3).reshape(b, -1, win * win, c)
        # 4-D attention, windows folded into the batch: CPU's flash kernel (5-D runs the slower math one) and
        # ONNX export both want it. q, k, v [B nW, heads, N, d] are views; the mask [nW or 1, heads, N, N] is
        # broadcast, not copied, unless shifted windows of B > 1 scenes need it per scene.
        q, k, v = self.qkv(windows).unflatten(-1, (3, heads, -1)).permute(3, 0, 1, 4, 2, 5).flatten(1, 2)
        # [heads, N, N], contiguous: else the mask below is laid out heads-last, slower to build and copied again
        bias = self.bias_table[self.bias_index].permute(2, 0, 1).contiguous()
        mask = (bias + self.shift_mask).to(q.dtype)
        if self.shift:
            mask = mask.expand(b, -1, -1, -1, -1).flatten(0, 1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        # A copy, not reshape: torch.export's attention claims other strides than it returns, and its
        # reshape then fails as a view (the copy is the one reshape makes in eager).
        out = out.transpose(1, 2).clone(memory_format=torch.contiguous_format)
        out = self.proj(out.view(b, h // win, w // win, win, win, c).transpose(2, 3).reshape(b, h, w, c))
        if self.shift:
            out = torch.roll(out, (self.shift, self.shift), dims=(1, 2))
        return out


class SwinBlock(nn.Module):
    """Pre-norm (shifted-)window attention and MLP, each a residual branch with stochastic depth."""

    def __init__(
        self, dim: int, num_heads: int, resolution: tuple[int, int], window: int, shift: int,
        mlp_ratio: float = 4.0, drop_path: float = 0.0,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, num_heads, resolution, window, shift)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.drop_path(self.attn(self.norm1(x)))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class SwinStage(nn.Module):
    """`depth` blocks alternating plain and shifted windows on a fixed grid, then optionally a patch
    merging. Returns (input to the next stage, this stage's features before merging).

    Grids no larger than the window are attended as one window without shift, as in Swin.
    """

    def __init__(
        self, dim: int, depth: int, num_heads: int, resolution: tuple[int, int], window: int,
        mlp_ratio: float = 4.0, drop_path: list[float] | float = 0.0, downsample: bool = True,
    ) -> None:
        super().__init__()
        window = min(window, *resolution)
        if resolution[0] % window or resolution[1] % window:
            raise ValueError(f"token grid {resolution} is not a multiple of the window {window}")
        shift = window // 2 if window < min(resolution) else 0
        rates = drop_path if isinstance(drop_path, list) else [drop_path] * depth
        self.blocks = nn.ModuleList(
            SwinBlock(dim, num_heads, resolution, window, shift if i % 2 else 0, mlp_ratio, rates[i])
            for i in range(depth)
        )
        self.downsample = PatchMerging(dim) if downsample else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for block in self.blocks:
            x = block(x)
        return (x if self.downsample is None else self.downsample(x)), x
