"""tools/zoo_table.py end to end on a tiny world and budget: the table, the JSON and the plot it writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from PIL import Image

REPO = Path(__file__).resolve().parents[1]


def test_zoo_table_trains_scores_and_plots_a_model_beside_cv(tmp_path: Path):
    out = tmp_path / "zoo"
    command = [sys.executable, "tools/zoo_table.py", "--minutes", "0.1", "--out", str(out), "--models",
               "ofmpnet_unext", "--train-scenes", "8", "--val-scenes", "4", "--curve-scenes", "2", "--val-every", "1",
               "--workers", "0"]
    result = subprocess.run(command, cwd=REPO, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads((out / "zoo.json").read_text())
    assert [row["name"] for row in report["rows"]] == ["ofmpnet_unext", "cv", "cv_halo", "cv_lanes", "cv_follow"]
    assert all(row["num_scenes"] == 4 for row in report["rows"])
    assert report["machine"]["cores_used"] == len(os.sched_getaffinity(0))  # those it may run on, not the machine's
    training = report["training"]["ofmpnet_unext"]
    points = report["curves"]["ofmpnet_unext"]
    assert training["steps"] >= 1 and len(points) == training["validations"] >= 1
    assert all(0 <= auc <= 1 for _, auc in points) and [s for s, _ in points] == sorted(s for s, _ in points)
    table = (out / "zoo.md").read_text()
    assert "| ofmpnet_unext |" in table and "| cv |" in table and "**" in table  # best per column in bold
    assert "Against the constant-velocity baseline" in table
    assert f"{len(os.sched_getaffinity(0))} of {os.cpu_count()} CPU cores" in table
    with Image.open(out / "zoo.png") as image:
        assert image.format == "PNG" and image.size[0] > 400
    assert not list(out.glob(".*")), "no temporary files may be left behind"
