"""Synthetic WOMD scenes: a map, its traffic simulated for 9.1 s after a warm-up, seen from the SDC.

Scene `index` of `split` under `seed` is a pure function of those three (and the recipe): its random
numbers come from `numpy.random.SeedSequence(seed, spawn_key=(split, index, attempt))`, and the
simulation of a batch treats its scenes independently, so a scene is the same whichever batch, shard
or process makes it. `attempt` moves on only when a draw has no vehicle fit to be the SDC.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Sequence

import numpy as np

from ofmpnet.data.example import NUM_AGENTS, NUM_ROADGRAPH_SAMPLES, NUM_TRAFFIC_LIGHTS
from ofmpnet.data.scenario import sample_polygon
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, STEP_SECONDS, TYPE_VEHICLE, Scene
from ofmpnet.data.womd import CROSSWALK_TYPE, POLYLINE_TYPE_OFFSETS, SPLITS, STOP_SIGN_TYPE
from ofmpnet.sim import roads
from ofmpnet.sim.agents import Population, Traffic, parked_cars, populate
from ofmpnet.sim.roadmap import Feature, RoadMap
from ofmpnet.sim.traffic import Trajectories, route_polyline, simulate
from ofmpnet.sim.visibility import observed

WARMUP_STEPS = 45
MAX_MODELED_AGENTS = 8
_MAX_ATTEMPTS = 20


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A world recipe: how often each layout is drawn, and how busy the traffic is."""

    layouts: dict[str, float]
    traffic: Traffic = Traffic()


RECIPES: dict[str, Recipe] = {
    "default": Recipe({"four_way": 0.45, "t_junction": 0.3, "straight": 0.1, "curved": 0.15}),
    "junctions": Recipe({"four_way": 0.55, "t_junction": 0.45}),
    "roads": Recipe({"straight": 0.5, "curved": 0.5}),
    "busy": Recipe(
        {"four_way": 0.45, "t_junction": 0.3, "straight": 0.1, "curved": 0.15},
        Traffic(vehicle_rate=(0.2, 0.4), pedestrian_rate=(0.3, 0.8), parked_share=(0.7, 1.0)),
    ),
}


def scenario_id(seed: int, split: str, index: int) -> str:
    """The 16 hex digits naming scene `index` of `split`, as WOMD's ids look."""
    return hashlib.blake2b(f"ofmpnet.sim/{seed}/{split}/{index}".encode(), digest_size=8).hexdigest()


def scene_rng(seed: int, split: str, index: int, attempt: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SPLITS.index(split), index, attempt)))


@dataclasses.dataclass
class World:
    """One scene before it becomes a `Scene`: its map, agents and their simulated motion."""

    scenario_id: str
    split: str
    rng: np.random.Generator
    road_map: RoadMap
    population: Population
    parked_poses: np.ndarray  # [K, 3]
    parked_shapes: np.ndarray  # [K, 3]
    trajectories: Trajectories | None = None


def draw_world(seed: int, split: str, index: int, recipe: Recipe, attempt: int = 0) -> World:
    """The map and agents of a scene, not yet simulated."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {', '.join(SPLITS)}")
    rng = scene_rng(seed, split, index, attempt)
    names = list(recipe.layouts)
    weights = np.array([recipe.layouts[name] for name in names], dtype=np.float64)
    layout = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    road_map = roads.build_map(rng, layout)
    population = populate(rng, road_map, recipe.traffic, WARMUP_STEPS + NUM_STEPS)
    poses, shapes = parked_cars(rng, road_map, recipe.traffic)
    return World(scenario_id(seed, split, index), split, rng, road_map, population, poses, shapes)


def simulate_worlds(worlds: Sequence[World]) -> None:
    """Fills in the trajectories of a batch of worlds."""
    results = simulate([(w.road_map, w.population) for w in worlds], WARMUP_STEPS + NUM_STEPS, WARMUP_STEPS)
    for world, trajectories in zip(worlds, results):
        world.trajectories = trajectories


@dataclasses.dataclass
class Motion:
    """Every agent of a world (simulated ones, then parked cars) at the 91 steps, world frame."""

    kind: np.ndarray  # [A]
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    x: np.ndarray  # [T, A]
    y: np.ndarray
    heading: np.ndarray
    velocity_x: np.ndarray
    velocity_y: np.ndarray
    present: np.ndarray  # bool [T, A]
    route: np.ndarray  # [A], -1 for parked cars


def world_motion(world: World) -> Motion:
    """Poses from positions along the routes: interpolated points and tangents, plus each agent's lateral
    offset; parked cars stand still."""
    road_map, population, traj = world.road_map, world.population, world.trajectories
    used = np.unique(population.route)
    lines = [route_polyline(road_map, r) for r in used]
    sizes = np.array([len(line) for line in lines])
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    points = np.concatenate(lines)
    last = first + sizes - 1
    # Unit segment directions, and at each vertex the mean of the segments either side (one at the ends).
    delta = np.diff(points, axis=0)
    seg = np.hypot(delta[:, 0], delta[:, 1])
    seg[last[:-1]] = 0.0  # no segment from one polyline to the next
    unit = np.concatenate([delta / np.maximum(seg, 1e-12)[:, None], np.zeros((1, 2))])
    before = np.concatenate([unit[:1], unit[:-1]])
    before[first] = unit[first]
    after = unit.copy()
    after[last] = before[last]
    tangents = before + after
    # Arc length along each polyline, polylines laid end to end 1 m apart.
    along = np.concatenate([[0.0], np.cumsum(seg + np.isin(np.arange(len(seg)), last[:-1]))])
    slot = np.searchsorted(used, population.route)
    total = (along[last] - along[first])[slot]
    base = along[first]
    position = base[slot] + np.clip(traj.s, 0.0, total)
    segment = np.searchsorted(along, position, side="right") - 1
    segment = np.clip(segment, first[slot], first[slot] + sizes[slot] - 2)
    frac = (position - along[segment]) / np.maximum(along[segment + 1] - along[segment], 1e-9)

    def lerp(values: np.ndarray) -> np.ndarray:
        return values[segment] + frac * (values[segment + 1] - values[segment])

    tx, ty = lerp(tangents[:, 0]), lerp(tangents[:, 1])
    norm = np.hypot(tx, ty)
    tx, ty = tx / norm, ty / norm
    x = lerp(points[:, 0]) - ty * population.lateral
    y = lerp(points[:, 1]) + tx * population.lateral
    poses, shapes = world.parked_poses, world.parked_shapes
    steps = traj.s.shape[0]
    parked = lambda values: np.broadcast_to(values, (steps, len(values)))  # noqa: E731
    return Motion(
        kind=np.concatenate([population.kind, np.full(len(poses), TYPE_VEHICLE)]),
        length=np.concatenate([population.length, shapes[:, 0]]),
        width=np.concatenate([population.width, shapes[:, 1]]),
        height=np.concatenate([population.height, shapes[:, 2]]),
        x=np.concatenate([x, parked(poses[:, 0])], axis=1),
        y=np.concatenate([y, parked(poses[:, 1])], axis=1),
        heading=np.concatenate([np.arctan2(ty, tx), parked(poses[:, 2])], axis=1),
        velocity_x=np.concatenate([traj.v * tx, np.zeros((steps, len(poses)))], axis=1),
        velocity_y=np.concatenate([traj.v * ty, np.zeros((steps, len(poses)))], axis=1),
        present=np.concatenate([traj.active, np.ones((steps, len(poses)), bool)], axis=1),
        route=np.concatenate([population.route, np.full(len(poses), -1)]),
    )


def _choose_sdc(world: World, motion: Motion) -> int | None:
    """A vehicle on the map all 9.1 s, near the junction now; None if there is none."""
    simulated = len(world.population.route)
    vehicle = np.zeros(len(motion.kind), bool)
    vehicle[:simulated] = motion.kind[:simulated] == TYPE_VEHICLE
    centre = world.road_map.centre
    distance = np.hypot(motion.x[CURRENT_STEP] - centre[0], motion.y[CURRENT_STEP] - centre[1])
    for radius in (45.0, 70.0):
        candidates = np.flatnonzero(vehicle & motion.present.all(0) & (distance < radius))
        if len(candidates):
            controlled = np.array([world.road_map.routes[r].movement >= 0 for r in motion.route[candidates]])
            weights = np.where(controlled, 2.0, 1.0)
            return int(candidates[world.rng.choice(len(candidates), p=weights / weights.sum())])
    return None


def roadgraph(features: list[Feature], z: float) -> dict[str, np.ndarray]:
    """The motion tf.Example roadgraph of map features, as Waymo's converter samples them: features in
    id order, cut at the budget; a polyline 0.5 m apart gives its own points (`roadmap.resample` keeps
    the last step over 0.01 m, as the converter's resampling needs to return them), polygon edges are
    sampled every metre, stop signs are their one point; `dir` points to the next sample of the feature."""
    budget = NUM_ROADGRAPH_SAMPLES
    parts, ids, types = [], [], []
    count = 0
    for feature in sorted(features, key=lambda f: f.id):
        if count >= budget:
            break
        points = feature.points
        if feature.kind == "crosswalk":
            flat = np.concatenate([points, np.full((len(points), 1), z)], axis=1)
            samples, code = sample_polygon(flat, 1.0, budget - count)[:, :2], CROSSWALK_TYPE
        elif feature.kind == "stop_sign":
            samples, code = points[:1], STOP_SIGN_TYPE
        else:
            samples, code = points[: budget - count], POLYLINE_TYPE_OFFSETS[feature.kind] + feature.subtype
        parts.append(samples)
        ids.append(np.full(len(samples), feature.id))
        types.append(np.full(len(samples), code))
        count += len(samples)
    samples = np.concatenate(parts)
    xyz = np.concatenate([samples, np.full((count, 1), z)], axis=1)
    # sample_directions of the converter, on all features at once: the last sample of each has none.
    direction = np.zeros_like(xyz)
    delta = xyz[1:] - xyz[:-1]
    length = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1] + delta[:, 2] * delta[:, 2])
    ids = np.concatenate(ids)
    same = (ids[1:] == ids[:-1]) & (length > 0)
    direction[:-1][same] = delta[same] * (1.0 / length[same])[:, None]

    def padded(values: np.ndarray, dtype: type) -> np.ndarray:
        out = np.full((budget,) + values.shape[1:], -1, dtype=dtype)
        out[:count] = values
        return out

    return {
        "roadgraph_xyz": padded(xyz, np.float32), "roadgraph_dir": padded(direction, np.float32),
        "roadgraph_type": padded(np.concatenate(types), np.int64), "roadgraph_id": padded(ids, np.int64),
        "roadgraph_valid": np.arange(budget) < count,
    }


def micros(steps: np.ndarray) -> np.ndarray:
    """Waymo's converter's timestamps of steps 0.1 s apart: float32 seconds times 1e6, truncated."""
    return ((steps * STEP_SECONDS).astype(np.float32).astype(np.float64) * 1e6).astype(np.int64)


def _lights(world: World) -> dict[str, np.ndarray]:
    """Traffic-light slots: the signalised vehicle movements, at their stop points, per step."""
    road_map = world.road_map
    signals = [i for i, m in enumerate(road_map.movements) if m.control == roads.SIGNAL and not m.pedestrian]
    signals = signals[:NUM_TRAFFIC_LIGHTS]
    shape = (NUM_STEPS, NUM_TRAFFIC_LIGHTS)
    out = {
        "traffic_light_state": np.full(shape, -1, np.int64), "traffic_light_valid": np.zeros(shape, bool),
        "traffic_light_x": np.full(shape, -1, np.float32), "traffic_light_y": np.full(shape, -1, np.float32),
        "traffic_light_z": np.full(shape, -1, np.float32), "traffic_light_id": np.full(shape, -1, np.int64),
    }
    if signals:
        states = road_map.light_states(WARMUP_STEPS + NUM_STEPS)[WARMUP_STEPS:, signals]
        stops = np.array([road_map.paths[road_map.movements[m].path].points[0] for m in signals])
        lanes = [road_map.paths[road_map.movements[m].path].lane_id for m in signals]
        k = len(signals)
        out["traffic_light_state"][:, :k] = states
        out["traffic_light_valid"][:, :k] = True
        out["traffic_light_x"][:, :k] = stops[:, 0]
        out["traffic_light_y"][:, :k] = stops[:, 1]
        out["traffic_light_z"][:, :k] = road_map.z
        out["traffic_light_id"][:, :k] = lanes
    out["traffic_light_timestamp_micros"] = micros(np.arange(NUM_STEPS))
    return out


def _slot_order(valid: np.ndarray, distance: np.ndarray, modeled: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Agents in the converter's slot order: modeled ones by id, then those valid now by distance to the
    SDC, then the rest by number of valid states; at most 128."""
    seen = np.flatnonzero(valid.any(0))
    first = seen[modeled[seen]]
    first = first[np.argsort(ids[first], kind="stable")]
    rest = seen[~modeled[seen]]
    now_rest = rest[valid[CURRENT_STEP, rest]]
    later = rest[~valid[CURRENT_STEP, rest]]
    order = np.concatenate([
        first,
        now_rest[np.argsort(distance[now_rest], kind="stable")],
        later[np.argsort(-valid[:, later].sum(0), kind="stable")],
    ])
    return order[:NUM_AGENTS]


def _tracked(world: World, motion: Motion, viewer: np.ndarray, sdc: int) -> np.ndarray:
    """bool [T, A]: the steps at which the SDC's tracker has each agent (itself always), within a sensor
    range drawn per scene, vehicles and buildings occluding."""
    valid = observed(
        viewer, motion.x, motion.y, motion.heading, motion.length, motion.width, motion.height, motion.present,
        motion.kind == TYPE_VEHICLE, np.array(world.road_map.buildings).reshape(-1, 4, 2),
        float(world.rng.uniform(68, 80)),
    )
    valid[:, sdc] = True
    return valid


def _modeled(rng: np.random.Generator, motion: Motion, valid: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """bool [A]: the agents to predict: valid now and for most of the future, near the SDC, moving ones
    preferred; at most MAX_MODELED_AGENTS."""
    future = valid[CURRENT_STEP + 1 :].mean(0)
    speed = np.hypot(motion.velocity_x[CURRENT_STEP], motion.velocity_y[CURRENT_STEP])
    eligible = np.flatnonzero(valid[CURRENT_STEP] & (future > 0.8) & (distance < 50))
    weights = np.where(speed[eligible] > 1.0, 3.0, 1.0)
    picked = rng.choice(eligible, size=min(MAX_MODELED_AGENTS, len(eligible)), replace=False, p=weights / weights.sum())
    modeled = np.zeros(len(motion.kind), bool)
    modeled[picked] = True
    return modeled


def _record(world: World, motion: Motion, valid: np.ndarray, order: np.ndarray, ids: np.ndarray, sdc: int,
            modeled: np.ndarray) -> Scene:
    """The Scene holding the agents `order` in its slots, their states where `valid` (-1 elsewhere), and
    the world's roadgraph and traffic lights."""
    count = len(order)

    def per_step(values: np.ndarray, dtype: type = np.float32) -> np.ndarray:
        out = np.full((NUM_AGENTS, NUM_STEPS), -1, dtype=dtype)
        out[:count] = np.where(valid[:, order], values[:, order], -1).T
        return out

    def per_agent(values: np.ndarray, fill: int = -1, dtype: type = np.int64) -> np.ndarray:
        out = np.full(NUM_AGENTS, fill, dtype=dtype)
        out[:count] = values[order]
        return out

    steps = np.broadcast_to(np.arange(NUM_STEPS)[:, None], valid.shape)
    velocity_x = motion.velocity_x.astype(np.float32)
    velocity_y = motion.velocity_y.astype(np.float32)
    box = lambda values: np.broadcast_to(values, valid.shape)  # noqa: E731
    slot_valid = np.zeros((NUM_AGENTS, NUM_STEPS), bool)
    slot_valid[:count] = valid[:, order].T
    return Scene(
        scenario_id=world.scenario_id,
        x=per_step(motion.x), y=per_step(motion.y),
        z=per_step(box(world.road_map.z + motion.height / 2)),
        bbox_yaw=per_step(np.arctan2(np.sin(motion.heading), np.cos(motion.heading))),
        length=per_step(box(motion.length)), width=per_step(box(motion.width)), height=per_step(box(motion.height)),
        velocity_x=per_step(velocity_x), velocity_y=per_step(velocity_y),
        vel_yaw=per_step(np.arctan2(velocity_y.astype(np.float64), velocity_x.astype(np.float64))),
        timestamp_micros=per_step(micros(steps), np.int64),
        valid=slot_valid,
        agent_type=per_agent(motion.kind),
        agent_id=per_agent(ids),
        is_sdc=per_agent(np.arange(len(motion.kind)) == sdc, False, bool),
        tracks_to_predict=per_agent(modeled, False, bool),
        **roadgraph(world.road_map.features, world.road_map.z),
        **_lights(world),
        objects_of_interest=per_agent(np.zeros(len(motion.kind), np.int64)),
        difficulty_level=per_agent(np.zeros(len(motion.kind), np.int64)),
    )


def assemble(world: World) -> Scene | None:
    """The Scene a sensor on a chosen SDC records of a simulated world; None if no vehicle can be the SDC."""
    motion = world_motion(world)
    sdc = _choose_sdc(world, motion)
    if sdc is None:
        return None
    rng = world.rng
    viewer = np.stack([motion.x[:, sdc], motion.y[:, sdc]], axis=1)
    valid = _tracked(world, motion, viewer, sdc)
    ids = int(rng.integers(0, 4000)) + rng.permutation(len(motion.kind))
    distance = np.hypot(
        motion.x[CURRENT_STEP] - viewer[CURRENT_STEP, 0], motion.y[CURRENT_STEP] - viewer[CURRENT_STEP, 1]
    )
    modeled = _modeled(rng, motion, valid, distance)
    order = _slot_order(valid, distance, modeled, ids)
    scene = _record(world, motion, valid, order, ids, sdc, modeled).validate()
    return hide_future(scene) if world.split == "testing" else scene


def hide_future(scene: Scene) -> Scene:
    """The scene as WOMD's test split has it: no future states or lights, agents never seen dropped."""
    future = slice(CURRENT_STEP + 1, NUM_STEPS)
    fields = {}
    for name in Scene.AGENT_STEP_FIELDS:
        values = getattr(scene, name).copy()
        values[:, future] = False if name == "valid" else -1
        fields[name] = values
    keep = np.flatnonzero(fields["valid"].any(1))
    slots = np.concatenate([keep, np.flatnonzero(~fields["valid"].any(1))])
    padding = np.arange(len(slots)) >= len(keep)
    for name in Scene.AGENT_STEP_FIELDS:
        fields[name] = fields[name][slots]
    for name in Scene.AGENT_FIELDS + ("objects_of_interest", "difficulty_level"):
        values = getattr(scene, name)[slots].copy()
        values[padding] = False if values.dtype == bool else -1
        fields[name] = values
    lights = {}
    for name in Scene.TRAFFIC_LIGHT_FIELDS:
        values = getattr(scene, name).copy()
        values[future] = False if values.dtype == bool else -1
        lights[name] = values
    light_times = scene.traffic_light_timestamp_micros.copy()
    light_times[future] = -1
    return dataclasses.replace(scene, **fields, **lights, traffic_light_timestamp_micros=light_times).validate()


def generate_worlds(
    seed: int, split: str, indices: Sequence[int], recipe: Recipe, batch_size: int = 16
) -> Iterator[tuple[Scene, World]]:
    """The scenes `indices` of `split` in that order, each with the world it was recorded from,
    simulated `batch_size` at a time."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    indices = list(indices)
    for start in range(0, len(indices), batch_size):
        chunk = indices[start : start + batch_size]
        done: dict[int, tuple[Scene, World]] = {}
        attempts = {index: 0 for index in chunk}
        while len(done) < len(chunk):
            pending = [index for index in chunk if index not in done]
            worlds = [draw_world(seed, split, index, recipe, attempts[index]) for index in pending]
            simulate_worlds(worlds)
            for index, world in zip(pending, worlds):
                scene = assemble(world)
                if scene is not None:
                    done[index] = (scene, world)
                elif attempts[index] + 1 >= _MAX_ATTEMPTS:
                    raise RuntimeError(f"{split} scene {index}: no SDC candidate in {_MAX_ATTEMPTS} draws")
                else:
                    attempts[index] += 1
        yield from (done[index] for index in chunk)


def generate(seed: int, split: str, indices: Sequence[int], recipe: Recipe, batch_size: int = 16) -> Iterator[Scene]:
    """The scenes `indices` of `split`, in that order."""
    return (scene for scene, _ in generate_worlds(seed, split, indices, recipe, batch_size))
