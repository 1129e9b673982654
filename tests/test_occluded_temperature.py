"""tools/occluded_temperature.py on a small checkpoint and a tiny simulated world: at temperature 1 it scores as
`evaluate` does, and a temperature moves the occluded metrics (which fold in the flow-grounded ones) and nothing
else."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ofmpnet.data.womd import split_glob
from ofmpnet.evaluate import evaluate_models

REPO = Path(__file__).resolve().parents[1]
UNMOVED = ("vehicles_observed_auc", "vehicles_observed_iou", "vehicles_flow_epe")


def test_a_temperature_moves_only_what_the_occluded_channel_feeds(tmp_path, small_checkpoint, sim_dataset):
    result = subprocess.run(
        [sys.executable, "tools/occluded_temperature.py", "--run", f"{small_checkpoint}:{sim_dataset}",
         "--temperatures", "4", "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    record = json.loads((tmp_path / "occluded_temperature.json").read_text())
    (scores,) = record["runs"].values()
    plain, divided = scores["1.0"], scores["4.0"]
    (evaluated,) = evaluate_models([small_checkpoint], split_glob(sim_dataset, "validation"))
    for key, value in plain.items():
        assert value == pytest.approx(evaluated[key], abs=1e-6), key
    for key in UNMOVED:
        assert divided[key] == plain[key], key
    assert divided["vehicles_occluded_iou"] != plain["vehicles_occluded_iou"]
    assert "| 4 |" in (tmp_path / "occluded_temperature.md").read_text()


def test_a_bad_run_is_a_usage_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "tools/occluded_temperature.py", "--run", f"{tmp_path}/none.ckpt:{tmp_path}"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 2 and "is not CHECKPOINT:DATA" in result.stderr
