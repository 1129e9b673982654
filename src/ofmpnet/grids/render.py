"""Rendering a batch's agents into occupancy and flow, and the roadgraph and agent-trail pictures: box
sample points of the agent states that the requested grids need, put into cells as the reference does."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from ofmpnet.data.scene import AGENT_TYPES
from ofmpnet.grids.frame import SdcFrame
from ofmpnet.reference_math import eigen_sincos

_AGENT_TRAILS_DECAY = np.float32(0.8)
TYPE_CODES = tuple(AGENT_TYPES.values())  # type slot i renders agents of type code TYPE_CODES[i]


@dataclasses.dataclass
class _AgentPoints:
    """Box sample points of the valid agent states that some requested grid needs, one row a state."""

    scene: torch.Tensor  # [N] int64
    agent: torch.Tensor
    step: torch.Tensor
    type_slot: torch.Tensor  # [N] int64, index into TYPE_CODES
    col: torch.Tensor  # [N, points] float32 whole numbers, offsets from the SDC's cell
    row: torch.Tensor
    cell: torch.Tensor  # [N, points] int32, relative to the SDC's cell in an apron plane (SdcFrame.to_cells)
    row_of_state: torch.Tensor  # [B, A, T] int64, the row of each sampled state or -1


def _unit_lattice(points_along: int) -> np.ndarray:
    """Box-relative offsets in [-0.5, 0.5], computed in float64 then cast, as the reference does."""
    if points_along == 1:
        return np.zeros(1, dtype=np.float32)
    step = 1.0 / (points_along - 1)
    return np.array([i * step - 0.5 for i in range(points_along)], dtype=np.float32)


def _type_slots(agent_type: torch.Tensor) -> torch.Tensor:
    """Type slot of each agent, -1 for types that are never rendered (unset, other, padding)."""
    slots = torch.full_like(agent_type, -1)
    for slot, code in enumerate(TYPE_CODES):
        slots[agent_type == code] = slot
    return slots


def sample_agent_points(frame: SdcFrame, wanted: torch.Tensor) -> _AgentPoints:
    """Samples the boxes of valid agents at the (step, type slot) pairs where `wanted` [T, types] is True."""
    batch, config = frame.batch, frame.config
    device = batch.x.device
    type_slot = _type_slots(batch.agent_type)
    wanted_for_agent = wanted[:, type_slot.clamp(min=0)].permute(1, 2, 0) & (type_slot >= 0)[:, :, None]
    scene, agent, step = (batch.valid & wanted_for_agent).nonzero(as_tuple=True)
    row_of_state = torch.full(batch.valid.shape, -1, dtype=torch.int64, device=device)
    row_of_state[scene, agent, step] = torch.arange(len(scene), device=device)

    x, y = frame.to_frame(batch.x[scene, agent, step], batch.y[scene, agent, step], scene)
    yaw = batch.bbox_yaw[scene, agent, step]
    if config.normalize_sdc_yaw:
        yaw = yaw + frame.angle[scene]
    sin_yaw, cos_yaw = eigen_sincos(yaw)
    length = batch.length[scene, agent, step]
    width = batch.width[scene, agent, step]
    along = torch.from_numpy(_unit_lattice(config.agent_points_per_side_length)).to(device)
    across = torch.from_numpy(_unit_lattice(config.agent_points_per_side_width)).to(device)
    # tx = cos*length*u - sin*width*v + x and ty = sin*length*u + cos*width*v + y, in the reference's
    # order of operations; u runs over the length, v over the width.
    point_x = ((cos_yaw * length)[:, None] * along)[:, :, None] - ((sin_yaw * width)[:, None] * across)[:, None, :]
    point_x += x[:, None, None]
    point_y = ((sin_yaw * length)[:, None] * along)[:, :, None] + ((cos_yaw * width)[:, None] * across)[:, None, :]
    point_y += y[:, None, None]
    col, row, cell = frame.to_cells(point_x.flatten(1), point_y.flatten(1))
    return _AgentPoints(
        scene=scene,
        agent=agent,
        step=step,
        type_slot=type_slot[scene, agent],
        col=col,
        row=row,
        cell=cell,
        row_of_state=row_of_state,
    )


class Renderer:
    """Scatters the sampled agent points into planes with a one-cell apron that collects off-grid points.

    Planes are [B, types, ..., steps, H + 2, W + 2]; `crop` cuts the apron off.
    """

    def __init__(self, frame: SdcFrame, points: _AgentPoints) -> None:
        self.frame = frame
        self.points = points
        batch = frame.batch
        self.device = batch.x.device
        self.apron_hw = (frame.config.grid_height_cells + 2, frame.config.grid_width_cells + 2)
        self.batch_size = batch.batch_size
        history = batch.valid[:, :, : frame.config.num_past_steps + 1].any(dim=2)
        self.occluded = ~history[points.scene, points.agent]

    def _position_table(self, values: Sequence[int], size: int) -> torch.Tensor:
        """Table of each of range(size)'s position in `values`, or -1."""
        table = torch.full((size,), -1, dtype=torch.int64, device=self.device)
        positions = torch.tensor(list(values), dtype=torch.int64, device=self.device)
        table[positions] = torch.arange(len(values), device=self.device)
        return table

    def _select(
        self, steps: Sequence[int], types: Sequence[int], rows_wanted: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of the states at `steps` of `types` (and `rows_wanted`), and their plane numbers, counted
        over (scene, type, step)."""
        points = self.points
        step_pos = self._position_table(steps, self.frame.batch.num_steps)[points.step]
        type_pos = self._position_table(types, len(TYPE_CODES))[points.type_slot]
        selected = (step_pos >= 0) & (type_pos >= 0)
        if rows_wanted is not None:
            selected &= rows_wanted
        rows = selected.nonzero().squeeze(1)
        plane = (points.scene[rows] * len(types) + type_pos[rows]) * len(steps) + step_pos[rows]
        return rows, plane

    def _cell_index(self, rows: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
        """Flat index of each point of `rows` in planes numbered `plane`."""
        first_cell = plane * (self.apron_hw[0] * self.apron_hw[1]) + self.frame.apron_origin
        return (first_cell[:, None] + self.points.cell[rows]).view(-1)

    @staticmethod
    def crop(planes: torch.Tensor) -> torch.Tensor:
        return planes[..., 1:-1, 1:-1]

    def occupancy(self, steps: Sequence[int], types: Sequence[int]) -> torch.Tensor:
        """bool [B, types, 2, steps, H + 2, W + 2]: cells covered by the currently observed agents (index
        0 of dim 2) and by the currently occluded ones (index 1)."""
        rows, plane = self._select(steps, types)
        # Insert the observed/occluded axis above the steps.
        plane = plane + (plane // len(steps) + self.occluded[rows]) * len(steps)
        shape = (self.batch_size, len(types), 2, len(steps)) + self.apron_hw
        planes = torch.zeros(int(np.prod(shape)), dtype=torch.bool, device=self.device)
        planes.index_fill_(0, self._cell_index(rows, plane), True)
        return planes.view(shape)

    def flow(self, later_steps: Sequence[int], types: Sequence[int]) -> torch.Tensor:
        """float32 [B, types, steps, H, W, 2]: backward flow into each later step, all agents."""
        points = self.points
        waypoint_size = self.frame.config.waypoint_size
        earlier = points.row_of_state[points.scene, points.agent, (points.step - waypoint_size).clamp(min=0)]
        rows, plane = self._select(later_steps, types, (points.step >= waypoint_size) & (earlier >= 0))
        earlier = earlier[rows]
        index = self._cell_index(rows, plane)
        shape = (self.batch_size, len(types), len(later_steps)) + self.apron_hw
        # Channels dx, dy, and the number of points. Displacements are whole numbers, so the float32 sums
        # are exact in any order. 1-D scatters: index_add_ over rows of a 2-D tensor is several times slower.
        sums = torch.zeros((3, int(np.prod(shape))), dtype=torch.float32, device=self.device)
        sums[0].index_add_(0, index, (points.col.index_select(0, earlier) - points.col.index_select(0, rows)).view(-1))
        sums[1].index_add_(0, index, (points.row.index_select(0, earlier) - points.row.index_select(0, rows)).view(-1))
        sums[2].index_add_(0, index, torch.ones(len(index), device=self.device))
        flow = sums[:2].div_(sums[2].clamp_(min=1))  # cells without points stay 0 / 1 = 0
        return self.crop(flow.view((2,) + shape)).movedim(0, -1)


def render_roadgraph(frame: SdcFrame) -> torch.Tensor:
    """bool [B, H, W, 1]: cells holding a valid roadgraph sample."""
    batch, config = frame.batch, frame.config
    scene = torch.arange(batch.batch_size, device=batch.x.device)[:, None].expand_as(batch.roadgraph_x)
    x, y = frame.to_frame(batch.roadgraph_x, batch.roadgraph_y, scene)
    _, _, cell = frame.to_cells(x, y)
    apron = (config.grid_height_cells + 2, config.grid_width_cells + 2)
    index = (scene * (apron[0] * apron[1]) + frame.apron_origin + cell).masked_fill_(~batch.roadgraph_valid, 0)
    grid = torch.zeros(batch.batch_size * apron[0] * apron[1], dtype=torch.bool, device=batch.x.device)
    grid.index_fill_(0, index.view(-1), True)  # invalid samples go to cell 0, in the apron
    return grid.view((batch.batch_size,) + apron)[:, 1:-1, 1:-1, None]


def agent_trails(history: torch.Tensor) -> torch.Tensor:
    """float32 [B, H, W, 1]: past and current boxes of all types, older ones fading by 0.8 a step.

    `history` is the bool [B, types, num_past_steps + 1, H, W] occupancy of steps 0..current.
    """
    per_step = history.float().sum(dim=1)  # [B, steps, H, W]: summed over types, exact for 0/1 values
    decay = torch.tensor(_AGENT_TRAILS_DECAY, device=history.device)
    trails = torch.zeros_like(per_step[:, 0])
    for step in range(per_step.shape[1] - 1):
        trails = torch.clamp(trails * decay + per_step[:, step], 0, 1)
    trails = torch.clamp(trails * decay * decay + per_step[:, -1], 0, 1)
    return trails[..., None]
