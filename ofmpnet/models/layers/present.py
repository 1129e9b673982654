"""The present at full resolution, straight into the output: `PresentSkip`, and the constant-velocity
extrapolation of the present occupancy by its own backward flow that it may use.

Extrapolation: a cell occupied now, whose vehicle came from `flow` (dx, dy) cells away one waypoint
interval ago, is where that vehicle would be `s` intervals ahead at constant velocity when moved by
`-s * flow`, and its backward flow there is `flow` again. Cells are splatted forward with bilinear
weights, so a sub-cell motion keeps the vehicle's mass; occupancy sums are clipped to 1 and flows are
mass-weighted means. It is the constant-velocity baseline's prediction computed from the model's inputs
on the grid (translation only: the boxes do not turn).

Waymo's per-cell flow is a mean of rounded point displacements, so it varies by a few tenths of a cell
within one rigid box; over 8 intervals that would smear the box. The flow is therefore first averaged
over each cell's occupied neighbours (`smoothing` x `smoothing` cells).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ofmpnet.features import HISTORY_OCCUPANCY_CHANNELS, FeatureConfig, ModelInputs
from ofmpnet.models.base import crop_to_output

# The skip's logits are in these units, so that Adam's steps of about lr reach a confident logit in
# hundreds of steps, not thousands.
_LOGIT_SCALE = 8.0


@torch.no_grad()
def extrapolate(occupancy: torch.Tensor, flow: torch.Tensor, intervals: Sequence[float],
                smoothing: int = 9) -> tuple[torch.Tensor, torch.Tensor]:
    """occupancy [B, H, W] and its backward flow [B, 2, H, W] (cells over one interval) -> the occupancy
    moved on by `intervals[k]` intervals [B, K, H, W], and its backward flow there [B, K, 2, H, W] (zero
    where nothing arrives). Mass moved off the grid is dropped."""
    if smoothing % 2 == 0:
        raise ValueError(f"smoothing must be an odd window, got {smoothing}")
    b, h, w = occupancy.shape
    k = len(intervals)
    if smoothing > 1:
        weight = occupancy[:, None]
        flow = _window_mean(flow * weight, smoothing) / _window_mean(weight, smoothing).clamp(min=1e-6)
    scale = torch.as_tensor(intervals, dtype=flow.dtype, device=flow.device).view(1, k, 1, 1)
    rows = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, 1, h, 1)
    cols = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, 1, w)
    occupied = (occupancy > 0)[:, None].expand(b, k, h, w)
    x = (cols - scale * flow[:, None, 0])[occupied]
    y = (rows - scale * flow[:, None, 1])[occupied]
    mass = occupancy[:, None].expand(b, k, h, w)[occupied]
    carried = torch.stack([mass, mass * flow[:, None, 0].expand(b, k, h, w)[occupied],
                           mass * flow[:, None, 1].expand(b, k, h, w)[occupied]], dim=1)  # [N, 3]
    plane = torch.arange(b * k, device=flow.device).view(b, k, 1, 1).expand(b, k, h, w)[occupied] * (h * w)
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    out = torch.zeros(b * k * h * w, 3, dtype=occupancy.dtype, device=occupancy.device)
    for dx, dy, weight in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        col, row = (x0 + dx).long(), (y0 + dy).long()
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out.index_add_(0, (plane + row * w + col)[inside], (carried * weight[:, None])[inside])
    out = out.view(b, k, h, w, 3)
    arrived = out[..., 0]
    moved_flow = torch.where(arrived[..., None] > 0, out[..., 1:] / arrived[..., None].clamp(min=1e-6), 0)
    return arrived.clamp(max=1), moved_flow.movedim(-1, 2)


def _window_mean(x: torch.Tensor, size: int) -> torch.Tensor:
    """Mean over each cell's `size` x `size` window, zero padding counted."""
    return F.avg_pool2d(x, size, stride=1, padding=size // 2)


class PresentSkip(nn.Module):
    """ModelInputs -> (observed-occupancy logits [B, K, H, W], flow [B, K, 2, H, W] or None) to add to a
    decoder's output on the output grid.

    The logits: a 3x3 conv over the current occupancy (both channels) at full resolution, in units of
    `_LOGIT_SCALE`; the stride-4 features of a decoder cannot place a vehicle to the cell. Without
    `extrapolated` it starts at zero, so the model begins as its decoder alone. With `extrapolated`, the
    conv also sees the current vehicles extrapolated to every waypoint (`extrapolate`) and starts as
    their occupancy (logit +4 where a vehicle arrives, -8 elsewhere), and the extrapolation's flow is added
    to the flow with a per-waypoint gain starting at 1: the model begins as the constant-velocity
    prediction, and its decoder learns what constant velocity gets wrong.
    """

    def __init__(self, feature_config: FeatureConfig, extrapolated: bool) -> None:
        super().__init__()
        self.feature_config = feature_config
        self.num_waypoints = feature_config.task.num_waypoints
        k = self.num_waypoints
        present_channels = len(HISTORY_OCCUPANCY_CHANNELS)
        self.extrapolated = extrapolated
        self.logits = nn.Conv2d(present_channels + (k if extrapolated else 0), k, 3, padding=1)
        nn.init.zeros_(self.logits.weight)
        nn.init.zeros_(self.logits.bias)
        self.flow_gain = None
        if extrapolated:
            with torch.no_grad():
                self.logits.weight[range(k), range(present_channels, present_channels + k), 1, 1] = 12.0 / _LOGIT_SCALE
                self.logits.bias.fill_(-8.0 / _LOGIT_SCALE)
            self.flow_gain = nn.Parameter(torch.ones(k))

    def forward(self, inputs: ModelInputs) -> tuple[torch.Tensor, torch.Tensor | None]:
        present = inputs.history_occupancy[:, :, -1]  # [B, 2, Hin, Win]
        flow = None
        if self.extrapolated:
            ahead, flow = extrapolate(present[:, 0], inputs.history_flow, range(1, self.num_waypoints + 1))
            present = torch.cat([present, ahead], dim=1)
            flow = crop_to_output(flow, self.feature_config) * self.flow_gain.view(1, -1, 1, 1, 1)
        return _LOGIT_SCALE * self.logits(crop_to_output(present, self.feature_config)), flow
