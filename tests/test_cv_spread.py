"""tools/cv_spread.py on a tiny simulated world: spreading cv's flow changes EPE and nothing else."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_spread_moves_only_the_epe():
    result = subprocess.run(
        [sys.executable, "tools/cv_spread.py", "--seed", "3", "--scenes", "6", "--cells", "8", "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    cv, spread = json.loads(result.stdout)
    assert (cv["name"], spread["name"]) == ("boxes, flow unspread", "boxes, flow spread 8 cells")
    assert cv["num_scenes"] == spread["num_scenes"] == 6
    assert spread["vehicles_flow_epe"] < cv["vehicles_flow_epe"]
    for metric in ("vehicles_observed_auc", "vehicles_observed_iou", "vehicles_flow_warped_occupancy_auc",
                   "vehicles_flow_warped_occupancy_iou"):
        assert spread[metric] == cv[metric], metric
