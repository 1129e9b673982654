"""Predictions that need no training, in the form a model's take: the floor every learned model must beat.

`constant_velocity_prediction` moves every agent valid at the current step on at its current velocity
and heading, and renders that future into the waypoint grids exactly as the ground truth is rendered
(`ofmpnet.grids.build_grids`): its occupancy is the predicted observed occupancy (probability 0 or 1),
its backward flow the predicted flow. Agents not seen at all in the history cannot be extrapolated, so
the occluded prediction is zero. The result plugs into `ofmpnet.metrics.compute_metrics` as `pred`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, STEP_SECONDS, Scene
from ofmpnet.grids import build_grids, waypoint_key
from ofmpnet.task import TaskConfig

_KEYS = (waypoint_key("observed_occupancy"), waypoint_key("flow"))


def extrapolate(scene: Scene) -> Scene:
    """The scene with its future replaced: agents valid now keep their current velocity, heading and size;
    all other agents have no future state. The history is unchanged."""
    now = scene.valid[:, CURRENT_STEP]
    future = slice(CURRENT_STEP + 1, NUM_STEPS)
    seconds = (np.arange(CURRENT_STEP + 1, NUM_STEPS) - CURRENT_STEP) * STEP_SECONDS
    fields = {}
    for name in ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y"):
        values = getattr(scene, name).copy()
        current = values[:, CURRENT_STEP : CURRENT_STEP + 1].astype(np.float64)
        if name in ("x", "y"):
            velocity = getattr(scene, f"velocity_{name}")[:, CURRENT_STEP : CURRENT_STEP + 1].astype(np.float64)
            current = current + velocity * seconds
        values[:, future] = np.where(now[:, None], current, -1)
        fields[name] = values
    valid = scene.valid.copy()
    valid[:, future] = now[:, None]
    return dataclasses.replace(scene, **fields, valid=valid)


def constant_velocity_prediction(
    scenes: Scene | Sequence[Scene], config: TaskConfig | None = None, device: torch.device | str | None = None
) -> dict[str, torch.Tensor]:
    """Predicted vehicle grids of the constant-velocity extrapolation: observed_occupancy and
    occluded_occupancy [B, K, H, W, 1] and flow [B, K, H, W, 2], float32."""
    config = config or TaskConfig()
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    grids = build_grids([extrapolate(scene) for scene in scenes], config, keys=_KEYS, device=device)
    observed = grids[waypoint_key("observed_occupancy")].to(torch.float32)
    return {
        "observed_occupancy": observed,
        "occluded_occupancy": torch.zeros_like(observed),
        "flow": grids[waypoint_key("flow")].clone(),
    }
