"""The input builder: contract shapes, Waymo-exact history occupancy and flow in the output window, the
agent selection (observed nearest first, approaching from outside, the SDC included), and the road map
(continuous polylines, lights at their stop points)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from ofmpnet.data import read_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.data.scene import CURRENT_STEP, TYPE_PEDESTRIAN, TYPE_VEHICLE, Scene
from ofmpnet.features import AGENT_SCALES, build_inputs, input_task
from ofmpnet.grids import build_grids
from ofmpnet.model_inputs import LANE_DIRECTION_CHANNELS, ROAD_MAP_CHANNELS, FeatureConfig, ModelInputs
from ofmpnet.models.layers.present import lane_flow
from ofmpnet.task import TaskConfig

TASK = TaskConfig(grid_height_cells=128, grid_width_cells=128, sdc_y_in_grid=96, sdc_x_in_grid=64)
CONFIG = FeatureConfig(task=TASK, input_height_cells=256, input_width_cells=256, num_observed_agents=6,
                       num_approaching_agents=2)
WINDOW = (slice(64, 192), slice(64, 192))  # the output grid inside the input grid


@pytest.fixture(scope="module")
def random_scenes() -> list[Scene]:
    return [random_scene(seed, num_slots=40, num_roadgraph_points=500) for seed in (11, 12)]


def test_inputs_match_the_contract(random_scenes):
    inputs = build_inputs(random_scenes, CONFIG)
    example = ModelInputs.random(CONFIG, 2)
    for field in dataclasses.fields(ModelInputs):
        built, expected = getattr(inputs, field.name), getattr(example, field.name)
        assert built.shape == expected.shape and built.dtype == expected.dtype, field.name
        assert torch.isfinite(built.float()).all(), field.name


def test_input_task_widens_the_grid_around_the_same_frame():
    task = input_task(FeatureConfig())
    grid = (task.grid_height_cells, task.grid_width_cells, task.sdc_y_in_grid, task.sdc_x_in_grid)
    assert grid == (512, 512, 320, 256)
    assert task.pixels_per_meter == FeatureConfig().task.pixels_per_meter
    with pytest.raises(ValueError):
        input_task(dataclasses.replace(CONFIG, input_height_cells=129))


def test_history_occupancy_and_flow_are_waymo_exact_in_the_output_window(random_scenes):
    inputs = build_inputs(random_scenes, CONFIG)
    keys = [f"timestep/{name}/{field}" for name in ("vehicles", "pedestrians", "cyclists")
            for field in ("past_occupancy", "current_occupancy")] + ["timestep/vehicles/all_flow"]
    grids = build_grids(random_scenes, TASK, keys=keys)

    def history(name: str) -> torch.Tensor:
        steps = torch.cat([grids[f"timestep/{name}/past_occupancy"], grids[f"timestep/{name}/current_occupancy"]], -1)
        return steps.permute(0, 3, 1, 2).float()

    occupancy = inputs.history_occupancy[..., WINDOW[0], WINDOW[1]]
    assert torch.equal(occupancy[:, 0], history("vehicles"))
    assert torch.equal(occupancy[:, 1], torch.clamp(history("pedestrians") + history("cyclists"), 0, 1))
    flow = grids["timestep/vehicles/all_flow"][..., 0, :].permute(0, 3, 1, 2)  # into the current step
    assert torch.equal(inputs.history_flow[..., WINDOW[0], WINDOW[1]], flow)
    assert inputs.history_occupancy.sum() > occupancy.sum()  # the margin holds agents too


def _scene(*agents: tuple[int, np.ndarray, np.ndarray], roadgraph_points: int = 4) -> Scene:
    """A scene whose SDC sits at the world origin heading +y (so the SDC frame is the world frame), with
    `agents` (type, x [91], y [91]) of 2 m x 2 m, valid at every step; no roadgraph (`roadgraph_points` invalid
    slots), no lights. The SDC drives at 10 m/s and is at the origin at the current step."""
    scene = random_scene(0, num_slots=len(agents) + 2, num_agents=len(agents) + 1,
                         num_roadgraph_points=roadgraph_points, num_lights=2)
    sdc = scene.sdc_index
    others = [slot for slot in range(scene.num_agents) if slot != sdc]
    scene.valid[:] = False
    scene.x[sdc], scene.y[sdc], scene.bbox_yaw[sdc] = 0.0, np.arange(91.0) - CURRENT_STEP, math.pi / 2
    scene.velocity_x[sdc], scene.velocity_y[sdc] = 0.0, 10.0
    scene.valid[sdc] = True
    for slot, (kind, x, y) in zip(others, agents):
        scene.agent_type[slot], scene.x[slot], scene.y[slot], scene.valid[slot] = kind, x, y, True
        scene.bbox_yaw[slot], scene.length[slot], scene.width[slot], scene.height[slot] = 0.0, 2.0, 2.0, 1.5
    scene.roadgraph_valid[:] = False
    scene.traffic_light_valid[:] = False
    return scene.validate()


def _slot_of(inputs: ModelInputs, x_m: float) -> int:
    """Agent slot whose current x is `x_m` meters."""
    matches = (inputs.agents[0, :, -1, 0] * AGENT_SCALES[0] - x_m).abs() < 1e-3
    matches &= inputs.agent_valid[0, :, -1]
    assert matches.sum() == 1
    return int(matches.nonzero()[0, 0])


def test_agent_selection():
    steps = np.arange(91, dtype=np.float32)
    near = (TYPE_PEDESTRIAN, np.full(91, 5.0), np.full(91, 0.0))
    far = (TYPE_VEHICLE, np.full(91, 15.0), np.full(91, 0.0))
    coming = (TYPE_VEHICLE, 200.0 - steps, np.zeros(91))  # outside the 40 m view, closing in
    leaving = (TYPE_VEHICLE, -200.0 - steps, np.zeros(91))  # outside, moving away
    inputs = build_inputs(_scene(far, leaving, near, coming), CONFIG)
    assert inputs.agent_valid[0].any(-1).tolist() == [True, True, True, False, False, False, True, False]
    # The SDC first (at the origin: validity comes from the flags), then by distance.
    assert torch.allclose(inputs.agents[0, 0, -1], torch.tensor([0.0, 0.0, 0.0, 1.0, 0.5]), atol=1e-6)
    assert _slot_of(inputs, 5.0) == 1 and _slot_of(inputs, 15.0) == 2
    assert _slot_of(inputs, 200.0 - CURRENT_STEP) == CONFIG.num_observed_agents
    assert inputs.agent_types[0, 1].tolist() == [0.0, 1.0, 0.0] and inputs.agent_types[0, 2].tolist() == [1.0, 0.0, 0.0]
    assert inputs.agents[0, 3:6].abs().sum() == 0 and inputs.agent_types[0, 3:6].abs().sum() == 0


def test_agent_features_are_in_the_sdc_frame():
    """An SDC heading world +x: an agent 10 m ahead of it, driving along, is at frame (0, 10) with
    velocity (0, v) and the SDC's yaw (pi/2)."""
    scene = _scene((TYPE_VEHICLE, np.full(91, 10.0), np.full(91, 0.0)))
    sdc = scene.sdc_index
    scene.x[sdc], scene.y[sdc], scene.bbox_yaw[sdc] = 0.0, 0.0, 0.0
    other = 1 - sdc  # the two agents fill slots 0 and 1
    scene.velocity_x[other], scene.velocity_y[other] = 4.0, 0.0
    inputs = build_inputs(scene, CONFIG)
    expected = torch.tensor([0.0, 10.0, 0.0, 4.0, math.pi / 2]) / torch.tensor(AGENT_SCALES)
    assert torch.allclose(inputs.agents[0, 1, -1], expected, atol=1e-5)


def test_road_map_draws_continuous_lanes_and_lights_at_their_stop_points():
    scene = _scene()
    scene.roadgraph_xyz[:2] = [[0.0, 5.0, 0.0], [0.0, 15.0, 0.0]]  # a lane 10 m straight ahead
    scene.roadgraph_type[:2], scene.roadgraph_id[:2], scene.roadgraph_valid[:2] = 2, 7, True
    scene.roadgraph_xyz[2] = [-10.0, 0.0, 0.0]  # a stop sign 10 m to the left
    scene.roadgraph_type[2], scene.roadgraph_id[2], scene.roadgraph_valid[2] = 17, 8, True
    scene.traffic_light_valid[CURRENT_STEP, 0] = True
    scene.traffic_light_state[CURRENT_STEP, 0] = 4  # stop
    scene.traffic_light_x[CURRENT_STEP, 0], scene.traffic_light_y[CURRENT_STEP, 0] = 10.0, 0.0
    road = build_inputs(scene, CONFIG).road_map[0]
    ppm = TASK.pixels_per_meter
    lane = road[ROAD_MAP_CHANNELS.index("lane_center")]
    rows = lane[:, TASK.sdc_x_in_grid].nonzero()[:, 0]
    assert rows.tolist() == list(range(TASK.sdc_y_in_grid - round(15 * ppm), TASK.sdc_y_in_grid - round(5 * ppm) + 1))
    assert lane.sum() == len(rows)
    light = road[ROAD_MAP_CHANNELS.index("light_stop")]
    assert light[TASK.sdc_y_in_grid, TASK.sdc_x_in_grid + round(10 * ppm)] == 1
    sign = road[ROAD_MAP_CHANNELS.index("stop_sign")]
    assert sign[TASK.sdc_y_in_grid, TASK.sdc_x_in_grid - round(10 * ppm)] == 1
    drawn = ("lane_center", "light_stop", "stop_sign", *LANE_DIRECTION_CHANNELS)
    others = [c for c, name in enumerate(ROAD_MAP_CHANNELS) if name not in drawn]
    assert road[others].sum() == 0
    # The lane runs from 5 m to 15 m ahead, up the grid (rows falling): direction (0, -1) on it, 0 off it.
    direction = road[[ROAD_MAP_CHANNELS.index(name) for name in LANE_DIRECTION_CHANNELS]]
    assert torch.equal(direction[:, lane > 0], torch.tensor([[0.0], [-1.0]]).expand(2, len(rows)))
    assert (direction[:, lane == 0] == 0).all()


def test_lane_direction_is_the_mean_of_the_lanes_in_a_cell():
    """A lane driving right crossing one driving up, and a lone one driving left: the crossing's cell holds a
    mean of the two unit directions (not renormalised), the others their lane's own."""
    scene = _scene(roadgraph_points=6)
    points = [[-5.0, 10.0], [5.0, 10.0], [0.0, 5.0], [0.0, 15.0], [5.0, 20.0], [-5.0, 20.0]]
    for index, (point, ident) in enumerate(zip(points, (1, 1, 2, 2, 3, 3))):
        scene.roadgraph_xyz[index] = [*point, 0.0]
        scene.roadgraph_type[index], scene.roadgraph_id[index], scene.roadgraph_valid[index] = 2, ident, True
    road = build_inputs(scene, CONFIG).road_map[0]
    direction = road[[ROAD_MAP_CHANNELS.index(name) for name in LANE_DIRECTION_CHANNELS]]
    ppm = TASK.pixels_per_meter
    row, col = TASK.sdc_y_in_grid - round(10 * ppm), TASK.sdc_x_in_grid
    dx, dy = direction[:, row, col].tolist()  # right (1, 0) and up (0, -1), by their samples in the cell
    assert dx > 0 and dy < 0 and dx - dy == pytest.approx(1.0)
    assert direction[:, row, col + 5].tolist() == [1.0, 0.0]
    assert direction[:, TASK.sdc_y_in_grid - round(20 * ppm), col].tolist() == [-1.0, 0.0]


def test_real_scene(womd_dir):
    scene = next(iter(read_scenes([womd_dir / "motion_data_one_example.tfrecord"])))
    inputs = build_inputs(scene)
    assert inputs.agent_valid[0, 0, -1] and inputs.agents[0, 0, -1, :2].abs().max() < 1e-6  # the SDC
    assert inputs.agent_valid[0, :48].any(-1).sum() > 20
    road = inputs.road_map[0].sum((1, 2))
    for name in ("lane_center", "road_line", "road_edge"):
        assert road[ROAD_MAP_CHANNELS.index(name)] > 500, name
    assert road[ROAD_MAP_CHANNELS.index("light_go")] > 0  # the lights are drawn in the SDC frame


def test_real_vehicles_drive_their_lanes_way(womd_dir):
    """In a real scene, the lane direction at (or within LANE_SPREAD_CELLS of) a moving vehicle's centre points the way
    it drives, for most of them (the others are in intersections, where crossing lanes mix): the channels are
    the direction of travel, in the flow's axes."""
    scene = next(iter(read_scenes([womd_dir / "motion_data_one_scenario.tfrecord"])))
    config = FeatureConfig()
    inputs = build_inputs(scene, config)
    heading = -lane_flow(inputs.road_map, torch.ones(1))[0, 0]  # driving each lane at 1 cell a waypoint
    x, y, vx, vy = (inputs.agents[0, :, -1, :4] * torch.tensor(AGENT_SCALES[:4])).unbind(-1)
    task = config.task
    col = (x * task.pixels_per_meter).round().long() + task.sdc_x_in_grid
    row = (-y * task.pixels_per_meter).round().long() + task.sdc_y_in_grid
    moving = inputs.agent_valid[0, :, -1] & (inputs.agent_types[0, :, 0] > 0) & (torch.hypot(vx, vy) > 2)
    moving &= (row >= 0) & (row < task.grid_height_cells) & (col >= 0) & (col < task.grid_width_cells)
    along = heading[:, row[moving], col[moving]]
    on_lane = along.norm(dim=0) > 0
    velocity = torch.stack([vx[moving], -vy[moving]])  # grid rows run against y
    cosine = (along * velocity).sum(0) / (along.norm(dim=0) * velocity.norm(dim=0)).clamp(min=1e-6)
    assert on_lane.sum() >= 10
    assert (cosine[on_lane] > 0.5).sum() >= 0.8 * on_lane.sum(), cosine
