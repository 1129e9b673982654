"""`ofmpnet demo` end to end at toy size: every step runs and leaves its outputs where it says, and a second
demo of the same seed, bounded by steps, scores the same to the last digit."""

from __future__ import annotations

import json
from pathlib import Path

from ofmpnet.cli import main
from ofmpnet.metrics import METRIC_NAMES


def _toy_demo(out: Path, pictures: int) -> list[dict]:
    assert main(["demo", "--out", str(out), "--train-scenes", "8", "--val-scenes", "4", "--train-steps", "3",
                 "--train-time", "5m", "--workers", "0", "--pictures", str(pictures), "--seed", "5"]) == 0
    return json.loads((out / "metrics.json").read_text())


def test_demo_at_toy_size(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # runs from anywhere
    out = tmp_path / "demo"
    rows = _toy_demo(out, pictures=2)
    printed = capsys.readouterr().out
    assert [row["name"] for row in rows] == ["ofmpnet_swin_t (demo)", "cv", "cv_halo", "cv_lanes", "cv_follow"]
    assert all(row["num_scenes"] == 4 and set(METRIC_NAMES) <= set(row) for row in rows)
    assert "| cv |" in printed and "constant-velocity" in (out / "metrics.md").read_text() + printed
    assert (out / "run" / "checkpoints" / "last.ckpt").is_file()
    assert (out / "viz" / "index.html").is_file() and len(list((out / "viz").glob("*.gif"))) == 2
    assert "for 3 steps" in printed
    again = _toy_demo(tmp_path / "again", pictures=1)  # the same steps on the same seed: the same scores
    scores = [{key: value for key, value in row.items() if key != "source"} for row in rows]
    assert [{key: value for key, value in row.items() if key != "source"} for row in again] == scores
    assert scores[0]["vehicles_flow_epe"] != scores[1]["vehicles_flow_epe"]  # the model's row, not cv's twice
