"""read_scenes / write_scenes: both record formats, format detection per record, errors and skipping."""

from __future__ import annotations

import dataclasses
import logging
import os
import struct

import numpy as np
import pytest

from ofmpnet.data import (
    RecordError,
    SceneError,
    TFRecordReader,
    decode_record,
    read_scenes,
    scenario_to_scene,
    write_records,
    write_scenes,
)
from ofmpnet.data.tfrecord import frame_record
from ofmpnet.protos import example_pb2, scenario_pb2


@pytest.fixture(scope="module")
def payloads(womd_dir) -> dict[str, bytes]:
    out = {}
    for kind in ("example", "scenario"):
        with TFRecordReader(womd_dir / f"motion_data_one_{kind}.tfrecord") as reader:
            out[kind] = next(reader).data
    return out


def assert_scenes_equal(a, b):
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), field.name
        else:
            assert x == y, field.name


def test_reads_both_real_formats(womd_dir):
    scenes = list(read_scenes(womd_dir / "motion_data_one_*.tfrecord"))
    assert [s.scenario_id for s in scenes] == ["a3bb37c25ce56418", "637f20cafde22ff8"]
    listed = read_scenes(
        [womd_dir / "motion_data_one_scenario.tfrecord", str(womd_dir / "motion_data_one_example.tfrecord")]
    )
    assert [s.scenario_id for s in listed] == ["637f20cafde22ff8", "a3bb37c25ce56418"]


def test_formats_are_told_apart_per_record(tmp_path, payloads):
    path = tmp_path / "mixed.tfrecord"
    write_records(path, [payloads["scenario"], payloads["example"], payloads["scenario"]])
    assert [s.scenario_id for s in read_scenes(path)] == ["637f20cafde22ff8", "a3bb37c25ce56418", "637f20cafde22ff8"]
    assert isinstance(decode_record(payloads["example"]), example_pb2.Example)
    assert isinstance(decode_record(payloads["scenario"]), scenario_pb2.Scenario)


def packed_timestamps(scenario: scenario_pb2.Scenario) -> bytes:
    """The Scenario with its timestamps_seconds (field 1) encoded packed, as a parser must also accept:
    then it starts like a tf.Example, with a length-delimited field 1."""
    data = struct.pack(f"<{len(scenario.timestamps_seconds)}d", *scenario.timestamps_seconds)
    rest = scenario_pb2.Scenario()
    rest.CopyFrom(scenario)
    rest.ClearField("timestamps_seconds")
    length, prefix = len(data), bytearray()
    while True:
        prefix.append((length & 0x7F) | (0x80 if length > 0x7F else 0))
        length >>= 7
        if not length:
            break
    return b"\x0a" + bytes(prefix) + data + rest.SerializeToString()


def test_scenarios_that_look_like_examples_are_still_scenarios(payloads, make_scenario):
    real = scenario_pb2.Scenario.FromString(payloads["scenario"])
    for scenario in (real, make_scenario()):
        payload = packed_timestamps(scenario)
        assert payload[:1] == b"\x0a"
        decoded = decode_record(payload)
        assert isinstance(decoded, scenario_pb2.Scenario)
        assert list(decoded.timestamps_seconds) == list(scenario.timestamps_seconds)
    # A Scenario without timestamps starts with its tracks (field 2).
    no_times = make_scenario()
    no_times.ClearField("timestamps_seconds")
    assert isinstance(decode_record(no_times.SerializeToString()), scenario_pb2.Scenario)


def test_examples_with_a_stray_field_are_still_examples(payloads):
    decoded = decode_record(payloads["example"] + b"\x10\x01")  # field 2, unknown to tf.Example
    assert isinstance(decoded, example_pb2.Example) and len(decoded.features.feature) == 72


def test_garbage_is_neither_format():
    with pytest.raises(SceneError, match="neither a tf.Example nor a Scenario"):
        decode_record(b"\x0a\x05\xff\xff")


def test_write_read_round_trip(tmp_path, make_scene):
    scenes = [make_scene(seed) for seed in range(3)]
    for name in ("scenes.tfrecord", "scenes.tfrecord.gz"):
        assert write_scenes(tmp_path / name, scenes) == 3
        for read, written in zip(read_scenes(tmp_path / name), scenes, strict=True):
            assert_scenes_equal(read, written)


def test_real_scenario_round_trips_through_the_example_writer(tmp_path, payloads):
    scene = scenario_to_scene(payloads["scenario"])
    write_scenes(tmp_path / "converted.tfrecord", [scene])
    (read,) = read_scenes(tmp_path / "converted.tfrecord")
    assert_scenes_equal(read, scene)


def test_errors_name_file_record_and_offset(tmp_path, payloads):
    good = payloads["example"]
    bad = example_pb2.Example.FromString(good)
    bad.features.feature["state/is_sdc"].int64_list.value[:] = [0] * 128
    path = tmp_path / "bad.tfrecord"
    write_records(path, [good, bad.SerializeToString()])
    with pytest.raises(SceneError) as caught:
        list(read_scenes(path))
    offset = len(frame_record(good))
    assert str(caught.value).startswith(f"{path}, record 1, byte offset {offset}: ")
    assert "expected exactly one SDC, found 0" in str(caught.value)


def test_skip_mode_counts_bad_records(tmp_path, payloads, caplog):
    bad_scene = example_pb2.Example.FromString(payloads["example"])
    del bad_scene.features.feature["state/past/valid"]
    records = [payloads["example"], bad_scene.SerializeToString(), b"garbage", payloads["scenario"]]
    data = bytearray(b"".join(frame_record(r) for r in records))
    data[len(frame_record(records[0])) + len(frame_record(records[1])) + 13] ^= 1  # the garbage's payload CRC
    path = tmp_path / "mixed.tfrecord"
    path.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        reader = read_scenes(path, on_error="skip")
        scenes = list(reader)
    assert [s.scenario_id for s in scenes] == ["a3bb37c25ce56418", "637f20cafde22ff8"]
    assert reader.skipped == 2
    assert "record 1" in caplog.text and "state/past/valid" in caplog.text
    assert "record 2" in caplog.text and "CRC mismatch" in caplog.text
    with pytest.raises(SceneError, match="state/past/valid"):
        list(read_scenes(path))


def test_bad_paths_are_errors_naming_them(tmp_path):
    with pytest.raises(RecordError, match="nothing.tfrecord: no such file"):
        read_scenes(tmp_path / "nothing.tfrecord")
    with pytest.raises(RecordError, match=r"\*.tfrecord: no file matches"):
        read_scenes(str(tmp_path / "*.tfrecord"))
    with pytest.raises(RecordError, match="not a file"):
        read_scenes(tmp_path)


def test_empty_file_is_an_error(tmp_path):
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    with pytest.raises(RecordError, match="empty.tfrecord: empty file"):
        list(read_scenes(empty))


def test_empty_record_is_an_error(tmp_path):
    path = tmp_path / "one-empty-record.tfrecord"
    write_records(path, [b""])
    with pytest.raises(SceneError, match="record 0"):
        list(read_scenes(path))


def test_write_scenes_is_atomic(tmp_path, make_scene):
    path = tmp_path / "out.tfrecord"
    write_scenes(path, [make_scene(0)])
    before = path.read_bytes()
    broken = make_scene(1)
    broken.is_sdc[:] = False
    with pytest.raises(SceneError) as caught:
        write_scenes(path, [make_scene(2), broken])
    assert f"{path}, record 1" in str(caught.value)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["out.tfrecord"]


def test_write_scenes_with_its_arguments_swapped_says_so_and_writes_nothing(tmp_path, make_scene, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(TypeError, match=r"write_scenes\(path, scenes\): the first argument is the file to write, "
                                        r"got list"):
        write_scenes([make_scene(0)], "out.tfrecord")
    assert os.listdir(tmp_path) == []
