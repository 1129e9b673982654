"""The WOMD motion tf.Example format <-> `Scene`.

The required features are the 56 fixed-length ones of Waymo's `occupancy_flow_data.parse_tf_example`
(128 agent slots, 20000 roadgraph samples, 16 traffic-light slots; 10 past, 1 current, 80 future steps).
A missing one, one of the wrong kind (float/int64/bytes) or of the wrong size is an error naming it, as in
TensorFlow's parser. The optional ones that a Scene holds are read when present and otherwise filled with
the converter's invalid values (-1, valid 0), or left None for the per-agent extras.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from google.protobuf.message import DecodeError

from ofmpnet.data.scene import (
    NUM_FUTURE_STEPS,
    NUM_PAST_STEPS,
    Scene,
    SceneError,
)
from ofmpnet.protos import example_pb2

NUM_AGENTS = 128
NUM_ROADGRAPH_SAMPLES = 20000
NUM_TRAFFIC_LIGHTS = 16
# The converter's value for every field of a padding slot or missing state.
INVALID = -1

FLOAT, INT64, BYTES = "float_list", "int64_list", "bytes_list"
_DTYPES = {FLOAT: np.float32, INT64: np.int64}
# (time span, steps): the motion format splits every per-step feature in three.
SPANS = (("past", NUM_PAST_STEPS), ("current", 1), ("future", NUM_FUTURE_STEPS))


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """One fixed-length feature: its key, kind, shape and whether parse_tf_example requires it."""

    name: str
    kind: str
    shape: tuple[int, ...]
    required: bool

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))


# Per-step agent features; all float but two. `speed` is written (the converter does) but not read,
# as a Scene derives it from the velocity.
_AGENT_STEP_KINDS = {name: FLOAT for name in Scene.AGENT_STEP_FIELDS} | {"timestamp_micros": INT64, "valid": INT64}
# Traffic-light features per step: Scene field -> (feature suffix, kind).
_LIGHT_FEATURES = {
    "traffic_light_state": ("state", INT64),
    "traffic_light_valid": ("valid", INT64),
    "traffic_light_x": ("x", FLOAT),
    "traffic_light_y": ("y", FLOAT),
    "traffic_light_z": ("z", FLOAT),
    "traffic_light_id": ("id", INT64),
}


def _build_specs() -> dict[str, FeatureSpec]:
    specs = [
        FeatureSpec("scenario/id", BYTES, (1,), True),
        FeatureSpec("roadgraph_samples/dir", FLOAT, (NUM_ROADGRAPH_SAMPLES, 3), True),
        FeatureSpec("roadgraph_samples/id", INT64, (NUM_ROADGRAPH_SAMPLES, 1), True),
        FeatureSpec("roadgraph_samples/type", INT64, (NUM_ROADGRAPH_SAMPLES, 1), True),
        FeatureSpec("roadgraph_samples/valid", INT64, (NUM_ROADGRAPH_SAMPLES, 1), True),
        FeatureSpec("roadgraph_samples/xyz", FLOAT, (NUM_ROADGRAPH_SAMPLES, 3), True),
        # Waymo stores agent ids and types as floats.
        FeatureSpec("state/id", FLOAT, (NUM_AGENTS,), True),
        FeatureSpec("state/type", FLOAT, (NUM_AGENTS,), True),
        FeatureSpec("state/is_sdc", INT64, (NUM_AGENTS,), True),
        FeatureSpec("state/tracks_to_predict", INT64, (NUM_AGENTS,), True),
        FeatureSpec("state/objects_of_interest", INT64, (NUM_AGENTS,), False),
        FeatureSpec("state/difficulty_level", INT64, (NUM_AGENTS,), False),
    ]
    for span, steps in SPANS:
        for name, kind in _AGENT_STEP_KINDS.items():
            specs.append(FeatureSpec(f"state/{span}/{name}", kind, (NUM_AGENTS, steps), True))
        specs.append(FeatureSpec(f"state/{span}/speed", FLOAT, (NUM_AGENTS, steps), False))
        for suffix, kind in _LIGHT_FEATURES.values():
            required = span != "future" and suffix != "id"
            shape = (steps, NUM_TRAFFIC_LIGHTS)
            specs.append(FeatureSpec(f"traffic_light_state/{span}/{suffix}", kind, shape, required))
        specs.append(FeatureSpec(f"traffic_light_state/{span}/timestamp_micros", INT64, (steps,), False))
    return {spec.name: spec for spec in specs}


FEATURES: dict[str, FeatureSpec] = _build_specs()
REQUIRED_FEATURES: tuple[str, ...] = tuple(name for name, spec in FEATURES.items() if spec.required)
assert len(REQUIRED_FEATURES) == 56, "parse_tf_example requires 56 features"


def parse_example(payload: bytes) -> example_pb2.Example:
    """Decodes a serialized tf.Example; undecodable bytes raise SceneError."""
    try:
        return example_pb2.Example.FromString(payload)
    except DecodeError as error:
        raise SceneError(f"not a tf.Example: {error}") from error


def example_to_scene(example: example_pb2.Example | bytes) -> Scene:
    """Reads a motion tf.Example (message or serialized) into a validated Scene."""
    if isinstance(example, (bytes, bytearray, memoryview)):
        example = parse_example(bytes(example))
    reader = _FeatureReader(example)

    def agent_steps(name: str) -> np.ndarray:
        return np.concatenate([reader.get(f"state/{span}/{name}") for span, _ in SPANS], axis=1)

    def light_steps(suffix: str, fill: int) -> np.ndarray:
        parts = []
        for span, _ in SPANS:
            spec = FEATURES[f"traffic_light_state/{span}/{suffix}"]
            part = reader.get_optional(spec.name)
            parts.append(np.full(spec.shape, fill, _DTYPES[spec.kind]) if part is None else part)
        return np.concatenate(parts)

    steps = {name: agent_steps(name) for name in Scene.AGENT_STEP_FIELDS}
    steps["valid"] = steps["valid"] > 0
    lights = {field: light_steps(suffix, INVALID) for field, (suffix, _) in _LIGHT_FEATURES.items()}
    lights["traffic_light_valid"] = lights["traffic_light_valid"] > 0  # absent (-1) reads as invalid
    has_light_times = any(reader.has(f"traffic_light_state/{span}/timestamp_micros") for span, _ in SPANS)
    scene = Scene(
        scenario_id=reader.scenario_id(),
        **steps,
        agent_type=reader.get_integers("state/type"),
        agent_id=reader.get_integers("state/id"),
        is_sdc=reader.get("state/is_sdc") > 0,
        tracks_to_predict=reader.get("state/tracks_to_predict") > 0,
        roadgraph_xyz=reader.get("roadgraph_samples/xyz"),
        roadgraph_dir=reader.get("roadgraph_samples/dir"),
        roadgraph_type=reader.get("roadgraph_samples/type")[:, 0],
        roadgraph_id=reader.get("roadgraph_samples/id")[:, 0],
        roadgraph_valid=reader.get("roadgraph_samples/valid")[:, 0] > 0,
        **lights,
        objects_of_interest=reader.get_optional("state/objects_of_interest"),
        difficulty_level=reader.get_optional("state/difficulty_level"),
        traffic_light_timestamp_micros=light_steps("timestamp_micros", INVALID) if has_light_times else None,
    )
    return scene.validate()


class _FeatureReader:
    """Checked access to an Example's features against `FEATURES`."""

    def __init__(self, example: example_pb2.Example):
        self._features = example.features.feature
        missing = [name for name in REQUIRED_FEATURES if name not in self._features]
        if missing:
            raise SceneError(f"not a motion tf.Example: missing required feature(s) {', '.join(map(repr, missing))}")

    def has(self, name: str) -> bool:
        return name in self._features

    def get(self, name: str) -> np.ndarray:
        """A present (e.g. required) feature as an array of its spec's shape."""
        spec = FEATURES[name]
        return np.asarray(self._values(spec), dtype=_DTYPES[spec.kind]).reshape(spec.shape)

    def get_optional(self, name: str) -> np.ndarray | None:
        """Like `get`, but None for an absent feature."""
        return self.get(name) if name in self._features else None

    def get_integers(self, name: str) -> np.ndarray:
        """A float feature that codes integers (ids, types), as int64."""
        values = self.get(name)
        if not np.all(np.isfinite(values) & (values == np.round(values))):
            raise SceneError(f"feature {name!r} holds values that are not whole numbers")
        return values.astype(np.int64)

    def scenario_id(self) -> str:
        (value,) = self._values(FEATURES["scenario/id"])
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError as error:
            raise SceneError(f"feature 'scenario/id' is not UTF-8 text: {value[:40]!r}") from error

    def _values(self, spec: FeatureSpec):
        feature = self._features[spec.name]
        kind = feature.WhichOneof("kind")
        if kind != spec.kind:
            raise SceneError(f"feature {spec.name!r} holds {kind or 'no list'}, expected {spec.kind}")
        values = getattr(feature, kind).value
        if len(values) != spec.size:
            raise SceneError(
                f"feature {spec.name!r} has {len(values)} values, expected {spec.size} (shape {list(spec.shape)})"
            )
        return values


def scene_to_example(scene: Scene) -> example_pb2.Example:
    """The motion tf.Example of a Scene: the 56 required features, the optional ones the Scene holds, and
    `state/*/speed` as the converter computes it (float32 |velocity|, -1 where invalid).

    The Scene must have the motion format's sizes (128 agents, 20000 roadgraph samples, 16 lights).
    Padding agent slots (agent_id < 0) get is_sdc and tracks_to_predict -1, as the converter writes them.
    """
    scene.validate()
    for name, actual, expected in (
        ("agent slots", scene.num_agents, NUM_AGENTS),
        ("roadgraph samples", scene.roadgraph_xyz.shape[0], NUM_ROADGRAPH_SAMPLES),
        ("traffic-light slots", scene.traffic_light_state.shape[1], NUM_TRAFFIC_LIGHTS),
    ):
        if actual != expected:
            raise SceneError(f"scene {scene.scenario_id!r} has {actual} {name}; the motion tf.Example holds {expected}")
    example = example_pb2.Example()
    features = example.features.feature

    def put(name: str, values: np.ndarray) -> None:
        kind = FEATURES[name].kind
        getattr(features[name], kind).value.extend(np.asarray(values, _DTYPES[kind]).ravel().tolist())

    features["scenario/id"].bytes_list.value.append(scene.scenario_id.encode("utf-8"))
    put("roadgraph_samples/xyz", scene.roadgraph_xyz)
    put("roadgraph_samples/dir", scene.roadgraph_dir)
    put("roadgraph_samples/type", scene.roadgraph_type)
    put("roadgraph_samples/id", scene.roadgraph_id)
    put("roadgraph_samples/valid", scene.roadgraph_valid)
    padding = scene.agent_id < 0
    put("state/id", scene.agent_id)
    put("state/type", scene.agent_type)
    put("state/is_sdc", np.where(padding, INVALID, scene.is_sdc))
    put("state/tracks_to_predict", np.where(padding, INVALID, scene.tracks_to_predict))
    for name in ("objects_of_interest", "difficulty_level"):
        if getattr(scene, name) is not None:
            put(f"state/{name}", getattr(scene, name))
    velocity_x, velocity_y = scene.velocity_x.astype(np.float32), scene.velocity_y.astype(np.float32)
    with np.errstate(over="ignore"):  # as in float C++ arithmetic: inf
        speed = np.where(scene.valid, np.sqrt(velocity_x * velocity_x + velocity_y * velocity_y), np.float32(INVALID))
    start = 0
    for span, steps in SPANS:
        window = slice(start, start + steps)
        for name in Scene.AGENT_STEP_FIELDS:
            put(f"state/{span}/{name}", getattr(scene, name)[:, window])
        put(f"state/{span}/speed", speed[:, window])
        for field, (suffix, _) in _LIGHT_FEATURES.items():
            put(f"traffic_light_state/{span}/{suffix}", getattr(scene, field)[window])
        if scene.traffic_light_timestamp_micros is not None:
            put(f"traffic_light_state/{span}/timestamp_micros", scene.traffic_light_timestamp_micros[window])
        start += steps
    return example
