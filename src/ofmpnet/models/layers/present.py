"""The present at full resolution, straight into the output: `PresentSkip`, and `spread_flow`, which
carries the constant-velocity prediction's flow past its boxes.

Waymo's EPE is taken over every cell where a vehicle truly is, and a cell that the constant-velocity
boxes miss costs its whole true flow there. A vehicle's motion is about that of its neighbours' cells,
so the flow of each constant-velocity box is spread over the free cells around it: on 200 simulated
validation scenes (world seed 11, small grid), spreading 4 / 8 / 16 / 32 cells took cv's EPE from 13.86
to 12.40 / 11.68 / 11.17 / 10.82, and no other metric moved (occupancy is untouched, and the
flow-grounded metrics multiply by it).
"""

from __future__ import annotations

import torch
from torch import nn

from ofmpnet.data.scene import STEP_SECONDS
from ofmpnet.model_inputs import HISTORY_OCCUPANCY_CHANNELS, LANE_DIRECTION, FeatureConfig, ModelInputs
from ofmpnet.models.base import crop_to_output

# The skip's logits are in these units, so that Adam's steps of about lr reach a confident logit in
# hundreds of steps, not thousands.
_LOGIT_SCALE = 8.0
# How far (cells) `PresentSkip` spreads the constant-velocity flow by default; the decoder learns the rest.
FLOW_SPREAD_CELLS = 16
# The lane prior: how far (cells, Chebyshev) a lane centre's direction reaches to either side, about 1.9 m at
# 3.2 px/m, so that a vehicle's cells around its lane's centre line all have it; and the unit of its learned
# speeds, m/s (they start at 1, so at 5 m/s).
LANE_SPREAD_CELLS = 6
LANE_SPEED_UNIT = 5.0


def spread_flow(flow: torch.Tensor, occupied: torch.Tensor, cells: int) -> torch.Tensor:
    """flow [..., 2, H, W], defined where `occupied` [..., H, W] > 0 -> the flow where it was, and in each
    free cell within `cells` cells (Chebyshev) of an occupied one, the mean flow of its nearest filled
    neighbours (one 3x3 ring a step). Cells farther away stay zero."""
    return spread_flow_and_reach(flow, occupied, cells)[0]


@torch.no_grad()
def spread_flow_and_reach(flow: torch.Tensor, occupied: torch.Tensor, cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`spread_flow`'s flow, and bool [..., H, W]: the cells it reached (within `cells` of an occupied one),
    which tells a spread zero flow from no flow."""
    shape = flow.shape
    height, width = shape[-2:]
    flow = flow.reshape(-1, 2, height, width)
    # Channels: flow x, flow y, filled; zero-padded by one cell so that a 3x3 box sum is six shifted adds.
    # In place, into buffers made once: 16 rings on [4, 8] 128x128 grids take 0.35 s on one CPU thread,
    # against 0.78 s with avg_pool2d (benchmarks/spread.py), on the demo's training step's hot path.
    padded = flow.new_zeros(flow.shape[0], 3, height + 2, width + 2)
    state = padded[..., 1:-1, 1:-1]
    state[:, 2:] = occupied.reshape(-1, 1, height, width) > 0
    state[:, :2] = flow * state[:, 2:]
    rows = flow.new_empty(*padded.shape[:-2], height, width + 2)
    box = torch.empty_like(state)
    for _ in range(cells):
        torch.add(padded[..., :-2, :], padded[..., 1:-1, :], out=rows).add_(padded[..., 2:, :])
        torch.add(rows[..., :-2], rows[..., 1:-1], out=box).add_(rows[..., 2:])
        reached = (box[:, 2:] > 0) & (state[:, 2:] == 0)
        box[:, :2] /= box[:, 2:].clamp(min=1e-6)
        box[:, 2:] = 1
        state.copy_(torch.where(reached, box, state))
    return state[:, :2].reshape(shape), (state[:, 2] > 0).reshape(shape[:-3] + shape[-2:])


class PresentSkip(nn.Module):
    """ModelInputs -> (observed-occupancy logits [B, K, H, W], flow [B, K, 2, H, W] or None) to add to a
    decoder's output on the output grid.

    The logits: a 3x3 conv over the current occupancy (both channels) at full resolution, in units of
    `_LOGIT_SCALE`; the stride-4 features of a decoder cannot place a vehicle to the cell. Without
    `extrapolated` it starts at zero, so the model begins as its decoder alone. With `extrapolated`, the
    conv also sees the constant-velocity prediction's occupancy at every waypoint
    (`ModelInputs.constant_velocity`) and starts as it (logit +4 where a box is, -8 elsewhere), and that
    prediction's flow, spread `flow_spread_cells` around its boxes (`spread_flow`), is added to the flow
    with a per-waypoint gain starting at 1: the model begins as the constant-velocity prediction, with
    a denser flow, and its decoder learns what constant velocity gets wrong. Where the feature config spreads
    that prediction over speeds (`FeatureConfig.speed_factors` other than (1.0,)), the conv sees the spread
    occupancy of every waypoint too, with weights starting at zero.

    With `lane_prior` (and `extrapolated`), every cell that the spread flow leaves out but a lane centre
    reaches (`LANE_SPREAD_CELLS`) gets the backward flow of a vehicle driving that lane's way
    (`LANE_DIRECTION_CHANNELS`, spread) at a learned speed per waypoint, starting at `LANE_SPEED_UNIT`.
    Waymo's EPE counts every cell where a vehicle truly is: on 200 simulated validation scenes (world seed
    11, small grid) 40% of those were beyond cv's spread flow and held 59% of its end-point error.
    """

    def __init__(
        self, feature_config: FeatureConfig, extrapolated: bool, flow_spread_cells: int = FLOW_SPREAD_CELLS,
        lane_prior: bool = False,
    ) -> None:
        super().__init__()
        if flow_spread_cells < 0:
            raise ValueError(f"flow_spread_cells must be 0 or more, not {flow_spread_cells}")
        if lane_prior and not extrapolated:
            raise ValueError("lane_prior fills the cells that the extrapolated flow leaves out: it needs extrapolated")
        self.flow_spread_cells = flow_spread_cells
        self.feature_config = feature_config
        self.num_waypoints = feature_config.task.num_waypoints
        k = self.num_waypoints
        present_channels = len(HISTORY_OCCUPANCY_CHANNELS)
        self.extrapolated = extrapolated
        self.use_speed_spread = extrapolated and feature_config.speed_factors != (1.0,)
        extra = (k if extrapolated else 0) + (k if self.use_speed_spread else 0)
        self.logits = nn.Conv2d(present_channels + extra, k, 3, padding=1)
        nn.init.zeros_(self.logits.weight)
        nn.init.zeros_(self.logits.bias)
        self.flow_gain = None
        if extrapolated:
            with torch.no_grad():
                self.logits.weight[range(k), range(present_channels, present_channels + k), 1, 1] = 12.0 / _LOGIT_SCALE
                self.logits.bias.fill_(-8.0 / _LOGIT_SCALE)
            self.flow_gain = nn.Parameter(torch.ones(k))
        self.lane_speed = nn.Parameter(torch.ones(k)) if lane_prior else None
        self.lane_speed_cells = cells_per_waypoint(feature_config, LANE_SPEED_UNIT)

    def forward(self, inputs: ModelInputs) -> tuple[torch.Tensor, torch.Tensor | None]:
        present = crop_to_output(inputs.history_occupancy[:, :, -1], self.feature_config)  # [B, 2, H, W]
        flow = None
        if self.extrapolated:
            occupancy, flow = inputs.constant_velocity_parts()
            spread = [inputs.speed_spread()] if self.use_speed_spread else []
            present = torch.cat([present, occupancy, *spread], dim=1)
            flow, reached = spread_flow_and_reach(flow, occupancy, self.flow_spread_cells)
            flow = flow * self.flow_gain.view(1, -1, 1, 1, 1)
            if self.lane_speed is not None:
                lane = lane_flow(inputs.road_map, self.lane_speed * self.lane_speed_cells)
                flow = torch.where(reached[:, :, None], flow, lane)
        return _LOGIT_SCALE * self.logits(present), flow


def cells_per_waypoint(feature_config: FeatureConfig, metres_per_second: float) -> float:
    """A speed in m/s -> grid cells a waypoint interval (the flow's unit)."""
    task = feature_config.task
    return metres_per_second * task.pixels_per_meter * task.waypoint_size * STEP_SECONDS


def lane_flow(road_map: torch.Tensor, speed_cells: torch.Tensor) -> torch.Tensor:
    """road_map [B, len(ROAD_MAP_CHANNELS), H, W], speeds [K] (cells a waypoint) -> [B, K, 2, H, W]: the
    backward flow of driving each lane's way at each waypoint's speed, within `LANE_SPREAD_CELLS` of a lane
    centre (its direction spread by `spread_flow`); 0 farther away."""
    direction = road_map[:, LANE_DIRECTION]
    heading = spread_flow(direction, (direction != 0).any(1), LANE_SPREAD_CELLS)
    return -speed_cells.view(1, -1, 1, 1, 1) * heading[:, None]
