"""tools/demo_margins.py on demo folders written here: the margins over cv, met or missed, and the exit status."""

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
    rows = [{"name": "m (demo)", "model": "ofmpnet_swin_t", **CV, **model}, {"name": "cv", "model": "cv", **CV}]
    (folder / "metrics.json").write_text(json.dumps(rows))
    return folder


def _run(*folders: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "tools/demo_margins.py", "--json", *map(str, folders)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_margins_are_measured_against_cv_and_a_miss_fails(tmp_path: Path):
    good = _demo(tmp_path / "a", 21, vehicles_flow_epe=12.5, vehicles_observed_iou=0.62,
                 vehicles_flow_warped_occupancy_iou=0.63, vehicles_flow_warped_occupancy_auc=0.70)
    result = _run(good)
    assert result.returncode == 0, result.stderr
    (run,) = json.loads(result.stdout)
    assert run["seed"] == 21 and run["steps"] == 210
    assert run["margins"]["vehicles_flow_epe"][0] == pytest.approx(1 - 12.5 / 14.0)
    assert run["margins"]["vehicles_observed_iou"][0] == pytest.approx(0.07)
    assert all(met for _, met in run["margins"].values())

    short = _demo(tmp_path / "b", 22, vehicles_flow_epe=13.0, vehicles_observed_iou=0.62,
                  vehicles_flow_warped_occupancy_iou=0.63, vehicles_flow_warped_occupancy_auc=0.70)
    result = _run(good, short)
    assert result.returncode == 1
    missed = [metric for metric, (_, met) in json.loads(result.stdout)[1]["margins"].items() if not met]
    assert missed == ["vehicles_flow_epe"]  # 7.1% below cv, not 10%


def test_a_folder_without_metrics_is_named(tmp_path: Path):
    result = _run(tmp_path)
    assert result.returncode != 0 and f"{tmp_path}/metrics.json: no metrics.json" in result.stderr
