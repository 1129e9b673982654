"""Scenario -> Scene: the converter's agent selection, roadgraph sampling and traffic lights."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ofmpnet.data import (
    ConversionConfig,
    SceneError,
    TFRecordReader,
    parse_scenario,
    scenario_to_scene,
)
from ofmpnet.data.scenario import sample_directions, sample_polygon, sample_polyline
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS
from ofmpnet.data.stdsort import std_sort
from ofmpnet.errors import ConfigError
from ofmpnet.protos import map_pb2, scenario_pb2

ROADGRAPH_TYPES = set(range(0, 21))


@pytest.fixture(scope="module")
def real(womd_dir):
    (record,) = TFRecordReader(womd_dir / "motion_data_one_scenario.tfrecord")
    scenario = parse_scenario(record.data)
    return scenario, scenario_to_scene(record.data)


def test_real_scenario_agents(real):
    scenario, scene = real
    assert scene.scenario_id == "637f20cafde22ff8"
    assert scene.num_agents == 128
    real_slots = scene.agent_id >= 0
    assert real_slots.sum() == len(scenario.tracks) == 83
    assert np.all(scene.agent_type[~real_slots] == -1) and not scene.valid[~real_slots].any()
    assert scene.agent_id[scene.sdc_index] == scenario.tracks[scenario.sdc_track_index].id
    # Modeled agents first, by id; then the SDC, nearest to itself.
    modeled = sorted(scenario.tracks[r.track_index].id for r in scenario.tracks_to_predict)
    assert scene.agent_id[: len(modeled)].tolist() == modeled
    assert scene.tracks_to_predict.tolist() == [True] * len(modeled) + [False] * (128 - len(modeled))
    assert scene.sdc_index == len(modeled)
    difficulty = {scenario.tracks[r.track_index].id: r.difficulty for r in scenario.tracks_to_predict}
    assert scene.difficulty_level[:3].tolist() == [difficulty[i] for i in modeled]


def test_real_scenario_context_order(real):
    scenario, scene = real
    tracks = {track.id: track for track in scenario.tracks}
    sdc_state = scenario.tracks[scenario.sdc_track_index].states[CURRENT_STEP]
    context = [tracks[i] for i in scene.agent_id[3:] if i >= 0]
    valid_now = [track.states[CURRENT_STEP].valid for track in context]
    assert valid_now == sorted(valid_now, reverse=True)  # valid ones first
    near = [np.hypot(t.states[10].center_x - sdc_state.center_x, t.states[10].center_y - sdc_state.center_y)
            for t, v in zip(context, valid_now, strict=True) if v]
    assert near == sorted(near)
    counts = [sum(s.valid for s in t.states) for t, v in zip(context, valid_now, strict=True) if not v]
    assert counts == sorted(counts, reverse=True)


def test_real_scenario_states_are_cast_like_the_converter(real):
    scenario, scene = real
    slot = scene.sdc_index
    track = scenario.tracks[scenario.sdc_track_index]
    state = track.states[CURRENT_STEP]
    assert scene.x[slot, CURRENT_STEP] == np.float32(state.center_x)
    # atan2 in double of the float velocities, as the converter's call resolves to ::atan2(double, double).
    assert scene.vel_yaw[slot, CURRENT_STEP] == np.float32(np.arctan2(state.velocity_y, state.velocity_x))
    expected_micros = (np.float32(scenario.timestamps_seconds[CURRENT_STEP]).astype(np.float64) * 1e6).astype(np.int64)
    assert scene.timestamp_micros[slot, CURRENT_STEP] == expected_micros
    assert scene.valid[slot].tolist() == [s.valid for s in track.states]


def test_real_scenario_roadgraph(real):
    scenario, scene = real
    valid = scene.roadgraph_valid
    count = int(valid.sum())
    assert 0 < count <= 20000 and valid[:count].all()
    assert np.all(np.diff(scene.roadgraph_id[:count]) >= 0)  # features in id order
    assert set(np.unique(scene.roadgraph_type[:count]).tolist()) <= ROADGRAPH_TYPES
    assert np.all(scene.roadgraph_xyz[count:] == -1) and np.all(scene.roadgraph_id[count:] == -1)
    norms = np.linalg.norm(scene.roadgraph_dir[:count], axis=1)
    assert np.all((np.abs(norms - 1) < 1e-5) | (norms == 0))
    # With 0.5 m resampling of 0.5 m polylines, a polyline's samples are its own points.
    first = min(scenario.map_features, key=lambda feature: feature.id)
    polyline = getattr(first, first.WhichOneof("feature_data")).polyline
    points = np.array([(p.x, p.y, p.z) for p in polyline], dtype=np.float32)
    assert len(points) > 2 and np.array_equal(scene.roadgraph_xyz[: len(points)], points)
    assert np.all(scene.roadgraph_id[: len(points)] == first.id)


def test_real_scenario_traffic_lights(real):
    scenario, scene = real
    lanes = scenario.dynamic_map_states[CURRENT_STEP].lane_states
    assert scene.traffic_light_valid[CURRENT_STEP].sum() == min(len(lanes), 16)
    assert scene.traffic_light_id[CURRENT_STEP, : len(lanes)].tolist() == [lane.lane for lane in lanes][:16]
    assert scene.traffic_light_state[CURRENT_STEP, : len(lanes)].tolist() == [lane.state for lane in lanes][:16]


def converter_test_scenario() -> scenario_pb2.Scenario:
    """The scenario of the converter's own unit test (ScenarioToExample.Convert), stretched to 91 steps:
    SDC 101, modeled 102 and 104, and 103, a pedestrian seen only at step 0."""
    scenario = scenario_pb2.Scenario(scenario_id="123", sdc_track_index=0, objects_of_interest=[102, 103])
    scenario.timestamps_seconds.extend(1.0 + step for step in range(NUM_STEPS))
    for track_id, x, kind, valid_steps in (
        (101, 0.5, scenario_pb2.Track.TYPE_VEHICLE, NUM_STEPS),
        (102, 1.5, scenario_pb2.Track.TYPE_VEHICLE, NUM_STEPS),
        (103, 2.5, scenario_pb2.Track.TYPE_PEDESTRIAN, 1),
        (104, 2.5, scenario_pb2.Track.TYPE_VEHICLE, NUM_STEPS),
    ):
        track = scenario.tracks.add(id=track_id, object_type=kind)
        for step in range(NUM_STEPS):
            track.states.add(center_x=x + 0.1 * step, center_y=x - 0.3, center_z=0.1, length=1, width=1, height=1,
                             heading=0.3, velocity_x=0.1, velocity_y=0.1, valid=step < valid_steps)
    scenario.tracks_to_predict.add(track_index=1, difficulty=1)
    scenario.tracks_to_predict.add(track_index=3, difficulty=2)
    stop = scenario.map_features.add(id=1)
    stop.stop_sign.position.CopyFrom(map_pb2.MapPoint(x=5, y=5, z=3))
    stop.stop_sign.lane.append(3)
    lane = scenario.map_features.add(id=2)
    lane.lane.type = map_pb2.LaneCenter.TYPE_SURFACE_STREET
    for y in (1, 2, 3):
        lane.lane.polyline.add(x=1, y=y, z=1)
    return scenario


def test_converter_unit_test_agents():
    config = ConversionConfig(max_num_agents=4, max_roadgraph_samples=6)
    scene = scenario_to_scene(converter_test_scenario(), config)
    assert scene.agent_id.tolist() == [102, 104, 101, 103]
    assert scene.agent_type.tolist() == [1, 1, 1, 2]
    assert scene.is_sdc.tolist() == [False, False, True, False]
    assert scene.tracks_to_predict.tolist() == [True, True, False, False]
    assert scene.difficulty_level.tolist() == [1, 2, 0, 0]
    assert scene.objects_of_interest.tolist() == [1, 0, 0, 1]
    assert scene.valid[3].tolist() == [True] + [False] * (NUM_STEPS - 1)
    assert scene.timestamp_micros[:, 0].tolist() == [1_000_000] * 4
    assert scene.timestamp_micros[:, CURRENT_STEP].tolist() == [11_000_000] * 3 + [-1]
    assert scene.x[3, CURRENT_STEP] == -1


def test_converter_unit_test_roadgraph():
    by_type = scenario_to_scene(converter_test_scenario(), ConversionConfig(max_num_agents=4, max_roadgraph_samples=6,
                                                                            roadgraph_order="type"))
    assert by_type.roadgraph_id.tolist() == [2, 2, 2, 1, -1, -1]
    assert by_type.roadgraph_type.tolist() == [2, 2, 2, 17, -1, -1]
    assert by_type.roadgraph_valid.tolist() == [True] * 4 + [False] * 2
    assert by_type.roadgraph_xyz.tolist() == [[1, 1, 1], [1, 2, 1], [1, 3, 1], [5, 5, 3], [-1] * 3, [-1] * 3]
    assert by_type.roadgraph_dir.tolist() == [[0, 1, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0], [-1] * 3, [-1] * 3]
    by_id = scenario_to_scene(converter_test_scenario(), ConversionConfig(max_num_agents=4, max_roadgraph_samples=6))
    assert by_id.roadgraph_id.tolist() == [1, 2, 2, 2, -1, -1]


# The converter's unit-test polyline (AddInterpolatedRoadgraphSamples): 0.5 m source spacing.
POLYLINE = np.array(
    [[1, 1, 1], [1, 1.5, 1], [1.5, 1.5, 1], [2.20710678119, 2.20710678119, 1], [2.20710678119, 2.70710678119, 1]]
)


@pytest.mark.parametrize(
    "spacing, points, directions",
    [
        (0.5, POLYLINE.tolist(), [[0, 1, 0], [1, 0, 0], [0.70710677, 0.70710677, 0], [0, 1, 0], [0, 0, 0]]),
        (1.0, [[1, 1, 1], [1.5, 1.5, 1], [2.2071068, 2.7071068, 1]],
         [[0.707107, 0.707107, 0], [0.505449, 0.862856, 0], [0, 0, 0]]),
        (0.75, [[1, 1, 1], [1.20581, 1.48706, 1], [2.20711, 2.20711, 1], [2.20711, 2.70711, 1]],
         [[0.389229, 0.921141, 0], [0.811875, 0.583832, 0], [0, 1, 0], [0, 0, 0]]),
    ],
)
def test_polyline_resampling_matches_the_converters_tests(spacing, points, directions):
    samples = sample_polyline(POLYLINE, spacing, 0.5, budget=1000)
    np.testing.assert_allclose(samples, points, atol=1e-4)
    np.testing.assert_allclose(sample_directions(samples), directions, atol=1e-4)


def test_polygon_sampling_matches_the_converters_test():
    square = np.array([[0, 0, 0], [9, 0, 0], [9, 6, 0], [0, 6, 0]], dtype=np.float64)
    samples = sample_polygon(square, 3.0, budget=10000)
    assert samples.tolist() == [[0, 0, 0], [3, 0, 0], [6, 0, 0], [9, 0, 0], [9, 3, 0], [9, 6, 0], [6, 6, 0],
                                [3, 6, 0], [0, 6, 0], [0, 3, 0], [0, 0, 0]]
    assert sample_directions(samples).tolist() == [[1, 0, 0]] * 3 + [[0, 1, 0]] * 2 + [[-1, 0, 0]] * 3 + \
        [[0, -1, 0]] * 2 + [[0, 0, 0]]


def test_sampling_stops_at_the_budget():
    assert sample_polyline(POLYLINE, 0.5, 0.5, budget=2).tolist() == POLYLINE[:2].tolist()
    square = np.array([[0, 0, 0], [9, 0, 0], [9, 6, 0], [0, 6, 0]], dtype=np.float64)
    assert sample_polygon(square, 3.0, budget=5).tolist() == [[0, 0, 0], [3, 0, 0], [6, 0, 0], [9, 0, 0], [9, 3, 0]]
    # The last source point is dropped when within 0.01 m of the last sample.
    close = np.array([[0, 0, 0], [0.5, 0, 0], [0.505, 0, 0]])
    assert sample_polyline(close, 0.5, 0.5, budget=10).tolist() == [[0, 0, 0], [0.5, 0, 0]]


@pytest.mark.parametrize(
    "kind, subtype, expected",
    [("lane", 3, 3), ("road_line", 0, 5), ("road_line", 8, 13), ("road_edge", 2, 16), ("crosswalk", None, 18),
     ("speed_bump", None, 19), ("driveway", None, 20), ("stop_sign", None, 17)],
)
def test_roadgraph_types(make_scenario, kind, subtype, expected):
    scenario = make_scenario()
    feature = scenario.map_features.add(id=7)
    data = getattr(feature, kind)
    if kind == "stop_sign":
        data.position.x = 1.0
    else:
        points = data.polyline if subtype is not None else data.polygon
        for x in (0.0, 0.5, 1.0):
            points.add(x=x, y=0.0, z=0.0)
    if subtype is not None:
        data.type = subtype
    scene = scenario_to_scene(scenario)
    assert set(scene.roadgraph_type[scene.roadgraph_valid].tolist()) == {expected}
    assert set(scene.roadgraph_id[scene.roadgraph_valid].tolist()) == {7}


def test_modeled_agents_are_capped_at_eight_in_tracks_to_predict_order(make_scenario):
    scenario = make_scenario([(float(i), 0.0) for i in range(12)], predict=tuple(range(11, 0, -1)))
    scene = scenario_to_scene(scenario)
    assert scene.agent_id[:8].tolist() == [100 + i for i in range(4, 12)]
    assert scene.tracks_to_predict.sum() == 8
    assert scene.agent_id[8:12].tolist() == [100, 101, 102, 103]  # the rest, by distance to the SDC


def test_far_agents_are_cut_beyond_128_slots(make_scenario):
    scenario = make_scenario([(float(i), 0.0) for i in range(140)])
    scene = scenario_to_scene(scenario)
    assert scene.num_agents == 128
    assert sorted(scene.agent_id.tolist()) == [100 + i for i in range(128)]


def test_invalid_agents_follow_valid_ones_by_number_of_valid_states(make_scenario):
    scenario = make_scenario([(0.0, 0.0), (1.0, 0.0), (50.0, 0.0), (2.0, 0.0), (3.0, 0.0)],
                             valid_now=[True, True, True, False, False])
    for step in range(20):
        scenario.tracks[3].states[step].valid = False  # track 3 has fewer valid states than track 4
    scene = scenario_to_scene(scenario)
    assert scene.agent_id[:5].tolist() == [101, 100, 102, 104, 103]


def test_tracks_of_unset_type_have_no_valid_state(make_scenario):
    scenario = make_scenario()
    scenario.tracks[2].object_type = scenario_pb2.Track.TYPE_UNSET
    scene = scenario_to_scene(scenario)
    slot = scene.agent_id.tolist().index(102)
    assert scene.agent_type[slot] == 0 and not scene.valid[slot].any()


def test_short_scenarios_have_invalid_futures(make_scenario):
    scenario = make_scenario(num_steps=11)
    for _ in range(15):
        scenario.dynamic_map_states.add().lane_states.add(lane=5, state=3)
    scene = scenario_to_scene(scenario)
    assert scene.valid[:3, :11].all() and not scene.valid[:, 11:].any()
    assert np.all(scene.timestamp_micros[:, 11:] == -1)
    assert scene.traffic_light_valid[:15, 0].all() and not scene.traffic_light_valid[15:].any()
    assert scene.traffic_light_timestamp_micros[10] == 1_000_000
    assert scene.traffic_light_timestamp_micros[11:15].tolist() == [-1_000_000] * 4  # no timestamp: -1 s
    assert scene.traffic_light_timestamp_micros[15:].tolist() == [-1] * (NUM_STEPS - 15)


def test_traffic_lights_keep_the_first_sixteen_lane_states(make_scenario):
    scenario = make_scenario()
    for _ in range(NUM_STEPS):
        state = scenario.dynamic_map_states.add()
        for lane in range(20):
            state.lane_states.add(lane=lane, state=lane % 9, stop_point=map_pb2.MapPoint(x=lane, y=2.0, z=3.0))
    scene = scenario_to_scene(scenario)
    assert scene.traffic_light_id.shape == (NUM_STEPS, 16)
    assert scene.traffic_light_id[0].tolist() == list(range(16))
    assert scene.traffic_light_x[5].tolist() == [float(lane) for lane in range(16)]
    assert scene.traffic_light_valid.all()


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda s: setattr(s, "sdc_track_index", 5), "sdc_track_index 5"),
        (lambda s: s.tracks[1].states.pop(), "track 1 .* has 90 states for 91 timestamps"),
        (lambda s: s.tracks_to_predict.add(track_index=9), "track index 9, out of range"),
        (lambda s: s.ClearField("tracks_to_predict"), "no tracks_to_predict entry is valid"),
        (lambda s: setattr(s.tracks[0].states[CURRENT_STEP], "valid", False), "SDC .* not valid at the current step"),
        (lambda s: s.timestamps_seconds.__setitem__(3, float("nan")), "non-finite"),
    ],
    ids=["sdc-index", "states", "predict-index", "no-modeled", "sdc-invalid", "nan-time"],
)
def test_bad_scenarios_are_rejected(make_scenario, edit, message):
    scenario = make_scenario()
    edit(scenario)
    with pytest.raises(SceneError, match=message):
        scenario_to_scene(scenario)


def test_too_few_timestamps_are_rejected(make_scenario):
    with pytest.raises(SceneError, match="5 timestamps_seconds"):
        scenario_to_scene(make_scenario(num_steps=5))


def test_undecodable_bytes_are_rejected():
    with pytest.raises(SceneError, match="not a Scenario"):
        scenario_to_scene(b"\x12\xff\xff\xff")
    with pytest.raises(SceneError, match="scenario_id is not UTF-8"):
        scenario_to_scene(b"\x2a\x02\xff\xfe")  # field 5, scenario_id


def test_invalid_config_is_rejected():
    with pytest.raises(ConfigError, match="roadgraph_order"):
        ConversionConfig(roadgraph_order="name")
    with pytest.raises(ConfigError, match="max_num_agents"):
        ConversionConfig(max_num_agents=0)


@given(st.lists(st.integers(-1000, 1000), max_size=200, unique=True))
def test_std_sort_sorts(keys):
    assert std_sort(keys, lambda a, b: a < b) == sorted(keys)


@given(st.lists(st.tuples(st.integers(0, 3), st.integers()), max_size=200))
def test_std_sort_with_ties_keeps_every_element_in_order(items):
    result = std_sort(items, lambda a, b: a[0] < b[0])
    assert sorted(result) == sorted(items)
    assert [key for key, _ in result] == sorted(key for key, _ in items)


@pytest.mark.parametrize("spacing", [0.5, 0.3, 1.7])
def test_all_polylines_at_once_are_each_polyline_resampled_alone_to_the_bit(spacing):
    """`_sample_polylines`, which resamples a map's polylines together, gives every polyline's samples of
    `sample_polyline` without a budget, bit for bit: polylines of 1, 2, 3 and many points, some repeated."""
    from ofmpnet.data.scenario import _sample_polylines
    from ofmpnet.protos import map_pb2

    generator = np.random.default_rng(7)
    lines = []
    for length in [1, 2, 3, 4, 17, 1, 60, 2, 250, 5]:
        points = np.cumsum(generator.normal(0, 0.6, (length, 3)), axis=0) * generator.uniform(0.1, 3)
        if length > 3:  # a repeated point mid-way
            points[length // 2] = points[length // 2 - 1]
        lines.append([map_pb2.MapPoint(x=x, y=y, z=z) for x, y, z in points])
    together = _sample_polylines(lines, spacing, 0.5, 20000)
    for line, samples in zip(lines, together, strict=True):
        alone = sample_polyline(np.array([(p.x, p.y, p.z) for p in line]), spacing, 0.5, 10**9)
        assert samples.dtype == alone.dtype and samples.tobytes() == alone.tobytes()
    # A spacing far below the source's sizes nothing past the budget (a longer polyline is cut, for the
    # caller to resample within what is left): no huge arrays, no overflow.
    tiny = _sample_polylines(lines, 1e-300, 0.5, 5)
    assert all(len(samples) <= 5 + 3 for samples in tiny)  # the budget, 2 samples more and the closing point
