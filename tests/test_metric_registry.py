"""A metric of one's own is one entry: registering it here, in this file alone, puts it in `compute_metrics`,
both modes of `MetricsAccumulator`, and `ofmpnet evaluate`'s JSON, table and per-waypoint table."""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import pytest
import torch

from ofmpnet.cli import main
from ofmpnet.data import read_scenes
from ofmpnet.errors import MetricsError
from ofmpnet.inference import load_model, predict
from ofmpnet.metrics import (
    CHALLENGE_METRICS,
    METRIC_NAMES,
    METRICS,
    WAYPOINT_COUNT_NAMES,
    Metric,
    MetricsAccumulator,
    Stats,
    compute_metrics,
)
from ofmpnet.samples import SampleBuilder
from ofmpnet.task import TaskConfig

BRIER = "vehicles_observed_brier"


def _squared_errors(true: Mapping[str, torch.Tensor], pred: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Per scene and waypoint: the sum of (pred - true)^2 over the observed-occupancy cells, and the cells."""
    errors = (pred["observed_occupancy"] - true["observed_occupancy"]).square().sum((2, 3, 4))
    cells = torch.full_like(errors, true["observed_occupancy"][0, 0].numel())
    return torch.stack([errors, cells], dim=-1)


def _brier(stats: Stats) -> torch.Tensor:
    errors, cells = stats.extra[BRIER].unbind(-1)
    return errors / cells


OBSERVED_BRIER = Metric(BRIER, "observed Brier", False, "num_scenes_with_observed_occupancy", _brier,
                        statistic=_squared_errors, statistic_shape=(2,))


@pytest.fixture
def brier() -> Iterator[Metric]:
    METRICS.register(OBSERVED_BRIER)
    try:
        yield OBSERVED_BRIER
    finally:
        METRICS.unregister(BRIER)


def _expected_brier(truth: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray]) -> tuple[float, np.ndarray]:
    """The scene's Brier score (the mean over the waypoints with observed occupancy) and each waypoint's,
    in numpy, from the definition."""
    true, predicted = (np.asarray(grids["observed_occupancy"], np.float64) for grids in (truth, pred))
    true, predicted = true.reshape(-1, *true.shape[-3:]), predicted.reshape(-1, *true.shape[-3:])  # [K, H, W, 1]
    per_waypoint = ((predicted - true) ** 2).mean((1, 2, 3))
    counted = true.reshape(len(true), -1).max(1) > 0
    return float(per_waypoint[counted].mean()), per_waypoint


def test_the_registry_holds_the_challenge_seven_then_ones_own(brier: Metric) -> None:
    assert METRICS.keys() == (*METRIC_NAMES, BRIER)
    assert METRICS[BRIER] is brier and METRICS[-1] is brier and brier in METRICS
    assert tuple(METRICS)[:7] == CHALLENGE_METRICS
    with pytest.raises(MetricsError, match="metric named .vehicles_observed_brier. is registered already"):
        METRICS.register(brier)
    for reserved in ("num_scenes", "num_waypoints_with_flow", "num_scenes_with_flow", "per_waypoint"):
        with pytest.raises(MetricsError, match=f"'{reserved}' is a reserved name"):
            METRICS.register(Metric(reserved, "x", True, "num_scenes_with_flow", _brier))
    with pytest.raises(MetricsError, match="counted_by"):
        Metric("x", "x", True, "num_scenes_with_rain", _brier)
    with pytest.raises(MetricsError, match="not a registered metric of one.s own"):
        METRICS.unregister(METRIC_NAMES[0])


def test_an_accumulator_keeps_the_metrics_it_was_made_with(brier: Metric) -> None:
    with_brier = MetricsAccumulator(TaskConfig(grid_height_cells=8, grid_width_cells=8))
    METRICS.unregister(BRIER)
    try:
        assert [metric.key for metric in with_brier.metrics] == [*METRIC_NAMES, BRIER]
        with pytest.raises(MetricsError, match="different modes, metrics"):
            with_brier.merge(MetricsAccumulator(TaskConfig(grid_height_cells=8, grid_width_cells=8)))
    finally:
        METRICS.register(brier)


def test_a_registered_metric_is_in_evaluate_json_and_tables(brier: Metric, womd_dir: Path, tmp_path: Path) -> None:
    records = [womd_dir / name for name in ("motion_data_one_example.tfrecord", "motion_data_one_scenario.tfrecord")]
    task_path = womd_dir / "challenge_config.textproto"
    code = main(["evaluate", "--model", "cv", "--task", str(task_path), "--data", *map(str, records),
                 "--out", str(tmp_path / "out"), "--device", "cpu", "--quiet"])
    assert code == 0
    (row,) = json.loads((tmp_path / "out" / "metrics.json").read_text())

    # The scenes' own Brier scores, from the definition; the challenge's seven unchanged beside it.
    model = load_model("cv", preset="paper")
    task, builder = model.feature_config.task, SampleBuilder(model.feature_config)
    scenes = [(sample.targets.truth_grids(), predict(model, sample.inputs))
              for sample in map(builder, read_scenes(records))]
    expected = [_expected_brier(truth, pred) for truth, pred in scenes]
    assert row[BRIER] == pytest.approx(np.mean([scene for scene, _ in expected]), rel=1e-6)
    per_scene = [compute_metrics(truth, pred, task) for truth, pred in scenes]
    assert [single[BRIER] for single in per_scene] == pytest.approx([scene for scene, _ in expected], rel=1e-6)
    for name in METRIC_NAMES:
        assert row[name] == pytest.approx(np.mean([single[name] for single in per_scene]), rel=1e-6, abs=1e-7)
    for k, waypoint in enumerate(row["per_waypoint"]):
        assert waypoint[BRIER] == pytest.approx(np.mean([waypoints[k] for _, waypoints in expected]), rel=1e-6)
        assert set(WAYPOINT_COUNT_NAMES) <= set(waypoint)

    report = (tmp_path / "out" / "metrics.md").read_text()
    header, rule, line = report.split("## Occupancy and flow metrics\n\n")[1].splitlines()[:3]
    assert header.split(" | ")[-2] == "observed Brier"
    assert line.split(" | ")[-2] == f"{row[BRIER]:.4f}"
    assert "observed Brier" in report.split("per waypoint")[1]

    # Pooled: the batch's squared errors over its cells, as one call of compute_metrics on both scenes.
    pooled = MetricsAccumulator(task, pooled=True)
    for truth, pred in scenes:
        pooled.update(truth, pred)
    both = [{key: np.concatenate([scene[i][key] for scene in scenes]) for key in scenes[0][i]} for i in (0, 1)]
    assert pooled.compute()[BRIER] == pytest.approx(compute_metrics(*both, task)[BRIER], rel=1e-9)
