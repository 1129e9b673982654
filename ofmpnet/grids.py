"""Ground-truth occupancy and flow grids, cell for cell as Waymo's reference renders them.

Mirrors `waymo_open_dataset.utils.occupancy_flow_{renderer,grids}` without TensorFlow, vectorised in
torch over a batch of scenes, on any device. The reference's subtle points, all reproduced here:

- float32 throughout, each multiply and add rounded on its own (no fused ops), in the reference's order;
- the scene is translated to the SDC's current position and, with `normalize_sdc_yaw`, rotated by
  float32(pi/2) - yaw so the SDC heads up, with TF's own sine and cosine (`reference_math`);
- each box is sampled on a `agent_points_per_side_length` x `agent_points_per_side_width` lattice;
  points go to cells by `round` (half to even) of meters x pixels_per_meter;
- "currently observed" means valid at any past or current step; occluded agents are the others;
- flow is backward: (earlier - later) position in whole cells, placed at the later position, where both
  states are valid, averaged per cell over the points that land there;
- cumulative waypoints take the max occupancy over the interval and, per flow channel, the mean of
  the non-zero values.

Only what is asked for is computed: the agent states of the steps that the requested keys need are
sampled once and shared by every grid.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
import torch

from ofmpnet.config import TaskConfig
from ofmpnet.data.scene import CURRENT_STEP, TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE, Scene
from ofmpnet.reference_math import HALF_PI_FLOAT32, eigen_sincos, libm_sincos

AGENT_TYPES: dict[str, int] = {
    "vehicles": TYPE_VEHICLE,
    "pedestrians": TYPE_PEDESTRIAN,
    "cyclists": TYPE_CYCLIST,
}
TIMESTEP_FIELDS = (
    "current_occupancy",
    "past_occupancy",
    "future_observed_occupancy",
    "future_occluded_occupancy",
    "all_flow",
    "all_occupancy",
)
WAYPOINT_FIELDS = ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")
VIS_KEYS = ("vis/roadgraph", "vis/agent_trails")
ALL_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in TIMESTEP_FIELDS)
    + tuple(f"waypoint/{name}/{field}" for name in AGENT_TYPES for field in WAYPOINT_FIELDS)
    + VIS_KEYS
)
# What a training sample needs: the 11 input steps of every type, the map, and the vehicle targets.
TRAINING_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in ("past_occupancy", "current_occupancy"))
    + ("vis/roadgraph",)
    + tuple(f"waypoint/vehicles/{field}" for field in WAYPOINT_FIELDS)
)
_AGENT_TRAILS_DECAY = np.float32(0.8)


@dataclasses.dataclass
class SceneBatch:
    """The scene fields the grids need, stacked over a batch and padded to the largest scene."""

    x: torch.Tensor  # [B, A, T] float32
    y: torch.Tensor
    bbox_yaw: torch.Tensor
    length: torch.Tensor
    width: torch.Tensor
    valid: torch.Tensor  # [B, A, T] bool
    agent_type: torch.Tensor  # [B, A] int64
    sdc_x: torch.Tensor  # [B] float32, the SDC's current pose
    sdc_y: torch.Tensor
    sdc_yaw: torch.Tensor
    roadgraph_x: torch.Tensor  # [B, P] float32
    roadgraph_y: torch.Tensor
    roadgraph_valid: torch.Tensor  # [B, P] bool

    @property
    def batch_size(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[2])

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene], device: torch.device | str | None = None) -> SceneBatch:
        if not scenes:
            raise ValueError("build_grids needs at least one scene")
        num_agents = max(scene.num_agents for scene in scenes)
        num_points = max(len(scene.roadgraph_valid) for scene in scenes)

        def stack(values: list[np.ndarray], dtype: np.dtype, length: int) -> torch.Tensor:
            padded = np.zeros((len(values), length) + values[0].shape[1:], dtype=dtype)
            for i, value in enumerate(values):
                padded[i, : len(value)] = value
            return torch.from_numpy(padded).to(device)

        sdc = [scene.sdc_index for scene in scenes]
        fields = {
            name: stack([getattr(scene, name) for scene in scenes], np.float32, num_agents)
            for name in ("x", "y", "bbox_yaw", "length", "width")
        }
        return cls(
            **fields,
            valid=stack([scene.valid for scene in scenes], np.bool_, num_agents),
            agent_type=stack([scene.agent_type for scene in scenes], np.int64, num_agents),
            sdc_x=_float32([scene.x[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_y=_float32([scene.y[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_yaw=_float32([scene.bbox_yaw[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            roadgraph_x=stack([scene.roadgraph_xyz[:, 0] for scene in scenes], np.float32, num_points),
            roadgraph_y=stack([scene.roadgraph_xyz[:, 1] for scene in scenes], np.float32, num_points),
            roadgraph_valid=stack([scene.roadgraph_valid for scene in scenes], np.bool_, num_points),
        )


def _float32(values: Sequence[float] | np.ndarray, device: torch.device | str | None) -> torch.Tensor:
    return torch.from_numpy(np.asarray(values, dtype=np.float32)).to(device)


class _Frame:
    """The SDC-centred, SDC-heading-up frame of each scene, and its mapping to grid cells."""

    def __init__(self, batch: SceneBatch, config: TaskConfig) -> None:
        self.batch = batch
        self.config = config
        self.ppm = torch.tensor(config.pixels_per_meter, dtype=torch.float32, device=batch.x.device)
        if config.normalize_sdc_yaw:
            angle = HALF_PI_FLOAT32 - batch.sdc_yaw.cpu().numpy()
            # One angle per scene: the reference evaluates it on TF's scalar path (libm).
            sine, cosine = libm_sincos(angle)
            self.angle = _float32(angle, batch.x.device)
            self.sin = _float32(sine, batch.x.device)
            self.cos = _float32(cosine, batch.x.device)

    def to_frame(self, x: torch.Tensor, y: torch.Tensor, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World (x, y) of points in scenes `scene` (same shape) -> SDC frame, in meters."""
        x = x - self.batch.sdc_x[scene]
        y = y - self.batch.sdc_y[scene]
        if self.config.normalize_sdc_yaw:
            cos, sin = self.cos[scene], self.sin[scene]
            x, y = cos * x - sin * y, sin * x + cos * y
        return x, y

    def to_cells(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """SDC-frame meters -> (column, row) as float32 whole numbers, and whether the cell is on the grid."""
        config = self.config
        col = torch.round(x * self.ppm) + config.sdc_x_in_grid
        row = torch.round(-y * self.ppm) + config.sdc_y_in_grid
        on_grid = (col >= 0) & (row >= 0) & (col < config.grid_width_cells) & (row < config.grid_height_cells)
        return col, row, on_grid


@dataclasses.dataclass
class _AgentPoints:
    """Box sample points of the valid, renderable agent states at the sampled steps, one row a state."""

    scene: torch.Tensor  # [N] int64
    agent: torch.Tensor
    step: torch.Tensor
    type_slot: torch.Tensor  # [N] int64, 0 vehicles, 1 pedestrians, 2 cyclists
    col: torch.Tensor  # [N, points] float32 whole numbers
    row: torch.Tensor
    on_grid: torch.Tensor  # [N, points] bool
    cell: torch.Tensor  # [N, points] int64, row * W + col, meaningful where on_grid
    row_of_state: torch.Tensor  # [B, A, T] int64, the row of each sampled state or -1


def _unit_lattice(points_along: int) -> np.ndarray:
    """Box-relative offsets in [-0.5, 0.5], computed in float64 then cast, as the reference does."""
    if points_along == 1:
        return np.zeros(1, dtype=np.float32)
    step = 1.0 / (points_along - 1)
    return np.array([i * step - 0.5 for i in range(points_along)], dtype=np.float32)


def _sample_agent_points(frame: _Frame, steps: torch.Tensor) -> _AgentPoints:
    """Samples every valid vehicle, pedestrian and cyclist box at the steps where `steps` [T] is True."""
    batch, config = frame.batch, frame.config
    device = batch.x.device
    type_slot_of = torch.full((max(AGENT_TYPES.values()) + 1,), -1, dtype=torch.int64, device=device)
    type_slot_of[torch.tensor(list(AGENT_TYPES.values()), device=device)] = torch.arange(len(AGENT_TYPES), device=device)
    agent_type = batch.agent_type.clamp(0, len(type_slot_of) - 1)
    renderable = (type_slot_of[agent_type] >= 0) & (batch.agent_type == agent_type)
    sampled = batch.valid & steps[None, None, :] & renderable[:, :, None]
    scene, agent, step = sampled.nonzero(as_tuple=True)
    row_of_state = torch.full(sampled.shape, -1, dtype=torch.int64, device=device)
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
    point_x = point_x + x[:, None, None]
    point_y = ((sin_yaw * length)[:, None] * along)[:, :, None] + ((cos_yaw * width)[:, None] * across)[:, None, :]
    point_y = point_y + y[:, None, None]
    col, row, on_grid = frame.to_cells(point_x.flatten(1), point_y.flatten(1))
    cell = torch.where(on_grid, row * config.grid_width_cells + col, 0).to(torch.int64)
    return _AgentPoints(
        scene=scene,
        agent=agent,
        step=step,
        type_slot=type_slot_of[batch.agent_type[scene, agent]],
        col=col,
        row=row,
        on_grid=on_grid,
        cell=cell,
        row_of_state=row_of_state,
    )


class _Renderer:
    """Scatters sampled agent points into [B, types, steps, H, W] planes."""

    def __init__(self, frame: _Frame, points: _AgentPoints) -> None:
        self.frame = frame
        self.points = points
        batch = frame.batch
        self.device = batch.x.device
        self.shape_hw = (frame.config.grid_height_cells, frame.config.grid_width_cells)
        self.num_cells = self.shape_hw[0] * self.shape_hw[1]
        self.batch_size = batch.batch_size
        history = batch.valid[:, :, : frame.config.num_past_steps + 1].any(dim=2)
        self.observed = history[points.scene, points.agent]

    def _slot_of_step(self, steps: Sequence[int]) -> torch.Tensor:
        slot = torch.full((self.frame.batch.num_steps,), -1, dtype=torch.int64, device=self.device)
        slot[torch.tensor(list(steps), dtype=torch.int64, device=self.device)] = torch.arange(len(steps), device=self.device)
        return slot

    def _plane_offset(self, rows: torch.Tensor, slot: torch.Tensor, num_slots: int) -> torch.Tensor:
        points = self.points
        plane = (points.scene[rows] * len(AGENT_TYPES) + points.type_slot[rows]) * num_slots + slot
        return plane * self.num_cells

    def _plane_shape(self, num_slots: int) -> tuple[int, ...]:
        return (self.batch_size, len(AGENT_TYPES), num_slots) + self.shape_hw

    def occupancy(self, steps: Sequence[int], agents: str) -> torch.Tensor:
        """bool [B, types, len(steps), H, W]: cells covered by the `agents` ('all', 'observed', 'occluded')."""
        points = self.points
        slot = self._slot_of_step(steps)[points.step]
        selected = slot >= 0
        if agents == "observed":
            selected &= self.observed
        elif agents == "occluded":
            selected &= ~self.observed
        rows = selected.nonzero().squeeze(1)
        index = self._plane_offset(rows, slot[rows], len(steps))[:, None] + points.cell[rows]
        planes = torch.zeros(int(np.prod(self._plane_shape(len(steps)))), dtype=torch.bool, device=self.device)
        planes[index[points.on_grid[rows]]] = True
        return planes.view(self._plane_shape(len(steps)))

    def flow(self, later_steps: Sequence[int]) -> torch.Tensor:
        """float32 [B, types, len(later_steps), H, W, 2]: backward flow into each later step, all agents."""
        points = self.points
        waypoint_size = self.frame.config.waypoint_size
        slot = self._slot_of_step(later_steps)[points.step]
        earlier_step = (points.step - waypoint_size).clamp(min=0)
        earlier = points.row_of_state[points.scene, points.agent, earlier_step]
        rows = ((slot >= 0) & (points.step >= waypoint_size) & (earlier >= 0)).nonzero().squeeze(1)
        earlier = earlier[rows]
        on_grid = points.on_grid[rows]
        displacement = torch.stack(
            (points.col[earlier] - points.col[rows], points.row[earlier] - points.row[rows]), dim=-1
        )[on_grid]
        index = (self._plane_offset(rows, slot[rows], len(later_steps))[:, None] + points.cell[rows])[on_grid]
        size = int(np.prod(self._plane_shape(len(later_steps))))
        # Displacements are whole numbers, so these float32 sums are exact in any order.
        sums = torch.zeros((size, 2), dtype=torch.float32, device=self.device).index_add_(0, index, displacement)
        counts = torch.zeros(size, dtype=torch.float32, device=self.device).index_add_(
            0, index, torch.ones_like(index, dtype=torch.float32)
        )
        flow = torch.where(counts[:, None] > 0, sums / counts.clamp(min=1)[:, None], 0.0)
        return flow.view(self._plane_shape(len(later_steps)) + (2,))


def _render_roadgraph(frame: _Frame) -> torch.Tensor:
    """float32 [B, H, W, 1]: cells holding a valid roadgraph sample."""
    batch, config = frame.batch, frame.config
    scene = torch.arange(batch.batch_size, device=batch.x.device)[:, None].expand_as(batch.roadgraph_x)
    x, y = frame.to_frame(batch.roadgraph_x, batch.roadgraph_y, scene)
    col, row, on_grid = frame.to_cells(x, y)
    keep = on_grid & batch.roadgraph_valid
    height, width = config.grid_height_cells, config.grid_width_cells
    index = (scene * height + row.long()) * width + col.long()
    grid = torch.zeros(batch.batch_size * height * width, dtype=torch.float32, device=batch.x.device)
    grid[index[keep]] = 1.0
    return grid.view(batch.batch_size, height, width, 1)


def _agent_trails(history: torch.Tensor) -> torch.Tensor:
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


class Grids:
    """Grids of a batch of scenes, keyed and laid out like Waymo's: `grids[key]` is [B, ...golden shape]."""

    def __init__(self, tensors: dict[str, torch.Tensor], scenario_ids: list[str]) -> None:
        self.tensors = tensors
        self.scenario_ids = scenario_ids

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.tensors[key]

    def __contains__(self, key: str) -> bool:
        return key in self.tensors

    def keys(self) -> list[str]:
        return list(self.tensors)

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def to_numpy(self, i: int = 0) -> dict[str, np.ndarray]:
        """float32 arrays of scene i, keyed and shaped exactly like the golden `*_grids.npz` files."""
        return {key: value[i].to(torch.float32).contiguous().cpu().numpy() for key, value in self.tensors.items()}


def build_grids(
    scenes: Scene | Sequence[Scene],
    config: TaskConfig | None = None,
    keys: Iterable[str] | None = None,
    device: torch.device | str | None = None,
) -> Grids:
    """Renders the requested ground-truth grids (default: all of `ALL_KEYS`) for one scene or a batch."""
    config = config or TaskConfig()
    scene_list = [scenes] if isinstance(scenes, Scene) else list(scenes)
    requested = list(ALL_KEYS if keys is None else dict.fromkeys(keys))
    unknown = [key for key in requested if key not in ALL_KEYS]
    if unknown:
        raise KeyError(f"unknown grid key(s) {unknown}; known keys are ofmpnet.grids.ALL_KEYS")
    batch = SceneBatch.from_scenes(scene_list, device)
    expected_steps = config.num_past_steps + 1 + config.num_future_steps
    if batch.num_steps != expected_steps:
        raise ValueError(f"scenes have {batch.num_steps} steps, the config needs {expected_steps}")
    plan = _Plan(config, requested)
    frame = _Frame(batch, config)
    step_mask = torch.zeros(batch.num_steps, dtype=torch.bool, device=batch.x.device)
    if plan.sampled_steps:
        step_mask[torch.tensor(sorted(plan.sampled_steps), device=batch.x.device)] = True
    renderer = _Renderer(frame, _sample_agent_points(frame, step_mask))
    tensors = plan.assemble(renderer, frame)
    return Grids({key: tensors[key] for key in requested}, [scene.scenario_id for scene in scene_list])


class _Plan:
    """Which steps each requested key needs, and how to assemble the keys from shared renders."""

    def __init__(self, config: TaskConfig, keys: list[str]) -> None:
        self.config = config
        self.keys = keys
        past, current = config.num_past_steps, config.num_past_steps
        total = config.num_past_steps + 1 + config.num_future_steps
        size = config.waypoint_size
        fields = {key.split("/")[-1] for key in keys if not key.startswith("vis/")}
        self.history_steps = list(range(past + 1))
        self.future_steps = list(range(current + 1, total))
        ends = [current + (k + 1) * size for k in range(config.num_waypoints)]
        if config.cumulative_waypoints:
            self.waypoint_steps = self.future_steps
            self.origin_steps = list(range(current + 1 - size, total - size))
        else:
            self.waypoint_steps = ends
            self.origin_steps = [end - size for end in ends]
        self.all_flow_steps = list(range(size, total))

        self.need_history = bool(fields & {"current_occupancy", "past_occupancy", "all_occupancy"}) or (
            "vis/agent_trails" in keys
        )
        self.need_all_occupancy = "all_occupancy" in fields
        self.need_future_observed = "future_observed_occupancy" in fields or self.need_all_occupancy
        self.need_future_occluded = "future_occluded_occupancy" in fields or self.need_all_occupancy
        later: set[int] = set()
        if "all_flow" in fields:
            later.update(self.all_flow_steps)
        if "flow" in fields:
            later.update(self.waypoint_steps)
        self.flow_steps = sorted(later)
        sampled: set[int] = set(later) | {step - size for step in later}
        if self.need_history:
            sampled.update(self.history_steps)
        if self.need_future_observed or self.need_future_occluded:
            sampled.update(self.future_steps)
        if fields & {"observed_occupancy", "occluded_occupancy"}:
            sampled.update(self.waypoint_steps)
        if "flow_origin_occupancy" in fields:
            sampled.update(self.origin_steps)
        self.sampled_steps = sampled

    def _segments(self, planes: torch.Tensor, steps: list[int], reduce: str) -> torch.Tensor:
        """[B, types, len(steps), H, W(, 2)] over `steps` -> [B, types, K, H, W(, 2)] per waypoint."""
        if not self.config.cumulative_waypoints:
            return planes
        k, size = self.config.num_waypoints, self.config.waypoint_size
        segments = planes.view(planes.shape[:2] + (k, size) + planes.shape[3:])
        if reduce == "any":
            return segments.any(dim=3)
        # Per flow channel, the mean of the non-zero values, summed in step order as TF does.
        total = segments[:, :, :, 0]
        for i in range(1, size):
            total = total + segments[:, :, :, i]
        nonzero = (segments != 0).sum(dim=3).to(torch.float32)
        return torch.where(nonzero > 0, total / nonzero.clamp(min=1), 0.0)

    def assemble(self, renderer: _Renderer, frame: _Frame) -> dict[str, torch.Tensor]:
        keys, config = self.keys, self.config
        fields = {key.split("/")[-1] for key in keys if not key.startswith("vis/")}
        out: dict[str, torch.Tensor] = {}
        history = renderer.occupancy(self.history_steps, "all") if self.need_history else None
        future_observed = renderer.occupancy(self.future_steps, "observed") if self.need_future_observed else None
        future_occluded = renderer.occupancy(self.future_steps, "occluded") if self.need_future_occluded else None

        def waypoint_occupancy(agents: str, full: torch.Tensor | None) -> torch.Tensor:
            if full is not None:
                index = [self.future_steps.index(step) for step in self.waypoint_steps]
                planes = full[:, :, index]
            else:
                planes = renderer.occupancy(self.waypoint_steps, agents)
            return self._segments(planes, self.waypoint_steps, "any")

        per_type: dict[str, torch.Tensor] = {}
        if "observed_occupancy" in fields:
            per_type["observed_occupancy"] = waypoint_occupancy("observed", future_observed)
        if "occluded_occupancy" in fields:
            per_type["occluded_occupancy"] = waypoint_occupancy("occluded", future_occluded)
        if "flow_origin_occupancy" in fields:
            origin = renderer.occupancy(self.origin_steps, "all")
            per_type["flow_origin_occupancy"] = self._segments(origin, self.origin_steps, "any")
        flow = renderer.flow(self.flow_steps) if self.flow_steps else None
        if "flow" in fields:
            index = [self.flow_steps.index(step) for step in self.waypoint_steps]
            per_type["flow"] = self._segments(flow[:, :, index], self.waypoint_steps, "mean")

        for type_slot, name in enumerate(AGENT_TYPES):
            timestep = {}
            if history is not None:
                timestep["current_occupancy"] = history[:, type_slot, -1:]
                timestep["past_occupancy"] = history[:, type_slot, :-1]
            if future_observed is not None:
                timestep["future_observed_occupancy"] = future_observed[:, type_slot]
            if future_occluded is not None:
                timestep["future_occluded_occupancy"] = future_occluded[:, type_slot]
            if self.need_all_occupancy:
                future_all = future_observed[:, type_slot] | future_occluded[:, type_slot]
                timestep["all_occupancy"] = torch.cat((history[:, type_slot], future_all), dim=1)
            for field, planes in timestep.items():
                key = f"timestep/{name}/{field}"
                if key in keys:
                    out[key] = planes.permute(0, 2, 3, 1).to(torch.float32)  # [B, H, W, steps]
            if f"timestep/{name}/all_flow" in keys:
                index = [self.flow_steps.index(step) for step in self.all_flow_steps]
                out[f"timestep/{name}/all_flow"] = flow[:, type_slot, index].permute(0, 2, 3, 1, 4)
            for field, planes in per_type.items():
                key = f"waypoint/{name}/{field}"
                if key in keys:
                    value = planes[:, type_slot]
                    out[key] = value if field == "flow" else value[..., None].to(torch.float32)
        if "vis/roadgraph" in keys:
            out["vis/roadgraph"] = _render_roadgraph(frame)
        if "vis/agent_trails" in keys:
            out["vis/agent_trails"] = _agent_trails(history)
        return out
