"""Figures that describe a data set of scenes, for the synthetic world beside real WOMD samples.

Per scene: agents (tracks, and valid now per type). Of the vehicles valid now: the share moving (over
1 m/s), stopped (under 0.5 m/s) and queueing (stopped right behind another slow vehicle). Of the moving
ones, with a future: the share that turn (heading at their last valid future state over 30 degrees
from now) or stop (under 0.5 m/s at some future step) within the 8 s. Per waypoint: vehicle cells of
observed and occluded occupancy, and the share of scenes with any occluded vehicle. Histograms of
vehicle speed and of acceleration (speed change over 0.5 s), as shares of valid states.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ofmpnet.data.scene import (
    CURRENT_STEP,
    STEP_SECONDS,
    TYPE_CYCLIST,
    TYPE_PEDESTRIAN,
    TYPE_VEHICLE,
    Scene,
)
from ofmpnet.errors import ConfigError
from ofmpnet.grids import build_grids, waypoint_key
from ofmpnet.task import TaskConfig

SPEED_BINS = np.arange(0.0, 32.0, 2.0)  # m/s, the last bin open-ended
ACCELERATION_BINS = np.arange(-6.5, 7.0, 1.0)  # m/s^2, centred on whole numbers, both end bins open-ended
_TURN = np.radians(30.0)
_ACCELERATION_STEPS = 5
_GRID_KEYS = (waypoint_key("observed_occupancy"), waypoint_key("occluded_occupancy"))
_BATCH = 8


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


class _Tally:
    """Running sums over scenes."""

    def __init__(self, num_waypoints: int) -> None:
        self.scenes = 0
        self.sums: dict[str, float] = {}
        self.observed_cells = np.zeros(num_waypoints)
        self.occluded_cells = np.zeros(num_waypoints)
        self.speed = np.zeros(len(SPEED_BINS) - 1)
        self.acceleration = np.zeros(len(ACCELERATION_BINS) - 1)

    def add(self, name: str, value: float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(value)


def _scene_counts(scene: Scene, tally: _Tally) -> None:
    real = scene.agent_id >= 0
    now = scene.valid[:, CURRENT_STEP]
    tally.add("tracks", real.sum())
    for name, code in (("vehicles", TYPE_VEHICLE), ("pedestrians", TYPE_PEDESTRIAN), ("cyclists", TYPE_CYCLIST)):
        tally.add(f"{name}_now", (now & (scene.agent_type == code)).sum())
    vehicles = np.flatnonzero(now & (scene.agent_type == TYPE_VEHICLE))
    speed = np.hypot(scene.velocity_x, scene.velocity_y)
    current = speed[vehicles, CURRENT_STEP]
    moving, stopped = current > 1.0, current < 0.5
    tally.add("vehicles_counted", len(vehicles))
    tally.add("moving", moving.sum())
    tally.add("stopped", stopped.sum())
    # Queueing: stopped with another slow vehicle at most 12 m ahead in the same lane.
    x, y, yaw = scene.x[vehicles, CURRENT_STEP], scene.y[vehicles, CURRENT_STEP], scene.bbox_yaw[vehicles, CURRENT_STEP]
    dx, dy = x[None, :] - x[:, None], y[None, :] - y[:, None]
    ahead = dx * np.cos(yaw)[:, None] + dy * np.sin(yaw)[:, None]
    aside = -dx * np.sin(yaw)[:, None] + dy * np.cos(yaw)[:, None]
    behind_slow = (ahead > 0.5) & (ahead < 12.0) & (np.abs(aside) < 1.5) & (current[None, :] < 1.0)
    tally.add("queueing", (stopped & behind_slow.any(1)).sum())
    # Turning and stopping of the moving vehicles that have a future.
    future = scene.valid[:, CURRENT_STEP + 1 :]
    for vehicle in vehicles[moving]:
        steps = np.flatnonzero(future[vehicle]) + CURRENT_STEP + 1
        if not len(steps):
            continue
        turns = abs(_wrap(scene.bbox_yaw[vehicle, steps[-1]] - scene.bbox_yaw[vehicle, CURRENT_STEP])) > _TURN
        stops = speed[vehicle, steps].min() < 0.5
        tally.add("moving_with_future", 1)
        tally.add("turning", turns)
        tally.add("stopping", stops)
        tally.add("turning_or_stopping", turns or stops)
    # Histograms over all valid vehicle states.
    vehicle_rows = scene.agent_type == TYPE_VEHICLE
    vehicle_speed = np.minimum(speed[vehicle_rows][scene.valid[vehicle_rows]], SPEED_BINS[-1] - 1e-3)
    tally.speed += np.histogram(vehicle_speed, bins=SPEED_BINS)[0]
    both = scene.valid[vehicle_rows, _ACCELERATION_STEPS:] & scene.valid[vehicle_rows, :-_ACCELERATION_STEPS]
    change = (
        speed[vehicle_rows, _ACCELERATION_STEPS:] - speed[vehicle_rows, :-_ACCELERATION_STEPS]
    ) / (_ACCELERATION_STEPS * STEP_SECONDS)
    clipped = np.clip(change[both], ACCELERATION_BINS[0] + 1e-3, ACCELERATION_BINS[-1] - 1e-3)
    tally.acceleration += np.histogram(clipped, bins=ACCELERATION_BINS)[0]


def _grid_counts(scenes: list[Scene], config: TaskConfig, tally: _Tally) -> None:
    grids = build_grids(scenes, config, keys=_GRID_KEYS)
    observed = grids[_GRID_KEYS[0]].sum((2, 3, 4)).double().numpy()
    occluded = grids[_GRID_KEYS[1]].sum((2, 3, 4)).double().numpy()
    tally.observed_cells += observed.sum(0)
    tally.occluded_cells += occluded.sum(0)
    tally.add("scenes_with_occluded_vehicles", (occluded.sum(1) > 0).sum())


def scene_statistics(scenes: Iterable[Scene], config: TaskConfig | None = None) -> dict:
    """The figures of the module docstring over `scenes`, as a JSON-ready dict."""
    config = config or TaskConfig()
    tally = _Tally(config.num_waypoints)
    batch: list[Scene] = []
    for scene in scenes:
        tally.scenes += 1
        _scene_counts(scene, tally)
        batch.append(scene)
        if len(batch) == _BATCH:
            _grid_counts(batch, config, tally)
            batch = []
    if batch:
        _grid_counts(batch, config, tally)
    if not tally.scenes:
        raise ConfigError("no scenes to describe")
    sums = tally.sums
    share = lambda name, of: round(sums.get(name, 0.0) / sums[of], 4) if sums.get(of) else None  # noqa: E731
    per_scene = lambda name: round(sums.get(name, 0.0) / tally.scenes, 3)  # noqa: E731
    return {
        "scenes": tally.scenes,
        "agents_per_scene": {
            "tracks": per_scene("tracks"),
            "vehicles_now": per_scene("vehicles_now"),
            "pedestrians_now": per_scene("pedestrians_now"),
            "cyclists_now": per_scene("cyclists_now"),
        },
        "vehicles_now": {
            "moving": share("moving", "vehicles_counted"),
            "stopped": share("stopped", "vehicles_counted"),
            "queueing": share("queueing", "vehicles_counted"),
        },
        "moving_vehicles_within_8s": {
            "counted": int(sums.get("moving_with_future", 0)),
            "turning": share("turning", "moving_with_future"),
            "stopping": share("stopping", "moving_with_future"),
            "turning_or_stopping": share("turning_or_stopping", "moving_with_future"),
        },
        "vehicle_cells_per_waypoint": {
            "observed": np.round(tally.observed_cells / tally.scenes, 1).tolist(),
            "occluded": np.round(tally.occluded_cells / tally.scenes, 1).tolist(),
            "scenes_with_occluded": round(sums.get("scenes_with_occluded_vehicles", 0.0) / tally.scenes, 4),
        },
        "speed_histogram": {
            "bins_m_per_s": SPEED_BINS.tolist(),
            "share": np.round(tally.speed / max(tally.speed.sum(), 1), 4).tolist(),
        },
        "acceleration_histogram": {
            "bins_m_per_s2": ACCELERATION_BINS.tolist(),
            "share": np.round(tally.acceleration / max(tally.acceleration.sum(), 1), 4).tolist(),
        },
    }
