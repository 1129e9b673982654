"""Random scenes of the WOMD schema, for tests and parity checks on data no test has seen.

Not a traffic simulator (that is `ofmpnet.sim`): agents move at random constant-ish velocities, but the
validity patterns are the hard cases for the grids: agents that appear after the current step
(occluded), vanish, drop out for a few steps, padding slots, all three agent types and unrenderable ones.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ofmpnet.data.scene import (
    CURRENT_STEP,
    NUM_STEPS,
    STEP_SECONDS,
    TYPE_CYCLIST,
    TYPE_OTHER,
    TYPE_PEDESTRIAN,
    TYPE_VEHICLE,
    Scene,
)
from ofmpnet.protos import map_pb2, scenario_pb2

# (length, width, height) in meters, and a typical speed in m/s, per type.
_TYPE_SHAPES = {
    TYPE_VEHICLE: ((4.6, 2.0, 1.6), 8.0),
    TYPE_PEDESTRIAN: ((0.7, 0.7, 1.7), 1.3),
    TYPE_CYCLIST: ((1.8, 0.7, 1.7), 4.0),
    TYPE_OTHER: ((1.0, 1.0, 1.0), 0.5),
}


@dataclasses.dataclass(frozen=True)
class _Agents:
    """The agents of a random scene: type [N], (length, width, height) [N, 3], and per step [N, T]
    yaw, velocity and position ([N, T, 2]) and validity."""

    sdc: int
    types: np.ndarray
    shape: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    position: np.ndarray
    valid: np.ndarray


def _random_agents(rng: np.random.Generator, count: int, sdc: int, origin: np.ndarray, extent_m: float) -> _Agents:
    """`count` agents around `origin`, the SDC a vehicle at it: typical sizes and speeds of their type,
    slowly turning, positions a little noisy."""
    steps = np.arange(NUM_STEPS) - CURRENT_STEP
    types = rng.choice([TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER], size=count, p=[0.7, 0.15, 0.1, 0.05])
    types[sdc] = TYPE_VEHICLE
    shape = np.array([_TYPE_SHAPES[t][0] for t in types]) * rng.uniform(0.8, 1.25, size=(count, 1))
    speed = np.array([_TYPE_SHAPES[t][1] for t in types]) * rng.uniform(0.0, 1.6, size=count)
    heading = rng.uniform(-np.pi, np.pi, size=count)
    turn = rng.normal(0, 0.02, size=count)
    yaw = heading[:, None] + turn[:, None] * steps[None, :]
    start = origin + rng.uniform(-extent_m, extent_m, size=(count, 2))
    start[sdc] = origin
    velocity = speed[:, None, None] * np.stack((np.cos(yaw), np.sin(yaw)), axis=-1)
    step = velocity * STEP_SECONDS
    position = start[:, None, :] + np.cumsum(step, axis=1) - step[:, :1] * (CURRENT_STEP + 1)
    position += rng.normal(0, 0.03, size=position.shape)
    return _Agents(sdc, types, shape, yaw, velocity, position, _random_validity(rng, count, sdc))


def _random_validity(rng: np.random.Generator, count: int, sdc: int) -> np.ndarray:
    """bool [N, T]: the SDC always valid, the others mostly, or appearing, vanishing, with gaps, or
    occluded until after the current step."""
    valid = np.ones((count, NUM_STEPS), dtype=bool)
    pattern = rng.choice(
        ["always", "appears", "vanishes", "gaps", "occluded"], size=count, p=[0.45, 0.15, 0.15, 0.15, 0.1]
    )
    for agent in range(count):
        if agent == sdc:
            continue
        if pattern[agent] == "appears":
            valid[agent, : rng.integers(1, NUM_STEPS - 1)] = False
        elif pattern[agent] == "vanishes":
            valid[agent, rng.integers(1, NUM_STEPS) :] = False
        elif pattern[agent] == "gaps":
            valid[agent] = rng.random(NUM_STEPS) > 0.3
        elif pattern[agent] == "occluded":
            valid[agent, : CURRENT_STEP + 1 + rng.integers(0, 60)] = False
    return valid


def _agent_fields(rng: np.random.Generator, agents: _Agents, num_slots: int) -> dict[str, np.ndarray]:
    """The Scene's agent fields, agents in the first slots, padding after; draws elevation, ids and
    which agents to predict."""
    count, valid = len(agents.types), agents.valid
    steps = np.arange(NUM_STEPS) - CURRENT_STEP

    def slots(values: np.ndarray, fill: float, dtype: type = np.float32) -> np.ndarray:
        out = np.full((num_slots,) + values.shape[1:], fill, dtype=dtype)
        out[:count] = values
        return out

    def per_step(values: np.ndarray) -> np.ndarray:
        return slots(np.where(valid, values, -1.0), -1.0)

    agent_valid = slots(valid, False, bool)
    shape, yaw, velocity, position = agents.shape, agents.yaw, agents.velocity, agents.position
    return dict(
        x=per_step(position[..., 0]),
        y=per_step(position[..., 1]),
        z=per_step(np.broadcast_to(rng.normal(0, 1, size=(count, 1)), (count, NUM_STEPS))),
        bbox_yaw=per_step(np.arctan2(np.sin(yaw), np.cos(yaw))),
        length=per_step(np.broadcast_to(shape[:, :1], (count, NUM_STEPS))),
        width=per_step(np.broadcast_to(shape[:, 1:2], (count, NUM_STEPS))),
        height=per_step(np.broadcast_to(shape[:, 2:], (count, NUM_STEPS))),
        velocity_x=per_step(velocity[..., 0]),
        velocity_y=per_step(velocity[..., 1]),
        vel_yaw=per_step(yaw),
        timestamp_micros=np.where(agent_valid, (steps[None, :] + CURRENT_STEP) * 100_000, -1).astype(np.int64),
        valid=agent_valid,
        agent_type=slots(agents.types, -1, np.int64),
        agent_id=slots(rng.permutation(10_000)[:count], -1, np.int64),
        is_sdc=slots(np.arange(count) == agents.sdc, False, bool),
        tracks_to_predict=slots(rng.random(count) < 0.1, False, bool),
    )


def _roadgraph_fields(rng: np.random.Generator, points: np.ndarray, direction: np.ndarray,
                      valid: np.ndarray) -> dict[str, np.ndarray]:
    """The Scene's roadgraph fields of the given samples, with random types and ids."""
    count = len(valid)
    return dict(
        roadgraph_xyz=np.where(valid[:, None], points, -1).astype(np.float32),
        roadgraph_dir=np.where(valid[:, None], direction, 0).astype(np.float32),
        roadgraph_type=np.where(valid, rng.integers(1, 20, count), -1).astype(np.int64),
        roadgraph_id=np.where(valid, rng.integers(0, 500, count), -1).astype(np.int64),
        roadgraph_valid=valid,
    )


def _light_fields(rng: np.random.Generator, valid: np.ndarray, origin: np.ndarray) -> dict[str, np.ndarray]:
    """The Scene's traffic-light fields where `valid` [T, L]: random states, positions near `origin`, ids."""
    return dict(
        traffic_light_state=np.where(valid, rng.integers(0, 9, valid.shape), -1).astype(np.int64),
        traffic_light_valid=valid,
        traffic_light_x=np.where(valid, rng.uniform(-50, 50, valid.shape) + origin[0], -1).astype(np.float32),
        traffic_light_y=np.where(valid, rng.uniform(-50, 50, valid.shape) + origin[1], -1).astype(np.float32),
        traffic_light_z=np.where(valid, 5.0, -1).astype(np.float32),
        traffic_light_id=np.where(valid, rng.integers(0, 500, valid.shape), -1).astype(np.int64),
    )


def random_scene(
    seed: int | np.random.Generator,
    num_slots: int = 128,
    num_agents: int | None = None,
    num_roadgraph_points: int = 20000,
    num_lights: int = 16,
    extent_m: float = 70.0,
) -> Scene:
    """A validated random Scene; `num_agents` of the `num_slots` slots hold agents, the rest padding."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    count = int(num_agents if num_agents is not None else rng.integers(8, num_slots + 1))
    if not 1 <= count <= num_slots:
        raise ValueError(f"num_agents must be in [1, {num_slots}], got {count}")
    origin = rng.uniform(-5000, 5000, size=2)
    sdc = int(rng.integers(count))
    agents = _random_agents(rng, count, sdc, origin, extent_m)
    points = rng.uniform(-extent_m * 1.3, extent_m * 1.3, size=(num_roadgraph_points, 3)) + [*origin, 0.0]
    direction = rng.normal(size=(num_roadgraph_points, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    roadgraph_valid = np.arange(num_roadgraph_points) < rng.integers(0, num_roadgraph_points + 1)
    light_valid = rng.random((NUM_STEPS, num_lights)) > 0.5
    # Keyword arguments are evaluated in order: the helpers' draws follow the scenario id's.
    return Scene(
        scenario_id=f"random{rng.integers(1 << 48):012x}",
        **_agent_fields(rng, agents, num_slots),
        **_roadgraph_fields(rng, points, direction, roadgraph_valid),
        **_light_fields(rng, light_valid, origin),
    ).validate()


def random_scenario(seed: int, num_tracks: int = 160, num_lanes: int = 40) -> scenario_pb2.Scenario:
    """A random `Scenario` proto with `num_tracks` tracks (more than the 128 slots of the motion format),
    lane polylines and traffic-light states, to exercise the Scenario converter's agent selection."""
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, num_slots=num_tracks, num_agents=num_tracks, num_roadgraph_points=8)
    scenario = scenario_pb2.Scenario(
        scenario_id=scene.scenario_id,
        timestamps_seconds=[STEP_SECONDS * step for step in range(NUM_STEPS)],
        current_time_index=CURRENT_STEP,
        sdc_track_index=scene.sdc_index,
    )
    for agent in range(num_tracks):
        track = scenario.tracks.add(id=int(scene.agent_id[agent]), object_type=int(max(scene.agent_type[agent], 0)))
        for step in range(NUM_STEPS):
            state = track.states.add(valid=bool(scene.valid[agent, step]))
            if state.valid:
                state.center_x, state.center_y = float(scene.x[agent, step]), float(scene.y[agent, step])
                state.center_z = float(scene.z[agent, step])
                state.length, state.width = float(scene.length[agent, step]), float(scene.width[agent, step])
                state.height, state.heading = float(scene.height[agent, step]), float(scene.bbox_yaw[agent, step])
                state.velocity_x = float(scene.velocity_x[agent, step])
                state.velocity_y = float(scene.velocity_y[agent, step])
    for agent in rng.choice(num_tracks, size=min(12, num_tracks), replace=False):
        scenario.tracks_to_predict.add(track_index=int(agent), difficulty=int(rng.integers(0, 3)))
    sdc = scene.sdc_index
    centre = np.array([scene.x[sdc, CURRENT_STEP], scene.y[sdc, CURRENT_STEP]], dtype=np.float64)
    lane_ids = rng.permutation(100_000)[:num_lanes]
    for lane_id in lane_ids:
        start = centre + rng.uniform(-80, 80, size=2)
        heading = rng.uniform(-np.pi, np.pi)
        length = rng.uniform(5, 120)
        along = np.arange(0.0, length, 1.0)[:, None] * [np.cos(heading), np.sin(heading)]
        feature = scenario.map_features.add(id=int(lane_id))
        feature.lane.type = int(rng.integers(0, 4))
        for x, y in start + along:
            feature.lane.polyline.add(x=float(x), y=float(y), z=0.0)
    for step in range(NUM_STEPS):
        dynamic = scenario.dynamic_map_states.add()
        for lane_id in lane_ids[: int(rng.integers(0, 20))]:
            dynamic.lane_states.add(
                lane=int(lane_id), state=int(rng.integers(0, 9)),
                stop_point=map_pb2.MapPoint(x=float(centre[0]), y=float(centre[1]), z=0.0),
            )
    return scenario
