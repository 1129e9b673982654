"""Checks the data layer against Waymo's reference (TensorFlow + waymo-open-dataset), on the real samples.

Run with the reference venv, from the repository root:

    /work/refvenv/bin/python tools/parity/reference_parity.py [WOMD_DIR]

The two sides cannot share a process (the project's generated protos need a newer protobuf than
TensorFlow's), so this script calls itself under .venv/bin/python with --ours for our side, passing files
through a temporary folder. It checks:
  1. our .proto files against Waymo's and TensorFlow's descriptors: every message, field (number, name,
     label, type, packedness, default, oneof) and enum value;
  2. TFRecord framing both ways: TF-written files (plain, GZIP) read by us, ours read by tf.data;
  3. our reading of the real motion tf.Example against `parse_tf_example`, all 56 features, exactly;
  4. our writer: the real Example read and written again gives the same 72 features, and Waymo's
     `parse_tf_example` and ground-truth grid code accept the Example we make from the real Scenario.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OUR_PROTOS = ("feature", "example", "map", "scenario")


def ours(womd: Path, scratch: Path) -> None:
    """Our side, under the project's venv: writes what the reference side checks."""
    from google.protobuf import descriptor_pb2

    from ofmpnet.data import TFRecordReader, read_scenes, write_records, write_scenes
    from ofmpnet.protos import example_pb2, feature_pb2, map_pb2, scenario_pb2

    files = descriptor_pb2.FileDescriptorSet()
    for module in (feature_pb2, example_pb2, map_pb2, scenario_pb2):
        module.DESCRIPTOR.CopyToProto(files.file.add())
    (scratch / "descriptors.bin").write_bytes(files.SerializeToString())

    for name in ("tf_written.tfrecord", "tf_written.tfrecord.gz"):
        payloads = [record.data.hex() for record in TFRecordReader(scratch / name)]
        (scratch / f"{name}.ours.json").write_text(json.dumps(payloads))
    payloads = [bytes([i]) * (i * 37) for i in range(20)]
    write_records(scratch / "ours.tfrecord", payloads)
    write_records(scratch / "ours.tfrecord.gz", payloads)

    (example_scene,) = read_scenes(womd / "motion_data_one_example.tfrecord")
    np.savez(scratch / "example_scene.npz", **_scene_arrays(example_scene))
    write_scenes(scratch / "rewritten_example.tfrecord", [example_scene])
    (scenario_scene,) = read_scenes(womd / "motion_data_one_scenario.tfrecord")
    np.savez(scratch / "scenario_scene.npz", **_scene_arrays(scenario_scene))
    write_scenes(scratch / "scenario_example.tfrecord.gz", [scenario_scene])


def _scene_arrays(scene) -> dict[str, np.ndarray]:
    import dataclasses

    return {field.name: np.asarray(getattr(scene, field.name)) for field in dataclasses.fields(scene)}


def reference(womd: Path) -> int:
    """The reference side, under the reference venv."""
    import tensorflow as tf

    failures: list[str] = []
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        rng = np.random.default_rng(0)
        tf_payloads = [rng.bytes(int(n)) for n in rng.integers(0, 5000, size=25)]
        for name, options in (("tf_written.tfrecord", None), ("tf_written.tfrecord.gz", "GZIP")):
            with tf.io.TFRecordWriter(str(scratch / name), options=options) as writer:
                for payload in tf_payloads:
                    writer.write(payload)
        subprocess.run(
            [str(ROOT / ".venv/bin/python"), __file__, "--ours", str(scratch), str(womd)], check=True, cwd=ROOT
        )
        failures += check_descriptors(scratch / "descriptors.bin")
        failures += check_framing(scratch, tf_payloads)
        failures += check_example_reading(womd, scratch)
        failures += check_writer(womd, scratch)
    for failure in failures:
        print("FAIL", failure)
    print("all reference checks passed" if not failures else f"{len(failures)} reference check(s) failed")
    return 1 if failures else 0


def check_descriptors(path: Path) -> list[str]:
    from google.protobuf import descriptor_pb2
    from tensorflow.core.example import example_pb2, feature_pb2
    from waymo_open_dataset.protos import map_pb2, scenario_pb2

    ours_set = descriptor_pb2.FileDescriptorSet.FromString(path.read_bytes())
    failures = []
    for our_file, module in zip(ours_set.file, (feature_pb2, example_pb2, map_pb2, scenario_pb2), strict=True):
        theirs = descriptor_pb2.FileDescriptorProto()
        module.DESCRIPTOR.CopyToProto(theirs)
        if (our_file.syntax or "proto2") != (theirs.syntax or "proto2"):
            failures.append(f"{our_file.name}: syntax {our_file.syntax!r} vs {theirs.syntax!r}")
        failures += _compare_messages(our_file.name, our_file.message_type, theirs.message_type, our_file.syntax)
        failures += _compare_enums(our_file.name, our_file.enum_type, theirs.enum_type)
    print(f"descriptors: {len(ours_set.file)} files compared")
    return failures


# Scenario fields we leave undeclared on purpose (they need Waymo's lidar and camera-token protos).
_UNDECLARED = {"Scenario": {12, 13}}


def _compare_messages(where: str, ours_list, theirs_list, syntax: str) -> list[str]:
    failures = []
    ours_by_name = {message.name: message for message in ours_list}
    for theirs in theirs_list:
        message = ours_by_name.get(theirs.name)
        if message is None:
            failures.append(f"{where}: message {theirs.name} missing")
            continue
        ours_fields = {field.number: field for field in message.field}
        theirs_fields = {field.number: field for field in theirs.field}
        expected = set(theirs_fields) - _UNDECLARED.get(theirs.name, set())
        if set(ours_fields) != expected:
            failures.append(f"{where}: {theirs.name} field numbers {sorted(ours_fields)} vs {sorted(expected)}")
        for number in expected & set(ours_fields):
            a, b = ours_fields[number], theirs_fields[number]
            for attribute in ("name", "label", "type", "default_value", "oneof_index", "json_name"):
                if getattr(a, attribute) != getattr(b, attribute):
                    ours_value, theirs_value = getattr(a, attribute), getattr(b, attribute)
                    failures.append(f"{where}: {theirs.name}.{b.name} {attribute}: {ours_value!r} vs {theirs_value!r}")
            if a.type_name.rsplit(".", 1)[-1] != b.type_name.rsplit(".", 1)[-1]:
                failures.append(f"{where}: {theirs.name}.{b.name} type {a.type_name} vs {b.type_name}")
            if _packed(a, syntax) != _packed(b, syntax):
                failures.append(f"{where}: {theirs.name}.{b.name} packed differs")
        failures += _compare_messages(f"{where}:{theirs.name}", message.nested_type, theirs.nested_type, syntax)
        failures += _compare_enums(f"{where}:{theirs.name}", message.enum_type, theirs.enum_type)
        if message.options.map_entry != theirs.options.map_entry:
            failures.append(f"{where}: {theirs.name} map_entry differs")
    return failures


def _packed(field, syntax: str) -> bool:
    scalar = field.type not in (field.TYPE_MESSAGE, field.TYPE_STRING, field.TYPE_BYTES, field.TYPE_GROUP)
    if field.label != field.LABEL_REPEATED or not scalar:
        return False
    if field.options.HasField("packed"):
        return field.options.packed
    return syntax == "proto3"


def _compare_enums(where: str, ours_list, theirs_list) -> list[str]:
    ours_by_name = {enum.name: enum for enum in ours_list}
    failures = []
    for theirs in theirs_list:
        enum = ours_by_name.get(theirs.name)
        values = None if enum is None else [(v.name, v.number) for v in enum.value]
        if values != [(v.name, v.number) for v in theirs.value]:
            failures.append(f"{where}: enum {theirs.name} differs: {values}")
    return failures


def check_framing(scratch: Path, tf_payloads: list[bytes]) -> list[str]:
    import tensorflow as tf

    failures = []
    for name in ("tf_written.tfrecord", "tf_written.tfrecord.gz"):
        read = [bytes.fromhex(h) for h in json.loads((scratch / f"{name}.ours.json").read_text())]
        if read != tf_payloads:
            failures.append(f"framing: our reading of TF's {name} differs")
    expected = [bytes([i]) * (i * 37) for i in range(20)]
    for name, compression in (("ours.tfrecord", ""), ("ours.tfrecord.gz", "GZIP")):
        read = [r.numpy() for r in tf.data.TFRecordDataset(str(scratch / name), compression_type=compression)]
        if read != expected:
            failures.append(f"framing: tf.data's reading of our {name} differs")
    print("framing: TF -> ours and ours -> TF compared (plain and GZIP)")
    return failures


def _reference_parse(path: Path, compression: str = "") -> tuple[dict[str, np.ndarray], object]:
    import tensorflow as tf
    from waymo_open_dataset.utils import occupancy_flow_data

    (record,) = list(tf.data.TFRecordDataset(str(path), compression_type=compression))
    parsed = occupancy_flow_data.parse_tf_example(record)
    return {key: np.asarray(value.numpy()) for key, value in parsed.items()}, record


def _features_from_scene(scene: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The 56 parse_tf_example features, rebuilt from our Scene arrays."""
    spans = (("past", slice(0, 10)), ("current", slice(10, 11)), ("future", slice(11, 91)))
    out = {
        "scenario/id": np.array(str(scene["scenario_id"]).encode()),
        "roadgraph_samples/xyz": scene["roadgraph_xyz"],
        "roadgraph_samples/dir": scene["roadgraph_dir"],
        "roadgraph_samples/type": scene["roadgraph_type"][:, None],
        "roadgraph_samples/id": scene["roadgraph_id"][:, None],
        "roadgraph_samples/valid": scene["roadgraph_valid"][:, None].astype(np.int64),
        "state/id": scene["agent_id"].astype(np.float32),
        "state/type": scene["agent_type"].astype(np.float32),
    }
    padding = scene["agent_id"] < 0
    out["state/is_sdc"] = np.where(padding, -1, scene["is_sdc"]).astype(np.int64)
    out["state/tracks_to_predict"] = np.where(padding, -1, scene["tracks_to_predict"]).astype(np.int64)
    for span, window in spans:
        for name in ("x", "y", "z", "bbox_yaw", "length", "width", "height", "velocity_x", "velocity_y", "vel_yaw",
                     "timestamp_micros", "valid"):
            value = scene[name][:, window]
            out[f"state/{span}/{name}"] = value.astype(np.int64) if name == "valid" else value
        if span != "future":
            for suffix in ("state", "valid", "x", "y", "z"):
                value = scene[f"traffic_light_{suffix}"][window]
                out[f"traffic_light_state/{span}/{suffix}"] = value.astype(np.int64) if suffix == "valid" else value
    return out


def _compare_features(label: str, reference: dict[str, np.ndarray], ours: dict[str, np.ndarray]) -> list[str]:
    failures = []
    if set(reference) != set(ours):
        failures.append(f"{label}: feature sets differ: {sorted(set(reference) ^ set(ours))}")
    for key in sorted(set(reference) & set(ours)):
        a, b = reference[key], ours[key]
        if a.shape != b.shape or a.dtype != b.dtype or not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
            failures.append(f"{label}: {key} differs ({a.shape} {a.dtype} vs {b.shape} {b.dtype})")
    print(f"{label}: {len(reference)} features compared")
    return failures


def check_example_reading(womd: Path, scratch: Path) -> list[str]:
    reference_features, _ = _reference_parse(womd / "motion_data_one_example.tfrecord")
    scene = dict(np.load(scratch / "example_scene.npz"))
    ours_features = _features_from_scene(scene)
    return _compare_features("real tf.Example, parse_tf_example vs ours", reference_features, ours_features)


def check_writer(womd: Path, scratch: Path) -> list[str]:
    import tensorflow as tf
    from tensorflow.core.example import example_pb2
    from waymo_open_dataset.protos import occupancy_flow_metrics_pb2
    from waymo_open_dataset.utils import occupancy_flow_data, occupancy_flow_grids

    failures = []
    (original,) = list(tf.data.TFRecordDataset(str(womd / "motion_data_one_example.tfrecord")))
    (rewritten,) = list(tf.data.TFRecordDataset(str(scratch / "rewritten_example.tfrecord")))
    a = example_pb2.Example.FromString(original.numpy()).features.feature
    b = example_pb2.Example.FromString(rewritten.numpy()).features.feature
    if set(a) != set(b):
        failures.append(f"writer: rewritten features differ in keys: {sorted(set(a) ^ set(b))}")
    failures += [f"writer: rewritten feature {key} differs" for key in sorted(set(a) & set(b)) if a[key] != b[key]]
    print(f"writer: real tf.Example read and rewritten, {len(a)} features compared")

    reference_features, record = _reference_parse(scratch / "scenario_example.tfrecord.gz", "GZIP")
    scene = dict(np.load(scratch / "scenario_scene.npz"))
    failures += _compare_features("Scenario -> our tf.Example, parse_tf_example vs ours", reference_features,
                                  _features_from_scene(scene))
    config = occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig()
    from google.protobuf import text_format

    text_format.Parse((womd / "challenge_config.textproto").read_text(), config)
    inputs = occupancy_flow_data.parse_tf_example(record[tf.newaxis][0])
    inputs = occupancy_flow_data.add_sdc_fields({key: value[tf.newaxis] for key, value in inputs.items()})
    grids = occupancy_flow_grids.create_ground_truth_timestep_grids(inputs, config)
    occupancy = float(tf.reduce_sum(grids.vehicles.current_occupancy))
    print(f"writer: Waymo's grids of our Scenario-made Example: vehicle current occupancy sum {occupancy:.1f}")
    if not occupancy > 0:
        failures.append("writer: Waymo's grids of our Scenario-made Example show no vehicle")
    return failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ours", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("womd", nargs="?", type=Path, default=ROOT.parent / "shared" / "data" / "womd")
    args = parser.parse_args()
    if args.ours is not None:
        ours(args.womd, args.ours)
        return 0
    return reference(args.womd)


if __name__ == "__main__":
    sys.exit(main())
