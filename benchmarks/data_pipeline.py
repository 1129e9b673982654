"""Data-pipeline speed: training samples per second per worker process, challenge config, one thread.

    .venv/bin/python benchmarks/data_pipeline.py [--scenes N] [--threads T]

Writes N random WOMD-sized scenes to a temporary TFRecord, then times a full pass of
`SceneShards(path, SampleBuilder())` with num_workers=0 (what one DataLoader worker does: read, parse,
build ModelInputs at 512x512 and Targets at 256x256), after one warm-up sample. It also times the stages
(parse, inputs, targets) on the same scenes, to show where the time goes. Prints JSON. Target: >= 20/s.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from ofmpnet.data import SceneShards, TFRecordReader, parse_scene, write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.features import build_inputs
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.samples import SampleBuilder, build_targets


def _mean_seconds(items: list, function: Callable) -> float:
    """Mean seconds of `function` over `items`."""
    times = []
    for item in items:
        start = time.perf_counter()
        function(item)
        times.append(time.perf_counter() - start)
    return statistics.fmean(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20, help="random scenes to write and read")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (one worker's share)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = FeatureConfig()
    builder = SampleBuilder(config)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenes.tfrecord"
        write_scenes(path, (random_scene(seed) for seed in range(args.scenes)))
        builder(random_scene(args.scenes))  # warm-up
        start = time.perf_counter()
        count = sum(1 for _ in SceneShards(path, builder))
        seconds = time.perf_counter() - start
        with TFRecordReader(path) as records:
            payloads = [record.data for record in records]
    scenes = [parse_scene(payload) for payload in payloads]
    stages = {
        "parse": _mean_seconds(payloads, parse_scene),
        "inputs": _mean_seconds(scenes, lambda scene: build_inputs([scene], config)),
        "targets": _mean_seconds(scenes, lambda scene: build_targets([scene], config.task)),
    }
    print(json.dumps({
        "samples": count,
        "threads": args.threads,
        "input_grid": [config.input_height_cells, config.input_width_cells],
        "output_grid": [config.task.grid_height_cells, config.task.grid_width_cells],
        "samples_per_second_per_worker": count / seconds,
        "target_samples_per_second": 20.0,
        "stage_ms": {name: 1000 * value for name, value in stages.items()},
    }, indent=2))


if __name__ == "__main__":
    main()
