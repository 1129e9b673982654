"""WOMD `Scenario` proto -> `Scene`, reproducing Waymo's C++ converter to the motion tf.Example.

The converter is waymo_open_dataset/data_conversion/scenario_conversion.cc (`ScenarioToExample`). Its
rules, as implemented here (scenario step t is scene step t: the converter's last step is 90, so the
current step is 10 = 90 - 80 future steps):

Validation (`ValidateScenarioProto`): timestamps_seconds non-empty, sdc_track_index a valid track index,
every track with one state per timestamp. We also reject what makes the C++ code crash or misbehave: no
state at the current step (fewer than 11 timestamps), a tracks_to_predict index out of range, non-finite
timestamps.

Agents (`AddSdcAndAgentsStateFeatures`):
  * Modeled agents: the tracks_to_predict entries whose track is valid at the current step, at most
    `max_num_modeled_agents` distinct tracks, in tracks_to_predict order; sorted by track id. None at all
    is an error, as in the converter ("No valid modeled agents").
  * Context agents: every other track, in scenario order, sorted by libstdc++'s (unstable) std::sort
    with the converter's comparison: tracks valid at the current step first, nearer to the SDC's
    current (x, y) first (`std::hypot`); then the others, more valid states (over all steps) first.
    Cut or padded to `max_num_agents` slots in all.
  * Per slot: id and type (-1 for padding); is_sdc; tracks_to_predict 1 for modeled agents, 0 for
    context ones; objects_of_interest 1 when the track id is in Scenario.objects_of_interest; difficulty
    from the track's first tracks_to_predict entry, else 0 (-1 for padding).
  * Per step, a state counts only if the track's type is set and the state is valid; otherwise every
    field is -1 and valid 0. x, y, z, length, width, height, heading, velocity are cast to float32;
    vel_yaw = float32(atan2(vy, vx)) in double; timestamp_micros = int64(float32(t_seconds) * 1e6).
    The selection above uses the raw `valid` flags, as the converter does.

Roadgraph (`AddRoadGraphSamples`), at most `max_roadgraph_samples` points, then padding (xyz, dir, id, type
-1, valid 0). Map features are visited in id order (`roadgraph_order="id"`: the order of the released
motion tf.Examples, which mix types) or, as in the converter's current source, by type priority (lanes,
road lines, stop signs, crosswalks, speed bumps, road edges, then the rest in scenario order;
`roadgraph_order="type"`). A feature is skipped once the budget is spent.
  * Lanes, road lines, road edges: resampled every `polyline_sample_spacing` meters, taking the source
    points as `source_polyline_spacing` apart: sample k lies at fractional index k*s/src; linear
    interpolation on the first and last two segments, Catmull-Rom in between; then the last source point
    unless within 0.01 m of the last sample. With s = src = 0.5 (the released data) that is the source
    polyline itself. Stop signs: their one position.
  * Crosswalks, speed bumps, driveways: every polygon edge (the closing one too) sampled at
    max(int(1 + length/polygon_sample_spacing), 2) - 1 equally spaced points from its start, then the
    first vertex again to close the ring.
  * dir of a sample: unit vector to the next sample of the same feature, (0, 0, 0) for the last one.
  * type: lane type 0-3 -> 0-3, road line 0-8 -> 5-13, road edge 0-2 -> 14-16, stop sign 17, crosswalk
    18, speed bump 19, driveway 20. valid 1, id the feature id.

Traffic lights (`AddTrafficLightStateFeatures`): at step t, the first `max_traffic_lights` lane states
of dynamic_map_states[t], in order: stop point x, y, z, state, lane id, valid 1; -1/0 for the remaining
slots and for steps without a dynamic map state. The step's timestamp is that of the scenario, or -1 where
the step has no dynamic map state.

Not published by Waymo, hence assumed: Vec3d's normalization (like Vec2d's: v * (1/|v|), zero stays
zero) and length (sqrt of the squared norm). An empty polygon is skipped (the C++ code reads out of range).
"""

from __future__ import annotations

import dataclasses
import itertools
import operator
from typing import Literal

import numpy as np
from google.protobuf.message import DecodeError

from ofmpnet.data.example import INVALID
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, TYPE_UNSET, Scene, SceneError
from ofmpnet.data.stdsort import std_sort
from ofmpnet.data.womd import (
    CROSSWALK_TYPE,
    DRIVEWAY_TYPE,
    POLYLINE_SUBTYPE_COUNTS,
    POLYLINE_TYPE_OFFSETS,
    SPEED_BUMP_TYPE,
    STOP_SIGN_TYPE,
)
from ofmpnet.errors import ConfigError
from ofmpnet.protos import map_pb2, scenario_pb2

_POLYGON_TYPES = {"crosswalk": CROSSWALK_TYPE, "speed_bump": SPEED_BUMP_TYPE, "driveway": DRIVEWAY_TYPE}
_TYPE_PRIORITY = ("lane", "road_line", "stop_sign", "crosswalk", "speed_bump", "road_edge")
_LAST_POINT_MIN_DISTANCE = 0.01
_XYZ = operator.attrgetter("x", "y", "z")


@dataclasses.dataclass(frozen=True)
class ConversionConfig:
    """Waymo's MotionExampleConversionConfig, set as for the released motion tf.Examples (128 agents, 8
    modeled, 20000 roadgraph samples 0.5 m apart, 16 lights) where the proto's defaults differ.

    The polygon spacing of the released data is not known (our sample has no polygon); 1.0 m is the
    proto's default.
    """

    max_num_agents: int = 128
    max_num_modeled_agents: int = 8
    max_roadgraph_samples: int = 20000
    source_polyline_spacing: float = 0.5
    polyline_sample_spacing: float = 0.5
    polygon_sample_spacing: float = 1.0
    max_traffic_lights: int = 16
    roadgraph_order: Literal["id", "type"] = "id"

    def __post_init__(self) -> None:
        for name in ("max_num_agents", "max_num_modeled_agents", "max_traffic_lights"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_roadgraph_samples < 0:
            raise ConfigError(f"max_roadgraph_samples must be >= 0, got {self.max_roadgraph_samples}")
        if not self.source_polyline_spacing > 0:
            raise ConfigError(f"source_polyline_spacing must be > 0, got {self.source_polyline_spacing}")
        if self.roadgraph_order not in ("id", "type"):
            raise ConfigError(f"roadgraph_order must be 'id' or 'type', got {self.roadgraph_order!r}")


def parse_scenario(payload: bytes) -> scenario_pb2.Scenario:
    """Decodes a serialized Scenario; undecodable bytes raise SceneError."""
    try:
        return scenario_pb2.Scenario.FromString(payload)
    except DecodeError as error:
        raise SceneError(f"not a Scenario proto: {error}") from error


def scenario_to_scene(scenario: scenario_pb2.Scenario | bytes, config: ConversionConfig | None = None) -> Scene:
    """Converts a Scenario (message or serialized) into the validated Scene of its motion tf.Example."""
    if isinstance(scenario, (bytes, bytearray, memoryview)):
        scenario = parse_scenario(bytes(scenario))
    config = config or ConversionConfig()
    scenario_id = scenario.scenario_id
    if not isinstance(scenario_id, str):  # protobuf hands out a proto2 string that is not UTF-8 as bytes
        raise SceneError(f"Scenario.scenario_id is not UTF-8 text: {scenario_id[:40]!r}")
    timestamps = _checked_timestamps(scenario, scenario_id)
    tracks = _TrackArrays(scenario, len(timestamps), scenario_id)
    slots, num_modeled = _agent_slots(scenario, tracks, config, scenario_id)
    scene = Scene(
        scenario_id=scenario_id,
        **_agent_fields(scenario, tracks, slots, num_modeled, timestamps),
        **_roadgraph_fields(scenario, config),
        **_traffic_light_fields(scenario, timestamps, config.max_traffic_lights),
    )
    return scene.validate()


def _micros(seconds: np.ndarray) -> np.ndarray:
    """The converter's timestamp: a float32 number of seconds times 1e6 (in double), truncated."""
    return (seconds.astype(np.float32).astype(np.float64) * 1e6).astype(np.int64)


def _checked_timestamps(scenario: scenario_pb2.Scenario, scenario_id: str) -> np.ndarray:
    timestamps = np.asarray(scenario.timestamps_seconds, dtype=np.float64)
    where = f"scenario {scenario_id!r}"
    if len(timestamps) <= CURRENT_STEP:
        raise SceneError(
            f"{where}: {len(timestamps)} timestamps_seconds, but the current step {CURRENT_STEP} needs "
            f"at least {CURRENT_STEP + 1}"
        )
    if not np.all(np.isfinite(timestamps)) or np.abs(timestamps).max() > 9e12:
        raise SceneError(f"{where}: timestamps_seconds holds non-finite or out-of-range values")
    if not 0 <= scenario.sdc_track_index < len(scenario.tracks):
        raise SceneError(
            f"{where}: sdc_track_index {scenario.sdc_track_index} is not the index of one of its "
            f"{len(scenario.tracks)} tracks"
        )
    for required in scenario.tracks_to_predict:
        if not 0 <= required.track_index < len(scenario.tracks):
            raise SceneError(f"{where}: tracks_to_predict names track index {required.track_index}, out of range")
    return timestamps


class _TrackArrays:
    """Every track's states as float64 [N, T] arrays (the proto's floats convert exactly), ids and types."""

    _FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x", "velocity_y")
    _GET = operator.attrgetter(*_FIELDS, "valid")

    def __init__(self, scenario: scenario_pb2.Scenario, num_steps: int, scenario_id: str):
        rows = []
        for index, track in enumerate(scenario.tracks):
            if len(track.states) != num_steps:
                raise SceneError(
                    f"scenario {scenario_id!r}: track {index} (id {track.id}) has {len(track.states)} states "
                    f"for {num_steps} timestamps"
                )
            rows.append(map(self._GET, track.states))
        # One flat pass over every state's fields: far faster than numpy reading nested lists.
        values = itertools.chain.from_iterable(itertools.chain.from_iterable(rows))
        width = len(self._FIELDS) + 1
        table = np.fromiter(values, dtype=np.float64, count=len(rows) * num_steps * width)
        table = table.reshape(len(rows), num_steps, width)
        self.values = {name: table[:, :, i] for i, name in enumerate(self._FIELDS)}
        self.raw_valid = table[:, :, -1] > 0
        self.ids = np.array([track.id for track in scenario.tracks], dtype=np.int64)
        self.types = np.array([track.object_type for track in scenario.tracks], dtype=np.int64)


def _agent_slots(
    scenario: scenario_pb2.Scenario, tracks: _TrackArrays, config: ConversionConfig, scenario_id: str
) -> tuple[list[int | None], int]:
    """Track index per agent slot (None for padding), and how many of the first slots hold modeled agents."""
    valid_now = tracks.raw_valid[:, CURRENT_STEP]
    modeled: list[int] = []
    for required in scenario.tracks_to_predict:
        index = required.track_index
        if valid_now[index] and len(modeled) < config.max_num_modeled_agents and index not in modeled:
            modeled.append(index)
    if not modeled:
        raise SceneError(
            f"scenario {scenario_id!r}: no tracks_to_predict entry is valid at the current step "
            "(Waymo's converter rejects such scenarios)"
        )
    modeled.sort(key=lambda index: tracks.ids[index])
    sdc = scenario.sdc_track_index
    with np.errstate(invalid="ignore", over="ignore"):
        distance = np.hypot(
            tracks.values["center_x"][:, CURRENT_STEP] - tracks.values["center_x"][sdc, CURRENT_STEP],
            tracks.values["center_y"][:, CURRENT_STEP] - tracks.values["center_y"][sdc, CURRENT_STEP],
        )
    unordered = np.flatnonzero(valid_now & np.isnan(distance))
    if len(unordered):
        # NaN breaks the comparison std::sort needs (undefined behaviour in the converter).
        raise SceneError(
            f"scenario {scenario_id!r}: track {unordered[0]} has no finite distance to the SDC at the current step"
        )
    distance = distance.tolist()
    valid_count = tracks.raw_valid.sum(axis=1).tolist()
    valid_flags = valid_now.tolist()

    def closer(a: int, b: int) -> bool:
        if valid_flags[a] or valid_flags[b]:
            if valid_flags[a] and valid_flags[b]:
                return distance[a] < distance[b]
            return valid_flags[a]
        return valid_count[a] > valid_count[b]

    chosen = set(modeled)
    context = std_sort([index for index in range(len(scenario.tracks)) if index not in chosen], closer)
    slots: list[int | None] = [*modeled, *context]
    slots = slots[: config.max_num_agents]
    return slots + [None] * (config.max_num_agents - len(slots)), len(modeled)


def _agent_fields(
    scenario: scenario_pb2.Scenario,
    tracks: _TrackArrays,
    slots: list[int | None],
    num_modeled: int,
    timestamps: np.ndarray,
) -> dict[str, np.ndarray]:
    num_slots, num_steps = len(slots), min(len(timestamps), NUM_STEPS)
    real = np.array([slot is not None for slot in slots])
    rows = np.array([0 if slot is None else slot for slot in slots], dtype=np.int64)
    # A state counts where the slot holds a track of a set type and the state is valid.
    valid = np.zeros((num_slots, NUM_STEPS), dtype=bool)
    valid[:, :num_steps] = tracks.raw_valid[rows, :num_steps] & (real & (tracks.types[rows] != TYPE_UNSET))[:, None]

    def per_step(values: np.ndarray, dtype: type) -> np.ndarray:
        out: np.ndarray = np.full((num_slots, NUM_STEPS), INVALID, dtype=dtype)
        with np.errstate(over="ignore"):  # beyond float32's range is inf, as in C++; validate() rejects it
            out[:, :num_steps] = values[rows, :num_steps].astype(dtype)
        out[~valid] = INVALID
        return out

    velocity_x = tracks.values["velocity_x"].astype(np.float32).astype(np.float64)
    velocity_y = tracks.values["velocity_y"].astype(np.float32).astype(np.float64)
    fields = {
        name: per_step(tracks.values[source], np.float32)
        for name, source in (
            ("x", "center_x"), ("y", "center_y"), ("z", "center_z"), ("bbox_yaw", "heading"),
            ("length", "length"), ("width", "width"), ("height", "height"),
            ("velocity_x", "velocity_x"), ("velocity_y", "velocity_y"),
        )
    }
    fields["vel_yaw"] = per_step(np.arctan2(velocity_y, velocity_x), np.float32)
    fields["timestamp_micros"] = per_step(np.broadcast_to(_micros(timestamps), tracks.raw_valid.shape), np.int64)
    fields["valid"] = valid

    def per_slot(values: np.ndarray) -> np.ndarray:
        return np.where(real, values[rows], INVALID).astype(np.int64)

    # Per track id of interest, the first track with that id; per track, its first tracks_to_predict entry.
    interesting = np.zeros(len(scenario.tracks), dtype=np.int64)
    first_with_id: dict[int, int] = {}
    for index, track_id in enumerate(tracks.ids.tolist()):
        first_with_id.setdefault(track_id, index)
    for track_id in scenario.objects_of_interest:
        if track_id in first_with_id:
            interesting[first_with_id[track_id]] = 1
    difficulty = np.zeros(len(scenario.tracks), dtype=np.int64)
    for required in reversed(scenario.tracks_to_predict):
        difficulty[required.track_index] = required.difficulty
    return fields | {
        "agent_id": per_slot(tracks.ids),
        "agent_type": per_slot(tracks.types),
        "is_sdc": real & (rows == scenario.sdc_track_index),
        "tracks_to_predict": np.arange(num_slots) < num_modeled,
        "objects_of_interest": per_slot(interesting),
        "difficulty_level": per_slot(difficulty),
    }


def _roadgraph_fields(scenario: scenario_pb2.Scenario, config: ConversionConfig) -> dict[str, np.ndarray]:
    """The roadgraph samples of the map features in `roadgraph_order`, up to the budget: every polyline
    resampled at once (`_sample_polylines`, the converter's floats operation by operation), the polygons and
    stop signs one by one, and the feature that crosses the budget sampled again within what is left of it.
    A feature sampled within a budget at least its own count of samples gives the samples it gives without
    one, so the result is the feature-by-feature converter's."""
    budget = config.max_roadgraph_samples
    spacing = config.polyline_sample_spacing if config.polyline_sample_spacing > 0 else config.source_polyline_spacing
    features = [(feature, feature.WhichOneof("feature_data"))
                for feature in _ordered_features(scenario.map_features, config.roadgraph_order)]
    features = [(feature, kind) for feature, kind in features if kind is not None]
    polylines = [getattr(feature, kind).polyline for feature, kind in features if _is_polyline(kind)]
    # Non-finite or huge coordinates give inf and NaN samples, as in the C++ code.
    with np.errstate(invalid="ignore", over="ignore"):
        resampled = iter(_sample_polylines([line for line in polylines if line], spacing,
                                           config.source_polyline_spacing, budget) if budget else ())
        pieces, ids, types, count = [], [], [], 0
        for feature, kind in features:
            if count >= budget:
                break
            data = getattr(feature, kind)
            if _is_polyline(kind):
                if not data.polyline:
                    continue
                points, sample_type = next(resampled), _polyline_type(kind, data.type)
                if len(points) > budget - count:  # the feature that crosses the budget
                    points = sample_polyline(_points(data.polyline), spacing, config.source_polyline_spacing,
                                             budget - count)
            else:
                sampled = _sample_stop_sign_or_polygon(kind, data, config, budget - count)
                if sampled is None:
                    continue
                points, sample_type = sampled
            pieces.append(points)
            ids.append(feature.id)
            types.append(sample_type)
            count += len(points)
        return _roadgraph_arrays(pieces, ids, types, budget)


def _is_polyline(kind: str) -> bool:
    return kind != "stop_sign" and kind not in _POLYGON_TYPES


def _polyline_type(kind: str, subtype: int) -> int:
    return POLYLINE_TYPE_OFFSETS[kind] + subtype if 0 <= subtype < POLYLINE_SUBTYPE_COUNTS[kind] else INVALID


def _roadgraph_arrays(pieces: list[np.ndarray], ids: list[int], types: list[int], budget: int) -> dict[str, np.ndarray]:
    """The roadgraph fields of the features' samples (float64 [n_i, 3] each, in order, at most `budget` in
    all), padded to `budget`; each sample's direction is to the next of its own feature."""
    xyz = np.full((budget, 3), INVALID, dtype=np.float32)
    direction = np.full((budget, 3), INVALID, dtype=np.float32)
    ids_out = np.full(budget, INVALID, dtype=np.int64)
    types_out = np.full(budget, INVALID, dtype=np.int64)
    counts = np.array([len(piece) for piece in pieces], dtype=np.int64)
    count = int(counts.sum())
    if count:
        samples = np.concatenate(pieces)
        xyz[:count] = samples
        direction[:count] = _segment_directions(samples, counts)
        ids_out[:count] = np.repeat(np.array(ids, dtype=np.int64), counts)
        types_out[:count] = np.repeat(np.array(types, dtype=np.int64), counts)
    return {
        "roadgraph_xyz": xyz,
        "roadgraph_dir": direction,
        "roadgraph_type": types_out,
        "roadgraph_id": ids_out,
        "roadgraph_valid": np.arange(budget) < count,
    }


def _segment_directions(samples: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """`sample_directions` of each feature's run of `samples` (float64 [N, 3], runs of `counts`), at once."""
    out = np.zeros_like(samples)
    delta = samples[1:] - samples[:-1]
    length = np.sqrt(_squared_norm(delta))
    last_of_run = np.zeros(len(samples), dtype=bool)
    last_of_run[np.cumsum(counts) - 1] = True
    moving = (length > 0) & ~last_of_run[:-1]
    out[:-1][moving] = delta[moving] * (1.0 / length[moving])[:, None]
    return out


def _sample_polylines(polylines: list, spacing: float, source_spacing: float, budget: int) -> list[np.ndarray]:
    """`sample_polyline` of each polyline (repeated MapPoints, at least one each) within `budget`, all at once:
    the same float64 operations on every sample, in the same order, so the same samples to the bit. A polyline
    whose samples would run past the budget is cut there (as `sample_polyline` cuts it), to be resampled
    within what is left of the budget by the caller, so that a tiny spacing never sizes arrays past it."""
    if not polylines:
        return []
    n = np.array([len(line) for line in polylines], dtype=np.int64)
    coordinates = itertools.chain.from_iterable(map(_XYZ, itertools.chain.from_iterable(polylines)))
    points = np.fromiter(coordinates, dtype=np.float64, count=3 * int(n.sum())).reshape(-1, 3)
    first_point = np.cumsum(n) - n
    limit = np.minimum((n - 1) * source_spacing / spacing, budget).astype(np.int64) + 2  # at least 2 a polyline
    start = np.cumsum(limit) - limit
    local = np.arange(int(limit.sum()), dtype=np.int64) - np.repeat(start, limit)
    distance = local.astype(np.float64) * spacing
    left = (distance / source_spacing).astype(np.int64)
    size = np.repeat(n, limit)
    # Each polyline's samples stop before the first that reaches its last source point.
    keep = np.minimum.reduceat(np.where(left >= size - 1, local, np.repeat(limit, limit)), start)
    kept = local < np.repeat(keep, limit)
    distance, left, size = distance[kept], left[kept], size[kept]
    index = np.repeat(first_point, keep) + left
    alpha = ((distance - left * source_spacing) / source_spacing)[:, None]
    samples = _interpolate(points, index, alpha, (left < 1) | (left > size - 3))
    # The last source point closes a polyline unless its last sample is within 1 cm of it.
    last = points[first_point + n - 1]
    ends = np.cumsum(keep) - 1
    gap = last - samples[np.maximum(ends, 0)] if len(samples) else np.zeros_like(last)
    closed = (keep == 0) | (_squared_norm(gap) > _LAST_POINT_MIN_DISTANCE * _LAST_POINT_MIN_DISTANCE)
    return [np.concatenate([piece, end[None]]) if close else piece
            for piece, end, close in zip(np.split(samples, np.cumsum(keep)[:-1]), last, closed)]


def _ordered_features(features, order: str) -> list[map_pb2.MapFeature]:
    if order == "id":
        return sorted(features, key=lambda feature: feature.id)
    def rank(feature: map_pb2.MapFeature) -> int:
        kind = feature.WhichOneof("feature_data")
        return _TYPE_PRIORITY.index(kind) if kind in _TYPE_PRIORITY else len(_TYPE_PRIORITY)

    return sorted(features, key=rank)  # stable: scenario order within a type


def _sample_stop_sign_or_polygon(kind: str, data, config: ConversionConfig,
                                 budget: int) -> tuple[np.ndarray, int] | None:
    """The samples (float64 [n, 3], 1 <= n <= budget) and sample type of a stop sign or a polygon (crosswalk,
    speed bump, driveway); None for a polygon without points. Polylines are `_sample_polylines`'."""
    if kind == "stop_sign":
        point = data.position
        return np.array([[point.x, point.y, point.z]]), STOP_SIGN_TYPE
    if not data.polygon:
        return None
    return sample_polygon(_points(data.polygon), config.polygon_sample_spacing, budget), _POLYGON_TYPES[kind]


def _points(points) -> np.ndarray:
    return np.array([(point.x, point.y, point.z) for point in points], dtype=np.float64).reshape(-1, 3)


def sample_polyline(points: np.ndarray, spacing: float, source_spacing: float, budget: int) -> np.ndarray:
    """The converter's resampling of a polyline ([n, 3] float64, n >= 1) into at most `budget` >= 1 points."""
    n = len(points)
    # Sample k sits at distance k * spacing, i.e. between source points left = int(distance / source)
    # and left + 1; the samples stop before the last source point (left >= n - 1).
    limit = min(int((n - 1) * source_spacing / spacing) + 2, budget + 1)
    distance = np.arange(limit, dtype=np.float64) * spacing
    left = (distance / source_spacing).astype(np.int64)
    keep = int(np.argmax(left >= n - 1)) if np.any(left >= n - 1) else limit
    keep = min(keep, budget)
    distance, left = distance[:keep], left[:keep]
    alpha = ((distance - left * source_spacing) / source_spacing)[:, None]
    samples = _interpolate(points, left, alpha, (left < 1) | (left > n - 3))
    if keep < budget:
        last = points[-1]
        if keep == 0 or _squared_norm(last - samples[-1]) > _LAST_POINT_MIN_DISTANCE * _LAST_POINT_MIN_DISTANCE:
            samples = np.concatenate([samples, last[None]])
    return samples


def _interpolate(points: np.ndarray, index: np.ndarray, alpha: np.ndarray, linear: np.ndarray) -> np.ndarray:
    """The converter's samples [k, 3] between source points `index` and `index + 1` at fractions `alpha`
    [k, 1]: linear where `linear` (the first and last segments), else Catmull-Rom over the four points
    around, evaluated in the converter's order of operations."""
    samples = np.empty((len(index), 3), dtype=np.float64)
    p1, p2, a = points[index[linear]], points[index[linear] + 1], alpha[linear]
    samples[linear] = p1 + a * (p2 - p1)
    cubic = ~linear
    i, a = index[cubic], alpha[cubic]
    p0, p1, p2, p3 = points[i - 1], points[i], points[i + 1], points[i + 2]
    ca = 0.5 * (-p0 + 3.0 * p1 - 3.0 * p2 + p3)
    cb = 0.5 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3)
    cc = 0.5 * (-p0 + p2)
    samples[cubic] = p1 + a * (cc + a * (cb + a * ca))
    return samples


def sample_polygon(points: np.ndarray, spacing: float, budget: int) -> np.ndarray:
    """The converter's sampling of a polygon's edges ([n, 3] float64, n >= 1) into at most `budget` >= 1
    points, closed by its first vertex."""
    samples: list[np.ndarray] = []
    count = 0
    edges = [(points[i], points[i + 1]) for i in range(len(points) - 1)] + [(points[-1], points[0])]
    for start, end in edges:
        if count >= budget:
            break
        if spacing <= 0:
            pieces = start[None]
        else:
            ray = end - start
            pieces_wanted = 1 + np.sqrt(_squared_norm(ray)) / spacing
            # static_cast<int> of a value beyond int's range, or of NaN, is INT_MIN on x86: then max(., 2) = 2.
            num = max(int(pieces_wanted) if pieces_wanted < 2**31 else 2, 2)
            steps = np.arange(min(num - 1, budget - count), dtype=np.float64)[:, None]
            pieces = start + (ray * steps) * (1.0 / (num - 1))
        samples.append(pieces)
        count += len(pieces)
    if count < budget:
        samples.append(points[:1])
    return np.concatenate(samples)


def _squared_norm(vectors: np.ndarray) -> np.ndarray:
    return vectors[..., 0] * vectors[..., 0] + vectors[..., 1] * vectors[..., 1] + vectors[..., 2] * vectors[..., 2]


def sample_directions(points: np.ndarray) -> np.ndarray:
    """Unit vector from each sample to the next, (0, 0, 0) for the last and for repeated points."""
    out = np.zeros_like(points)
    delta = points[1:] - points[:-1]
    length = np.sqrt(_squared_norm(delta))
    moving = length > 0
    out[:-1][moving] = delta[moving] * (1.0 / length[moving])[:, None]
    return out


def _traffic_light_fields(
    scenario: scenario_pb2.Scenario, timestamps: np.ndarray, num_lights: int
) -> dict[str, np.ndarray]:
    state = np.full((NUM_STEPS, num_lights), INVALID, dtype=np.int64)
    lane = np.full((NUM_STEPS, num_lights), INVALID, dtype=np.int64)
    stop_point = np.full((NUM_STEPS, num_lights, 3), INVALID, dtype=np.float64)
    valid = np.zeros((NUM_STEPS, num_lights), dtype=bool)
    micros = np.full(NUM_STEPS, INVALID, dtype=np.int64)
    for step, dynamic_state in enumerate(scenario.dynamic_map_states[:NUM_STEPS]):
        # A step beyond the timestamps has time -1 s, hence -1e6 us (as in the converter).
        micros[step] = _micros(timestamps[step : step + 1])[0] if step < len(timestamps) else -1_000_000
        for slot, lane_state in enumerate(dynamic_state.lane_states[:num_lights]):
            point = lane_state.stop_point
            stop_point[step, slot] = (point.x, point.y, point.z)
            state[step, slot] = lane_state.state
            lane[step, slot] = lane_state.lane
            valid[step, slot] = True
    with np.errstate(over="ignore"):
        stop_point = stop_point.astype(np.float32)
    return {
        "traffic_light_state": state,
        "traffic_light_valid": valid,
        "traffic_light_x": stop_point[..., 0],
        "traffic_light_y": stop_point[..., 1],
        "traffic_light_z": stop_point[..., 2],
        "traffic_light_id": lane,
        "traffic_light_timestamp_micros": micros,
    }
