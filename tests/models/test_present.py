"""The present skip: the constant-velocity prediction in the model inputs is the baseline's, cell for cell, and
its spread over speeds their mean; its flow spreads to the free cells near its boxes and no farther; the skip
starts as that prediction."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ofmpnet import models
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.errors import ConfigError
from ofmpnet.extrapolation import constant_velocity_prediction, speed_spread_occupancy
from ofmpnet.features import build_inputs
from ofmpnet.models.base import small_feature_config
from ofmpnet.models.layers.present import FLOW_SPREAD_CELLS, spread_flow

H, W = 32, 40


def _box(top: int, left: int, height: int = 2, width: int = 3) -> torch.Tensor:
    grid = torch.zeros(1, H, W)
    grid[0, top: top + height, left: left + width] = 1
    return grid


def test_a_box_flow_spreads_to_its_neighbourhood_and_no_farther():
    box = _box(10, 10)
    flow = torch.tensor([3.0, -1.5]).view(1, 2, 1, 1) * box[:, None]
    spread = spread_flow(flow, box, 4)
    reach = torch.zeros(1, H, W)
    reach[0, 6:16, 6:17] = 1  # the box widened by 4 cells on every side
    assert torch.equal(spread, torch.tensor([3.0, -1.5]).view(1, 2, 1, 1) * reach[:, None])
    assert torch.equal(spread_flow(flow, box, 0), flow)


def test_between_two_boxes_a_free_cell_takes_the_mean_of_the_nearer_flows():
    left, right = _box(10, 4, 1, 1), _box(10, 8, 1, 1)
    flow = (torch.tensor([2.0, 0.0]).view(1, 2, 1, 1) * left[:, None]
            + torch.tensor([0.0, 4.0]).view(1, 2, 1, 1) * right[:, None])
    spread = spread_flow(flow, left + right, 3)
    assert spread[0, :, 10, 5].tolist() == [2.0, 0.0]  # one cell from the left box, three from the right
    assert spread[0, :, 10, 6].tolist() == [1.0, 2.0]  # two from each
    assert spread[0, :, 10, 7].tolist() == [0.0, 4.0]


def test_the_inputs_carry_the_constant_velocity_prediction_of_the_output_grid():
    config = small_feature_config()
    scene = random_scene(3, num_agents=24)
    inputs = build_inputs(scene, config)
    baseline = constant_velocity_prediction(scene, config.task)
    assert inputs.constant_velocity.shape == (1, 8, 4, 128, 128) and inputs.constant_velocity.is_contiguous()
    assert torch.equal(inputs.constant_velocity[:, :, 0], baseline["observed_occupancy"][..., 0])
    assert torch.equal(inputs.constant_velocity[:, :, 1:3], baseline["flow"].permute(0, 1, 4, 2, 3))
    assert inputs.constant_velocity[:, :, 0].sum() > 0
    occupancy, flow = inputs.constant_velocity_parts()
    assert torch.equal(occupancy, inputs.constant_velocity[:, :, 0])
    assert torch.equal(flow, inputs.constant_velocity[:, :, 1:3])
    assert torch.equal(inputs.speed_spread(), occupancy)  # speed_factors (1.0,): the occupancy itself


def test_the_speed_spread_is_the_mean_occupancy_over_the_speed_factors(sim_worlds):
    scenes = [scene for scene, _ in sim_worlds[:3]]
    config = dataclasses.replace(small_feature_config(), speed_factors=(0.5, 1.0, 1.5))
    spread = build_inputs(scenes, config).speed_spread()
    one = {factor: speed_spread_occupancy(scenes, (factor,), config.task)[..., 0] for factor in (0.5, 1.0, 1.5)}
    torch.testing.assert_close(spread, (one[0.5] + one[1.0] + one[1.5]) / 3)
    assert torch.equal(one[1.0], constant_velocity_prediction(scenes, config.task)["observed_occupancy"][..., 0])
    assert not torch.equal(one[0.5], one[1.0]) and not torch.equal(one[1.5], one[1.0])
    assert spread.unique().tolist() == pytest.approx([0.0, 1 / 3, 2 / 3, 1.0])
    # At factor 0 every vehicle stands where it is now: every waypoint shows the same boxes.
    standing = speed_spread_occupancy(scenes, (0.0,), config.task)
    assert torch.equal(standing, standing[:, :1].expand_as(standing)) and standing.sum() > 0
    # Following the lanes, on simulated traffic: the inputs hold follow_lanes' occupancy, and its spread.
    lanes = build_inputs(scenes, dataclasses.replace(config, follow_lanes=True))
    followed = constant_velocity_prediction(scenes, config.task, lanes=True)["observed_occupancy"][..., 0]
    assert torch.equal(lanes.constant_velocity[:, :, 0], followed)
    assert not torch.equal(followed, one[1.0])
    torch.testing.assert_close(lanes.speed_spread(), speed_spread_occupancy(scenes, (0.5, 1.0, 1.5), config.task,
                                                                             lanes=True)[..., 0])
    assert not torch.equal(lanes.speed_spread(), spread)
    for factors in ((), (-0.5,), (float("nan"),)):
        with pytest.raises(ValueError, match="speed factors must be one or more finite numbers of 0 or more"):
            speed_spread_occupancy(scenes, factors, config.task)


def test_the_speed_spread_enters_the_skip_at_zero_and_learns():
    plain = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True)
    spread = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                           speed_factors=[0.7, 1.0, 1.3])
    assert spread.feature_config.speed_factors == (0.7, 1.0, 1.3) and plain.feature_config.speed_factors == (1.0,)
    inputs = spread.example_inputs(2, generator=torch.Generator().manual_seed(0))
    inputs.constant_velocity[:, :, 3] = torch.rand(inputs.constant_velocity[:, :, 3].shape)
    logits, _ = spread.present(inputs)
    torch.testing.assert_close(logits, plain.present(inputs)[0])  # the same start
    logits.square().sum().backward()
    assert (spread.present.logits.weight.grad[:, -8:] != 0).any()  # the spread's weights learn
    with pytest.raises(ConfigError, match="follow_lanes and speed_factors shape the extrapolation"):
        models.create("ofmpnet_swin_t", preset="small", present_skip=True, speed_factors=[0.5, 1.0])
    with pytest.raises(ConfigError, match="speed_factors must be one or more finite numbers of 0 or more"):
        models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                      speed_factors=[-1.0])


def test_the_skip_starts_as_the_constant_velocity_prediction():
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True)
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(0))
    logits, flow = model.present(inputs)
    occupancy = inputs.constant_velocity[:, :, 0]
    assert torch.allclose(logits, 12 * occupancy - 8, atol=1e-5)
    assert torch.equal(flow, spread_flow(inputs.constant_velocity[:, :, 1:3], occupancy, FLOW_SPREAD_CELLS))
    assert flow.abs().sum() > inputs.constant_velocity[:, :, 1:3].abs().sum()  # spread beyond the boxes
    with pytest.raises(ConfigError, match="extrapolated_skip feeds the present skip: it needs present_skip=True"):
        models.create("ofmpnet_swin_t", preset="small", extrapolated_skip=True)


def test_the_spread_distance_is_a_model_option():
    model = models.create(
        "ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True, flow_spread_cells=2
    )
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    _, flow = model.present(inputs)
    occupancy = inputs.constant_velocity[:, :, 0]
    assert torch.equal(flow, spread_flow(inputs.constant_velocity[:, :, 1:3], occupancy, 2))
    assert not torch.equal(flow, spread_flow(inputs.constant_velocity[:, :, 1:3], occupancy, FLOW_SPREAD_CELLS))
    with pytest.raises(ConfigError, match="flow_spread_cells must be 0 or more, not -1"):
        models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                      flow_spread_cells=-1)
    with pytest.raises(ConfigError, match="flow_spread_cells spreads the flow that extrapolated_skip adds"):
        models.create("ofmpnet_swin_t", preset="small", present_skip=True, flow_spread_cells=2)


def test_the_lane_prior_starts_as_cv_lanes_and_its_speeds_get_gradients():
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                          lane_flow_prior=True)
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(0))
    inputs.constant_velocity[:, :, :, 60:] = 0  # no boxes in the lower half: the lanes' flow fills it
    _, flow = model.present(inputs)
    expected = models.create("cv_lanes", preset="small")(inputs)[:, :, 2:]
    assert torch.allclose(flow, expected) and (flow[..., 100:, :] != 0).any()
    flow[..., 100:, :].square().sum().backward()
    assert (model.present.lane_speed.grad != 0).all()
    with pytest.raises(ConfigError, match="lane_flow_prior fills the cells that extrapolated_skip's flow"):
        models.create("ofmpnet_swin_t", preset="small", present_skip=True, lane_flow_prior=True)


def test_the_extrapolated_variant_passes_every_model_check(check_model):
    torch.manual_seed(0)
    check_model(models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True))


def test_the_extrapolated_variant_runs_under_bf16_autocast():
    """Under bf16 autocast the output is finite, and float32 (the float32 extrapolated flow promotes it)."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True)
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(0))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        output = model(inputs)
    assert output.dtype == torch.float32 and torch.isfinite(output).all()
