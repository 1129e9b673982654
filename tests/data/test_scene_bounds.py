"""Scene.validate bounds what a real scene can hold: values beyond them are a SceneError naming the field and
the agent, sample or light, or a counted skip under on_error="skip"; padding at invalid states is left alone."""

from __future__ import annotations

import numpy as np
import pytest

from ofmpnet.data import SceneError, read_scenes
from ofmpnet.data.scene import MAX_ABS_POSITION_M, MAX_SIZE_M
from ofmpnet.data.tfrecord import frame_record
from ofmpnet.protos import example_pb2

AGENT_CASES = [
    ("x", 1e30, r"field 'x' of agent 36 \(slot 5\) at step 20 lies outside \[-1e\+06, 1e\+06\]: 1e\+30"),
    ("y", -3.4e38, r"field 'y' of agent 36 \(slot 5\) at step 20 lies outside"),
    ("length", -0.5, r"field 'length' of agent 36 \(slot 5\) at step 20 lies outside \[0, 1000\]: -0.5"),
    ("width", 2e3, r"field 'width' of agent 36 \(slot 5\) at step 20 lies outside \[0, 1000\]: 2000"),
    ("velocity_x", np.inf, r"field 'velocity_x' of agent 36 \(slot 5\) at step 20 is not finite: inf"),
    ("bbox_yaw", 1e9, r"field 'bbox_yaw' of agent 36 \(slot 5\) at step 20 lies outside \[-1000, 1000\]"),
    ("vel_yaw", np.nan, r"field 'vel_yaw' of agent 36 \(slot 5\) at step 20 is not finite: nan"),
]


@pytest.mark.parametrize(("field", "value", "message"), AGENT_CASES, ids=[case[0] for case in AGENT_CASES])
def test_a_value_no_real_scene_holds_names_field_and_agent(make_scene, field, value, message):
    scene = make_scene()
    scene.valid[5, 20] = True
    getattr(scene, field)[5, 20] = value
    with pytest.raises(SceneError, match=message):
        scene.validate()


def test_roadgraph_and_light_values_are_bounded(make_scene):
    scene = make_scene(num_points=100)
    scene.roadgraph_xyz[7, 1] = 5e6
    with pytest.raises(SceneError, match=r"field 'roadgraph_xyz' of roadgraph sample 7 lies outside"):
        scene.validate()
    scene = make_scene(num_points=100)
    scene.roadgraph_dir[7, 2] = np.nan
    with pytest.raises(SceneError, match=r"field 'roadgraph_dir' of roadgraph sample 7 is not finite"):
        scene.validate()
    scene = make_scene()
    light = int(np.argwhere(scene.traffic_light_valid[30])[0, 0])
    scene.traffic_light_y[30, light] = -2e6
    with pytest.raises(SceneError, match=rf"field 'traffic_light_y' of traffic light {light} at step 30 lies outside"):
        scene.validate()


def test_values_at_the_bounds_and_garbage_at_invalid_states_pass(make_scene):
    scene = make_scene()
    scene.valid[5, 20], scene.valid[6, 20] = True, False
    scene.x[5, 20], scene.length[5, 20], scene.width[5, 20] = MAX_ABS_POSITION_M, MAX_SIZE_M, 0.0
    for field in ("x", "y", "length", "velocity_x", "bbox_yaw"):
        getattr(scene, field)[6, 20] = np.nan if field == "x" else 3.4e38  # padding: WOMD writes -1 there
    scene.roadgraph_xyz[~scene.roadgraph_valid] = np.inf
    assert scene.validate() is scene


def test_reading_skips_and_counts_a_scene_out_of_bounds(real_payload, tmp_path):
    example = example_pb2.Example.FromString(real_payload)
    valid = example.features.feature["state/current/valid"].int64_list.value
    agent = next(slot for slot, flag in enumerate(valid) if flag and slot != 8)  # 8 is the SDC
    example.features.feature["state/current/x"].float_list.value[agent] = 1e30
    path = tmp_path / "two.tfrecord"
    path.write_bytes(frame_record(example.SerializeToString()) + frame_record(real_payload))
    with pytest.raises(SceneError, match=rf"{path}.*record 0.*field 'x' of agent \d+ \(slot {agent}\) at step 10"):
        list(read_scenes(path))
    reader = read_scenes(path, on_error="skip")
    assert [scene.scenario_id for scene in reader] == ["a3bb37c25ce56418"]
    assert reader.skipped == 1
