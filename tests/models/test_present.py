"""The present skip and its constant-velocity extrapolation of the present: exact shifts (and flows) for
whole-cell motion, mass kept for sub-cell motion, nothing wrapped around the grid's edges, on a scene
moving at constant velocity what the constant-velocity baseline renders; the skip starts as that
prediction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ofmpnet import models
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, Scene
from ofmpnet.errors import ConfigError
from ofmpnet.extrapolation import constant_velocity_prediction
from ofmpnet.features import FeatureConfig, build_inputs, input_task
from ofmpnet.models.base import crop_to_output
from ofmpnet.models.layers.present import extrapolate

H, W = 32, 40


def _box(top: int, left: int, height: int = 2, width: int = 3) -> torch.Tensor:
    grid = torch.zeros(1, H, W)
    grid[0, top: top + height, left: left + width] = 1
    return grid


def test_whole_cell_motion_shifts_the_box_by_the_interval_times_the_reversed_flow():
    flow = torch.zeros(1, 2, H, W)
    flow[0, 0], flow[0, 1] = -2.0, 1.0  # came from 2 cells left, 1 below: moves right and up
    ahead, moved = extrapolate(_box(20, 5), flow * _box(20, 5), [1, 3])
    assert torch.equal(ahead[0, 0], _box(19, 7)[0])
    assert torch.equal(ahead[0, 1], _box(17, 11)[0])
    assert torch.equal(moved[0, 1, 0], -2.0 * _box(17, 11)[0]) and torch.equal(moved[0, 1, 1], _box(17, 11)[0])


def test_sub_cell_motion_keeps_the_mass_and_splits_the_edges():
    box = _box(10, 10)
    flow = torch.zeros(1, 2, H, W)
    flow[0, 0] = -0.5 * box[0]
    ahead = extrapolate(box, flow, [1])[0][0, 0]
    assert ahead.sum().item() == pytest.approx(box.sum().item())
    assert torch.allclose(ahead[10, 10:14], torch.tensor([0.5, 1.0, 1.0, 0.5]))


def test_mass_leaving_the_grid_is_dropped_not_wrapped():
    box = _box(5, W - 3)
    flow = torch.zeros(1, 2, H, W)
    flow[0, 0] = -4.0 * box[0]  # 4 cells right per interval: off the right edge
    ahead, moved = extrapolate(box, flow, [1, 2])
    assert ahead.sum() == 0 and moved.abs().sum() == 0


def _straight_line_scene(seed: int) -> Scene:
    """A random scene's agents valid now, 15 m apart on a lattice around the origin, at most 3 m/s, each
    on one straight line at its current velocity and heading over the whole history and future: all of
    them stay on the paper's input grid, and no two share a cell now."""
    scene = random_scene(seed, num_agents=12)
    now = slice(CURRENT_STEP, CURRENT_STEP + 1)
    valid = scene.valid[:, CURRENT_STEP]
    lattice = np.cumsum(valid) - 1
    start = {"x": 15.0 * (lattice % 4) - 22.5, "y": 15.0 * (lattice // 4) - 22.5}
    speed = np.hypot(scene.velocity_x[:, now], scene.velocity_y[:, now])
    slow = np.minimum(1.0, 3.0 / np.maximum(speed, 1e-6))
    seconds = (np.arange(NUM_STEPS) - CURRENT_STEP) * 0.1
    fields = {}
    for axis in ("x", "y"):
        velocity = np.repeat(getattr(scene, f"velocity_{axis}")[:, now] * slow, NUM_STEPS, 1).astype(np.float32)
        fields[axis] = (start[axis][:, None] + velocity * seconds).astype(np.float32)
        fields[f"velocity_{axis}"] = velocity
    for name in ("bbox_yaw", "length", "width"):
        fields[name] = np.repeat(getattr(scene, name)[:, now], NUM_STEPS, 1)
    return dataclasses.replace(scene, **fields, valid=np.repeat(valid[:, None], NUM_STEPS, 1))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_scene_at_constant_velocity_extrapolates_as_the_baseline_renders_it(seed):
    """On the input grid the splatted present matches the baseline's boxes: soft IoU above 0.85 at 1 s and
    0.7 at 8 s (the two differ by Waymo's sampling of each box into points, and the flow's rounding grows
    with time); without the flow smoothing, the boxes smear at the later waypoints."""
    scene = _straight_line_scene(seed)
    config = FeatureConfig()
    inputs = build_inputs(scene, config)
    baseline = constant_velocity_prediction(scene, input_task(config))["observed_occupancy"][..., 0]
    assert baseline[0].sum(dim=(1, 2)).min() > 100  # vehicles to compare at every waypoint

    def iou(smoothing: int) -> torch.Tensor:
        present = inputs.history_occupancy[:, 0, -1]
        ahead, _ = extrapolate(present, inputs.history_flow, range(1, 9), smoothing)
        intersection = (ahead * baseline).sum(dim=(0, 2, 3))
        return intersection / (ahead + baseline - ahead * baseline).sum(dim=(0, 2, 3))

    assert iou(9).min() > 0.7, iou(9)
    assert iou(9)[0] > 0.85, iou(9)
    assert iou(1)[-1] < iou(9)[-1] - 0.15, (iou(1), iou(9))


def test_the_skip_starts_as_the_constant_velocity_prediction():
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True)
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(0))
    logits, flow = model.present(inputs)
    config = model.feature_config
    ahead, moved = extrapolate(inputs.history_occupancy[:, 0, -1], inputs.history_flow, range(1, 9))
    assert torch.allclose(logits, 12 * crop_to_output(ahead, config) - 8, atol=1e-5)
    assert torch.equal(flow, crop_to_output(moved, config))
    assert flow.abs().sum() > 0
    with pytest.raises(ConfigError, match="extrapolated_skip feeds the present skip: it needs present_skip=True"):
        models.create("ofmpnet_swin_t", preset="small", extrapolated_skip=True)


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
