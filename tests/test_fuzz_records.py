"""Fuzzing the whole input path: real WOMD records of both formats, damaged in their bytes or their structure
and re-framed with a valid CRC (so that the parsers proper see the damage), go through `read_scenes`,
`build_grids(keys=TRAINING_KEYS)` and `build_sample`. Each ends in finite grids and samples or an
OfmpnetError naming the file; anything else (another exception, a NaN or inf in a tensor) fails. Scenes moved
anywhere within Scene.validate's bounds must grid finitely too. `pytest -s` prints how the cases ended."""

from __future__ import annotations

import copy
import dataclasses
import math
import tempfile
from pathlib import Path

import pytest
import torch
from fuzzing import FuzzOutcomes, byte_flips
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet.data import Scene, TFRecordReader, read_scenes
from ofmpnet.data.scene import MAX_ABS_ANGLE_RAD, MAX_ABS_POSITION_M, MAX_ABS_SPEED_M_S, MAX_SIZE_M
from ofmpnet.data.tfrecord import frame_record
from ofmpnet.errors import OfmpnetError
from ofmpnet.grids import TRAINING_KEYS, build_grids
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.protos import example_pb2, scenario_pb2
from ofmpnet.samples import build_sample
from ofmpnet.task import TaskConfig

pytestmark = pytest.mark.usefixtures("one_thread")

TASK = TaskConfig()
FEATURES = FeatureConfig(task=TASK, input_height_cells=256, input_width_cells=256)
FORMATS = ("example", "scenario")

# Values at and beyond what Scene.validate admits, and what a float32 or int64 field can hold at its edges.
HOSTILE_FLOATS = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -3.4e38, 1e6, -1e6, 1.0000001e6, 1e3, -1e3, 1001.0,
                     0.0, -0.0, -1.0, 5e-324, 1e-38]),
    st.floats(width=32),
)
HOSTILE_INTS = st.one_of(st.sampled_from([-1, 0, 1, 2**31, -(2**31) - 1, 2**63 - 1, -(2**63)]), st.integers(-5, 300))
HOSTILE_INT32S = st.one_of(st.sampled_from([-1, 0, 1, 2**31 - 1, -(2**31)]), st.integers(-5, 300))



class RealRecords(dict):
    """The payload of each format's real record, keyed by format; its repr stays short in hypothesis' reports."""

    def __repr__(self) -> str:
        return f"RealRecords({', '.join(f'{kind}: {len(payload)} bytes' for kind, payload in self.items())})"


@pytest.fixture(scope="module")
def real_records(womd_dir) -> RealRecords:
    payloads = RealRecords()
    for kind in FORMATS:
        with TFRecordReader(womd_dir / f"motion_data_one_{kind}.tfrecord") as reader:
            payloads[kind] = next(reader).data
    return payloads



def read_grid_and_build(payloads: list[bytes], outcomes: FuzzOutcomes, test: str) -> None:
    """Frames the payloads into one file and takes them through reading, grids and samples."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "fuzzed.tfrecord"
        path.write_bytes(b"".join(frame_record(payload) for payload in payloads))
        try:
            scenes = list(read_scenes(path))
        except OfmpnetError as error:
            assert str(path) in str(error), f"the error does not name the file: {error}"
            outcomes.count(test, "clear errors")
            return
    for scene in scenes:
        grid_and_build(scene)
    outcomes.count(test, "built")


def grid_and_build(scene: Scene) -> None:
    """Builds the training grids and the sample of `scene` and checks that every float in them is finite."""
    grids = build_grids(scene, TASK, keys=TRAINING_KEYS)
    for key in grids.keys():
        assert torch.isfinite(grids[key].float()).all(), f"{key} is not finite"
    sample = build_sample(scene, FEATURES)
    for part in (sample.inputs, sample.targets):
        for field in dataclasses.fields(part):
            tensor = getattr(part, field.name)
            if tensor is None:  # the other classes' targets, of a sample built for the vehicles alone
                continue
            assert not tensor.is_floating_point() or torch.isfinite(tensor).all(), f"{field.name} is not finite"


def byte_mutations(payload: bytes, other: bytes) -> st.SearchStrategy[bytes]:
    """`payload` with bytes flipped, inserted or removed, its tail cut, or a piece of `other` spliced in."""
    size = len(payload)
    at = st.integers(0, size)

    return st.one_of(
        byte_flips(payload),
        at.map(lambda n: payload[:n]),
        st.tuples(at, st.integers(1, 64)).map(lambda t: payload[: t[0]] + payload[t[0] + t[1]:]),
        st.tuples(at, st.binary(min_size=1, max_size=16)).map(lambda t: payload[: t[0]] + t[1] + payload[t[0]:]),
        st.tuples(at, st.integers(0, len(other)), st.integers(1, 256)).map(
            lambda t: payload[: t[0]] + other[t[1]: t[1] + t[2]] + payload[t[0]:]),
    )


@settings(max_examples=100)
@given(data=st.data())
def test_records_damaged_in_their_bytes(real_records, fuzz_outcomes, data):
    kind = data.draw(st.sampled_from(FORMATS))
    payload = data.draw(byte_mutations(real_records[kind], real_records[FORMATS[kind == "example"]]))
    read_grid_and_build([payload], fuzz_outcomes, "bytes")


def edit_example(example: example_pb2.Example, data: st.DataObject) -> None:
    """One structural edit of a motion tf.Example: a value made hostile, a feature dropped, resized or retyped."""
    features = example.features.feature
    name = data.draw(st.sampled_from(sorted(features)))
    feature = features[name]
    kind = feature.WhichOneof("kind")
    values = getattr(feature, kind).value
    edit = data.draw(st.sampled_from(["value", "value", "value", "drop", "resize", "retype"]))
    if edit == "drop":
        del features[name]
    elif edit == "resize":
        size = data.draw(st.integers(0, len(values) + 3))
        items = (list(values) or [b"x" if kind == "bytes_list" else 0]) * (size + 1)
        del values[:]
        values.extend(items[:size])
    elif edit == "retype":
        count = len(values)
        feature.ClearField(kind)
        if kind == "int64_list":
            feature.float_list.value.extend([1.0] * count)
        else:
            feature.int64_list.value.extend([1] * count)
    elif len(values):
        index = data.draw(st.integers(0, len(values) - 1))
        if kind == "float_list":
            values[index] = data.draw(HOSTILE_FLOATS)
        elif kind == "int64_list":
            values[index] = data.draw(HOSTILE_INTS)
        else:
            values[index] = data.draw(st.binary(max_size=20))


def edit_scenario(scenario: scenario_pb2.Scenario, data: st.DataObject) -> None:
    """One structural edit of a Scenario: a state, map point, light, index or timestamp made hostile, or a
    track or map feature removed."""
    edit = data.draw(st.sampled_from(["state", "state", "state", "valid", "track", "index", "map", "light", "time"]))
    track = scenario.tracks[data.draw(st.integers(0, len(scenario.tracks) - 1))]
    if edit == "state":
        state = track.states[data.draw(st.integers(0, len(track.states) - 1))]
        field = data.draw(st.sampled_from(["center_x", "center_y", "center_z", "length", "width", "height",
                                           "heading", "velocity_x", "velocity_y"]))
        setattr(state, field, data.draw(HOSTILE_FLOATS))
        state.valid = True
    elif edit == "valid":
        for state in track.states:
            state.valid = data.draw(st.booleans())
    elif edit == "track":
        if data.draw(st.booleans()):
            del scenario.tracks[data.draw(st.integers(0, len(scenario.tracks) - 1))]
        else:
            track.id, track.object_type = data.draw(HOSTILE_INT32S), data.draw(st.integers(0, 4))  # closed enums
    elif edit == "index":
        field = data.draw(st.sampled_from(["sdc_track_index", "current_time_index"]))
        setattr(scenario, field, data.draw(HOSTILE_INT32S))
        if data.draw(st.booleans()) and scenario.tracks_to_predict:
            scenario.tracks_to_predict[0].track_index = data.draw(HOSTILE_INT32S)
    elif edit == "map":
        feature = scenario.map_features[data.draw(st.integers(0, len(scenario.map_features) - 1))]
        kind = feature.WhichOneof("feature_data")
        holder = getattr(feature, kind)
        points = next((getattr(holder, name) for name in ("polyline", "polygon") if hasattr(holder, name)), None)
        if points is None or not len(points) or data.draw(st.booleans()):
            del scenario.map_features[:1]
        else:
            point = points[data.draw(st.integers(0, len(points) - 1))]
            setattr(point, data.draw(st.sampled_from("xyz")), data.draw(HOSTILE_FLOATS))
    elif edit == "light":
        states = [lane for step in scenario.dynamic_map_states for lane in step.lane_states]
        if states:
            lane = states[data.draw(st.integers(0, len(states) - 1))]
            lane.state = data.draw(st.integers(0, 8))
            setattr(lane.stop_point, data.draw(st.sampled_from("xyz")), data.draw(HOSTILE_FLOATS))
    else:
        del scenario.timestamps_seconds[data.draw(st.integers(0, len(scenario.timestamps_seconds))):]


@settings(max_examples=100)
@given(data=st.data())
def test_records_damaged_in_their_structure(real_records, fuzz_outcomes, data):
    kind = data.draw(st.sampled_from(FORMATS))
    if kind == "example":
        message = example_pb2.Example.FromString(real_records[kind])
        edit = edit_example
    else:
        message = scenario_pb2.Scenario.FromString(real_records[kind])
        edit = edit_scenario
    for _ in range(data.draw(st.integers(1, 3))):
        edit(message, data)
    read_grid_and_build([message.SerializeToString(), real_records[kind]], fuzz_outcomes, "structure")


@pytest.fixture(scope="module")
def real_scene(womd_dir) -> Scene:
    (scene,) = read_scenes(womd_dir / "motion_data_one_example.tfrecord")
    return scene


@settings(max_examples=30)
@given(data=st.data())
def test_scenes_anywhere_within_the_bounds_grid_finitely(real_scene, data):
    """Scene.validate's bounds are what grids and samples stay finite within: the SDC and a few agents moved
    anywhere inside them (the far corners included), at any size, speed and heading there."""
    scene = copy.deepcopy(real_scene)
    at_bounds = st.sampled_from([-1.0, 1.0, 0.0])
    position = st.one_of(at_bounds.map(lambda sign: sign * MAX_ABS_POSITION_M),
                         st.floats(-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, width=32))
    sdc = scene.sdc_index
    scene.x[sdc, :], scene.y[sdc, :] = data.draw(position), data.draw(position)
    agents = [slot for slot in range(scene.num_agents) if slot != sdc and scene.valid[slot].any()]
    for slot in data.draw(st.lists(st.sampled_from(agents), min_size=1, max_size=4, unique=True)):
        valid = scene.valid[slot]
        for name, bound in (("x", MAX_ABS_POSITION_M), ("y", MAX_ABS_POSITION_M), ("velocity_x", MAX_ABS_SPEED_M_S),
                            ("velocity_y", MAX_ABS_SPEED_M_S), ("bbox_yaw", MAX_ABS_ANGLE_RAD)):
            getattr(scene, name)[slot, valid] = data.draw(st.one_of(
                at_bounds.map(lambda sign, bound=bound: sign * bound), st.floats(-bound, bound, width=32)))
        for name in ("length", "width"):
            getattr(scene, name)[slot, valid] = data.draw(st.sampled_from([0.0, MAX_SIZE_M]) | st.floats(0, MAX_SIZE_M))
    grid_and_build(scene.validate())
