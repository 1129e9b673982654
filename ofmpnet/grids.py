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
        """SDC-frame meters -> (column, row) offsets from the SDC's cell, as float32 whole numbers, and
        each point's int32 cell relative to the SDC's cell in a plane with a one-cell apron, where
        off-grid points land (add `apron_origin` for the index in the plane).

        The reference's cell is round(x * ppm) + sdc_x_in_grid; keeping the offset apart changes no
        value below 2**24 cells (5000 km), and clamping into the apron replaces four comparisons.
        """
        config = self.config
        col = torch.mul(x, self.ppm).round_()
        row = torch.mul(y, -self.ppm).round_()
        cell = col.clamp(-config.sdc_x_in_grid - 1, config.grid_width_cells - config.sdc_x_in_grid)
        row_in_apron = row.clamp(-config.sdc_y_in_grid - 1, config.grid_height_cells - config.sdc_y_in_grid)
        # Whole numbers below 2**24, so exact in float32, fused or not.
        cell = cell.add_(row_in_apron, alpha=self.apron_width).to(torch.int32)
        return col, row, cell

    @property
    def apron_width(self) -> int:
        return self.config.grid_width_cells + 2

    @property
    def apron_origin(self) -> int:
        """Index of the SDC's cell in an apron plane."""
        return (self.config.sdc_y_in_grid + 1) * self.apron_width + self.config.sdc_x_in_grid + 1


_TYPE_CODES = tuple(AGENT_TYPES.values())  # type slot i renders agents of type code _TYPE_CODES[i]


@dataclasses.dataclass
class _AgentPoints:
    """Box sample points of the valid agent states that some requested grid needs, one row a state."""

    scene: torch.Tensor  # [N] int64
    agent: torch.Tensor
    step: torch.Tensor
    type_slot: torch.Tensor  # [N] int64, index into _TYPE_CODES
    col: torch.Tensor  # [N, points] float32 whole numbers, offsets from the SDC's cell
    row: torch.Tensor
    cell: torch.Tensor  # [N, points] int32, relative to the SDC's cell in an apron plane (_Frame.to_cells)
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
    for slot, code in enumerate(_TYPE_CODES):
        slots[agent_type == code] = slot
    return slots


def _sample_agent_points(frame: _Frame, wanted: torch.Tensor) -> _AgentPoints:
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


class _Renderer:
    """Scatters sampled agent points into [B, len(types), len(steps), H, W] planes.

    Planes are rendered with a one-cell apron that collects the off-grid points, then cropped.
    """

    def __init__(self, frame: _Frame, points: _AgentPoints) -> None:
        self.frame = frame
        self.points = points
        batch = frame.batch
        self.device = batch.x.device
        self.apron_hw = (frame.config.grid_height_cells + 2, frame.config.grid_width_cells + 2)
        self.batch_size = batch.batch_size
        history = batch.valid[:, :, : frame.config.num_past_steps + 1].any(dim=2)
        self.observed = history[points.scene, points.agent]

    def _lookup(self, values: Sequence[int], size: int) -> torch.Tensor:
        """Table mapping each of range(size) to its position in `values`, or -1."""
        table = torch.full((size,), -1, dtype=torch.int64, device=self.device)
        table[torch.tensor(list(values), dtype=torch.int64, device=self.device)] = torch.arange(
            len(values), device=self.device
        )
        return table

    def _select(
        self, steps: Sequence[int], types: Sequence[int], extra: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of the states at `steps` of `types` (and `extra`), and each point's index in the planes."""
        points = self.points
        step_pos = self._lookup(steps, self.frame.batch.num_steps)[points.step]
        type_pos = self._lookup(types, len(_TYPE_CODES))[points.type_slot]
        selected = (step_pos >= 0) & (type_pos >= 0)
        if extra is not None:
            selected &= extra
        rows = selected.nonzero().squeeze(1)
        plane = (points.scene[rows] * len(types) + type_pos[rows]) * len(steps) + step_pos[rows]
        index = (plane * (self.apron_hw[0] * self.apron_hw[1]) + self.frame.apron_origin)[:, None] + points.cell[rows]
        return rows, index.view(-1)

    def _planes(self, steps: Sequence[int], types: Sequence[int], channels: int = 0) -> tuple[torch.Tensor, tuple[int, ...]]:
        """Zeroed flat apron planes (bool, or float32 with `channels` leading channels) and their shape."""
        shape = (self.batch_size, len(types), len(steps)) + self.apron_hw
        if channels:
            return torch.zeros((channels, int(np.prod(shape))), dtype=torch.float32, device=self.device), shape
        return torch.zeros(int(np.prod(shape)), dtype=torch.bool, device=self.device), shape

    @staticmethod
    def _crop(planes: torch.Tensor) -> torch.Tensor:
        return planes[:, :, :, 1:-1, 1:-1]

    def occupancy(self, steps: Sequence[int], types: Sequence[int], agents: str = "all") -> torch.Tensor:
        """bool [B, types, steps, H, W]: cells covered by the `agents` ('all', 'observed', 'occluded')."""
        extra = {"all": None, "observed": self.observed, "occluded": ~self.observed}[agents]
        _, index = self._select(steps, types, extra)
        planes, shape = self._planes(steps, types)
        planes.index_fill_(0, index, True)
        return self._crop(planes.view(shape))

    def flow(self, later_steps: Sequence[int], types: Sequence[int]) -> torch.Tensor:
        """float32 [B, types, steps, H, W, 2]: backward flow into each later step, all agents."""
        points = self.points
        waypoint_size = self.frame.config.waypoint_size
        earlier_step = (points.step - waypoint_size).clamp(min=0)
        earlier = points.row_of_state[points.scene, points.agent, earlier_step]
        rows, index = self._select(later_steps, types, (points.step >= waypoint_size) & (earlier >= 0))
        earlier = earlier[rows]
        # Channels dx, dy, and the number of points. Displacements are whole numbers, so the float32 sums
        # are exact in any order. 1-D scatters: index_add_ over rows of a 2-D tensor is several times slower.
        sums, shape = self._planes(later_steps, types, channels=3)
        sums[0].index_add_(0, index, (points.col.index_select(0, earlier) - points.col.index_select(0, rows)).view(-1))
        sums[1].index_add_(0, index, (points.row.index_select(0, earlier) - points.row.index_select(0, rows)).view(-1))
        sums[2].index_add_(0, index, torch.ones(len(index), device=self.device))
        flow = sums[:2].div_(sums[2].clamp_(min=1))  # cells without points stay 0 / 1 = 0
        return self._crop(flow.view((2,) + shape).movedim(0, -1))


def _render_roadgraph(frame: _Frame) -> torch.Tensor:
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
    """Grids of a batch of scenes, keyed and laid out like Waymo's: `grids[key]` is [B, ...golden shape].

    Occupancy grids (and the roadgraph) are bool tensors, a quarter of float32's memory and traffic; flows
    and agent trails are float32. `to_numpy` returns float32 throughout, as the reference does. Tensors
    may be views into shared renders: copy one before writing into it.
    """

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
    renderer = _Renderer(frame, _sample_agent_points(frame, plan.wanted.to(batch.x.device)))
    tensors = plan.assemble(renderer, frame)
    return Grids({key: tensors[key] for key in requested}, [scene.scenario_id for scene in scene_list])


class _Plan:
    """Which (steps, types) each requested key needs, and how to assemble the keys from shared renders."""

    def __init__(self, config: TaskConfig, keys: list[str]) -> None:
        self.config = config
        self.keys = keys
        current = config.num_past_steps
        total = config.num_past_steps + 1 + config.num_future_steps
        size = config.waypoint_size
        self.history_steps = list(range(current + 1))
        self.future_steps = list(range(current + 1, total))
        ends = [current + (k + 1) * size for k in range(config.num_waypoints)]
        if config.cumulative_waypoints:
            self.waypoint_steps = self.future_steps
            self.origin_steps = list(range(current + 1 - size, total - size))
        else:
            self.waypoint_steps = ends
            self.origin_steps = [end - size for end in ends]
        self.all_flow_steps = list(range(size, total))

        def types(*fields: str) -> list[int]:
            wanted = {f"{group}/{name}/{field}" for group in ("timestep", "waypoint") for field in fields for name in AGENT_TYPES}
            return [slot for slot, name in enumerate(AGENT_TYPES) if any(key in wanted and f"/{name}/" in key for key in keys)]

        self.history_types = (
            list(range(len(_TYPE_CODES))) if "vis/agent_trails" in keys
            else types("current_occupancy", "past_occupancy", "all_occupancy")
        )
        self.future_observed_types = types("future_observed_occupancy", "all_occupancy")
        self.future_occluded_types = types("future_occluded_occupancy", "all_occupancy")
        self.observed_types = types("observed_occupancy")
        self.occluded_types = types("occluded_occupancy")
        self.origin_types = types("flow_origin_occupancy")
        self.flow_types = types("all_flow", "flow")
        later: set[int] = set()
        if types("all_flow"):
            later.update(self.all_flow_steps)
        if types("flow"):
            later.update(self.waypoint_steps)
        self.flow_steps = sorted(later)

        self.wanted = torch.zeros((total, len(_TYPE_CODES)), dtype=torch.bool)
        for steps, slots in (
            (self.history_steps, self.history_types),
            (self.future_steps, self.future_observed_types + self.future_occluded_types),
            (self.waypoint_steps, self.observed_types + self.occluded_types),
            (self.origin_steps, self.origin_types),
            (self.flow_steps + [step - size for step in self.flow_steps], self.flow_types),
        ):
            if steps and slots:
                self.wanted[torch.tensor(steps)[:, None], torch.tensor(slots)[None, :]] = True

    def _segments(self, planes: torch.Tensor, reduce: str) -> torch.Tensor:
        """[B, types, waypoint steps, H, W(, 2)] -> [B, types, K, H, W(, 2)]."""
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
        """Renders the planned planes and slices, reduces and lays them out as the requested keys."""
        out: dict[str, torch.Tensor] = {}

        def emit(key: str, planes: torch.Tensor, layout: str) -> None:
            if key not in self.keys:
                return
            if layout == "timestep":  # [B, steps, H, W] -> [B, H, W, steps]
                out[key] = planes.permute(0, 2, 3, 1)
            elif layout == "timestep_flow":  # [B, steps, H, W, 2] -> [B, H, W, steps, 2]
                out[key] = planes.permute(0, 2, 3, 1, 4)
            elif layout == "waypoint":  # [B, K, H, W] -> [B, K, H, W, 1]
                out[key] = planes[..., None]
            else:  # waypoint flow, already [B, K, H, W, 2]
                out[key] = planes

        def render(steps: list[int], slots: list[int], agents: str) -> torch.Tensor | None:
            return renderer.occupancy(steps, slots, agents) if slots else None

        history = render(self.history_steps, self.history_types, "all")
        future_observed = render(self.future_steps, self.future_observed_types, "observed")
        future_occluded = render(self.future_steps, self.future_occluded_types, "occluded")
        observed = render(self.waypoint_steps, self.observed_types, "observed")
        occluded = render(self.waypoint_steps, self.occluded_types, "occluded")
        origin = render(self.origin_steps, self.origin_types, "all")
        flow = renderer.flow(self.flow_steps, self.flow_types) if self.flow_types and self.flow_steps else None
        names = list(AGENT_TYPES)

        def planes_of(grid: torch.Tensor | None, slots: list[int], slot: int) -> torch.Tensor | None:
            return grid[:, slots.index(slot)] if grid is not None and slot in slots else None

        for slot, name in enumerate(names):
            prefix = f"timestep/{name}/"
            hist = planes_of(history, self.history_types, slot)
            fut_obs = planes_of(future_observed, self.future_observed_types, slot)
            fut_occ = planes_of(future_occluded, self.future_occluded_types, slot)
            if hist is not None:
                emit(prefix + "current_occupancy", hist[:, -1:], "timestep")
                emit(prefix + "past_occupancy", hist[:, :-1], "timestep")
            if fut_obs is not None:
                emit(prefix + "future_observed_occupancy", fut_obs, "timestep")
            if fut_occ is not None:
                emit(prefix + "future_occluded_occupancy", fut_occ, "timestep")
            if prefix + "all_occupancy" in self.keys:
                emit(prefix + "all_occupancy", torch.cat((hist, fut_obs | fut_occ), dim=1), "timestep")
            type_flow = planes_of(flow, self.flow_types, slot)
            if prefix + "all_flow" in self.keys:
                index = [self.flow_steps.index(step) for step in self.all_flow_steps]
                emit(prefix + "all_flow", type_flow[:, index], "timestep_flow")

            prefix = f"waypoint/{name}/"
            for field, grid, slots in (
                ("observed_occupancy", observed, self.observed_types),
                ("occluded_occupancy", occluded, self.occluded_types),
                ("flow_origin_occupancy", origin, self.origin_types),
            ):
                planes = planes_of(grid, slots, slot)
                if planes is not None:
                    emit(prefix + field, self._segments(planes[:, None], "any")[:, 0], "waypoint")
            if prefix + "flow" in self.keys:
                index = [self.flow_steps.index(step) for step in self.waypoint_steps]
                emit(prefix + "flow", self._segments(type_flow[:, None, index], "mean")[:, 0], "waypoint_flow")
        if "vis/roadgraph" in self.keys:
            out["vis/roadgraph"] = _render_roadgraph(frame)
        if "vis/agent_trails" in self.keys:
            out["vis/agent_trails"] = _agent_trails(history)
        return out
