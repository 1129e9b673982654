"""The constant-velocity baseline: rendered like the truth, perfect on constant-velocity motion; and its
lane-following variant, on drawn lanes and on simulated traffic."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, STEP_SECONDS, TYPE_VEHICLE, Scene
from ofmpnet.extrapolation import OFFSET_DECAY_S, constant_velocity_prediction, extrapolate, follow_lanes
from ofmpnet.grids import build_grids
from ofmpnet.metrics import compute_metrics
from ofmpnet.task import TaskConfig

CONFIG = TaskConfig(
    grid_height_cells=128, grid_width_cells=128, sdc_y_in_grid=96, sdc_x_in_grid=64, pixels_per_meter=1.6
)
TRUTH_KEYS = ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")


def truth(scenes) -> dict[str, torch.Tensor]:
    grids = build_grids(scenes, CONFIG, keys=[f"waypoint/vehicles/{k}" for k in TRUTH_KEYS])
    return {k: grids[f"waypoint/vehicles/{k}"].float() for k in TRUTH_KEYS}


def test_extrapolation_moves_agents_valid_now_at_their_velocity(sim_worlds):
    scene = sim_worlds[0][0]
    future = extrapolate(scene)
    now = scene.valid[:, CURRENT_STEP]
    np.testing.assert_array_equal(future.valid[:, : CURRENT_STEP + 1], scene.valid[:, : CURRENT_STEP + 1])
    assert (future.valid[:, CURRENT_STEP + 1 :] == now[:, None]).all()
    agent = int(np.flatnonzero(now)[0])
    expected = scene.x[agent, CURRENT_STEP] + scene.velocity_x[agent, CURRENT_STEP] * 2.0
    assert abs(future.x[agent, CURRENT_STEP + 20] - expected) < 1e-3


def test_prediction_is_perfect_when_agents_keep_their_velocity(sim_worlds):
    scenes = [extrapolate(scene) for scene, _ in sim_worlds[:2]]
    pred = constant_velocity_prediction(scenes, CONFIG)
    assert {k: (v.shape, v.dtype) for k, v in pred.items()} == {
        "observed_occupancy": ((2, 8, 128, 128, 1), torch.float32),
        "occluded_occupancy": ((2, 8, 128, 128, 1), torch.float32),
        "flow": ((2, 8, 128, 128, 2), torch.float32),
    }
    true = truth(scenes)
    torch.testing.assert_close(pred["observed_occupancy"], true["observed_occupancy"])
    torch.testing.assert_close(pred["flow"], true["flow"])
    assert not pred["occluded_occupancy"].any()
    metrics = compute_metrics(true, pred, CONFIG)
    assert metrics["vehicles_observed_iou"] > 0.999 and metrics["vehicles_flow_epe"] < 1e-6


def test_simulated_traffic_is_harder_than_constant_velocity(sim_worlds):
    scenes = [scene for scene, _ in sim_worlds[::3]]
    true = truth(scenes)
    baseline = compute_metrics(true, constant_velocity_prediction(scenes, CONFIG), CONFIG)
    perfect = compute_metrics(true, {k: true[k] for k in ("observed_occupancy", "occluded_occupancy", "flow")}, CONFIG)
    assert baseline["vehicles_observed_iou"] < perfect["vehicles_observed_iou"] - 0.15
    assert baseline["vehicles_flow_warped_occupancy_auc"] < perfect["vehicles_flow_warped_occupancy_auc"] - 0.15


# --- follow_lanes: a vehicle drives its lane ----------------------------------------------------------------

SECONDS = (np.arange(CURRENT_STEP + 1, NUM_STEPS) - CURRENT_STEP) * STEP_SECONDS


def arc(centre: tuple[float, float], radius: float, start: float, stop: float) -> np.ndarray:
    """A lane centre sampled every 0.5 m along a circle's arc from angle `start` to `stop` (radians)."""
    count = int(abs(stop - start) * radius / 0.5) + 1
    angle = np.linspace(start, stop, count)
    return np.stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle)], axis=1)


def line(start: tuple[float, float], stop: tuple[float, float]) -> np.ndarray:
    count = int(np.hypot(stop[0] - start[0], stop[1] - start[1]) / 0.5) + 1
    return np.linspace(start, stop, count)


def lane_scene(template: Scene, lanes: list[np.ndarray], agents: list[tuple], lane_type: int = 2) -> Scene:
    """`template` with these lane centres (roadgraph type `lane_type`, one id each) and, after a standing SDC far
    away, one agent per (x, y, velocity x, velocity y, type[, box yaw less heading]) now, moving at that velocity
    through the history, its box heading along it unless the last is given."""
    t = (np.arange(NUM_STEPS) - CURRENT_STEP) * STEP_SECONDS
    rows = [(-60.0, -60.0, 0.0, 0.0, TYPE_VEHICLE), *agents]
    x = np.stack([row[0] + row[2] * t for row in rows]).astype(np.float32)
    y = np.stack([row[1] + row[3] * t for row in rows]).astype(np.float32)
    full = np.ones_like(x)
    valid = np.zeros(x.shape, bool)
    valid[:, : CURRENT_STEP + 1] = True
    points = np.concatenate(lanes)
    return dataclasses.replace(
        template, x=x, y=y, z=0 * full, length=4.5 * full, width=2.0 * full, height=1.5 * full,
        bbox_yaw=np.stack([np.full(NUM_STEPS, np.arctan2(row[3], row[2]) + (row[5] if len(row) > 5 else 0.0))
                           for row in rows]).astype(np.float32),
        velocity_x=np.stack([np.full(NUM_STEPS, row[2]) for row in rows]).astype(np.float32),
        velocity_y=np.stack([np.full(NUM_STEPS, row[3]) for row in rows]).astype(np.float32),
        vel_yaw=0 * full, timestamp_micros=np.tile(np.arange(NUM_STEPS) * 100_000, (len(rows), 1)), valid=valid,
        agent_type=np.array([row[4] for row in rows]), agent_id=np.arange(len(rows)),
        is_sdc=np.arange(len(rows)) == 0, tracks_to_predict=np.zeros(len(rows), bool),
        objects_of_interest=np.zeros(len(rows), np.int64), difficulty_level=np.zeros(len(rows), np.int64),
        roadgraph_xyz=np.concatenate([points, np.zeros((len(points), 1))], axis=1).astype(np.float32),
        roadgraph_dir=np.zeros((len(points), 3), np.float32),
        roadgraph_type=np.full(len(points), lane_type, np.int64),
        roadgraph_id=np.concatenate([np.full(len(lane), 10 + i) for i, lane in enumerate(lanes)]).astype(np.int64),
        roadgraph_valid=np.ones(len(points), bool),
    )


def future_of(scene: Scene, agent: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The agent's future centre [80, 2] and box heading [80] in `scene`."""
    after = slice(CURRENT_STEP + 1, NUM_STEPS)
    return np.stack([scene.x[agent, after], scene.y[agent, after]], axis=1), scene.bbox_yaw[agent, after]


def test_a_vehicle_on_a_curved_lane_drives_along_it(sim_worlds):
    # A left turn: a quarter circle of radius 20 m around (0, 20), from (0, 0) heading +x to (20, 20) heading +y.
    scene = lane_scene(sim_worlds[0][0], [arc((0.0, 20.0), 20.0, -np.pi / 2, 0.0)], [(0.0, 0.0, 5.0, 0.0, 1)])
    centre, heading = future_of(follow_lanes(scene))
    angle = -np.pi / 2 + 5.0 * SECONDS / 20.0  # 5 m/s along the arc; it stays on it while it lasts (pi / 2 * 20 m)
    on = 5.0 * SECONDS <= np.pi / 2 * 20.0 - 0.5
    expected = np.stack([20.0 * np.cos(angle), 20.0 + 20.0 * np.sin(angle)], axis=1)
    np.testing.assert_allclose(centre[on], expected[on], atol=0.05)
    np.testing.assert_allclose(heading[on], (angle + np.pi / 2)[on], atol=0.05)
    # Past the lane's end it goes on straight, at the same speed, heading +y (within the last 0.5 m chord's
    # 0.0125 rad: 0.11 m across the 8.6 m it goes on).
    past = 5.0 * SECONDS >= np.pi / 2 * 20.0 + 0.5
    np.testing.assert_allclose(centre[past, 0], 20.0, atol=0.15)
    np.testing.assert_allclose(np.diff(centre[past, 1]) / STEP_SECONDS, 5.0, atol=1e-3)
    # The straight extrapolation leaves the lane: at 4 s it is 20 m along x, 10.4 m off the arc.
    straight, _ = future_of(extrapolate(scene))
    assert abs(np.hypot(*(straight[39] - (0.0, 20.0))) - 20.0) > 8.0


def test_at_a_lane_end_the_vehicle_takes_the_straightest_successor(sim_worlds):
    into = line((-20.0, 0.0), (0.0, 0.0))
    right = arc((0.0, -15.0), 15.0, np.pi / 2, 0.0)  # from (0, 0) heading +x, turning right to (15, -15)
    ahead = line((0.0, 0.0), (40.0, 0.0))
    vehicle = [(-10.0, 0.0, 8.0, 0.0, 1)]
    for lanes in ([into, right, ahead], [into, ahead, right]):  # in either order of the ids
        centre, _ = future_of(follow_lanes(lane_scene(sim_worlds[0][0], lanes, vehicle)))
        np.testing.assert_allclose(centre[:, 1], 0.0, atol=1e-4)
        np.testing.assert_allclose(centre[:, 0], -10.0 + 8.0 * SECONDS, atol=1e-3)
    centre, heading = future_of(follow_lanes(lane_scene(sim_worlds[0][0], [into, right], vehicle)))
    on_turn = (8.0 * SECONDS > 10.5) & (8.0 * SECONDS < 10.0 + np.pi / 2 * 15.0 - 0.5)
    radius = np.hypot(centre[on_turn, 0], centre[on_turn, 1] + 15.0)
    np.testing.assert_allclose(radius, 15.0, atol=0.05)  # the only way on is the right turn
    assert heading[-1] < -np.pi / 2 + 0.05


def test_an_offset_from_the_lane_centre_fades_out(sim_worlds):
    scene = lane_scene(sim_worlds[0][0], [line((-10.0, 0.0), (80.0, 0.0))], [(0.0, 1.0, 6.0, 0.0, 1)])
    centre, heading = future_of(follow_lanes(scene))
    np.testing.assert_allclose(centre[:, 1], np.clip(1.0 - SECONDS / OFFSET_DECAY_S, 0, None), atol=1e-5)
    np.testing.assert_allclose(centre[:, 0], 6.0 * SECONDS, atol=1e-4)
    np.testing.assert_allclose(heading, 0.0, atol=1e-6)


def test_on_a_diagonal_lane_the_offsets_of_place_and_box_fade_out(sim_worlds):
    angle = np.pi / 6
    direction, left = np.array([np.cos(angle), np.sin(angle)]), np.array([-np.sin(angle), np.cos(angle)])
    lane = line(tuple(-10 * direction), tuple(70 * direction))
    start = 0.8 * left  # 0.8 m left of the centre, its box turned 0.2 rad further left than it drives
    vehicle = [(start[0], start[1], *(6.0 * direction), 1, 0.2)]
    centre, heading = future_of(follow_lanes(lane_scene(sim_worlds[0][0], [lane], vehicle)))
    fade = np.clip(1.0 - SECONDS / OFFSET_DECAY_S, 0, None)
    expected = 6.0 * SECONDS[:, None] * direction + 0.8 * fade[:, None] * left
    np.testing.assert_allclose(centre, expected, atol=1e-4)
    np.testing.assert_allclose(heading, angle + 0.2 * fade, atol=1e-5)
    # Reversing down a lane: the box's half turn is no turn, so the box keeps the lane's heading, less pi.
    backwards = [(0.0, 0.0, *(6.0 * direction), 1, np.pi)]
    _, heading = future_of(follow_lanes(lane_scene(sim_worlds[0][0], [lane], backwards)))
    np.testing.assert_allclose(np.cos(2 * heading), np.cos(2 * angle), atol=1e-5)


def test_before_a_lane_and_past_its_end_the_vehicle_goes_on_unmoved_by_the_match(sim_worlds):
    lane = line((0.0, 0.0), (30.0, 0.0))
    for x in (-1.5, 31.0):  # 1.5 m before the lane starts, 1 m past its end (no lane goes on)
        centre, heading = future_of(follow_lanes(lane_scene(sim_worlds[0][0], [lane], [(x, 0.0, 5.0, 0.0, 1)])))
        np.testing.assert_allclose(centre[:, 0], x + 5.0 * SECONDS, atol=1e-4)
        np.testing.assert_allclose(centre[:, 1], 0.0, atol=1e-6)
        np.testing.assert_allclose(heading, 0.0, atol=1e-6)


def test_what_does_not_follow_a_lane_is_extrapolated_straight(sim_worlds):
    lane = line((-30.0, 0.0), (60.0, 0.0))
    agents = [
        (0.0, 2.5, 6.0, 0.0, 1),  # beyond MATCH_DISTANCE_M from the centre
        (0.0, 0.0, 0.0, 6.0, 1),  # across the lane
        (10.0, 0.0, -6.0, 0.0, 1),  # against it
        (20.0, 0.0, 0.3, 0.0, 1),  # creeping
        (30.0, 0.0, 1.4, 0.0, 2),  # a pedestrian
    ]
    scene = lane_scene(sim_worlds[0][0], [lane], agents)
    followed, straight = follow_lanes(scene), extrapolate(scene)
    for name in ("x", "y", "bbox_yaw", "valid"):
        np.testing.assert_array_equal(getattr(followed, name), getattr(straight, name), err_msg=name)
    # No lane to follow (a road line, or a bike lane, in its place): the same for a vehicle on it.
    on_it = [(0.0, 0.0, 6.0, 1.0, 1)]
    for kind in (6, 3):
        scene = lane_scene(sim_worlds[0][0], [lane], on_it, lane_type=kind)
        np.testing.assert_array_equal(follow_lanes(scene).y, extrapolate(scene).y)
    assert not np.array_equal(follow_lanes(lane_scene(sim_worlds[0][0], [lane], on_it)).y,
                              extrapolate(lane_scene(sim_worlds[0][0], [lane], on_it)).y)


def test_following_the_lanes_beats_the_straight_extrapolation_on_simulated_traffic(sim_worlds):
    scenes = [scene for scene, _ in sim_worlds]
    true = truth(scenes)
    straight = compute_metrics(true, constant_velocity_prediction(scenes, CONFIG), CONFIG)
    followed = compute_metrics(true, constant_velocity_prediction(scenes, CONFIG, lanes=True), CONFIG)
    # On these 14 scenes (at 1.6 px/m): +0.014, +0.009 and +0.0095, EPE 4.7% lower; deterministic worlds.
    for key in ("vehicles_observed_iou", "vehicles_flow_warped_occupancy_auc", "vehicles_flow_warped_occupancy_iou"):
        assert followed[key] > straight[key] + 0.005, (key, followed[key], straight[key])
    assert followed["vehicles_flow_epe"] < 0.97 * straight["vehicles_flow_epe"]
