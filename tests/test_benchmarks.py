"""The prepared GPU check, `benchmarks/gpu_check.sh`, where no GPU is: a clean fallback, and its probing dry-run on
the CPU (the CUDA path runs only when a device is lent)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def _gpu_check(*args: str) -> dict:
    result = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_check.sh"), *args], cwd=REPO,
                            env={**os.environ, "PYTHON": sys.executable}, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the fallback is for machines without CUDA")
def test_gpu_check_without_cuda_says_so_and_exits_0():
    report = _gpu_check()
    assert report["cuda"] is False and "no CUDA device" in report["reason"]


def test_gpu_check_probing_dry_run_on_the_cpu():
    report = _gpu_check("--device", "cpu", "--preset", "small", "--max-batch", "1", "--steps", "1", "--warmup", "0",
                        "--scenes", "2", "--no-compile")
    assert report["device"] == "cpu" and report["largest_batch"] == 1 and report["stopped"] is None
    assert report["cuda_tests"]["exit_code"] == 0, report["cuda_tests"]
    assert report["train_step"]["compile_off"]["samples_per_second"] > 0
    assert report["workers_per_gpu"] >= 1
    assert report["data_pipeline"]["output_grid"] == [128, 128]  # the small preset's
    assert report["device_build"]["parse_records_per_second"] > 0 and report["parse_workers_per_gpu"] >= 1
    assert report["device_build"]["batches"]["2"]["samples_per_second"] > 0  # the device's half, batches of 2
