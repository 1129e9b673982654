"""`benchmarks/data_pipeline.py` runs and reports both halves of a sample per build mode, and the cache."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_data_pipeline_reports_the_workers_and_the_devices_halves(womd_dir: Path):
    result = subprocess.run([sys.executable, str(REPO / "benchmarks" / "data_pipeline.py"), "--data",
                             str(womd_dir / "*.tfrecord"), "--preset", "small", "--batch-sizes", "2"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report["parse_ms_per_record"]) == {"Example", "Scenario"}  # one real record of each
    worker, device = report["build_on"]["worker"]["2"], report["build_on"]["device"]["2"]
    # The same parse in both; the worker build adds its build to it (arithmetic, not a race of timings).
    assert worker["worker_ms_per_sample"] == device["worker_ms_per_sample"] + worker["build_ms"]
    assert device["device_ms_per_sample"] > 0 and worker["device_ms_per_sample"] == 0
    assert report["cache"]["kb_per_sample"] > 0 and report["cache"]["read_ms_per_sample"] > 0
