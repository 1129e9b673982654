"""Challenge submissions: the byte layout, quantisation, metadata, `ofmpnet predict` / `ofmpnet submit`
and the round trip predict -> archive -> decode -> metrics."""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import subprocess
import sys
import tarfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from ofmpnet import inference
from ofmpnet.cli import main
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.data import read_scenes
from ofmpnet.errors import SubmissionError
from ofmpnet.inference import load_model, predict, read_scenario_ids, sample_batches
from ofmpnet.metrics import METRIC_NAMES, MetricsAccumulator
from ofmpnet.models.registry import count_parameters
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.submission import (
    build_metadata,
    check_submission,
    decode_scenario,
    dequantize,
    encode_scenario,
    format_parameter_count,
    pack_submission,
    quantize,
    read_submission,
    shard_name,
    write_submission,
)
from ofmpnet.task import TaskConfig

EXAMPLE_METADATA = BUILTIN_CONFIGS / "submission.example.yaml"
TINY = TaskConfig(grid_height_cells=8, grid_width_cells=6, sdc_y_in_grid=4, sdc_x_in_grid=3)


def metadata_values() -> dict:
    return yaml.safe_load(EXAMPLE_METADATA.read_text()) | {"num_model_parameters": "1K"}


def tiny_grids(seed: int, task: TaskConfig = TINY) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = (task.num_waypoints, task.grid_height_cells, task.grid_width_cells)
    return {"observed_occupancy": rng.uniform(size=(*shape, 1)), "occluded_occupancy": rng.uniform(size=(*shape, 1)),
            "flow": rng.uniform(-200, 200, size=(*shape, 2))}


def write_tiny_shards(folder: Path, shards: list[list[submission_pb2.ScenarioPrediction]]) -> Path:
    """The shards i-of-len(shards) with the example metadata, in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    for index, predictions in enumerate(shards):
        shard = build_metadata(metadata_values())
        shard.scenario_predictions.extend(predictions)
        (folder / shard_name(index, len(shards))).write_bytes(shard.SerializeToString())
    return folder


def task_yaml(path: Path, task: TaskConfig) -> Path:
    path.write_text(yaml.safe_dump({"task": dataclasses.asdict(task)}))
    return path


# The byte layout and quantisation.

def test_decode_reads_the_challenge_byte_layout():
    h, w = TINY.grid_height_cells, TINY.grid_width_cells
    observed = np.arange(h * w, dtype=np.uint8).reshape(h, w, 1) * 5
    dx = np.add.outer(np.arange(h), np.zeros(w, int)) - 3  # dx varies along rows, dy along columns
    dy = np.add.outer(np.zeros(h, int), np.arange(w)) * -20
    interleaved = bytes(value & 0xFF for pair in zip(dx.flat, dy.flat) for value in pair)  # row-major (dx, dy)
    prediction = submission_pb2.ScenarioPrediction(scenario_id="hand-made")
    for k in range(TINY.num_waypoints):
        prediction.waypoints.add(observed_vehicles_occupancy=zlib.compress(observed.tobytes()),
                                 occluded_vehicles_occupancy=zlib.compress(bytes([255 - k]) * (h * w)),
                                 all_vehicles_flow=zlib.compress(interleaved))
    grids = decode_scenario(prediction, TINY)
    assert {key: value.shape for key, value in grids.items()} == {
        "observed_occupancy": (8, h, w, 1), "occluded_occupancy": (8, h, w, 1), "flow": (8, h, w, 2)}
    assert all(value.dtype == np.float32 for value in grids.values())
    np.testing.assert_array_equal(grids["observed_occupancy"][3], observed / np.float32(255))
    np.testing.assert_array_equal(grids["occluded_occupancy"][5], np.full((h, w, 1), np.float32(250) / 255))
    np.testing.assert_array_equal(grids["flow"][7, ..., 0], dx)
    np.testing.assert_array_equal(grids["flow"][7, ..., 1], dy)


def test_encode_writes_what_the_tutorial_writes_and_decodes_back():
    grids = tiny_grids(0)
    prediction = encode_scenario("a", grids)
    assert prediction.scenario_id == "a" and len(prediction.waypoints) == TINY.num_waypoints
    waypoint = prediction.waypoints[2]
    # Waymo's tutorial, byte for byte.
    assert waypoint.observed_vehicles_occupancy == zlib.compress(
        np.round(grids["observed_occupancy"][2] * 255).astype(np.uint8).tobytes())
    assert waypoint.all_vehicles_flow == zlib.compress(
        np.clip(np.round(grids["flow"][2]), -128, 127).astype(np.int8).tobytes())
    decoded = decode_scenario(prediction, TINY)
    expected = dequantize(quantize(grids))
    for key in grids:
        np.testing.assert_array_equal(decoded[key], expected[key])


def test_quantisation_error_is_at_most_half_a_step():
    p = np.random.default_rng(1).uniform(size=100_000)
    q = quantize({"observed_occupancy": p, "occluded_occupancy": p, "flow": np.zeros(2)})
    assert q["observed_occupancy"].dtype == np.uint8 and q["flow"].dtype == np.int8
    assert np.abs(p - q["observed_occupancy"] / 255).max() <= 1 / 510 + 1e-7
    edges = quantize({"observed_occupancy": np.array([0.0, 1.0, 0.5 / 255, 1.5 / 255, 1.2, -0.1]),
                      "occluded_occupancy": np.zeros(1), "flow": np.zeros(1)})["observed_occupancy"]
    assert edges.tolist() == [0, 255, 0, 2, 255, 0]  # half to even, as numpy's round; out-of-range clipped
    flow = np.array([-300.0, -128.6, -128.4, -127.5, -0.5, 0.5, 1.5, 2.49, 126.5, 127.4, 127.6, 1e6])
    quantized = quantize({"observed_occupancy": np.zeros(1), "occluded_occupancy": np.zeros(1), "flow": flow})["flow"]
    assert quantized.tolist() == [-128, -128, -128, -128, 0, 0, 2, 2, 126, 127, 127, 127]
    with pytest.raises(SubmissionError, match="NaN"):
        encode_scenario("nan", {**tiny_grids(0), "flow": np.full((8, 8, 6, 2), np.nan)})


def test_parameter_counts_are_integers_with_a_suffix():
    assert [format_parameter_count(n) for n in (0, 499, 1_499, 200_000, 999_600, 13_245_000, 2_400_000_000)] == [
        "0K", "0K", "1K", "200K", "1M", "13M", "2B"]


# Metadata.

def test_metadata_requires_the_fields_the_server_needs():
    with pytest.raises(SubmissionError) as error:
        build_metadata({"account_name": "me@example.com", "uses_lidar_data": False})
    message = str(error.value)
    for name in ("unique_method_name", "authors", "uses_camera_data", "uses_public_model_pretraining",
                 "num_model_parameters"):
        assert name in message
    assert "uses_lidar_data" not in message and "account_name" not in message  # an explicit false is set
    assert "give them in the YAML of --metadata" in message and "--unique-method-name" in message
    metadata = build_metadata(metadata_values() | {"authors": "Solo Author"})
    assert list(metadata.authors) == ["Solo Author"] and metadata.HasField("uses_camera_data")
    for bad, match in [({"num_model_parameters": "13.2M"}, "suffix"), ({"num_model_parameters": "200"}, "suffix"),
                       ({"num_model_parameters": "\u0661\u0662M"}, "suffix"),  # \d would take Arabic-Indic digits
                       ({"uses_public_model_pretraining": True}, "public_model_names"),
                       ({"uses_lidar_data": "no"}, "true or false"), ({"authors": [1, 2]}, "list of text"),
                       ({"team": "x"}, "unknown")]:
        with pytest.raises(SubmissionError, match=match):
            build_metadata(metadata_values() | bad)


def test_predict_refuses_incomplete_metadata_and_writes_nothing(sim_dataset, tmp_path, capsys):
    out = tmp_path / "shards"
    code = main(["predict", "--model", "cv", "--data", str(sim_dataset / "tf_example" / "testing" / "*"),
                 "--out", str(out), "--account-name", "me@example.com", "--uses-lidar-data", "false", "--quiet"])
    assert code == 2
    error = capsys.readouterr().err
    assert "required field(s) missing: unique_method_name, authors, uses_camera_data" in error
    assert ("give them in the YAML of --metadata (`ofmpnet configs show submission.example` prints one) or as flags "
            "(--unique-method-name, --authors, --uses-camera-data, --uses-public-model-pretraining)") in error
    assert len(error.strip().splitlines()) == 1  # one line, no traceback
    assert not out.exists()


def test_predict_refuses_other_grids_and_stale_folders(sim_dataset, tmp_path):
    metadata = build_metadata(metadata_values())
    data = sim_dataset / "tf_example" / "testing" / "*"
    with pytest.raises(SubmissionError, match=r"grid_height_cells=128 \(challenge: 256\)"):
        write_submission(load_model("cv", preset="small"), data, tmp_path / "a", metadata)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / shard_name(0, 5)).write_bytes(b"")
    with pytest.raises(SubmissionError, match="another submission"):
        write_submission(load_model("cv"), data, tmp_path / "b", metadata)


def test_predict_with_no_scene_to_write_is_an_error_and_leaves_no_shard(sim_dataset, tmp_path, capsys):
    (tmp_path / "ids.txt").write_text("not-in-the-data\n")
    out = tmp_path / "shards"
    code = main(["predict", "--model", "cv", "--data", str(sim_dataset / "tf_example" / "testing" / "*"),
                 "--out", str(out), "--scenario-ids", str(tmp_path / "ids.txt"), "--metadata", str(EXAMPLE_METADATA),
                 "--quiet"])
    assert code == 2
    assert "none of the 1 listed scenario ids is in the 2 files from" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())  # no empty shard is left to be rejected


# The acceptance test: the simulated testing split, end to end.

@pytest.fixture(scope="module")
def testing_submission(sim_dataset, tmp_path_factory) -> dict[str, Path]:
    """`ofmpnet predict` of the paper-size `cv` model on the simulated testing split, with an archive."""
    root = tmp_path_factory.mktemp("testing_submission")
    paths = {"shards": root / "shards", "archive": root / "submit_testing.tar.gz",
             "ids": sim_dataset / "occupancy_flow_challenge" / "testing_scenario_ids.txt"}
    code = main(["predict", "--model", "cv", "--data", str(sim_dataset / "tf_example" / "testing" / "*"),
                 "--out", str(paths["shards"]), "--scenario-ids", str(paths["ids"]),
                 "--metadata", str(EXAMPLE_METADATA),
                 "--unique-method-name", "cv-test", "--uses-camera-data", "false", "--archive", str(paths["archive"]),
                 "--quiet"])
    assert code == 0
    return paths


def test_testing_archive_passes_the_check(testing_submission, sim_dataset, capsys):
    capsys.readouterr()
    archive, ids = str(testing_submission["archive"]), str(testing_submission["ids"])
    assert main(["submit", "--check", archive, "--scenario-ids", ids]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["shards"] == 2 and report["scenarios"] == 6
    decoded = read_submission(testing_submission["archive"])
    assert set(decoded) == read_scenario_ids(testing_submission["ids"])
    assert decoded[next(iter(decoded))]["flow"].shape == (8, 256, 256, 2)


def test_one_shard_per_input_shard_with_the_metadata(testing_submission, sim_dataset):
    inputs = sorted((sim_dataset / "tf_example" / "testing").glob("*"))
    names = [shard_name(i, 2) for i in range(2)]
    assert names == ["occupancy_flow_submission.binproto-00000-of-00002",
                     "occupancy_flow_submission.binproto-00001-of-00002"]
    assert sorted(path.name for path in testing_submission["shards"].iterdir()) == names
    with tarfile.open(testing_submission["archive"]) as tar:
        assert tar.getnames() == names  # flat
    for name, path in zip(names, inputs):
        shard = submission_pb2.ChallengeSubmission.FromString((testing_submission["shards"] / name).read_bytes())
        assert [p.scenario_id for p in shard.scenario_predictions] == [s.scenario_id for s in read_scenes(path)]
        assert all(len(p.waypoints) == 8 for p in shard.scenario_predictions)
        assert (shard.unique_method_name, shard.account_name, shard.num_model_parameters) == (
            "cv-test", "me@example.com", "0K")  # flag over YAML; cv has no parameters
        assert shard.HasField("uses_lidar_data") and shard.HasField("uses_public_model_pretraining")


def test_tutorial_style_archive_is_read(testing_submission, tmp_path):
    archive = tmp_path / "tutorial.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:  # as `tar czf ... -C shards .` makes it
        tar.add(testing_submission["shards"], arcname=".")
    report = check_submission(archive, read_scenario_ids(testing_submission["ids"]))
    assert report.ok, report.to_dict()


# The round trip, with a learned model's soft predictions.

def test_round_trip_loses_only_the_quantisation(sim_dataset, small_checkpoint, tmp_path, monkeypatch):
    # What `predict` saw and said, recorded as it ran (truth built alongside), for the unquantised scores.
    batches, predictions = [], []

    def recorded_batches(*args, **kwargs):
        for batch in sample_batches(*args, **{**kwargs, "with_targets": True}):
            batches.append(batch)
            yield batch

    def recorded_predict(model, inputs):
        grids = predict(model, inputs)
        predictions.append({key: value.numpy().copy() for key, value in grids.items()})
        return grids

    monkeypatch.setattr(inference, "sample_batches", recorded_batches)  # under predict_scenes, the one loop
    monkeypatch.setattr(inference, "predict", recorded_predict)
    data = sorted(str(path) for path in (sim_dataset / "tf_example" / "validation").glob("*"))
    ids = sorted(read_scenario_ids(sim_dataset / "occupancy_flow_challenge" / "validation_scenario_ids.txt"))[:4]
    (tmp_path / "ids.txt").write_text("\n".join(ids) + "\n")
    archive = tmp_path / "validation.tar.gz"
    metadata = tmp_path / "metadata.yaml"  # the parameter count left empty: the model's own is filled in
    metadata.write_text(EXAMPLE_METADATA.read_text() + "\nnum_model_parameters:\n")
    code = main(["predict", "--checkpoint", str(small_checkpoint), "--data", *data, "--out", str(tmp_path / "shards"),
                 "--scenario-ids", str(tmp_path / "ids.txt"), "--metadata", str(metadata), "--allow-any-task",
                 "--archive", str(archive), "--quiet"])
    assert code == 0
    model = load_model(small_checkpoint)
    task = model.feature_config.task
    shard = submission_pb2.ChallengeSubmission.FromString((tmp_path / "shards" / shard_name(0, 2)).read_bytes())
    assert shard.num_model_parameters == format_parameter_count(count_parameters(model))
    assert main(["submit", "--check", str(archive), "--scenario-ids", str(tmp_path / "ids.txt"),
                 "--task", str(task_yaml(tmp_path / "task.yaml", task))]) == 0
    decoded = read_submission(archive, task)
    assert sorted(decoded) == ids == sorted(i for batch in batches for i in batch.scenario_ids)

    unquantised, round_trip = MetricsAccumulator(task), MetricsAccumulator(task)
    for batch, pred in zip(batches, predictions, strict=True):
        for j, scenario_id in enumerate(batch.scenario_ids):
            expected = dequantize(quantize({key: value[j] for key, value in pred.items()}))
            for key, value in expected.items():  # nothing lost but the quantisation
                np.testing.assert_array_equal(decoded[scenario_id][key], value, err_msg=key)
        truth = batch.targets.truth_grids()
        unquantised.update(truth, pred)
        round_trip.update(truth, {key: np.stack([decoded[i][key] for i in batch.scenario_ids]) for key in pred})
    before, after = unquantised.compute(), round_trip.compute()
    # Occupancy moves by at most 1/510 a cell, flow by at most half a cell a component; the warp of the
    # flow-grounded occupancy moves with the flow, a lot for this untrained model's sub-cell flows.
    tolerances = {"vehicles_flow_epe": 0.5 * np.sqrt(2), "vehicles_flow_warped_occupancy_auc": 0.1,
                  "vehicles_flow_warped_occupancy_iou": 0.1}
    for name in METRIC_NAMES:
        assert abs(before[name] - after[name]) <= tolerances.get(name, 0.01), (name, before[name], after[name])
    assert before["num_waypoints_with_flow"] == after["num_waypoints_with_flow"]


# Several processes.

def test_two_torchrun_processes_write_the_single_process_submission(sim_dataset, small_checkpoint, tmp_path,
                                                                   free_port):
    # 2 files of 3 scenes, batches of 2: the ranks get 2 and 1 scenes of the first file; the listed ids leave
    # out the second file's record 1, rank 1's only scene there, and add one that no file holds.
    files = sorted((sim_dataset / "tf_example" / "validation").glob("*"))
    scenes = [[scene.scenario_id for scene in read_scenes(path)] for path in files]
    assert [len(ids) for ids in scenes] == [3, 3]
    wanted = [*scenes[0], scenes[1][0], scenes[1][2]]
    (tmp_path / "ids.txt").write_text("\n".join([*wanted, "not-in-the-data"]) + "\n")
    args = ["predict", "--checkpoint", str(small_checkpoint), "--data", str(files[0].parent / "*"),
            "--scenario-ids", str(tmp_path / "ids.txt"), "--metadata", str(EXAMPLE_METADATA), "--allow-any-task",
            "--batch-size", "2", "--device", "cpu", "--quiet"]
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}  # as torchrun sets it: the same float rounding
    one = subprocess.run([sys.executable, "-m", "ofmpnet.cli", *args, "--out", str(tmp_path / "one"),
                          "--archive", str(tmp_path / "one.tar.gz")], env=environment, capture_output=True,
                         text=True, timeout=300)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                          str(free_port), "-m", "ofmpnet.cli", *args, "--out", str(tmp_path / "two"),
                          "--archive", str(tmp_path / "two.tar.gz")], env=environment, capture_output=True,
                         text=True, timeout=300)
    assert two.returncode == 0, two.stdout + two.stderr
    summaries = [json.loads(line) for line in two.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1  # printed by the first rank only
    assert summaries[0] | {"out": None, "archive": None} == json.loads(one.stdout) | {"out": None, "archive": None}
    assert summaries[0]["scenarios"] == 5 and summaries[0]["missing"] == 1  # over both ranks' scenes

    task = load_model(small_checkpoint).feature_config.task
    (tmp_path / "wanted.txt").write_text("\n".join(wanted) + "\n")
    assert main(["submit", "--check", str(tmp_path / "two.tar.gz"), "--scenario-ids", str(tmp_path / "wanted.txt"),
                 "--task", str(task_yaml(tmp_path / "task.yaml", task))]) == 0
    for name in (shard_name(0, 2), shard_name(1, 2)):  # the scenes in record order, as one process writes them
        shard_one, shard_two = (submission_pb2.ChallengeSubmission.FromString((tmp_path / run / name).read_bytes())
                                for run in ("one", "two"))
        assert [p.scenario_id for p in shard_two.scenario_predictions] == [
            p.scenario_id for p in shard_one.scenario_predictions]
    single, split = read_submission(tmp_path / "one.tar.gz", task), read_submission(tmp_path / "two.tar.gz", task)
    assert sorted(split) == sorted(single) == sorted(wanted)
    # A scene's batch differs between the runs (2 scenes in one process, 1 on a rank), and with it the float
    # rounding of the convolutions on some CPUs (seen on an AMD EPYC): a value on a quantization boundary can
    # round one step the other way. Another scene's grids, or a shifted one, would differ in most cells.
    for scenario_id, grids in single.items():
        for key, value in grids.items():
            step = 1 / 255 if key.endswith("occupancy") else 1
            apart = np.abs(split[scenario_id][key] - value)
            assert apart.max() <= step * 1.001 and np.mean(apart > 0) < 1e-3, (scenario_id, key, apart.max(),
                                                                               np.mean(apart > 0))


@pytest.mark.parametrize("case, message", [("stale", "holds shards of another submission"),
                                           ("nothing listed", "none of the 1 listed scenario ids is in")])
def test_two_torchrun_processes_refuse_alike(case, message, sim_dataset, tmp_path, free_port):
    (tmp_path / "ids.txt").write_text("not-in-the-data\n")
    out = tmp_path / "out"
    out.mkdir()
    stale = [shard_name(0, 5)] if case == "stale" else []
    for name in stale:
        (out / name).write_bytes(b"")
    args = {"stale": [], "nothing listed": ["--scenario-ids", str(tmp_path / "ids.txt")]}[case]
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(free_port),
               "-m", "ofmpnet.cli", "predict", "--model", "cv", "--preset", "small", "--allow-any-task",
               "--data", str(sim_dataset / "tf_example" / "testing" / "*"), "--out", str(out),
               "--metadata", str(EXAMPLE_METADATA), "--device", "cpu", "--quiet", *args]
    result = subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode != 0
    # Said by each rank: one left waiting in a collective would be stopped by torchrun, saying nothing.
    assert (result.stdout + result.stderr).count(message) == 2, result.stdout + result.stderr
    assert sorted(path.name for path in out.iterdir()) == stale


# --check finds what is wrong.

def test_check_reports_missing_extra_duplicate_and_malformed_scenarios(tmp_path, capsys):
    good = [encode_scenario(f"ok{i}", tiny_grids(i)) for i in range(4)]
    broken = {}
    for reason in ("waypoints", "size", "zlib", "truncated", "field"):
        broken[reason] = encode_scenario(f"bad-{reason}", tiny_grids(9))
    del broken["waypoints"].waypoints[-1]
    broken["size"].waypoints[1].observed_vehicles_occupancy = zlib.compress(bytes(40))
    broken["zlib"].waypoints[2].all_vehicles_flow = b"not zlib at all"
    broken["truncated"].waypoints[3].occluded_vehicles_occupancy = zlib.compress(bytes(48))[:-5]
    broken["field"].waypoints[0].ClearField("all_vehicles_flow")
    folder = write_tiny_shards(tmp_path / "shards", [good[:2] + [broken["waypoints"], broken["size"]],
                                                     good[1:] + [broken["zlib"], broken["truncated"], broken["field"]]])
    archive = tmp_path / "bad.tar.gz"
    pack_submission(folder, archive)
    ids = {"ok0", "ok1", "ok2", "ok3"} | {f"bad-{reason}" for reason in broken} | {"never-predicted"}
    (tmp_path / "ids.txt").write_text("\n".join(sorted(ids - {"ok3"})))

    code = main(["submit", "--check", str(archive), "--scenario-ids", str(tmp_path / "ids.txt"),
                 "--task", str(task_yaml(tmp_path / "task.yaml", TINY))])
    assert code == 1
    captured = capsys.readouterr()
    assert "not a valid submission" in captured.err
    report = json.loads(captured.out)
    assert not report["ok"] and report["shards"] == 2 and report["scenarios"] == 10 and report["problems"] == []
    assert report["missing"] == {"count": 1, "examples": ["never-predicted"]}
    assert report["duplicate"] == {"count": 1, "examples": ["ok1"]}
    assert report["extra"] == {"count": 1, "examples": ["ok3"]}
    reasons = report["malformed"]["examples"]
    assert report["malformed"]["count"] == 5
    assert "7 waypoints, expected 8" in reasons["bad-waypoints"]
    assert "decodes to 40 bytes, expected 48 (8x6x1)" in reasons["bad-size"]
    assert "not zlib data" in reasons["bad-zlib"]
    assert "truncated" in reasons["bad-truncated"]
    assert "all_vehicles_flow: missing" in reasons["bad-field"]
    with pytest.raises(SubmissionError, match="bad-waypoints"):
        read_submission(archive, TINY)
    # At the challenge's size every tiny scenario is the wrong size.
    assert len(check_submission(archive).malformed) == 9  # every id, once


def test_check_reports_problems_of_the_archive(tmp_path):
    folder = write_tiny_shards(tmp_path / "shards", [[encode_scenario("a", tiny_grids(0))],
                                                     [encode_scenario("b", tiny_grids(1))]])
    shard = submission_pb2.ChallengeSubmission.FromString((folder / shard_name(1, 2)).read_bytes())
    shard.ClearField("account_name")
    shard.ClearField("uses_camera_data")
    (folder / shard_name(1, 2)).write_bytes(shard.SerializeToString())
    archive = tmp_path / "odd.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(folder / shard_name(1, 2), arcname=shard_name(1, 2))
        tar.add(folder / shard_name(0, 2), arcname=f"testing/{shard_name(0, 2)}")
        (tmp_path / "README").write_text("hello")
        tar.add(tmp_path / "README", arcname="README")
    report = check_submission(archive, frozenset({"a", "b"}), TINY)
    problems = "\n".join(report.problems)
    assert not report.ok and report.scenarios == 2 and not report.malformed
    assert f"testing/{shard_name(0, 2)}: not a shard name" in problems
    assert "README: not a shard name" in problems
    assert f"1 of 2 shards missing: {shard_name(0, 2)}" in problems
    assert "required field(s) missing: account_name, uses_camera_data" in problems
    assert "metadata differs" in problems
    (tmp_path / "junk.tar.gz").write_bytes(b"\x1f\x8b not really gzip")
    junk = check_submission(tmp_path / "junk.tar.gz")
    assert not junk.ok and "not a readable tar archive" in junk.problems[-1]


def test_check_reports_damage_that_parses(tmp_path):
    """What the parsers let through and `check` must not: a gzip checksum that fails (tar stops reading
    before it), links, an archive not gzip-compressed, a member declaring more than a proto holds, fields the
    proto has not, text that is not UTF-8, bytes after a zlib stream."""
    name = shard_name(0, 1)
    folder = write_tiny_shards(tmp_path / "shards", [[encode_scenario("a", tiny_grids(0))]])
    pack_submission(folder, tmp_path / "good.tar.gz")
    damaged = bytearray((tmp_path / "good.tar.gz").read_bytes())
    damaged[-8] ^= 1  # the gzip trailer's CRC-32
    (tmp_path / "crc.tar.gz").write_bytes(damaged)
    assert check_submission(tmp_path / "good.tar.gz", task=TINY).ok
    (problem,) = check_submission(tmp_path / "crc.tar.gz", task=TINY).problems
    assert problem.startswith(f"{tmp_path / 'crc.tar.gz'}: not a readable tar archive: CRC check failed")

    with tarfile.open(tmp_path / "plain.tar", "w") as tar:
        tar.add(folder / name, arcname=name)
        link = tarfile.TarInfo("link")
        link.type, link.linkname = tarfile.SYMTYPE, name
        tar.addfile(link)
    problems = check_submission(tmp_path / "plain.tar", task=TINY).problems
    assert problems[0] == f"{tmp_path / 'plain.tar'}: not gzip-compressed; the server takes a gzip tar (tar czf)"
    assert "link: a symbolic link, not a regular file" in problems

    huge = tarfile.TarInfo(name)
    huge.size = 2**40
    (tmp_path / "huge.tar.gz").write_bytes(gzip.compress(huge.tobuf(tarfile.GNU_FORMAT) + bytes(1024)))
    assert check_submission(tmp_path / "huge.tar.gz", task=TINY).problems == [
        f"{name}: declares {2**40} bytes, more than a ChallengeSubmission can hold ({2**31 - 1})",
        f"{tmp_path / 'huge.tar.gz'}: not a readable tar archive: unexpected end of data"]

    trailing, unknown = encode_scenario("trailing", tiny_grids(1)), encode_scenario("unknown", tiny_grids(2))
    trailing.waypoints[2].all_vehicles_flow += b"\x00"
    unknown.waypoints[0].MergeFromString(b"\x20\x01")  # field 4, a varint
    folder = write_tiny_shards(tmp_path / "odd", [[trailing, unknown, encode_scenario("scenario-x", tiny_grids(3))],
                                                  [encode_scenario("b", tiny_grids(4))]])
    first, second = folder / shard_name(0, 2), folder / shard_name(1, 2)
    payload = first.read_bytes().replace(b"scenario-x", b"scenario-\xff")
    first.write_bytes(payload.replace(b"Author One", b"Author\xffOne"))
    second.write_bytes(second.read_bytes() + b"\x68\x05")  # field 13 of the ChallengeSubmission
    report = check_submission(folder, task=TINY)
    assert report.malformed == {
        "trailing": f"waypoint 2 all_vehicles_flow: 1 bytes after the zlib stream (in {first.name})",
        "unknown": f"waypoint 0 holds field number(s) [4], which Waypoint has not: damaged, or another proto "
                   f"(in {first.name})",
        "scenario-\\xff": f"scenario_id is not UTF-8 text (in {first.name})"}
    assert report.problems == [
        f"{first.name}: authors: not UTF-8 text",
        f"{second.name}: not a ChallengeSubmission proto: it holds field number(s) [13], which ChallengeSubmission "
        "has not: damaged, or another proto"]
    json.dumps(report.to_dict())
    with pytest.raises(SubmissionError, match=rf"^{folder}: {first.name}: scenario 'trailing': waypoint 2"):
        read_submission(folder, TINY)


# Atomic outputs.

def test_an_error_mid_way_leaves_only_complete_shards(sim_dataset, tmp_path, monkeypatch, capsys):
    calls = []

    def failing_predict(model, inputs):
        calls.append(1)
        grids = predict(model, inputs)
        if len(calls) > 1:  # the second shard's batch
            grids["flow"][0, 0, 0, 0, 0] = float("nan")
        return grids

    monkeypatch.setattr(inference, "predict", failing_predict)
    out, archive = tmp_path / "shards", tmp_path / "submission.tar.gz"
    code = main(["predict", "--model", "cv", "--preset", "small", "--allow-any-task", "--batch-size", "8",
                 "--data", str(sim_dataset / "tf_example" / "testing" / "*"), "--out", str(out),
                 "--metadata", str(EXAMPLE_METADATA), "--archive", str(archive), "--quiet"])
    assert code == 2 and "NaN" in capsys.readouterr().err
    assert sorted(path.name for path in out.iterdir()) == [shard_name(0, 2)]  # no half shard, no temporary
    assert not list(tmp_path.glob("*.tar.gz")) and not list(tmp_path.glob(".*"))
    assert len(read_submission(out, load_model("cv", preset="small").feature_config.task)) == 3
    with pytest.raises(SubmissionError, match=f"1 of 2 shards missing: {shard_name(1, 2)}"):
        pack_submission(out, archive)


def test_check_of_an_archive_for_another_grid_says_so_once_and_passes_with_that_grid(tmp_path):
    small = TaskConfig.load("small_grid")
    folder = write_tiny_shards(tmp_path / "shards", [[encode_scenario(f"s{i}", tiny_grids(i, small))
                                                      for i in range(2)]])
    report = check_submission(folder)
    assert len(report.malformed) == 2 and report.problems == [
        "every scenario holds 128x128 grids where the task's are 256x256: an archive written for another grid "
        "(`predict --allow-any-task`) is checked with that grid's --task (the built-in small_grid is the small "
        "preset's)"]
    assert check_submission(folder, task=small).ok
    assert check_submission(folder, task=TINY).problems == [  # and the other way round
        "every scenario holds grids larger than the task's 8x6: an archive written for another grid "
        "(`predict --allow-any-task`) is checked with that grid's --task (the built-in small_grid is the small "
        "preset's)"]
    mixed = write_tiny_shards(tmp_path / "mixed", [[encode_scenario("s", tiny_grids(0, small)),
                                                    encode_scenario("t", tiny_grids(1, TINY))]])
    assert check_submission(mixed).problems == []  # sizes of two grids: no single other grid to name
