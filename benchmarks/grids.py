"""Grid speed: scenes per second on one thread, challenge config, all grids and the training subset.

    .venv/bin/python benchmarks/grids.py [--records R.tfrecord] [--random N] [--reference-python PY]

Times `build_grids` on each scene (the best of `--repeat` runs, after one warm-up) and prints JSON.
With `--reference-python` (the venv of ../shared/tools/reference_setup.sh) it also times Waymo's
reference on the same scenes, on one thread, and reports the ratio measured side by side.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
from pathlib import Path

import torch
from google.protobuf import text_format

from ofmpnet.data import read_scenes, write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.grids import ALL_KEYS, TRAINING_KEYS, build_grids
from ofmpnet.task import TaskConfig
from ofmpnet.timing import best_seconds

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / ".." / "shared" / "data" / "womd" / "motion_data_one_example.tfrecord"


def time_ours(scenes: list, config: TaskConfig, keys: tuple[str, ...], repeat: int, device: str) -> list[float]:
    """Best-of-`repeat` seconds per scene, grids materialised on the device (synchronised on GPU)."""
    return [best_seconds(lambda scene=scene: build_grids(scene, config, keys, device=device), repeat=max(repeat, 1),
                         device=device) for scene in scenes]


def time_reference(python: str, scenes: list, config: TaskConfig, repeat: int) -> list[float]:
    """Best-of-`repeat` seconds per scene of Waymo's reference, all grids, in its own venv."""
    with tempfile.TemporaryDirectory() as tmp:
        records = Path(tmp) / "scenes.tfrecord"
        write_scenes(records, scenes)
        config_path = Path(tmp) / "config.textproto"
        config_path.write_text(text_format.MessageToString(config.to_proto()))
        result = subprocess.run(
            [python, str(ROOT / "tools" / "parity" / "reference_grids.py"), "--records", str(records),
             "--config", str(config_path), "--repeat", str(repeat)],
            check=True, capture_output=True, text=True,
        )
    return json.loads(result.stdout.strip().splitlines()[-1])["seconds_per_scene"]


def summary(seconds: list[float]) -> dict[str, float]:
    median = statistics.median(seconds)
    return {"median_ms_per_scene": 1e3 * median, "scenes_per_second": 1.0 / median}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", type=Path, default=SAMPLE, help="scenes to time (default: the WOMD sample)")
    parser.add_argument("--random", type=int, default=0, help="time N random scenes instead")
    parser.add_argument("--config", type=Path, default=None, help="task config (default: the challenge's)")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reference-python", help="python of the reference venv, to time it side by side")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = TaskConfig.load(args.config) if args.config else TaskConfig()
    scenes = [random_scene(seed) for seed in range(args.random)] if args.random else list(read_scenes(args.records))
    report: dict = {
        "config": "challenge" if args.config is None else str(args.config),
        "scenes": len(scenes),
        "threads": args.threads,
        "device": args.device,
        "torch": torch.__version__,
    }
    for label, keys in (("all_grids", ALL_KEYS), ("training_subset", TRAINING_KEYS)):
        report[label] = summary(time_ours(scenes, config, keys, args.repeat, args.device))
    if args.reference_python:
        reference = summary(time_reference(args.reference_python, scenes, config, min(args.repeat, 3)))
        report["reference_all_grids"] = reference
        for label in ("all_grids", "training_subset"):
            report[f"{label}_speedup_vs_reference"] = (
                reference["median_ms_per_scene"] / report[label]["median_ms_per_scene"]
            )
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
