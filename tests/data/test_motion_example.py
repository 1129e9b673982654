"""The motion tf.Example format: reading the real sample, writer -> reader round trips, bad inputs."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from ofmpnet.data import SceneError, example_to_scene, scene_to_example
from ofmpnet.data.example import FEATURES, REQUIRED_FEATURES
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS
from ofmpnet.protos import example_pb2


def assert_scenes_equal(a, b):
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), field.name
            assert x.dtype == y.dtype and x.shape == y.shape, field.name
            assert np.array_equal(x, y), field.name
        else:
            assert x == y, field.name


def test_required_features_are_those_of_parse_tf_example():
    assert len(REQUIRED_FEATURES) == 56
    assert FEATURES["state/type"].kind == FEATURES["state/id"].kind == "float_list"
    assert FEATURES["roadgraph_samples/xyz"].shape == (20000, 3)
    assert FEATURES["traffic_light_state/past/state"].shape == (10, 16)
    assert FEATURES["state/future/x"].shape == (128, 80)
    assert not FEATURES["traffic_light_state/future/state"].required
    assert not FEATURES["traffic_light_state/current/id"].required


def test_real_example(real_payload):
    scene = example_to_scene(real_payload)
    assert scene.scenario_id == "a3bb37c25ce56418"
    assert scene.sdc_index == 8
    assert scene.x.shape == (128, NUM_STEPS) and scene.x.dtype == np.float32
    assert scene.valid.dtype == bool and scene.timestamp_micros.dtype == np.int64
    assert scene.roadgraph_xyz.shape == (20000, 3) and scene.roadgraph_valid.shape == (20000,)
    assert scene.traffic_light_state.shape == (NUM_STEPS, 16)
    # Known values of the sample: slot 0 is agent 7, a vehicle, at (-348.28, -401.16) now.
    assert scene.agent_id[0] == 7 and scene.agent_type[0] == 1
    assert scene.x[0, CURRENT_STEP] == np.float32(-348.28179931640625)
    assert scene.x[0, 0] == np.float32(-344.7308044433594)
    assert scene.timestamp_micros[0, :3].tolist() == [0, 99979, 199970]
    assert scene.roadgraph_id[0] == 4 and scene.roadgraph_type[0] == 11
    assert scene.traffic_light_id[CURRENT_STEP, :3].tolist() == [231, 236, 237]
    assert scene.traffic_light_state[CURRENT_STEP, :3].tolist() == [0, 6, 6]
    assert scene.traffic_light_valid[CURRENT_STEP].sum() == 11
    assert scene.traffic_light_timestamp_micros[CURRENT_STEP] == 999210
    assert scene.objects_of_interest is not None and scene.difficulty_level is not None


def test_real_example_is_rewritten_feature_for_feature(real_payload):
    original = example_pb2.Example.FromString(real_payload).features.feature
    rewritten = scene_to_example(example_to_scene(real_payload)).features.feature
    assert set(rewritten) == set(original)  # all 72, speed included
    for key in original:
        assert rewritten[key] == original[key], key


def test_reading_is_fast(real_payload):
    start = time.perf_counter()
    for _ in range(5):
        example_to_scene(real_payload)
    assert (time.perf_counter() - start) / 5 < 0.1  # about 2 ms here; generous for slow machines


def test_round_trip_of_every_field(make_scene):
    scene = make_scene(1)
    assert_scenes_equal(example_to_scene(scene_to_example(scene).SerializeToString()), scene)


def test_round_trip_without_optional_fields(make_scene):
    scene = dataclasses.replace(make_scene(2), objects_of_interest=None, difficulty_level=None,
                                traffic_light_timestamp_micros=None)
    example = scene_to_example(scene)
    assert "state/objects_of_interest" not in example.features.feature
    assert_scenes_equal(example_to_scene(example), scene)


def test_padding_slots_are_written_as_the_converter_does(make_scene):
    features = scene_to_example(make_scene(3, num_real=100)).features.feature
    assert features["state/is_sdc"].int64_list.value[100:] == [-1] * 28
    assert features["state/tracks_to_predict"].int64_list.value[100:] == [-1] * 28
    assert features["state/id"].float_list.value[127] == -1.0
    speed = np.array(features["state/current/speed"].float_list.value)
    valid = np.array(features["state/current/valid"].int64_list.value) == 1
    assert np.all(speed[~valid] == -1) and np.all(speed[valid] >= 0)


def strip(payload: bytes, *names: str) -> example_pb2.Example:
    example = example_pb2.Example.FromString(payload)
    for name in names:
        del example.features.feature[name]
    return example


def test_absent_optional_features_are_filled_with_invalid_values(real_payload):
    future = [f"traffic_light_state/future/{s}" for s in ("state", "valid", "x", "y", "z", "id", "timestamp_micros")]
    ids = [f"traffic_light_state/{span}/id" for span in ("past", "current")]
    times = [f"traffic_light_state/{span}/timestamp_micros" for span in ("past", "current")]
    example = strip(real_payload, *future, *ids, *times, "state/objects_of_interest", "state/difficulty_level")
    scene = example_to_scene(example)
    full = example_to_scene(real_payload)
    assert np.all(scene.traffic_light_state[CURRENT_STEP + 1:] == -1)
    assert not scene.traffic_light_valid[CURRENT_STEP + 1:].any()
    assert np.all(scene.traffic_light_x[CURRENT_STEP + 1:] == -1)
    assert np.all(scene.traffic_light_id == -1)
    assert np.array_equal(scene.traffic_light_state[: CURRENT_STEP + 1], full.traffic_light_state[: CURRENT_STEP + 1])
    assert scene.objects_of_interest is None and scene.difficulty_level is None
    assert scene.traffic_light_timestamp_micros is None


def test_missing_required_features_are_named(real_payload):
    with pytest.raises(SceneError, match=r"missing required feature\(s\) 'roadgraph_samples/id', 'state/past/x'"):
        example_to_scene(strip(real_payload, "state/past/x", "roadgraph_samples/id"))


def test_wrong_size_is_named(real_payload):
    example = example_pb2.Example.FromString(real_payload)
    del example.features.feature["state/current/y"].float_list.value[-1]
    with pytest.raises(SceneError, match=r"'state/current/y' has 127 values, expected 128 \(shape \[128, 1\]\)"):
        example_to_scene(example)


def test_wrong_kind_is_named(real_payload):
    example = example_pb2.Example.FromString(real_payload)
    example.features.feature["state/type"].int64_list.value.extend([1] * 128)
    with pytest.raises(SceneError, match=r"'state/type' holds int64_list, expected float_list"):
        example_to_scene(example)


def test_non_utf8_scenario_id_is_rejected(real_payload):
    example = example_pb2.Example.FromString(real_payload)
    example.features.feature["scenario/id"].bytes_list.value[0] = b"\xff\xfe"
    with pytest.raises(SceneError, match="scenario/id"):
        example_to_scene(example)


def with_sdc_flags(payload: bytes, flags: list[int]) -> example_pb2.Example:
    example = example_pb2.Example.FromString(payload)
    example.features.feature["state/is_sdc"].int64_list.value[:] = flags
    return example


def test_no_sdc_and_two_sdcs_are_rejected(real_payload):
    with pytest.raises(SceneError, match="exactly one SDC, found 0"):
        example_to_scene(with_sdc_flags(real_payload, [0] * 128))
    with pytest.raises(SceneError, match="exactly one SDC, found 2"):
        example_to_scene(with_sdc_flags(real_payload, [1, 1] + [0] * 126))


def test_nan_in_the_sdc_pose_is_rejected(real_payload):
    example = example_pb2.Example.FromString(real_payload)
    example.features.feature["state/current/x"].float_list.value[8] = float("nan")
    with pytest.raises(SceneError, match="SDC's current x, y or bbox_yaw is not finite"):
        example_to_scene(example)


def test_undecodable_bytes_are_rejected():
    with pytest.raises(SceneError, match="not a tf.Example"):
        example_to_scene(b"\x0a\xff\xff\xff")


def test_writer_rejects_scenes_not_in_the_motion_sizes(make_scene):
    with pytest.raises(SceneError, match="64 agent slots; the motion tf.Example holds 128"):
        scene_to_example(make_scene(num_agents=64, num_real=10))
    with pytest.raises(SceneError, match="1000 roadgraph samples"):
        scene_to_example(make_scene(num_points=1000))


def test_writer_validates_the_scene(make_scene):
    scene = make_scene()
    scene.is_sdc[:] = False
    with pytest.raises(SceneError, match="found 0"):
        scene_to_example(scene)
