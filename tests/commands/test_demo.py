"""`ofmpnet demo` end to end at toy size: every step runs and leaves its outputs where it says."""

from __future__ import annotations

import json
from pathlib import Path

from ofmpnet.cli import main
from ofmpnet.metrics import METRIC_NAMES


def test_demo_at_toy_size(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # runs from anywhere
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--train-scenes", "8", "--val-scenes", "4", "--train-time", "5s",
                 "--workers", "0", "--pictures", "2"]) == 0
    printed = capsys.readouterr().out
    rows = json.loads((out / "metrics.json").read_text())
    assert [row["name"] for row in rows] == ["ofmpnet_swin_t (demo)", "cv", "cv_halo", "cv_lanes", "cv_follow"]
    assert all(row["num_scenes"] == 4 and set(METRIC_NAMES) <= set(row) for row in rows)
    assert "| cv |" in printed and "constant-velocity" in (out / "metrics.md").read_text() + printed
    assert (out / "run" / "checkpoints" / "last.ckpt").is_file()
    assert (out / "viz" / "index.html").is_file() and len(list((out / "viz").glob("*.gif"))) == 2
