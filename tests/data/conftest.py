"""Builders of synthetic Scenes and Scenarios for the data-layer tests (session fixtures returning functions),
and the real motion tf.Example's payload."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from ofmpnet.data import Scene, TFRecordReader
from ofmpnet.data.scene import NUM_STEPS
from ofmpnet.protos import scenario_pb2


def build_scene(
    seed: int = 0, *, num_agents: int = 128, num_points: int = 20000, num_lights: int = 16, num_real: int = 100
) -> Scene:
    """A random but valid Scene in the motion tf.Example's sizes: `num_real` agents then padding, SDC in slot 3."""
    rng = np.random.default_rng(seed)
    real = np.arange(num_agents) < num_real
    valid = (rng.random((num_agents, NUM_STEPS)) < 0.8) & real[:, None]
    valid[3, :] = True

    def steps(low: float, high: float) -> np.ndarray:
        return np.where(valid, rng.uniform(low, high, (num_agents, NUM_STEPS)), -1).astype(np.float32)

    point_valid = np.arange(num_points) < num_points * 3 // 4
    light_valid = rng.random((NUM_STEPS, num_lights)) < 0.5
    return Scene(
        scenario_id=f"synthetic-{seed}",
        x=steps(-500, 500), y=steps(-500, 500), z=steps(-50, 50), bbox_yaw=steps(-3.1, 3.1),
        length=steps(0.5, 10), width=steps(0.5, 3), height=steps(0.5, 4),
        velocity_x=steps(-20, 20), velocity_y=steps(-20, 20), vel_yaw=steps(-3.1, 3.1),
        timestamp_micros=np.where(valid, np.arange(NUM_STEPS) * 100_000, -1).astype(np.int64),
        valid=valid,
        agent_type=np.where(real, rng.integers(1, 5, num_agents), -1).astype(np.int64),
        agent_id=np.where(real, np.arange(num_agents) * 7 + 1, -1).astype(np.int64),
        is_sdc=np.arange(num_agents) == 3,
        tracks_to_predict=real & (np.arange(num_agents) < 5),
        roadgraph_xyz=np.where(point_valid[:, None], rng.uniform(-500, 500, (num_points, 3)), -1).astype(np.float32),
        roadgraph_dir=np.where(point_valid[:, None], rng.uniform(-1, 1, (num_points, 3)), -1).astype(np.float32),
        roadgraph_type=np.where(point_valid, rng.integers(0, 21, num_points), -1).astype(np.int64),
        roadgraph_id=np.where(point_valid, np.arange(num_points) // 50, -1).astype(np.int64),
        roadgraph_valid=point_valid,
        traffic_light_state=np.where(light_valid, rng.integers(0, 9, (NUM_STEPS, num_lights)), -1).astype(np.int64),
        traffic_light_valid=light_valid,
        traffic_light_x=np.where(light_valid, rng.uniform(-500, 500, (NUM_STEPS, num_lights)), -1).astype(np.float32),
        traffic_light_y=np.where(light_valid, rng.uniform(-500, 500, (NUM_STEPS, num_lights)), -1).astype(np.float32),
        traffic_light_z=np.where(light_valid, rng.uniform(-50, 50, (NUM_STEPS, num_lights)), -1).astype(np.float32),
        traffic_light_id=np.where(light_valid, rng.integers(0, 400, (NUM_STEPS, num_lights)), -1).astype(np.int64),
        objects_of_interest=np.where(real, rng.integers(0, 2, num_agents), -1).astype(np.int64),
        difficulty_level=np.where(real, rng.integers(0, 3, num_agents), -1).astype(np.int64),
        traffic_light_timestamp_micros=np.arange(NUM_STEPS, dtype=np.int64) * 100_000,
    )


def build_scenario(
    positions: list[tuple[float, float]] | None = None,
    *,
    num_steps: int = NUM_STEPS,
    sdc: int = 0,
    predict: tuple[int, ...] = (1,),
    valid_now: list[bool] | None = None,
    ids: list[int] | None = None,
) -> scenario_pb2.Scenario:
    """A Scenario with one track per position (a vehicle at that (x, y) at every step, moving along x),
    valid everywhere unless `valid_now` marks it invalid at the current step; ids default to 100 + index."""
    positions = positions if positions is not None else [(0.0, 0.0), (10.0, 0.0), (5.0, 5.0)]
    scenario = scenario_pb2.Scenario(scenario_id="synthetic", sdc_track_index=sdc, current_time_index=10)
    scenario.timestamps_seconds.extend(0.1 * step for step in range(num_steps))
    for index, (x, y) in enumerate(positions):
        track = scenario.tracks.add(id=ids[index] if ids else 100 + index, object_type=scenario_pb2.Track.TYPE_VEHICLE)
        for step in range(num_steps):
            track.states.add(
                center_x=x + step, center_y=y, center_z=1.0, length=4.5, width=2.0, height=1.5, heading=0.1,
                velocity_x=10.0, velocity_y=0.5, valid=not (valid_now and step == 10 and not valid_now[index]),
            )
    for index in predict:
        scenario.tracks_to_predict.add(track_index=index, difficulty=1)
    return scenario


@pytest.fixture(scope="session")
def make_scene() -> Callable[..., Scene]:
    return build_scene


@pytest.fixture(scope="session")
def make_scenario() -> Callable[..., scenario_pb2.Scenario]:
    return build_scenario


@pytest.fixture(scope="module")
def real_payload(womd_dir) -> bytes:
    """The serialized tf.Example of ../shared's one real motion record."""
    (record,) = TFRecordReader(womd_dir / "motion_data_one_example.tfrecord")
    return record.data
