"""`ofmpnet evaluate`: its numbers are the metrics' per-scene values averaged over scenes (recomputed here
scene by scene, and waypoint by waypoint), rows keep their order and names, the scenario-id filter
restricts, the table marks the best and the comparison with cv, and bad input is a clear error."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ofmpnet.cli import main
from ofmpnet.data import read_scenes
from ofmpnet.errors import EvaluationError
from ofmpnet.evaluate import evaluate_models, format_table
from ofmpnet.inference import load_model, predict
from ofmpnet.metrics import COUNT_NAMES, METRIC_NAMES, WAYPOINT_COUNT_NAMES, compute_metrics
from ofmpnet.samples import SampleBuilder
from ofmpnet.task import TaskConfig

OFFICIAL_KEYS = (
    "vehicles_observed_auc", "vehicles_occluded_auc", "vehicles_observed_iou", "vehicles_occluded_iou",
    "vehicles_flow_epe", "vehicles_flow_warped_occupancy_auc", "vehicles_flow_warped_occupancy_iou",
)
ROW_KEYS = {"name", "model", "source", *OFFICIAL_KEYS, *COUNT_NAMES, "num_scenes", "processes", "per_waypoint"}
WOMD_RECORDS = ("motion_data_one_example.tfrecord", "motion_data_one_scenario.tfrecord")


def predictions(source: str | Path, records: list[Path], preset: str,
                scenario_ids: set[str] | None = None) -> tuple[TaskConfig, list[tuple[dict, dict]]]:
    """The task of `source`'s model and its (truth, prediction) grids of each scene of `records` (in
    `scenario_ids`, when given)."""
    model = load_model(source, preset=preset)
    builder = SampleBuilder(model.feature_config)
    samples = [builder(scene) for scene in read_scenes(records)
               if scenario_ids is None or scene.scenario_id in scenario_ids]
    return model.feature_config.task, [(sample.targets.truth_grids(), predict(model, sample.inputs))
                                       for sample in samples]


def waypoint_slice(grids: dict, waypoint: int) -> dict:
    return {key: value[:, waypoint:waypoint + 1] for key, value in grids.items()}


def assert_row_is_the_mean(row: dict, singles: list[dict]) -> None:
    assert row["num_scenes"] == len(singles)
    for name in METRIC_NAMES:
        assert row[name] == pytest.approx(np.mean([single[name] for single in singles]), rel=1e-6, abs=1e-7), name
    for name in COUNT_NAMES:  # counts of (scene, waypoint) pairs, summed as counts
        assert row[name] == sum(single[name] for single in singles), name


def test_cv_on_the_real_womd_sample_is_the_mean_of_per_scene_metrics(womd_dir: Path, tmp_path: Path, capsys) -> None:
    records = [womd_dir / name for name in WOMD_RECORDS]
    code = main(["evaluate", "--model", "cv", "--task", str(womd_dir / "challenge_config.textproto"),
                 "--data", *map(str, records), "--out", str(tmp_path / "out"), "--device", "cpu", "--quiet"])
    assert code == 0
    rows = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert [row["name"] for row in rows] == ["cv"]
    (row,) = rows
    assert set(row) == ROW_KEYS
    task, scenes = predictions("cv", records, "paper")
    assert_row_is_the_mean(row, [compute_metrics(truth, pred, task) for truth, pred in scenes])
    # Both scenes count every waypoint (checked here), so a waypoint's value is the plain mean of the
    # per-scene values of that waypoint scored alone.
    assert len(row["per_waypoint"]) == 8
    for k, waypoint in enumerate(row["per_waypoint"]):
        assert set(waypoint) == {*OFFICIAL_KEYS, *WAYPOINT_COUNT_NAMES}
        assert [waypoint[name] for name in WAYPOINT_COUNT_NAMES] == [2, 2, 2]
        one_waypoint = dataclasses.replace(task, num_waypoints=1)
        singles = [compute_metrics(waypoint_slice(truth, k), waypoint_slice(pred, k), one_waypoint)
                   for truth, pred in scenes]
        for name in METRIC_NAMES:
            assert waypoint[name] == pytest.approx(np.mean([single[name] for single in singles]), rel=1e-6), (k, name)
    # ...and then the overall values are the means of the per-waypoint ones.
    for name in METRIC_NAMES:
        assert row[name] == pytest.approx(np.mean([waypoint[name] for waypoint in row["per_waypoint"]]), rel=1e-6)
    report = (tmp_path / "out" / "metrics.md").read_text()
    assert report in capsys.readouterr().out
    assert "| cv | " in report and "### cv, per waypoint" in report


def test_rows_keep_their_order_and_the_scenario_ids_restrict(
    sim_dataset: Path, small_checkpoint: Path, tmp_path: Path, caplog
) -> None:
    records = sorted((sim_dataset / "tf_example" / "validation").iterdir())
    all_ids = [scene.scenario_id for scene in read_scenes(records)]
    chosen = {all_ids[1], all_ids[4]}
    (tmp_path / "ids.txt").write_text("\n".join([*chosen, "not-in-the-data"]) + "\n")
    with caplog.at_level(logging.WARNING, logger="ofmpnet.evaluate"):
        code = main(["evaluate", "--checkpoint", str(small_checkpoint), "--model", "cv", "--preset", "small",
                     "--data", str(sim_dataset / "tf_example" / "validation" / "*"),
                     "--scenario-ids", str(tmp_path / "ids.txt"), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 0
    assert "1 of the 3 listed scenario ids are not in the data" in caplog.text
    rows = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert [(row["name"], row["model"]) for row in rows] == [("ofmpnet_swin_t (small)", "ofmpnet_swin_t"), ("cv", "cv")]
    assert all(set(row) == ROW_KEYS for row in rows)
    for row, source in zip(rows, (small_checkpoint, "cv")):
        task, scenes = predictions(source, records, "small", chosen)
        assert_row_is_the_mean(row, [compute_metrics(truth, pred, task) for truth, pred in scenes])
    # Per-waypoint counts add up to the overall waypoint counts.
    for row in rows:
        for count, name in zip(WAYPOINT_COUNT_NAMES, COUNT_NAMES):
            assert sum(waypoint[count] for waypoint in row["per_waypoint"]) == row[name]

    # The other order, renamed, through the library: the same rows, swapped.
    swapped = evaluate_models(["cv", small_checkpoint], records, names=["baseline", "swin"], preset="small",
                              scenario_ids=frozenset(chosen))
    assert [row["name"] for row in swapped] == ["baseline", "swin"]
    for mine, other in zip(swapped, reversed(rows)):
        assert {key: mine[key] for key in OFFICIAL_KEYS} == pytest.approx({key: other[key] for key in OFFICIAL_KEYS})


def _row(name: str, model: str, values: tuple[float, ...]) -> dict:
    return {"name": name, "model": model, "num_scenes": 3, **dict(zip(
        ("vehicles_observed_auc", "vehicles_observed_iou", "vehicles_occluded_auc", "vehicles_occluded_iou",
         "vehicles_flow_epe", "vehicles_flow_warped_occupancy_auc", "vehicles_flow_warped_occupancy_iou"), values))}


def test_table_marks_the_best_per_column_and_what_beats_cv() -> None:
    rows = [
        _row("ours", "ofmpnet_swin_t", (0.8, 0.5, 0.1, 0.02, 3.0, 0.7, 0.6)),
        _row("cv", "cv", (0.5, 0.4, 0.2, 0.03, 5.0, 0.6, 0.5)),
    ]
    lines = format_table(rows).splitlines()
    assert lines[0].startswith("| model | observed AUC | observed soft IoU | occluded AUC | occluded soft IoU | EPE |")
    assert lines[2] == "| ours | **0.8000** | **0.5000** | 0.1000 | 0.0200 | **3.0000** | **0.7000** | **0.6000** | 3 |"
    assert lines[3] == "| cv | 0.5000 | 0.4000 | **0.2000** | **0.0300** | 5.0000 | 0.6000 | 0.5000 | 3 |"
    assert ("- ours beats it on observed AUC, observed soft IoU, EPE, flow-grounded AUC, flow-grounded soft IoU; "
            "not on occluded AUC, occluded soft IoU.") in lines
    alone = format_table(rows[:1])
    assert "**" not in alone and "beats" not in alone


@pytest.mark.parametrize("case, message", [
    ("missing data", "no such file"),
    ("no match", "no file matches this pattern"),
    ("empty data", "no scene to evaluate in"),
    ("missing checkpoint", "checkpoint not found"),
    ("corrupt checkpoint", "is unreadable (truncated, corrupt, or not a checkpoint)"),
    ("config mismatch", "small_config.textproto (its value vs that one): cumulative_waypoints False vs True, "
                        "grid_height_cells 256 vs 128"),
    ("no listed id found", "none of the 1 listed scenario ids"),
    ("names per model", "2 row name(s) for 1 model(s)"),
    ("no model", "needs --checkpoint CKPT or --model NAME"),
])
def test_bad_input_is_a_clear_error(case: str, message: str, womd_dir: Path, small_checkpoint: Path, tmp_path: Path,
                                    capsys) -> None:
    record = str(womd_dir / WOMD_RECORDS[0])
    (tmp_path / "corrupt.ckpt").write_bytes(small_checkpoint.read_bytes()[:1000])  # truncated
    (tmp_path / "ids.txt").write_text("not-in-the-data\n")
    (tmp_path / "empty.tfrecord").write_bytes(b"")
    arguments = {
        "missing data": ["--model", "cv", "--data", str(tmp_path / "missing.tfrecord")],
        "no match": ["--model", "cv", "--data", str(tmp_path / "*.none")],
        "empty data": ["--model", "cv", "--data", str(tmp_path / "empty.tfrecord")],
        "missing checkpoint": ["--checkpoint", str(tmp_path / "missing.ckpt"), "--data", record],
        "corrupt checkpoint": ["--checkpoint", str(tmp_path / "corrupt.ckpt"), "--data", record],
        "config mismatch": ["--model", "cv", "--task", str(womd_dir / "small_config.textproto"), "--data", record],
        "no listed id found": ["--model", "cv", "--data", record, "--scenario-ids", str(tmp_path / "ids.txt")],
        "names per model": ["--model", "cv", "--name", "a", "--name", "b", "--data", record],
        "no model": ["--data", record],
    }[case]
    with pytest.raises(SystemExit) if case == "no model" else contextlib.nullcontext() as usage:
        assert main(["evaluate", *arguments, "--quiet", "--out", str(tmp_path / "out")]) == 2
    assert usage is None or usage.value.code == 2  # a usage error exits as argparse's do
    error = capsys.readouterr().err
    assert message in error
    if case in ("missing data", "no match", "empty data", "missing checkpoint", "corrupt checkpoint"):
        assert str(tmp_path) in error  # names the thing
    assert not (tmp_path / "out").exists()


def test_unknown_model_is_a_usage_error(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", "--model", "no_such_model", "--data", "x"])
    assert exit_info.value.code == 2
    assert "unknown model 'no_such_model'" in capsys.readouterr().err


def test_two_torchrun_processes_give_the_single_process_rows(sim_dataset: Path, small_checkpoint: Path,
                                                              tmp_path: Path, free_port: int) -> None:
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    args = ["evaluate", "--checkpoint", str(small_checkpoint), "--model", "cv", "--preset", "small", "--data", data,
            "--quiet", "--device", "cpu"]
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", str(free_port),
               "-m", "ofmpnet.cli", *args, "--out", str(tmp_path / "two")]
    result = subprocess.run(command, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    single = json.loads((tmp_path / "one" / "metrics.json").read_text())
    split = json.loads((tmp_path / "two" / "metrics.json").read_text())
    assert [row["num_scenes"] for row in split] == [row["num_scenes"] for row in single] == [6, 6]
    assert [row["processes"] for row in split] == [2, 2] and [row["processes"] for row in single] == [1, 1]
    # The network's logits move by float rounding with the batch size; cv is exact whatever the batching.
    for one, two in zip(single, split, strict=True):
        assert two.keys() == one.keys()
        for name in METRIC_NAMES:
            assert two[name] == pytest.approx(one[name], rel=0, abs=1e-6), name
        for waypoint_one, waypoint_two in zip(one["per_waypoint"], two["per_waypoint"], strict=True):
            assert waypoint_two.keys() == waypoint_one.keys()
            for name, value in waypoint_one.items():  # None: no scene defines the metric at that waypoint
                assert waypoint_two[name] == (None if value is None else pytest.approx(value, rel=0, abs=1e-6)), name


def test_two_checkpoints_of_one_name_get_their_run_folders_in_their_rows(sim_dataset: Path, small_checkpoint: Path,
                                                                          tmp_path: Path) -> None:
    for run in ("a", "b"):
        (tmp_path / run / "checkpoints").mkdir(parents=True)
        shutil.copy(small_checkpoint, tmp_path / run / "checkpoints" / "best.ckpt")
    sources = [tmp_path / run / "checkpoints" / "best.ckpt" for run in ("a", "b")]
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    rows = evaluate_models(sources, data, preset="small")
    assert [row["name"] for row in rows] == ["ofmpnet_swin_t (a/best)", "ofmpnet_swin_t (b/best)"]
    with pytest.raises(EvaluationError, match="two rows would be called 'x': give each model a --name"):
        evaluate_models(sources, data, names=["x", "x"])


def test_a_model_is_built_at_the_checkpoints_preset_and_another_preset_is_refused_with_a_hint(
    sim_dataset: Path, small_checkpoint: Path, tmp_path: Path, capsys
) -> None:
    data = ["--data", str(sim_dataset / "tf_example" / "validation" / "*"), "--quiet"]
    assert main(["evaluate", "--checkpoint", str(small_checkpoint), "--model", "cv", *data,
                 "--out", str(tmp_path)]) == 0  # cv at the small checkpoint's preset, as the README prints it
    rows = json.loads((tmp_path / "metrics.json").read_text())
    assert [row["name"] for row in rows] == ["ofmpnet_swin_t (small)", "cv"]
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(small_checkpoint), "--model", "cv", "--preset", "paper", *data]) == 2
    assert "--preset small builds --model cv on that task" in capsys.readouterr().err


def test_evaluate_with_samples_built_on_the_device_gives_the_same_rows(womd_dir: Path, tmp_path: Path) -> None:
    """`--build-on device` (the loader workers only parse; each batch is built where the model runs) scores
    exactly what `--build-on worker` does, on the real WOMD records, with a loader worker."""
    records = [str(womd_dir / name) for name in WOMD_RECORDS]
    rows = {}
    for build_on in ("worker", "device"):
        code = main(["evaluate", "--model", "cv", "--task", str(womd_dir / "challenge_config.textproto"), "--data",
                     *records, "--out", str(tmp_path / build_on), "--device", "cpu", "--workers", "1",
                     "--batch-size", "2", "--build-on", build_on, "--quiet"])
        assert code == 0
        rows[build_on] = json.loads((tmp_path / build_on / "metrics.json").read_text())
    assert rows["device"] == rows["worker"]
