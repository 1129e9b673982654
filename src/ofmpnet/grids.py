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

from ofmpnet.data.scene import AGENT_TYPES, CURRENT_STEP, Scene
from ofmpnet.errors import ConfigError
from ofmpnet.reference_math import HALF_PI_FLOAT32, eigen_sincos, libm_sincos
from ofmpnet.task import TaskConfig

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


def waypoint_key(field: str, agents: str = "vehicles") -> str:
    """The key of a waypoint grid: `waypoint/<agents>/<field>`, e.g. waypoint/vehicles/flow."""
    return f"waypoint/{agents}/{field}"



ALL_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in TIMESTEP_FIELDS)
    + tuple(waypoint_key(field, name) for name in AGENT_TYPES for field in WAYPOINT_FIELDS)
    + VIS_KEYS
)
# Beyond Waymo's keys: the backward flow into the current step, which model inputs use (the reference has
# it only inside `all_flow`, whose 81 steps cost far more to render).
EXTRA_KEYS: tuple[str, ...] = tuple(f"timestep/{name}/current_flow" for name in AGENT_TYPES)
KNOWN_KEYS = ALL_KEYS + EXTRA_KEYS
# What a training sample needs: the 11 input steps of every type, the map, and the vehicle targets.
TRAINING_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in ("past_occupancy", "current_occupancy"))
    + ("vis/roadgraph",)
    + tuple(waypoint_key(field) for field in WAYPOINT_FIELDS)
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
        sdc = [scene.sdc_index for scene in scenes]
        fields = {
            name: stack_padded([getattr(scene, name) for scene in scenes], 0, device, np.float32)
            for name in ("x", "y", "bbox_yaw", "length", "width")
        }
        return cls(
            **fields,
            valid=stack_padded([scene.valid for scene in scenes], 0, device, np.bool_),
            agent_type=stack_padded([scene.agent_type for scene in scenes], 0, device, np.int64),
            sdc_x=_float32([scene.x[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_y=_float32([scene.y[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_yaw=_float32([scene.bbox_yaw[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            roadgraph_x=stack_padded([scene.roadgraph_xyz[:, 0] for scene in scenes], 0, device, np.float32),
            roadgraph_y=stack_padded([scene.roadgraph_xyz[:, 1] for scene in scenes], 0, device, np.float32),
            roadgraph_valid=stack_padded([scene.roadgraph_valid for scene in scenes], 0, device, np.bool_),
        )


def stack_padded(
    arrays: Sequence[np.ndarray], fill: float | int | bool, device: torch.device | str | None = None,
    dtype: type | None = None,
) -> torch.Tensor:
    """[B, max length, ...] tensor of per-scene arrays (of `dtype`, default the first's), padded with `fill`."""
    length = max(len(array) for array in arrays)
    out = np.full((len(arrays), length) + arrays[0].shape[1:], fill, dtype=dtype or arrays[0].dtype)
    for i, array in enumerate(arrays):
        out[i, : len(array)] = array
    return torch.from_numpy(out).to(device)


def _float32(values: Sequence[float] | np.ndarray, device: torch.device | str | None) -> torch.Tensor:
    return torch.from_numpy(np.asarray(values, dtype=np.float32)).to(device)


class SdcFrame:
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
    for slot, code in enumerate(_TYPE_CODES):
        slots[agent_type == code] = slot
    return slots


def _sample_agent_points(frame: SdcFrame, wanted: torch.Tensor) -> _AgentPoints:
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
        type_pos = self._position_table(types, len(_TYPE_CODES))[points.type_slot]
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


def _render_roadgraph(frame: SdcFrame) -> torch.Tensor:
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
    """Renders the requested grids (default: Waymo's, `ALL_KEYS`; any of `KNOWN_KEYS`) for one scene or a batch."""
    config = config or TaskConfig()
    scene_list = [scenes] if isinstance(scenes, Scene) else list(scenes)
    requested = list(ALL_KEYS if keys is None else dict.fromkeys(keys))
    unknown = [key for key in requested if key not in KNOWN_KEYS]
    if unknown:
        raise ConfigError(f"unknown grid key(s) {unknown}; known keys are ofmpnet.grids.KNOWN_KEYS")
    batch = SceneBatch.from_scenes(scene_list, device)
    expected_steps = config.num_past_steps + 1 + config.num_future_steps
    if batch.num_steps != expected_steps:
        raise ConfigError(f"scenes have {batch.num_steps} steps, the config needs {expected_steps}")
    if config.waypoint_size > config.num_past_steps + 1:
        raise ConfigError(
            f"waypoint size {config.waypoint_size} exceeds the {config.num_past_steps + 1} history steps, "
            "so the first waypoint has no flow origin (Waymo's reference refuses this config too)"
        )
    plan = _Plan(config, requested)
    frame = SdcFrame(batch, config)
    renderer = _Renderer(frame, _sample_agent_points(frame, plan.wanted.to(batch.x.device)))
    tensors = plan.assemble(renderer, frame)
    return Grids({key: tensors[key] for key in requested}, [scene.scenario_id for scene in scene_list])


class _Plan:
    """Which steps and types the requested keys need, and how to cut the keys out of two shared renders:
    one of occupancy (observed and occluded agents apart), one of flow."""

    def __init__(self, config: TaskConfig, keys: list[str]) -> None:
        self.config = config
        self.keys = keys
        current = config.num_past_steps
        total = config.num_past_steps + 1 + config.num_future_steps
        size = config.waypoint_size
        ends = [current + (k + 1) * size for k in range(config.num_waypoints)]
        cumulative = config.cumulative_waypoints
        # The steps each field reads, with the agents it counts.
        self.sources: dict[str, tuple[str, list[int]]] = {
            "current_occupancy": ("all", [current]),
            "past_occupancy": ("all", list(range(current))),
            "future_observed_occupancy": ("observed", list(range(current + 1, total))),
            "future_occluded_occupancy": ("occluded", list(range(current + 1, total))),
            "all_occupancy": ("all", list(range(total))),
            "all_flow": ("flow", list(range(size, total))),
            "current_flow": ("flow", [current]),
            "observed_occupancy": ("observed", list(range(current + 1, total)) if cumulative else ends),
            "occluded_occupancy": ("occluded", list(range(current + 1, total)) if cumulative else ends),
            "flow": ("flow", list(range(current + 1, total)) if cumulative else ends),
            "flow_origin_occupancy": (
                "all", list(range(current + 1 - size, total - size)) if cumulative else [e - size for e in ends]
            ),
        }
        wanted_fields = [(key.split("/")[1], key.split("/")[2]) for key in keys if not key.startswith("vis/")]
        if "vis/agent_trails" in keys:
            wanted_fields += [
                (name, field) for name in AGENT_TYPES for field in ("past_occupancy", "current_occupancy")
            ]
        self.wanted = torch.zeros((total, len(_TYPE_CODES)), dtype=torch.bool)
        occupancy_steps: set[int] = set()
        flow_steps: set[int] = set()
        occupancy_types: set[int] = set()
        flow_types: set[int] = set()
        for name, field in wanted_fields:
            agents, steps = self.sources[field]
            slot = list(AGENT_TYPES).index(name)
            self.wanted[steps, slot] = True
            if agents == "flow":
                self.wanted[[step - size for step in steps], slot] = True
                flow_steps.update(steps)
                flow_types.add(slot)
            else:
                occupancy_steps.update(steps)
                occupancy_types.add(slot)
        self.occupancy_steps, self.occupancy_types = sorted(occupancy_steps), sorted(occupancy_types)
        self.flow_steps, self.flow_types = sorted(flow_steps), sorted(flow_types)

    @staticmethod
    def _positions(steps: list[int], rendered: list[int]) -> slice | torch.Tensor:
        """Where `steps` sit among the `rendered` steps: a slice when contiguous, so a view is taken."""
        positions = [rendered.index(step) for step in steps]
        if positions == list(range(positions[0], positions[0] + len(positions))):
            return slice(positions[0], positions[0] + len(positions))
        return torch.tensor(positions)

    def _segments(self, planes: torch.Tensor, reduce: str) -> torch.Tensor:
        """[B, waypoint steps, H, W(, 2)] -> [B, K, H, W(, 2)]: per waypoint, over its interval."""
        if not self.config.cumulative_waypoints:
            return planes
        k, size = self.config.num_waypoints, self.config.waypoint_size
        segments = planes.reshape(planes.shape[:1] + (k, size) + planes.shape[2:])
        if reduce == "any":
            return segments.any(dim=2)
        # Per flow channel, the mean of the non-zero values, summed in step order as TF does.
        total = segments[:, :, 0]
        for i in range(1, size):
            total = total + segments[:, :, i]
        nonzero = (segments != 0).sum(dim=2).to(torch.float32)
        return torch.where(nonzero > 0, total / nonzero.clamp(min=1), 0.0)

    def assemble(self, renderer: _Renderer, frame: SdcFrame) -> dict[str, torch.Tensor]:
        """Renders once, then slices, reduces and lays out the requested keys."""
        occupancy = renderer.occupancy(self.occupancy_steps, self.occupancy_types) if self.occupancy_steps else None
        flow = renderer.flow(self.flow_steps, self.flow_types) if self.flow_steps else None
        cache: dict[tuple[str, tuple[int, ...]], torch.Tensor] = {}

        def source(field: str) -> torch.Tensor:
            """[B, types, steps, H, W(, 2)] that `field` reads."""
            agents, steps = self.sources[field]
            if (agents, tuple(steps)) not in cache:
                if agents == "flow":
                    planes = flow[:, :, self._positions(steps, self.flow_steps)]
                else:
                    planes = occupancy[:, :, :, self._positions(steps, self.occupancy_steps)]
                    if agents == "all":  # OR before cropping, while the planes are contiguous
                        planes = planes[:, :, 0] | planes[:, :, 1]
                    else:
                        planes = planes[:, :, 0 if agents == "observed" else 1]
                    planes = renderer.crop(planes)
                cache[agents, tuple(steps)] = planes
            return cache[agents, tuple(steps)]

        out: dict[str, torch.Tensor] = {}
        for key in self.keys:
            if key.startswith("vis/"):
                continue
            group, name, field = key.split("/")
            slot = list(AGENT_TYPES).index(name)
            types = self.flow_types if self.sources[field][0] == "flow" else self.occupancy_types
            planes = source(field)[:, types.index(slot)]
            if group == "timestep":
                # [B, steps, H, W(, 2)] -> [B, H, W, steps(, 2)]
                out[key] = planes.movedim(1, 3)
            elif field == "flow":
                out[key] = self._segments(planes, "mean")
            else:
                out[key] = self._segments(planes, "any")[..., None]
        if "vis/roadgraph" in self.keys:
            out["vis/roadgraph"] = _render_roadgraph(frame)
        if "vis/agent_trails" in self.keys:
            history = torch.cat((source("past_occupancy"), source("current_occupancy")), dim=2)
            out["vis/agent_trails"] = _agent_trails(history)
        return out
