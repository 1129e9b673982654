"""The parameter-free baselines behind the model interface, the floor every learned model must beat.

`cv` (the tables' baseline) is the box extrapolation: every agent valid now moved on at its current velocity
and heading as a box, rendered like the truth (`ModelInputs.constant_velocity`, `ofmpnet.extrapolation`),
with that prediction's flow spread `flow_spread_cells` around its boxes (`layers.present.spread_flow`; 16 by
default, what the learned models with `extrapolated_skip` start from). On 200 simulated validation scenes
(world seed 11, small grid) it beats `cv_grid` on every metric (docs/demo.md, "Baselines").

`cv_halo` is `cv` with a Gaussian halo around its boxes that grows with the waypoint: it trades observed soft
IoU for both AUCs (on those scenes: observed AUC 0.573 against cv's 0.546, flow-grounded AUC 0.654 against
0.600, observed soft IoU 0.389 against 0.557), so the tables report it beside cv. Its 2 cells a waypoint is
the best of 0.5, 1 and 2 on those scenes.

`cv_lanes` is `cv` whose flow, where the spread leaves none but a lane centre is near, is that of driving the
lane's way at 5 m/s (`layers.present.lane_flow`, what `lane_flow_prior` starts from): on those scenes EPE
9.33 against cv's 11.17, the rest unchanged, so the tables report it beside cv too. 3, 5 and 7 m/s gave
9.81, 9.33 and 9.30; 5 is kept, where the learned speeds start, as 7's 0.3% is one seed's.

`cv_follow` is `cv_lanes` on `extrapolation.follow_lanes`: moving vehicles drive their lane, into the straightest
lane that goes on, at their current speed (`FeatureConfig.follow_lanes`, what `follow_lanes` models start from).
On those scenes it beats cv on observed AUC and soft IoU, EPE and both flow-grounded metrics (docs/demo.md,
"Baselines"), so the tables report it beside cv; it is not the tables' baseline, as it needs the map.

`cv_grid` needs only the grids: it moves every currently occupied vehicle cell along its history flow.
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
  cell carries its flow(p); a cell reached by several takes their mean, an empty cell 0.

Both predict the vehicles only, and turn probabilities into logits by `torch.logit(p, eps)`, i.e. clamped
into [eps, 1 - eps] first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch.nn import functional as F

from ofmpnet.model_inputs import VEHICLES_ONLY, FeatureConfig, ModelInputs
from ofmpnet.models.base import OccupancyFlowModel, build, output_window
from ofmpnet.models.layers.present import (
    FLOW_SPREAD_CELLS,
    cells_per_waypoint,
    lane_flow,
    spread_flow_and_reach,
)
from ofmpnet.models.registry import register_model


class _VehiclesOnly(OccupancyFlowModel):
    """A baseline with no parameters that predicts the vehicles only (`output_classes` naming another class is
    refused), as logits clamped by `eps`."""

    def __init__(self, feature_config: FeatureConfig, eps: float = 1e-4,
                 output_classes: Sequence[str] = VEHICLES_ONLY) -> None:
        super().__init__(feature_config, output_classes)
        if self.output_classes != VEHICLES_ONLY:
            raise ValueError(f"the constant-velocity baselines predict the vehicles only: output_classes must "
                             f"be {list(VEHICLES_ONLY)}, not {list(self.output_classes)}")
        self.eps = eps

    def _output(self, observed: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
        """observed probabilities [B, K, 1, H, W] and flow [B, K, 2, H, W] -> the output [B, K, 4, H, W]
        (occluded: 0)."""
        logits = torch.logit(torch.cat([observed, torch.zeros_like(observed)], dim=2), eps=self.eps)
        return torch.cat([logits, flow], dim=2)


class ConstantVelocityBoxes(_VehiclesOnly):
    """The box extrapolation of `ModelInputs.constant_velocity`, its flow spread `flow_spread_cells` (Chebyshev)
    around its boxes. With `halo_cells_per_waypoint` > 0, the occupancy at waypoint k (0-based) is the larger
    of the boxes and the boxes blurred by a Gaussian of sigma (k + 1) times that many cells: a halo that grows
    as the future grows less certain, ranking cells near a box above far ones (AUC) while the boxes stay 1.
    With `lane_speed` > 0 (m/s), the cells that the spread leaves out get `lane_flow` at that speed. With
    `follow_lanes`, the extrapolation is the lane-following one (`FeatureConfig.follow_lanes`)."""

    def __init__(self, feature_config: FeatureConfig, eps: float = 1e-4, flow_spread_cells: int = FLOW_SPREAD_CELLS,
                 halo_cells_per_waypoint: float = 0.0, lane_speed: float = 0.0, follow_lanes: bool = False,
                 output_classes: Sequence[str] = VEHICLES_ONLY) -> None:
        if follow_lanes:
            feature_config = dataclasses.replace(feature_config, follow_lanes=True)
        super().__init__(feature_config, eps, output_classes)
        if flow_spread_cells < 0:
            raise ValueError(f"flow_spread_cells must be 0 or more, not {flow_spread_cells}")
        if not halo_cells_per_waypoint >= 0:
            raise ValueError(f"halo_cells_per_waypoint must be 0 or more, not {halo_cells_per_waypoint}")
        if not lane_speed >= 0:
            raise ValueError(f"lane_speed must be 0 or more, not {lane_speed}")
        self.flow_spread_cells = flow_spread_cells
        self.halo_cells_per_waypoint = halo_cells_per_waypoint
        self.lane_speed_cells = cells_per_waypoint(feature_config, lane_speed)

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        occupancy, flow = inputs.constant_velocity_parts()
        if self.halo_cells_per_waypoint > 0:
            blurred = [gaussian_blur(occupancy[:, k], self.halo_cells_per_waypoint * (k + 1))
                       for k in range(occupancy.shape[1])]
            observed = torch.maximum(occupancy, torch.stack(blurred, dim=1))
        else:
            observed = occupancy
        flow, reached = spread_flow_and_reach(flow, occupancy, self.flow_spread_cells)
        if self.lane_speed_cells > 0:
            speeds = flow.new_full((self.num_waypoints,), self.lane_speed_cells)
            flow = torch.where(reached[:, :, None], flow, lane_flow(inputs.road_map, speeds))
        return self._output(observed[:, :, None], flow)


def gaussian_blur(grid: torch.Tensor, sigma: float) -> torch.Tensor:
    """grid [..., H, W] blurred by a Gaussian of `sigma` cells (truncated at 3 sigma, zero beyond the edges),
    as two 1-D convolutions."""
    radius = max(1, round(3 * sigma))
    offsets = torch.arange(-radius, radius + 1, dtype=grid.dtype, device=grid.device)
    kernel = torch.exp(-offsets.square() / (2 * sigma**2))
    kernel = kernel / kernel.sum()
    flat = grid.reshape(-1, 1, *grid.shape[-2:])
    flat = F.conv2d(flat, kernel.view(1, 1, 1, -1), padding=(0, radius))
    flat = F.conv2d(flat, kernel.view(1, 1, -1, 1), padding=(radius, 0))
    return flat.reshape(grid.shape)


class ConstantVelocityGrid(_VehiclesOnly):
    """Moves every currently occupied vehicle cell along its history flow, one flow per waypoint."""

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
        return self._output(observed, moved_flow)


@register_model
def cv(preset: str = "paper", **overrides) -> ConstantVelocityBoxes:
    """The constant-velocity box extrapolation with its flow spread: the tables' baseline (no parameters;
    presets only set the grid sizes)."""
    return build(ConstantVelocityBoxes, {"paper": {}, "small": {}}, preset, overrides)


@register_model
def cv_halo(preset: str = "paper", **overrides) -> ConstantVelocityBoxes:
    """`cv` with a halo around its boxes that grows 2 cells of Gaussian sigma a waypoint: higher AUCs than cv,
    lower observed soft IoU (no parameters)."""
    return build(ConstantVelocityBoxes, {"paper": {"halo_cells_per_waypoint": 2.0},
                                         "small": {"halo_cells_per_waypoint": 2.0}}, preset, overrides)


@register_model
def cv_lanes(preset: str = "paper", **overrides) -> ConstantVelocityBoxes:
    """`cv` whose flow beyond its spread, near a lane, is that of driving the lane's way at 5 m/s: lower EPE than
    cv, the rest the same (no parameters)."""
    return build(ConstantVelocityBoxes, {"paper": {"lane_speed": 5.0}, "small": {"lane_speed": 5.0}}, preset,
                 overrides)


@register_model
def cv_follow(preset: str = "paper", **overrides) -> ConstantVelocityBoxes:
    """`cv_lanes` on the lane-following extrapolation: moving vehicles drive their lane (no parameters)."""
    lanes = {"lane_speed": 5.0, "follow_lanes": True}
    return build(ConstantVelocityBoxes, {"paper": lanes, "small": lanes}, preset, overrides)


@register_model
def cv_grid(preset: str = "paper", **overrides) -> ConstantVelocityGrid:
    """The grid-level constant-velocity baseline: occupied cells moved along the history flow (no parameters)."""
    return build(ConstantVelocityGrid, {"paper": {}, "small": {}}, preset, overrides)
