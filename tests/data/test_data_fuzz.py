"""Fuzzing: whatever bytes the readers and parsers get, they return a result or raise OfmpnetDataError."""

from __future__ import annotations

import gzip
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet.data import (
    ConversionConfig,
    OfmpnetDataError,
    TFRecordReader,
    example_to_scene,
    parse_scene,
    scenario_to_scene,
)
from ofmpnet.data.tfrecord import frame_record
from ofmpnet.protos import map_pb2, scenario_pb2

FUZZ = settings(max_examples=150)


def read_file_bytes(data: bytes, on_error: str) -> int:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "fuzz.tfrecord"
        path.write_bytes(data)
        with TFRecordReader(path, on_error=on_error) as reader:
            return sum(1 for _ in reader)


def framed_or_raw() -> st.SearchStrategy[bytes]:
    """Raw bytes, or valid records followed by raw bytes (so the reader gets past the first header)."""
    records = st.lists(st.binary(max_size=64), max_size=3).map(lambda ps: b"".join(frame_record(p) for p in ps))
    return st.one_of(st.binary(max_size=256), st.tuples(records, st.binary(max_size=64)).map(lambda t: t[0] + t[1]))


@FUZZ
@given(framed_or_raw(), st.booleans())
def test_record_reader_on_any_bytes(data, gzipped):
    if gzipped:  # a gzip stream, cut somewhere
        data = gzip.compress(data)[: len(data) + 10]
    try:
        read_file_bytes(data, "raise")
    except OfmpnetDataError:
        pass
    read_file_bytes(data, "skip")  # skip mode never raises


PARSERS = (parse_scene, example_to_scene, scenario_to_scene)


def parses_or_raises_ours(payload: bytes) -> None:
    for parse in PARSERS:
        try:
            parse(payload)
        except OfmpnetDataError:
            pass


@FUZZ
@given(st.binary(max_size=512))
def test_parsers_on_any_bytes(payload):
    parses_or_raises_ours(payload)


def mutations(payload: bytes) -> st.SearchStrategy[bytes]:
    """`payload` with a few bytes flipped, a slice removed or the tail cut."""
    size = len(payload)
    flips = st.lists(st.tuples(st.integers(0, size - 1), st.integers(1, 255)), min_size=1, max_size=4)

    def flip(changes):
        data = bytearray(payload)
        for position, mask in changes:
            data[position] ^= mask
        return bytes(data)

    cut = st.integers(0, size).map(lambda n: payload[:n])
    removed = st.tuples(st.integers(0, size), st.integers(1, 64)).map(lambda t: payload[: t[0]] + payload[t[0] + t[1]:])
    return st.one_of(flips.map(flip), cut, removed)


@pytest.fixture(scope="module")
def real_payloads(womd_dir) -> list[bytes]:
    payloads = []
    for kind in ("example", "scenario"):
        with TFRecordReader(womd_dir / f"motion_data_one_{kind}.tfrecord") as reader:
            payloads.append(next(reader).data)
    return payloads


@settings(max_examples=60)
@given(data=st.data())
def test_parsers_on_mutated_real_records(real_payloads, data):
    payload = data.draw(st.sampled_from(real_payloads).flatmap(mutations))
    try:
        parse_scene(payload)
    except OfmpnetDataError:
        pass


@FUZZ
@given(data=st.data())
def test_parsers_on_mutated_small_scenarios(make_scenario, data):
    scenario = make_scenario(num_steps=data.draw(st.sampled_from([11, 91])))
    feature = scenario.map_features.add(id=3)
    for x in (0.0, 1.0, 2.0):
        feature.crosswalk.polygon.add(x=x, y=x * x, z=0.0)
    scenario.dynamic_map_states.add().lane_states.add(lane=1, state=4)
    parses_or_raises_ours(data.draw(mutations(scenario.SerializeToString())))


finite_or_not = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300]))


@FUZZ
@given(data=st.data())
def test_scenario_conversion_on_odd_but_decodable_scenarios(make_scenario, data):
    """Structure-aware: any field values a Scenario can hold give a Scene or our error."""
    count = data.draw(st.integers(1, 6))
    scenario = make_scenario([(data.draw(finite_or_not), data.draw(finite_or_not)) for _ in range(count)],
                             num_steps=data.draw(st.integers(1, 95)), predict=(),
                             ids=data.draw(st.lists(st.integers(-5, 5), min_size=count, max_size=count)))
    scenario.sdc_track_index = data.draw(st.integers(-2, count + 1))
    for index in data.draw(st.lists(st.integers(-1, count), max_size=10)):
        scenario.tracks_to_predict.add(track_index=index, difficulty=data.draw(st.integers(0, 2)))
    scenario.objects_of_interest.extend(data.draw(st.lists(st.integers(-5, 5), max_size=4)))
    for track in scenario.tracks:
        track.object_type = data.draw(st.integers(0, 4))
        for state in track.states:
            state.valid = data.draw(st.booleans()) if data.draw(st.booleans()) else state.valid
    for _ in range(data.draw(st.integers(0, 3))):
        feature = scenario.map_features.add(id=data.draw(st.integers(-3, 3)))
        kind = data.draw(st.sampled_from(["lane", "road_line", "road_edge", "crosswalk", "speed_bump", "driveway",
                                          "stop_sign"]))
        size = data.draw(st.integers(0, 5))
        points = [map_pb2.MapPoint(x=data.draw(finite_or_not), y=0.0, z=0.0) for _ in range(size)]
        holder = getattr(feature, kind)
        if kind == "stop_sign":
            holder.lane.append(1)
        else:
            getattr(holder, "polyline" if kind in ("lane", "road_line", "road_edge") else "polygon").extend(points)
    for _ in range(data.draw(st.integers(0, 3))):
        scenario.dynamic_map_states.add().lane_states.add(lane=data.draw(st.integers(-3, 3)), state=4)
    config = ConversionConfig(
        max_num_agents=data.draw(st.integers(1, 8)),
        max_roadgraph_samples=data.draw(st.integers(0, 30)),
        polygon_sample_spacing=data.draw(st.sampled_from([0.0, 0.3, 1.0])),
        polyline_sample_spacing=data.draw(st.sampled_from([0.0, 0.25, 0.5, 1.3])),
    )
    try:
        scenario_to_scene(scenario_pb2.Scenario.FromString(scenario.SerializeToString()), config)
    except OfmpnetDataError:
        pass
