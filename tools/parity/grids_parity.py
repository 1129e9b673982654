"""Grid parity with Waymo's reference on scenes no test has seen.

    .venv/bin/python tools/parity/grids_parity.py --reference-python ~/.cache/ofmpnet-reference-venv/bin/python

Writes random motion tf.Examples (agents appearing, vanishing, dropping out), Scenario protos with more
than 128 tracks converted by our reader, and the real Scenario sample, runs the reference on them in its
own venv (tools/parity/reference_grids.py), and compares every array with ours. Prints JSON: per config,
the cells that differ per 10,000 occupied cells (acceptance: at most 1), and the worst keys.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ofmpnet.data import read_scenes, scenario_to_scene, write_scenes
from ofmpnet.data.random_scenes import random_scenario, random_scene
from ofmpnet.grids import build_grids
from ofmpnet.task import TaskConfig

HERE = Path(__file__).resolve().parent
SHARED = HERE.parents[1] / ".." / "shared" / "data" / "womd"


def make_scenes(num_scenes: int, num_scenarios: int, seed: int) -> list:
    scenes = [random_scene(seed + i) for i in range(num_scenes)]
    scenes += [scenario_to_scene(random_scenario(seed + 1000 + i)) for i in range(num_scenarios)]
    real = SHARED / "motion_data_one_scenario.tfrecord"
    if real.exists():
        scenes += list(read_scenes(real))
    return scenes


def compare(scenes: list, config_path: Path, reference_dir: Path) -> dict:
    config = TaskConfig.from_textproto(config_path)
    differing: dict[str, int] = {}
    occupied = 0
    for index, scene in enumerate(scenes):
        ours = build_grids(scene, config).to_numpy(0)
        with np.load(reference_dir / f"{index}.npz") as reference:
            for key in reference.files:
                if ours[key].shape != reference[key].shape:
                    raise SystemExit(f"{key}: shape {ours[key].shape} vs reference {reference[key].shape}")
                cells = ours[key] != reference[key]
                if key.endswith("flow"):
                    cells = cells.any(axis=-1)
                differing[key] = differing.get(key, 0) + int(cells.sum())
                occupied += int((reference[key] != 0).sum())
    total = sum(differing.values())
    worst = sorted(((n, k) for k, n in differing.items() if n), reverse=True)[:8]
    return {
        "scenes": len(scenes),
        "occupied_cells": occupied,
        "differing_cells": total,
        "differing_per_10000_occupied": 1e4 * total / max(occupied, 1),
        "worst_keys": {k: n for n, k in worst},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference-python", required=True, help="python of the reference venv")
    parser.add_argument("--scenes", type=int, default=16, help="random motion tf.Examples")
    parser.add_argument("--scenarios", type=int, default=4, help="random Scenario protos with 160 tracks")
    parser.add_argument("--seed", type=int, default=20261213)
    args = parser.parse_args()
    scenes = make_scenes(args.scenes, args.scenarios, args.seed)
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        records = Path(tmp) / "scenes.tfrecord"
        write_scenes(records, scenes)
        for name in ("challenge", "small"):
            config = SHARED / f"{name}_config.textproto"
            out = Path(tmp) / name
            subprocess.run(
                [args.reference_python, str(HERE / "reference_grids.py"), "--records", str(records),
                 "--config", str(config), "--out", str(out)],
                check=True, stdout=subprocess.DEVNULL,
            )
            report[name] = compare(scenes, config, out)
    json.dump(report, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
