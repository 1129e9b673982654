"""tools/demo_margins.py on demo folders written here: the margins over cv, met or missed, reruns of one seed
within the tolerance or not, and the exit status."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
CV = {"vehicles_observed_auc": 0.55, "vehicles_observed_iou": 0.55, "vehicles_occluded_auc": 0.0,
      "vehicles_occluded_iou": 0.0, "vehicles_flow_epe": 14.0, "vehicles_flow_warped_occupancy_auc": 0.59,
      "vehicles_flow_warped_occupancy_iou": 0.57}


def _demo(folder: Path, seed: int, **model: float) -> Path:
    (folder / "run" / "checkpoints").mkdir(parents=True)
    (folder / "run" / "config.yaml").write_text(f"name: run\nseed: {seed}\n")
    torch.save({"state_dict": {}, "global_step": 10 * seed}, folder / "run" / "checkpoints" / "last.ckpt")
    rows = [{"name": "m (demo)", "model": "ofmpnet_swin_t", **CV, **model}, {"name": "cv", "model": "cv", **CV},
            {"name": "cv_lanes", "model": "cv_lanes", **CV, "vehicles_flow_epe": 12.0}]
    (folder / "metrics.json").write_text(json.dumps(rows))
    return folder


GOOD = {"vehicles_flow_epe": 11.5, "vehicles_observed_iou": 0.62, "vehicles_flow_warped_occupancy_iou": 0.63,
        "vehicles_flow_warped_occupancy_auc": 0.75}


def _run(*folders: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "tools/demo_margins.py", "--json", *map(str, folders)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_margins_are_measured_against_cv_and_a_miss_fails(tmp_path: Path):
    good = _demo(tmp_path / "a", 21, **GOOD)
    result = _run(good)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    (run,) = report["runs"]
    assert run["seed"] == 21 and run["steps"] == 210 and report["reruns"] == {}
    assert run["margins"]["vehicles_flow_epe"][0] == pytest.approx(1 - 11.5 / 14.0)  # against cv, not cv_lanes
    assert run["margins"]["vehicles_observed_iou"][0] == pytest.approx(0.07)
    assert run["baselines"]["cv_lanes"]["vehicles_flow_epe"] == 12.0
    assert all(met for _, met in run["margins"].values())

    short = _demo(tmp_path / "b", 22, **{**GOOD, "vehicles_flow_epe": 12.5})
    result = _run(good, short)
    assert result.returncode == 1
    missed = [metric for metric, (_, met) in json.loads(result.stdout)["runs"][1]["margins"].items() if not met]
    assert missed == ["vehicles_flow_epe"]  # 10.7% below cv, not 15%


def test_reruns_of_one_seed_must_agree_within_the_tolerance(tmp_path: Path):
    first = _demo(tmp_path / "a", 21, **GOOD)
    close = _demo(tmp_path / "b", 21, **{**GOOD, "vehicles_observed_iou": 0.624})
    far = _demo(tmp_path / "c", 21, **{**GOOD, "vehicles_flow_warped_occupancy_auc": 0.76})
    result = _run(first, close)
    assert result.returncode == 0, result.stdout
    rerun = json.loads(result.stdout)["reruns"]["21"]
    assert rerun["within"] and rerun["differences"]["vehicles_observed_iou"] == pytest.approx(0.004)
    result = _run(first, close, far)
    assert result.returncode == 1
    rerun = json.loads(result.stdout)["reruns"]["21"]
    assert not rerun["within"] and rerun["differences"]["vehicles_flow_warped_occupancy_auc"] == pytest.approx(0.01)
    markdown = subprocess.run([sys.executable, "tools/demo_margins.py", str(first), str(far)], cwd=REPO,
                              capture_output=True, text=True, timeout=120).stdout
    assert f"| 21 | {first}, {far} |" in markdown and markdown.rstrip().endswith("| **no** |")


def test_a_folder_without_metrics_is_named(tmp_path: Path):
    result = _run(tmp_path)
    assert result.returncode != 0 and f"{tmp_path}/metrics.json: no metrics.json" in result.stderr
