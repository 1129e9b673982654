"""Bilinear resizing in channels_last, the layout that CPU's `upsample_bilinear2d` is fast in."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bilinear(x: torch.Tensor, size: tuple[int, int] | torch.Size | None = None,
             scale_factor: float | None = None) -> torch.Tensor:
    """`F.interpolate(x, size or scale_factor, mode="bilinear", align_corners=False)` of [N, C, H, W], computed
    in channels_last and returned so. The values are the same to float rounding; on CPU it is faster than the
    default layout, and the convolutions that follow run in channels_last too (benchmarks/kernels.py times it,
    benchmarks/original.py the whole model)."""
    return F.interpolate(x.contiguous(memory_format=torch.channels_last), size=size, scale_factor=scale_factor,
                         mode="bilinear", align_corners=False)
