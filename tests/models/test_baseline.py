"""The parameter-free baselines: `cv` (the box extrapolation, flow spread), `cv_halo`, `cv_lanes`, `cv_follow`
and `cv_grid`."""

from __future__ import annotations

import pytest
import torch

from ofmpnet import models
from ofmpnet.data.io import expand_paths, read_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.data.womd import split_glob
from ofmpnet.errors import ConfigError
from ofmpnet.inference import to_predictions
from ofmpnet.metrics import compute_metrics
from ofmpnet.model_inputs import LANE_DIRECTION_CHANNELS, ROAD_MAP_CHANNELS
from ofmpnet.models.baseline import gaussian_blur
from ofmpnet.models.layers.present import LANE_SPREAD_CELLS, spread_flow
from ofmpnet.samples import build_sample
from ofmpnet.sim.writer import write_dataset

BASELINES = ("cv", "cv_halo", "cv_lanes", "cv_follow", "cv_grid")


@pytest.fixture(scope="module")
def batch():
    config = models.create("cv", preset="small").feature_config
    return build_sample([random_scene(seed, num_slots=48, num_roadgraph_points=500) for seed in (3, 4)], config)


@pytest.mark.parametrize("name", BASELINES)
def test_baselines_have_no_parameters_and_refuse_other_classes(name):
    assert not list(models.create(name, preset="small").parameters())
    with pytest.raises(ConfigError, match="vehicles"):
        models.create(name, preset="small", output_classes=["vehicles", "pedestrians"])


def test_cv_is_the_box_extrapolation_with_its_flow_spread(batch):
    occupancy, flow = batch.inputs.constant_velocity_parts()
    assert occupancy.sum() > 50  # the scenes have moving boxes to extrapolate
    out = models.create("cv", preset="small")(batch.inputs)
    probability = out[:, :, :2].sigmoid()
    assert torch.equal(probability[:, :, 0] > 0.5, occupancy > 0.5)
    assert (probability[:, :, 1] < 1e-3).all()  # nothing occluded is predicted
    assert torch.equal(out[:, :, 2:], spread_flow(flow, occupancy, 16))
    # unspread, the flow is the extrapolation's own, zero off its boxes
    unspread = models.create("cv", preset="small", flow_spread_cells=0)(batch.inputs)
    assert torch.equal(unspread[:, :, 2:], flow) and (flow[occupancy[:, :, None].expand_as(flow) == 0] == 0).all()
    assert (out[:, :, 2:] != 0).sum() > (unspread[:, :, 2:] != 0).sum()


def test_cv_halo_keeps_the_boxes_and_grows_with_the_waypoint(batch):
    box = models.create("cv", preset="small")(batch.inputs)
    halo = models.create("cv_halo", preset="small")(batch.inputs)
    assert torch.equal(halo[:, :, 1:], box[:, :, 1:])  # occluded occupancy and flow are cv's
    occupancy, _ = batch.inputs.constant_velocity_parts()
    assert (halo[:, :, 0].sigmoid()[occupancy > 0.5] > 1 - 1e-3).all()
    # one 4x8 box in the middle at every waypoint: the halo (cells above 1e-3 off it) widens waypoint by waypoint
    inputs = batch.inputs.map(torch.zeros_like)
    inputs.constant_velocity[:, :, 0, 62:66, 60:68] = 1
    probability = models.create("cv_halo", preset="small")(inputs)[0, :, 0].sigmoid()
    reach = ((probability > 1e-3).sum(dim=(1, 2)) - 32).tolist()
    assert all(later > earlier > 0 for earlier, later in zip(reach, reach[1:])), reach


def test_cv_lanes_fills_what_the_spread_leaves_out_with_driving_the_lane():
    """A box at the top left, a lane up the grid's middle column far from it: near the box the flow is cv's;
    within LANE_SPREAD_CELLS of the lane, beyond the box's spread, it is the backward flow of driving up at
    5 m/s (16 cells a 1 s waypoint at 3.2 px/m); elsewhere 0."""
    inputs = models.create("cv", preset="small").example_inputs(1).map(torch.zeros_like)
    inputs.constant_velocity[:, :, 0, 4:8, 4:10] = 1
    inputs.constant_velocity[:, :, 1:3, 4:8, 4:10] = torch.tensor([-3.0, 1.0]).view(2, 1, 1)
    dy = ROAD_MAP_CHANNELS.index(LANE_DIRECTION_CHANNELS[1])
    inputs.road_map[:, dy, 40:120, 64] = -1.0  # driving up: rows falling
    cv = models.create("cv", preset="small")(inputs)[0, :, 2:]
    lanes = models.create("cv_lanes", preset="small")(inputs)
    assert torch.equal(lanes[0, :, :2], models.create("cv", preset="small")(inputs)[0, :, :2])  # occupancy is cv's
    flow = lanes[0, :, 2:]
    reached = torch.zeros(128, 128, dtype=torch.bool)
    reached[:8 + 16, :10 + 16] = True
    assert torch.equal(flow[:, :, reached], cv[:, :, reached])
    lane = torch.zeros(128, 128, dtype=torch.bool)
    lane[40 - LANE_SPREAD_CELLS:120 + LANE_SPREAD_CELLS, 64 - LANE_SPREAD_CELLS:64 + LANE_SPREAD_CELLS + 1] = True
    assert torch.allclose(flow[:, :, lane], torch.tensor([0.0, 16.0]).view(1, 2, 1), atol=1e-5)
    assert (flow[:, :, ~lane & ~reached] == 0).all()
    with pytest.raises(ConfigError, match="lane_speed must be 0 or more, not -1"):
        models.create("cv", preset="small", lane_speed=-1.0)


def test_gaussian_blur_keeps_mass_and_matches_its_sigma():
    grid = torch.zeros(1, 101, 101)
    grid[0, 50, 50] = 1
    blurred = gaussian_blur(grid, 4.0)
    assert blurred.sum().item() == pytest.approx(1.0, abs=1e-5)
    rows = torch.arange(101, dtype=torch.float32) - 50
    variance = (blurred[0].sum(dim=1) * rows.square()).sum()
    assert variance.item() == pytest.approx(16.0, rel=0.02)  # truncated at 3 sigma: a little under


def test_cv_beats_cv_grid_and_cv_lanes_beats_cv_on_simulated_scenes(tmp_path):
    """On a few scenes of the simulated world the box extrapolation is the stronger baseline: lower EPE,
    higher observed soft IoU (200 scenes: docs/demo.md, "Baselines"); driving the lanes beyond its spread
    lowers its EPE further and changes nothing else (but for the flow-grounded metrics, by under 1e-4)."""
    write_dataset(tmp_path, seed=5, num_scenes=12, shards=1, splits=["validation"])
    scenes = list(read_scenes(expand_paths(split_glob(tmp_path, "validation"))))
    config = models.create("cv", preset="small").feature_config
    sample = build_sample(scenes, config)
    truth = sample.targets.truth_grids()
    scores = {name: compute_metrics(truth, to_predictions(models.create(name, preset="small")(sample.inputs)),
                                    config.task) for name in ("cv", "cv_grid", "cv_lanes")}
    # cv_follow's inputs hold the lane-following extrapolation (its own feature config); on the same truth it
    # beats cv_lanes on EPE and cv on observed soft IoU and both flow-grounded metrics.
    follow = models.create("cv_follow", preset="small")
    assert follow.feature_config.follow_lanes and not config.follow_lanes
    followed = build_sample(scenes, follow.feature_config)
    torch.testing.assert_close(followed.targets.truth_grids(), truth)
    scores["cv_follow"] = compute_metrics(truth, to_predictions(follow(followed.inputs)), config.task)
    assert scores["cv_follow"]["vehicles_flow_epe"] < 0.95 * scores["cv_lanes"]["vehicles_flow_epe"], scores
    for key in ("vehicles_observed_iou", "vehicles_flow_warped_occupancy_iou", "vehicles_flow_warped_occupancy_auc"):
        assert scores["cv_follow"][key] > scores["cv"][key] + 0.01, key
    assert scores["cv"]["vehicles_flow_epe"] < 0.9 * scores["cv_grid"]["vehicles_flow_epe"], scores
    assert scores["cv"]["vehicles_observed_iou"] > scores["cv_grid"]["vehicles_observed_iou"], scores
    assert scores["cv_lanes"]["vehicles_flow_epe"] < 0.95 * scores["cv"]["vehicles_flow_epe"], scores
    for key, value in scores["cv"].items():
        if "flow_warped" in key:  # its flow warps into cells of probability eps too
            assert scores["cv_lanes"][key] == pytest.approx(value, abs=1e-4), key
        elif key != "vehicles_flow_epe":
            assert scores["cv_lanes"][key] == value, key


def test_cv_grid_moves_occupancy_along_the_history_flow():
    model = models.create("cv_grid", preset="small")
    assert not list(model.parameters())
    inputs = model.example_inputs(2)
    inputs.history_occupancy.zero_()
    inputs.history_flow.zero_()
    # Input grid 256, output grid its centre 128: input cell (130, 120) is output cell (66, 56).
    inputs.history_occupancy[1, 0, -1, 130, 120] = 1
    inputs.history_flow[1, :, 130, 120] = torch.tensor([2.0, -1.0])  # backward: it came from 2 right, 1 up
    inputs.history_occupancy[1, 1, -1, 10, 10] = 1  # pedestrians are not vehicles: ignored
    out = model(inputs)
    assert out.shape == (2, 8, 4, 128, 128) and torch.isfinite(out).all()
    probability = out[:, :, :2].sigmoid()
    assert (probability[0] < 1e-3).all() and (probability[:, :, 1] < 1e-3).all()
    for k in range(8):
        row, col = 66 + (k + 1), 56 - 2 * (k + 1)
        occupied = (probability[1, k, 0] > 0.5).nonzero().tolist()
        assert occupied == [[row, col]]
        assert out[1, k, 2:, row, col].tolist() == [2.0, -1.0]
        assert out[1, k, 2:].abs().sum() == 3.0  # flow only where the vehicle is
