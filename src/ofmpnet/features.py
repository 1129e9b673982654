"""The builder of model inputs: Scenes -> `ModelInputs` (the contract, `ofmpnet.model_inputs`), in the SDC
frame of the grids:

- history occupancy and flow are Waymo's own renders (`ofmpnet.grids`) on the input grid, a widened copy
  of the task grid around the same SDC cell (`input_task`), so their output-grid window equals the
  reference's grids cell for cell;
- the road map draws roadgraph polylines on the output grid densely (samples half a cell apart, so
  0.5 m roadgraph spacing leaves no gaps), stop signs, and each current traffic light at its stop point
  transformed into the SDC frame; and, from the same lane-centre samples, the lanes' direction of travel
  (the order of a lane's samples, as in WOMD);
- agents: validity from the valid flags (the SDC at the origin is an agent); observed agents are those
  inside the output grid at some history step, nearest first; approaching ones come from outside and
  get closer over the history;
- constant velocity: the constant-velocity baseline's prediction (`ofmpnet.extrapolation`), rendered from
  the current states as Waymo renders the truth, so a model can start from it and learn its residual.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch

from ofmpnet.data import womd
from ofmpnet.data.scene import CURRENT_STEP, TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE, Scene
from ofmpnet.data.womd import CROSSWALK_TYPE, STOP_SIGN_TYPE
from ofmpnet.extrapolation import constant_velocity_prediction, speed_spread_occupancy
from ofmpnet.grids import SceneBatch, SdcFrame, build_grids, stack_padded
from ofmpnet.model_inputs import (
    AGENT_FEATURES,
    DRAWN_ROAD_MAP_CHANNELS,
    HISTORY_OCCUPANCY_CHANNELS,
    LANE_DIRECTION_CHANNELS,
    FeatureConfig,
    ModelInputs,
)
from ofmpnet.task import TaskConfig

# --- The builder: Scenes -> ModelInputs ------------------------------------------------------------

# Roadgraph sample types (WOMD `roadgraph_samples/type`) drawn in each polyline channel of the road map.
_LANE, _LINE, _EDGE = (womd.POLYLINE_TYPE_OFFSETS[kind] for kind in ("lane", "road_line", "road_edge"))
ROAD_TYPES = {
    "lane_center": tuple(_LANE + sub for sub in (1, 2, 3)),  # freeway, surface street, bike lane
    "road_line": tuple(_LINE + sub for sub in range(1, womd.POLYLINE_SUBTYPE_COUNTS["road_line"])),  # all known
    "road_edge": tuple(_EDGE + sub for sub in (1, 2)),  # boundary, median
    "crosswalk": (CROSSWALK_TYPE,),
    "stop_sign": (STOP_SIGN_TYPE,),
}
_POLYGON_TYPES = (CROSSWALK_TYPE,)  # closed outlines: the last sample joins the first
_NUM_ROAD_TYPES = 32  # type codes below this are looked up (WOMD's go to 20); others are not drawn
# Traffic-light state (`data.womd`) -> its channel of the road map; an arrow or a flashing light counts as its
# colour.
_CHANNEL_OF_LIGHT = {
    womd.LIGHT_UNKNOWN: "light_unknown", womd.ARROW_STOP: "light_stop", womd.ARROW_CAUTION: "light_caution",
    womd.ARROW_GO: "light_go", womd.STOP: "light_stop", womd.CAUTION: "light_caution", womd.GO: "light_go",
    womd.FLASHING_STOP: "light_stop", womd.FLASHING_CAUTION: "light_caution",
}
_LIGHT_CHANNEL_OF_STATE = tuple(_CHANNEL_OF_LIGHT[state] for state in sorted(_CHANNEL_OF_LIGHT))
# Point features (stop signs, lights) are drawn as squares of this half-width, in meters.
POINT_RADIUS_M = 1.0
# Scales that bring AGENT_FEATURES to about unit range: meters, meters, m/s, m/s, radians.
AGENT_SCALES = (50.0, 50.0, 10.0, 10.0, math.pi)


def input_task(config: FeatureConfig) -> TaskConfig:
    """The task config of the history input grid: the output grid widened by equal margins around the
    same SDC frame and resolution, so its occupancy is Waymo-exact too."""
    task = config.task
    top, left = _margins(config)
    return dataclasses.replace(
        task, grid_height_cells=config.input_height_cells, grid_width_cells=config.input_width_cells,
        sdc_y_in_grid=task.sdc_y_in_grid + top, sdc_x_in_grid=task.sdc_x_in_grid + left,
    )


def _margins(config: FeatureConfig) -> tuple[int, int]:
    """(top, left) cells of the output grid inside the input grid, which centres it."""
    extra_h = config.input_height_cells - config.task.grid_height_cells
    extra_w = config.input_width_cells - config.task.grid_width_cells
    if extra_h < 0 or extra_w < 0 or extra_h % 2 or extra_w % 2:
        raise ValueError("the input grid must be the output grid plus an even, non-negative margin")
    return extra_h // 2, extra_w // 2


def build_inputs(
    scenes: Scene | Sequence[Scene], config: FeatureConfig | None = None, device: torch.device | str | None = None
) -> ModelInputs:
    """ModelInputs of a batch of scenes, rendered on `device` (CPU by default)."""
    config = config or FeatureConfig()
    scene_list = [scenes] if isinstance(scenes, Scene) else list(scenes)
    batch = SceneBatch.from_scenes(scene_list, device)
    frame = SdcFrame(batch, config.task)
    agents, agent_types, agent_valid = _agents(batch, scene_list, frame, config)
    history_occupancy, history_flow = _history_grids(scene_list, config, device)
    return ModelInputs(
        history_occupancy=history_occupancy,
        history_flow=history_flow,
        road_map=_road_map(scene_list, frame, config.task),
        agents=agents,
        agent_types=agent_types,
        agent_valid=agent_valid,
        constant_velocity=_constant_velocity(scene_list, config, device),
    )


def _constant_velocity(scenes: list[Scene], config: FeatureConfig, device: torch.device | str | None) -> torch.Tensor:
    """[B, K, 4, H, W]: the constant-velocity prediction's occupancy and flow (following the lanes with
    `config.follow_lanes`), and its occupancy spread over `config.speed_factors`, waypoint-major."""
    prediction = constant_velocity_prediction(scenes, config.task, device, lanes=config.follow_lanes)
    occupancy = prediction["observed_occupancy"]
    spread = occupancy if config.speed_factors == (1.0,) else speed_spread_occupancy(
        scenes, config.speed_factors, config.task, device, lanes=config.follow_lanes, unscaled=occupancy)
    # One pass: cat writes the channel-major output from the channel-last grids (no cat, then permute copy).
    return torch.cat([occupancy.movedim(-1, 2), prediction["flow"].movedim(-1, 2), spread.movedim(-1, 2)], dim=2)


def _history_grids(
    scenes: list[Scene], config: FeatureConfig, device: torch.device | str | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """On the input grid: [B, 2, T, Hin, Win] occupancy of vehicles, and of pedestrians or cyclists, at the T
    history steps; and [B, 2, Hin, Win] backward flow (dx, dy) of vehicles into the current step from one
    waypoint interval (1 s) earlier, exactly as Waymo's `all_flow` has it at that step."""
    names = {"vehicles": ("vehicles",), "pedestrians_and_cyclists": ("pedestrians", "cyclists")}
    keys = [f"timestep/{name}/{field}" for group in names.values() for name in group
            for field in ("past_occupancy", "current_occupancy")]
    grids = build_grids(scenes, input_task(config), keys=keys + ["timestep/vehicles/current_flow"], device=device)

    flow = grids["timestep/vehicles/current_flow"]  # [B, Hin, Win, 1, 2]
    b, h, w = flow.shape[:3]
    history = torch.empty((b, len(HISTORY_OCCUPANCY_CHANNELS), config.num_history_steps, h, w), device=flow.device)
    for channel, group in enumerate(HISTORY_OCCUPANCY_CHANNELS):
        for field, steps in (("past_occupancy", slice(0, -1)), ("current_occupancy", slice(-1, None))):
            occupied = grids[f"timestep/{names[group][0]}/{field}"]  # [B, Hin, Win, steps] bool
            for name in names[group][1:]:
                occupied = occupied | grids[f"timestep/{name}/{field}"]
            history[:, channel, steps].copy_(occupied.permute(0, 3, 1, 2))  # bool -> float32 in the copy
    return history, flow[:, :, :, 0].permute(0, 3, 1, 2).contiguous()


def _to_cells(frame: SdcFrame, x: torch.Tensor, y: torch.Tensor, task: TaskConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """SDC-frame meters -> integer (row, col) of the task grid, Waymo's rounding; may be off the grid."""
    col, row, _ = frame.to_cells(x, y)
    return row.long() + task.sdc_y_in_grid, col.long() + task.sdc_x_in_grid


def _road_map(scenes: list[Scene], frame: SdcFrame, task: TaskConfig) -> torch.Tensor:
    """[B, len(ROAD_MAP_CHANNELS), H, W] on the output grid: roadgraph polylines sampled every half cell,
    stop signs and the current traffic-light states at their stop points as squares, then the lane
    centres' mean direction of travel (`LANE_DIRECTION_CHANNELS`)."""
    device = frame.batch.x.device
    b, h, w = len(scenes), task.grid_height_cells, task.grid_width_cells
    px, py = frame.to_frame(frame.batch.roadgraph_x, frame.batch.roadgraph_y, _scene_index(frame.batch.roadgraph_x))
    valid = frame.batch.roadgraph_valid
    kind = stack_padded([scene.roadgraph_type for scene in scenes], -1, device)
    ident = stack_padded([scene.roadgraph_id for scene in scenes], -1, device)
    channel_of_type = torch.full((_NUM_ROAD_TYPES,), -1, dtype=torch.long, device=device)
    for name, types in ROAD_TYPES.items():
        channel_of_type[list(types)] = DRAWN_ROAD_MAP_CHANNELS.index(name)
    known = valid & (kind >= 0) & (kind < _NUM_ROAD_TYPES)
    channel = torch.where(known, channel_of_type[kind.clamp(0, _NUM_ROAD_TYPES - 1)], -1)  # -1: not drawn

    # Segments: consecutive samples of one polyline, and each polygon's closing edge.
    index = torch.arange(kind.shape[1], device=device).expand_as(kind)
    starts = torch.ones_like(valid)
    starts[:, 1:] = ident[:, 1:] != ident[:, :-1]
    first = torch.where(starts, index, 0).cummax(dim=1).values  # first sample of each sample's polyline
    ends = torch.ones_like(valid)
    ends[:, :-1] = starts[:, 1:]
    follower = torch.where(ends, first, (index + 1).clamp(max=kind.shape[1] - 1))
    polygon = torch.isin(kind, torch.tensor(_POLYGON_TYPES, device=device))
    joined = (channel >= 0) & (~ends | polygon)
    joined &= channel.gather(1, follower) == channel  # the follower is a valid sample of the same kind
    scene, start = joined.nonzero(as_tuple=True)
    end = follower[scene, start]
    x0, y0, x1, y1 = px[scene, start], py[scene, start], px[scene, end], py[scene, end]
    # Each segment as steps + 1 evenly spaced points, ends included, at most half a cell apart.
    steps = (torch.hypot(x1 - x0, y1 - y0) * frame.ppm * 2).ceil().long().clamp(1, 1024)
    segment = torch.repeat_interleave(torch.arange(len(steps), device=device), steps + 1)
    first_point = torch.cumsum(steps + 1, 0) - (steps + 1)
    t = (torch.arange(len(segment), device=device) - first_point[segment]) / steps[segment]
    x = x0[segment] + t * (x1 - x0)[segment]
    y = y0[segment] + t * (y1 - y0)[segment]
    raster = torch.zeros((b, len(DRAWN_ROAD_MAP_CHANNELS), h, w), dtype=torch.bool, device=device)
    _scatter(raster, frame, task, scene[segment], channel[scene, start][segment], x, y)
    lane = channel[scene, start] == DRAWN_ROAD_MAP_CHANNELS.index("lane_center")
    direction = _lane_directions(frame, task, (b, h, w), scene[segment], lane[segment], x, y,
                                 (x1 - x0)[segment], (y1 - y0)[segment])
    drawn_scene, drawn = (channel >= 0).nonzero(as_tuple=True)  # every sample too: stop signs are single ones
    _scatter(
        raster, frame, task, drawn_scene, channel[drawn_scene, drawn], px[drawn_scene, drawn], py[drawn_scene, drawn]
    )

    # Current traffic-light states at their stop points.
    light_valid = stack_padded([scene.traffic_light_valid[CURRENT_STEP] for scene in scenes], False, device)
    light_state = stack_padded([scene.traffic_light_state[CURRENT_STEP] for scene in scenes], 0, device)
    lx = stack_padded([scene.traffic_light_x[CURRENT_STEP].astype(np.float32) for scene in scenes], 0.0, device)
    ly = stack_padded([scene.traffic_light_y[CURRENT_STEP].astype(np.float32) for scene in scenes], 0.0, device)
    light_channel = torch.tensor([DRAWN_ROAD_MAP_CHANNELS.index(name) for name in _LIGHT_CHANNEL_OF_STATE],
                                 device=device)
    state = torch.where((light_state >= 0) & (light_state < len(light_channel)), light_state, 0)
    light_scene, light = light_valid.nonzero(as_tuple=True)
    lx, ly = frame.to_frame(lx[light_scene, light], ly[light_scene, light], light_scene)
    _scatter(raster, frame, task, light_scene, light_channel[state[light_scene, light]], lx, ly)

    _grow_points(
        raster, DRAWN_ROAD_MAP_CHANNELS.index("stop_sign"), max(int(round(POINT_RADIUS_M * task.pixels_per_meter)), 0)
    )
    return torch.cat([raster.float(), direction], dim=1)


def _lane_directions(
    frame: SdcFrame, task: TaskConfig, shape: tuple[int, int, int], scene: torch.Tensor, lane: torch.Tensor,
    x: torch.Tensor, y: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor,
) -> torch.Tensor:
    """[B, 2, H, W]: at every cell that lane-centre points (x, y) of `scene` fall in (where `lane`), the mean of
    their segments' unit directions (dx, dy, SDC-frame meters) in grid cells (column, row); 0 elsewhere. A
    segment of length 0 (a repeated sample) has no direction and is left out."""
    row, col = _to_cells(frame, x, y, task)
    length = torch.hypot(dx, dy)
    inside = lane & (length > 0) & (row >= 0) & (row < task.grid_height_cells)
    inside &= (col >= 0) & (col < task.grid_width_cells)
    length = length[inside]
    # The grid's rows run against the frame's y (`SdcFrame.to_cells`). Summed in float64, so that the order of
    # the additions (an accelerator's atomics) does not show in the float32 result.
    values = torch.stack([dx[inside] / length, -dy[inside] / length, torch.ones_like(length)], dim=1).double()
    b, h, w = shape
    sums = values.new_zeros((b * h * w, 3))
    sums.index_add_(0, (scene[inside] * h + row[inside]) * w + col[inside], values)
    sums = sums.view(b, h, w, 3).permute(0, 3, 1, 2)
    return (sums[:, :len(LANE_DIRECTION_CHANNELS)] / sums[:, -1:].clamp(min=1)).float()


def _grow_points(raster: torch.Tensor, first_channel: int, radius: int) -> None:
    """Grows every marked cell of channels `first_channel`.. (stop signs and lights) into a square of
    side 2 * radius + 1, clipped to the grid. The same as a max-pool over those channels, but these
    channels hold a few dozen cells, so drawing squares around them is ~50x cheaper."""
    if radius == 0:
        return
    height, width = raster.shape[-2:]
    scene, channel, row, col = raster[:, first_channel:].nonzero(as_tuple=True)
    offsets = torch.arange(-radius, radius + 1, device=raster.device)
    rows = (row[:, None, None] + offsets[None, :, None]).expand(-1, -1, len(offsets))
    cols = (col[:, None, None] + offsets[None, None, :]).expand(-1, len(offsets), -1)
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    scene = scene[:, None, None].expand_as(rows)[inside]
    channel = (channel + first_channel)[:, None, None].expand_as(rows)[inside]
    raster[scene, channel, rows[inside], cols[inside]] = True


def _scene_index(like: torch.Tensor) -> torch.Tensor:
    """[B, N] index of each row's scene."""
    return torch.arange(like.shape[0], device=like.device)[:, None].expand_as(like)


def _scatter(
    raster: torch.Tensor, frame: SdcFrame, task: TaskConfig, scene: torch.Tensor, channel: torch.Tensor,
    x: torch.Tensor, y: torch.Tensor,
) -> None:
    """Marks the cells of SDC-frame points (x, y) of `scene` in `channel` of raster [B, C, H, W]."""
    row, col = _to_cells(frame, x, y, task)
    inside = (row >= 0) & (row < task.grid_height_cells) & (col >= 0) & (col < task.grid_width_cells)
    raster[scene[inside], channel[inside], row[inside], col[inside]] = True


def _agents(
    batch: SceneBatch, scenes: list[Scene], frame: SdcFrame, config: FeatureConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trajectories [B, N, T, 5], type one-hots [B, N, 3] and validity [B, N, T] of the selected agents.

    Observed: agents inside the output grid at some valid history step, nearest to the SDC (at their
    last valid history step) first. Approaching: the others with a valid history whose distance shrinks
    from their first to their last valid history step, nearest first. Slots beyond the candidates are
    padding (all invalid, all zero).
    """
    task, t = config.task, config.num_history_steps
    device = batch.x.device
    valid = batch.valid[:, :, :t]
    x, y = frame.to_frame(
        batch.x[:, :, :t], batch.y[:, :, :t], _scene_index(batch.x[:, :, 0])[..., None].expand_as(valid)
    )
    vx = stack_padded([scene.velocity_x[:, :t].astype(np.float32) for scene in scenes], 0.0, device)
    vy = stack_padded([scene.velocity_y[:, :t].astype(np.float32) for scene in scenes], 0.0, device)
    yaw = batch.bbox_yaw[:, :, :t]
    if task.normalize_sdc_yaw:
        cos, sin = frame.cos[:, None, None], frame.sin[:, None, None]
        vx, vy = cos * vx - sin * vy, sin * vx + cos * vy
        yaw = yaw + frame.angle[:, None, None]
    yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
    features = torch.stack([x, y, vx, vy, yaw], dim=-1) / torch.tensor(AGENT_SCALES, device=device)
    features = features.masked_fill(~valid[..., None], 0.0)

    row, col = _to_cells(frame, x, y, task)
    in_view = (valid & (row >= 0) & (row < task.grid_height_cells) & (col >= 0) & (col < task.grid_width_cells)).any(-1)
    steps = torch.arange(t, device=device)
    last = torch.where(valid, steps, -1).amax(-1).clamp(min=0)
    first = torch.where(valid, steps, t).amin(-1).clamp(max=t - 1)
    distance = torch.hypot(x, y)
    last_distance = distance.gather(-1, last[..., None])[..., 0]
    first_distance = distance.gather(-1, first[..., None])[..., 0]
    seen = valid.any(-1)
    approaching = seen & ~in_view & (first_distance > last_distance)

    def nearest(candidate: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        key = torch.where(candidate, last_distance, math.inf)
        order = key.argsort(dim=1, stable=True)[:, :count]
        chosen = candidate.gather(1, order)
        if order.shape[1] < count:  # fewer agent slots than wanted
            pad = count - order.shape[1]
            order = torch.nn.functional.pad(order, (0, pad))
            chosen = torch.nn.functional.pad(chosen, (0, pad), value=False)
        return order, chosen

    orders, chosen = zip(
        nearest(in_view, config.num_observed_agents), nearest(approaching, config.num_approaching_agents)
    )
    order, chosen = torch.cat(orders, dim=1), torch.cat(chosen, dim=1)  # [B, N]
    agents = features.gather(1, order[..., None, None].expand(-1, -1, t, len(AGENT_FEATURES))) * chosen[..., None, None]
    agent_valid = valid.gather(1, order[..., None].expand(-1, -1, t)) & chosen[..., None]
    codes = torch.tensor([TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST], device=device)
    types = (batch.agent_type.gather(1, order)[..., None] == codes).float() * chosen[..., None]
    return agents, types, agent_valid
