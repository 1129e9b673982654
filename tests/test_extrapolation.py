"""The constant-velocity baseline: rendered like the truth, perfect on constant-velocity motion."""

from __future__ import annotations

import numpy as np
import torch

from ofmpnet.data.scene import CURRENT_STEP
from ofmpnet.extrapolation import constant_velocity_prediction, extrapolate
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
