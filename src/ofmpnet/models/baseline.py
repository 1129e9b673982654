"""`cv`: the grid-level constant-velocity baseline behind the model interface (no trainable parameters).

What it does, exactly:

- it takes the current vehicle occupancy (`history_occupancy[:, 0, -1]`) and the history flow, both on the
  whole input grid (so vehicles now outside the output grid can move into it);
- the history flow is backward, (earlier - later) cells over one waypoint interval (`grids` renders it
  over `waypoint_size` steps: 1 s for the challenge), so a vehicle cell p moves by -flow(p) per waypoint:
  at waypoint k (0-based) it lands on round(p - (k + 1) flow(p)) (half to even, as the grids round);
- observed occupancy at waypoint k: the max of the occupancy values landing on each output-grid cell
  (cells landing off the output grid are dropped); occluded occupancy: 0 everywhere (the model sees no
  occluded agent);
- flow at waypoint k: constant velocity means the same backward flow one interval later, so each moved
  cell carries its flow(p); a cell reached by several takes their mean, an empty cell 0;
- probabilities become logits by `torch.logit(p, eps)`, i.e. clamped into [eps, 1 - eps] first.

The scene-level baseline that extrapolates agent boxes is `ofmpnet.extrapolation`; this one needs only the
grids, so it runs wherever a learned model does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ofmpnet.model_inputs import VEHICLES_ONLY, FeatureConfig, ModelInputs
from ofmpnet.models.base import OccupancyFlowModel, build, output_window
from ofmpnet.models.registry import register_model


class ConstantVelocityGrid(OccupancyFlowModel):
    """Moves every currently occupied vehicle cell along its history flow, one flow per waypoint; it predicts
    the vehicles only (`output_classes` naming another class is refused)."""

    def __init__(self, feature_config: FeatureConfig, eps: float = 1e-4,
                 output_classes: Sequence[str] = VEHICLES_ONLY) -> None:
        super().__init__(feature_config, output_classes)
        if self.output_classes != VEHICLES_ONLY:
            raise ValueError(f"the constant-velocity baseline moves the vehicles' cells only: output_classes must "
                             f"be {list(VEHICLES_ONLY)}, not {list(self.output_classes)}")
        self.eps = eps

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        occupancy = inputs.history_occupancy[:, 0, -1]  # [B, Hin, Win], vehicles now
        flow = inputs.history_flow
        batch = occupancy.shape[0]
        waypoints = self.num_waypoints
        height, width = self.output_size
        rows, cols = output_window(self.feature_config)

        scene, row, col = occupancy.nonzero(as_tuple=True)  # the occupied cells, [M] each
        value = occupancy[scene, row, col]
        dx, dy = flow[scene, 0, row, col], flow[scene, 1, row, col]
        steps = torch.arange(1, waypoints + 1, device=occupancy.device, dtype=flow.dtype)[:, None]  # [K, 1]
        new_row = (row - steps * dy).round().long() - rows.start  # [K, M], in output-grid cells
        new_col = (col - steps * dx).round().long() - cols.start
        inside = (new_row >= 0) & (new_row < height) & (new_col >= 0) & (new_col < width)
        waypoint = torch.arange(waypoints, device=occupancy.device)[:, None].expand_as(inside)
        cell = ((scene * waypoints + waypoint) * height + new_row) * width + new_col
        cell = cell[inside]
        taken = inside.nonzero(as_tuple=True)[1]  # which source cell each landing comes from

        size = batch * waypoints * height * width
        observed = occupancy.new_zeros(size).scatter_reduce_(0, cell, value[taken], "amax")
        sums = flow.new_zeros(3, size)
        sums[0].index_add_(0, cell, dx[taken])
        sums[1].index_add_(0, cell, dy[taken])
        sums[2].index_add_(0, cell, torch.ones_like(dx[taken]))
        moved_flow = sums[:2] / sums[2].clamp(min=1)

        observed = observed.view(batch, waypoints, 1, height, width)
        moved_flow = moved_flow.view(2, batch, waypoints, height, width).movedim(0, 2)
        logits = torch.logit(torch.cat([observed, torch.zeros_like(observed)], dim=2), eps=self.eps)
        return torch.cat([logits, moved_flow], dim=2)


@register_model
def cv(preset: str = "paper", **overrides) -> ConstantVelocityGrid:
    """The grid-level constant-velocity baseline (no parameters; presets only set the grid sizes)."""
    return build(ConstantVelocityGrid, {"paper": {}, "small": {}}, preset, overrides)
