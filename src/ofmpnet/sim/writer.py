"""Writing synthetic data sets laid out as WOMD's: sharded TFRecords and the challenge's id lists.

    OUT/tf_example/<split>/<split>_tfexample.tfrecord-00000-of-00004   (motion tf.Examples)
    OUT/scenario/<split>/<split>.tfrecord-00000-of-00004               (Scenario protos, --format scenario)
    OUT/occupancy_flow_challenge/{validation,testing}_scenario_ids.txt

Shard i of K holds the scenes [i * N // K, (i + 1) * N // K) of its split, so reading the shards in
order gives the same scenes whatever K is, and any number of processes may write them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from ofmpnet.atomic import atomic_path
from ofmpnet.data import TFRecordWriter, scene_to_example
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, Scene
from ofmpnet.data.womd import (
    CHALLENGE_SPLITS,
    RECORD_FORMATS,
    SPLITS,
    scenario_ids_path,
    shard_name,
    split_folder,
)
from ofmpnet.errors import ConfigError, OutputExistsError
from ofmpnet.protos import map_pb2, scenario_pb2
from ofmpnet.signals import quiet_pool, raise_if_stopped
from ofmpnet.sim.roadmap import Feature
from ofmpnet.sim.world import RECIPES, World, generate_worlds, scenario_id

_MPH = 2.2369362920544


def shard_path(out: str | os.PathLike, fmt: str, split: str, shard: int, shards: int) -> Path:
    """Where shard `shard` of `shards` of a split goes, named as in WOMD."""
    return split_folder(out, split, fmt) / shard_name(split, fmt, shard, shards)


def shard_indices(num_scenes: int, shard: int, shards: int) -> range:
    return range(shard * num_scenes // shards, (shard + 1) * num_scenes // shards)


def _point(x: float, y: float, z: float) -> map_pb2.MapPoint:
    return map_pb2.MapPoint(x=x, y=y, z=z)


def _map_feature(feature: Feature, z: float) -> map_pb2.MapFeature:
    message = map_pb2.MapFeature(id=feature.id)
    points = [_point(float(x), float(y), z) for x, y in feature.points]
    if feature.kind == "lane":
        message.lane.type = feature.subtype
        message.lane.speed_limit_mph = feature.speed_limit * _MPH
        message.lane.polyline.extend(points)
        message.lane.entry_lanes.extend(feature.entry_lanes)
        message.lane.exit_lanes.extend(feature.exit_lanes)
    elif feature.kind == "stop_sign":
        message.stop_sign.lane.extend(feature.lanes)
        message.stop_sign.position.CopyFrom(points[0])
    elif feature.kind == "crosswalk":
        message.crosswalk.polygon.extend(points)
    else:
        getattr(message, feature.kind).type = feature.subtype
        getattr(message, feature.kind).polyline.extend(points)
    return message


def scene_to_scenario(scene: Scene, world: World) -> scenario_pb2.Scenario:
    """The Scenario proto of a synthetic scene: its tracks, the world's map features, light states per
    step. Waymo's converter turns it back into the same agents, roadgraph and lights. A testing scene
    has 11 steps, as WOMD's test Scenarios do."""
    num_steps = CURRENT_STEP + 1 if world.split == "testing" else NUM_STEPS
    scenario = scenario_pb2.Scenario(
        scenario_id=scene.scenario_id,
        timestamps_seconds=[step / 10 for step in range(num_steps)],
        current_time_index=CURRENT_STEP,
    )
    slots = [slot for slot in range(scene.num_agents) if scene.agent_id[slot] >= 0]
    columns = ("x", "y", "z", "length", "width", "height", "bbox_yaw", "velocity_x", "velocity_y")
    for track_index, slot in enumerate(slots):
        track = scenario.tracks.add(id=int(scene.agent_id[slot]), object_type=int(scene.agent_type[slot]))
        values = [getattr(scene, name)[slot, :num_steps].tolist() for name in columns]
        for step, valid in enumerate(scene.valid[slot, :num_steps].tolist()):
            if not valid:
                track.states.add(valid=False)
                continue
            x, y, z, length, width, height, heading, vx, vy = (column[step] for column in values)
            track.states.add(center_x=x, center_y=y, center_z=z, length=length, width=width, height=height,
                             heading=heading, velocity_x=vx, velocity_y=vy, valid=True)
        if scene.is_sdc[slot]:
            scenario.sdc_track_index = track_index
        if scene.tracks_to_predict[slot]:
            scenario.tracks_to_predict.add(track_index=track_index, difficulty=0)
    scenario.map_features.extend(_map_feature(feature, world.road_map.z) for feature in world.road_map.features)
    for step in range(num_steps):
        dynamic = scenario.dynamic_map_states.add()
        for light in range(scene.traffic_light_state.shape[1]):
            if scene.traffic_light_valid[step, light]:
                dynamic.lane_states.add(
                    lane=int(scene.traffic_light_id[step, light]),
                    state=int(scene.traffic_light_state[step, light]),
                    stop_point=_point(float(scene.traffic_light_x[step, light]),
                                      float(scene.traffic_light_y[step, light]),
                                      float(scene.traffic_light_z[step, light])),
                )
    return scenario


def _payload(scene: Scene, world: World, fmt: str) -> bytes:
    """The record's bytes; deterministic serialization (map keys sorted) keeps them the same across
    processes, whose hash seeds differ."""
    message = scene_to_example(scene) if fmt == "tf_example" else scene_to_scenario(scene, world)
    return message.SerializeToString(deterministic=True)


def write_shard(task: tuple[str, int, str, int, int, int, str, str, int]) -> tuple[str, int]:
    """Writes one shard; `task` is (out, seed, split, num_scenes, shard, shards, recipe, format, batch size)."""
    out, seed, split, num_scenes, shard, shards, recipe, fmt, batch_size = task
    raise_if_stopped()  # a queued task of a pool that its parent stops: nothing to do
    path = shard_path(out, fmt, split, shard, shards)
    path.parent.mkdir(parents=True, exist_ok=True)
    indices = shard_indices(num_scenes, shard, shards)
    with TFRecordWriter(path) as writer:
        for scene, world in generate_worlds(seed, split, indices, RECIPES[recipe], batch_size):
            raise_if_stopped()  # in a pool that its parent stops: the writer removes the partial shard
            writer.write(_payload(scene, world, fmt))
    return str(path), writer.count


def _run(tasks: list[tuple], workers: int) -> Iterator[tuple[str, int]]:
    """Shard results as they finish, from this process or a pool (stopped on the first error or interrupt:
    its workers leave Ctrl-C to this process, and remove their partial shards as it stops them, scene by
    scene)."""
    if workers == 1:
        yield from map(write_shard, tasks)
        return
    with quiet_pool(min(workers, len(tasks))) as pool:
        yield from pool.imap_unordered(write_shard, tasks)


def _earlier_files(out: str | os.PathLike, split: str, fmt: str, ids: str) -> list[Path]:
    """What a simulation of `split` in `fmt` would replace under `out`: the split's shards in that format,
    and its challenge id list where that lists other scenes (`ids` is the new list). The other format of
    the same data set (same scenes, same list) is no conflict."""
    first = shard_path(out, fmt, split, 0, 1)
    files = sorted(first.parent.glob(first.name.replace("00000-of-00001", "?????-of-?????")))
    id_list = scenario_ids_path(out, split)
    if split in CHALLENGE_SPLITS and id_list.is_file() and id_list.read_text() != ids:
        files.append(id_list)
    return files


def _id_list(seed: int, split: str, num_scenes: int) -> str:
    return "".join(f"{scenario_id(seed, split, i)}\n" for i in range(num_scenes))


def write_dataset(
    out: str | os.PathLike,
    *,
    seed: int,
    num_scenes: int,
    shards: int = 1,
    splits: Sequence[str] = SPLITS,
    recipe: str = "default",
    fmt: str = "tf_example",
    workers: int = 1,
    batch_size: int = 16,
    on_shard: Callable[[str, int], None] | None = None,
    overwrite: bool = False,
) -> dict[str, int]:
    """Writes `num_scenes` scenes of each split in `shards` shards (with `workers` processes) and the
    challenge id lists; returns the scene count per split. `on_shard(path, count)` reports progress.

    A split that `out` already holds (shards of this format, or an id list of other scenes) is refused, so
    that two data sets never mix; `overwrite` removes those files first, and nothing else."""
    if num_scenes < 1 or shards < 1 or workers < 1:
        raise ConfigError(f"scenes, shards and workers must be >= 1, got {num_scenes}, {shards}, {workers}")
    if shards > num_scenes:
        raise ConfigError(f"{shards} shards for {num_scenes} scenes per split would leave shards empty")
    unknown = [name for name in splits if name not in SPLITS]
    if unknown or not splits:
        raise ConfigError(f"unknown or no splits {unknown}; choose from {', '.join(SPLITS)}")
    if recipe not in RECIPES:
        raise ConfigError(f"unknown recipe {recipe!r}; choose from {', '.join(RECIPES)}")
    if fmt not in RECORD_FORMATS:
        raise ConfigError(f"unknown format {fmt!r}; choose from {', '.join(RECORD_FORMATS)}")
    earlier = [path for split in splits for path in _earlier_files(out, split, fmt, _id_list(seed, split, num_scenes))]
    if earlier and not overwrite:
        shown = ", ".join(str(path) for path in earlier[:2]) + (f" and {len(earlier) - 2} more" * (len(earlier) > 2))
        raise OutputExistsError(f"{out} already holds a data set of these splits ({shown}): give an empty --out, "
                                f"or --overwrite to replace those files")
    for path in earlier:
        path.unlink()
    tasks = [(os.fspath(out), seed, split, num_scenes, shard, shards, recipe, fmt, batch_size)
             for split in splits for shard in range(shards)]
    counts = dict.fromkeys(splits, 0)
    for path, count in _run(tasks, workers):
        counts[Path(path).parent.name] += count
        if on_shard:
            on_shard(path, count)
    for split in splits:
        if split in CHALLENGE_SPLITS:
            with atomic_path(scenario_ids_path(out, split)) as temp:
                temp.write_text(_id_list(seed, split, num_scenes))
    return counts
