"""Flow-guided deformable multi-head self-attention (OFMPNet's FG-MSA, after DAT, Xia et al. 2022).

Queries are the tokens of a [B, C, H, W] grid. An offset network (grouped conv, LayerNorm, GELU, 1x1
conv to (dx, dy) per group) moves each group's reference grid; each group's channels of the tokens are
bilinearly sampled at its moved points, and those samples give the keys and values (the original
overwrote the samples with the unmoved tokens, so the offsets only reached the position bias). Group g's
heads get a relative position bias read from a table at the displacement from each query to group g's
sample points.

"Flow-guided": with one group per waypoint, group k's offset field is projected to an embedding of the
motion to waypoint k, which the model adds to that waypoint's queries (`motion_embedding`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _normalised(points: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(x, y) in cells -> grid_sample's [-1, 1] coordinates (align_corners=True)."""
    scale = points.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return points * scale - 1.0


class FlowGuidedDeformableAttention(nn.Module):
    """[B, C, H, W] -> (attention output [B, C, H, W], offsets [B, G, 2, H, W] in tokens).

    C = `dim` splits into `num_heads` heads and `num_groups` offset groups (heads divisible by groups).
    Offsets are tanh-bounded to +-`offset_range` x (H/2, W/2) tokens.
    """

    def __init__(
        self, dim: int, resolution: tuple[int, int], num_heads: int = 8, num_groups: int = 8,
        offset_kernel: int = 3, offset_range: float = 1.0, position_bias: bool = True,
    ) -> None:
        super().__init__()
        if dim % num_heads or num_heads % num_groups:
            raise ValueError(f"dim {dim}, heads {num_heads} and groups {num_groups} must divide evenly")
        self.dim, self.num_heads, self.num_groups = dim, num_heads, num_groups
        self.resolution = resolution
        h, w = resolution
        self.proj_q = nn.Conv2d(dim, dim, 1)
        self.offset_conv = nn.Conv2d(dim, dim, offset_kernel, padding=offset_kernel // 2, groups=num_groups)
        self.offset_norm = nn.LayerNorm(dim // num_groups)
        self.offset_proj = nn.Conv2d(dim // num_groups, 2, 1, bias=False)
        self.proj_kv = nn.Conv2d(dim, 2 * dim, 1)
        self.proj_out = nn.Conv2d(dim, dim, 1)
        self.register_buffer("offset_scale", torch.tensor([w / 2, h / 2]) * offset_range, persistent=False)
        rows, cols = torch.meshgrid(
            torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
        )
        self.register_buffer("reference", torch.stack([cols, rows], dim=-1), persistent=False)  # [H, W, 2] as (x, y)
        if position_bias:
            self.bias_table = nn.Parameter(torch.zeros(num_heads, 2 * h - 1, 2 * w - 1))
            nn.init.trunc_normal_(self.bias_table, std=0.01)
        else:
            self.bias_table = None

    def offsets(self, q: torch.Tensor) -> torch.Tensor:
        """[B, C, H, W] projected queries -> [B * G, H, W, 2] bounded offsets (x, y) in tokens."""
        b, _, h, w = q.shape
        g = self.num_groups
        x = self.offset_conv(q).view(b * g, -1, h, w)
        x = F.gelu(self.offset_norm(x.permute(0, 2, 3, 1)))
        x = self.offset_proj(x.permute(0, 3, 1, 2))
        return torch.tanh(x.permute(0, 2, 3, 1)) * self.offset_scale

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, w = x.shape
        g, heads = self.num_groups, self.num_heads
        q = self.proj_q(x)
        offset = self.offsets(q)
        points = self.reference + offset  # [B*G, H, W, 2]
        sampled = F.grid_sample(
            x.reshape(b * g, c // g, h, w), _normalised(points, h, w), mode="bilinear", padding_mode="zeros",
            align_corners=True,
        ).reshape(b, c, h, w)
        k, v = self.proj_kv(sampled).flatten(2).view(b, 2, heads, c // heads, h * w).transpose(-1, -2).unbind(1)
        q = q.flatten(2).view(b, heads, c // heads, h * w).transpose(-1, -2)  # [B, heads, L, d]
        bias = None if self.bias_table is None else self._position_bias(points, b)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        out = self.proj_out(out.transpose(-1, -2).reshape(b, c, h, w))
        return out, offset.view(b, g, h, w, 2).permute(0, 1, 4, 2, 3)

    def _position_bias(self, points: torch.Tensor, batch: int) -> torch.Tensor:
        """[B, heads, L, L]: the bias table read bilinearly at each query-to-sample displacement."""
        h, w = self.resolution
        g, per_group = self.num_groups, self.num_heads // self.num_groups
        # Displacement query - sample, in [-(size - 1), size - 1], then shifted into table cells.
        displacement = self.reference.view(1, -1, 1, 2) - points.view(batch * g, 1, -1, 2)  # [B*G, Lq, Lk, 2]
        table_points = displacement + points.new_tensor([w - 1, h - 1])
        table = self.bias_table.view(1, g, per_group, 2 * h - 1, 2 * w - 1).expand(batch, -1, -1, -1, -1)
        bias = F.grid_sample(
            table.reshape(batch * g, per_group, 2 * h - 1, 2 * w - 1), _normalised(table_points, 2 * h - 1, 2 * w - 1),
            mode="bilinear", padding_mode="border", align_corners=True,
        )  # [B*G, per_group, Lq, Lk]
        return bias.view(batch, self.num_heads, h * w, h * w)
