"""Throughput of `ofmpnet.metrics.compute_metrics` under the challenge config: scenes per second on one
CPU thread (one scene per call) and, when CUDA is present, on the GPU (batches of scenes). Prints JSON.

    .venv/bin/python benchmarks/metrics.py [--repeats 30] [--gpu-batch 16]

The scene is the golden WOMD scene when ../shared/data/womd is present (OFMPNET_WOMD_SAMPLES), else a
synthetic one of similar sparsity; the prediction is a noisy copy of the truth with dense
probabilities and flows, like a model's output.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ofmpnet.metrics import TRUE_KEYS, compute_metrics
from ofmpnet.task import TaskConfig

WOMD = Path(os.environ.get("OFMPNET_WOMD_SAMPLES", Path(__file__).resolve().parents[2] / "shared" / "data" / "womd"))


def scene(config: TaskConfig, rng: np.random.Generator) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], str]:
    """Truth [K,H,W,C] (golden, else synthetic boxes) and a dense noisy prediction of it."""
    golden = WOMD / "golden" / "one_example_challenge_grids.npz"
    k, h, w = config.num_waypoints, config.grid_height_cells, config.grid_width_cells
    if golden.is_file() and config == TaskConfig():
        with np.load(golden) as grids:
            true = {key: grids[f"waypoint/vehicles/{key}"] for key in TRUE_KEYS}
        source = "golden scene"
    else:
        obs, occ, origin = (np.zeros((k, h, w, 1), np.float32) for _ in range(3))
        flow = np.zeros((k, h, w, 2), np.float32)
        for _ in range(40):
            y, x, dy, dx = rng.integers(0, h - 8), rng.integers(0, w - 16), rng.integers(-3, 4), rng.integers(-6, 7)
            grid = occ if rng.random() < 0.1 else obs
            def box(j: int) -> tuple[slice, slice]:
                top, left = y + dy * j, x + dx * j
                return slice(max(top, 0), max(top + 8, 0)), slice(max(left, 0), max(left + 16, 0))

            for j in range(k):
                grid[(j, *box(j))], flow[(j, *box(j))] = 1, (-dx, -dy)
                origin[(j, *box(j - 1))] = 1
        true = {"observed_occupancy": obs, "occluded_occupancy": occ, "flow": flow, "flow_origin_occupancy": origin}
        source = "synthetic scene"
    noise = lambda scale, like: rng.uniform(0, scale, like.shape).astype(np.float32)  # noqa: E731
    pred = {
        "observed_occupancy": np.clip(0.8 * true["observed_occupancy"] + noise(0.3, true["observed_occupancy"]), 0, 1),
        "occluded_occupancy": np.clip(0.5 * true["occluded_occupancy"] + noise(0.1, true["occluded_occupancy"]), 0, 1),
        "flow": (true["flow"] + rng.normal(0, 0.5, true["flow"].shape)).astype(np.float32),
    }
    return true, pred, source


def timed(run, repeats: int, synchronize=lambda: None) -> dict[str, float]:
    """Median and best seconds of `run` over `repeats` calls, after two warm-up calls."""
    for _ in range(2):
        run()
    synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        synchronize()
        times.append(time.perf_counter() - start)
    return {"median_s": float(np.median(times)), "min_s": float(np.min(times))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--gpu-batch", type=int, default=16, help="scenes per call on the GPU")
    args = parser.parse_args()
    config = TaskConfig()
    true, pred, source = scene(config, np.random.default_rng(0))
    report: dict = {"config": "challenge (256x256, 8 waypoints)", "scene": source, "torch": torch.__version__,
                    "cpu": platform.processor() or platform.machine()}

    torch.set_num_threads(1)
    cpu_true = {key: torch.from_numpy(value) for key, value in true.items()}
    cpu_pred = {key: torch.from_numpy(value) for key, value in pred.items()}
    timing = timed(lambda: compute_metrics(cpu_true, cpu_pred, config), args.repeats)
    report["cpu_one_thread"] = {**timing, "scenes_per_s": 1 / timing["median_s"], "scenes_per_call": 1}

    if torch.cuda.is_available():
        batch = args.gpu_batch
        gpu_true = {key: torch.from_numpy(np.stack([value] * batch)).cuda() for key, value in true.items()}
        gpu_pred = {key: torch.from_numpy(np.stack([value] * batch)).cuda() for key, value in pred.items()}
        timing = timed(lambda: compute_metrics(gpu_true, gpu_pred, config), args.repeats, torch.cuda.synchronize)
        report["gpu"] = {**timing, "scenes_per_s": batch / timing["median_s"], "scenes_per_call": batch,
                         "device": torch.cuda.get_device_name()}
    else:
        report["gpu"] = None
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
