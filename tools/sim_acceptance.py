"""Acceptance checks of `ofmpnet simulate` (issue 4), too heavy for the test suite.

    .venv/bin/python tools/sim_acceptance.py [--scenes 200] [--parity 16] [--reference-python /work/refvenv/bin/python]

Writes a validation split, then reports as JSON:
- records read by our reader, and by Waymo's `parse_tf_example` (in the reference venv);
- grid parity: Waymo's reference grids (tools/parity/reference_grids.py) against ours on the first
  `--parity` scenes, every key, cell for cell;
- the constant-velocity baseline against the perfect prediction (Waymo's per-scene means): the
  flow-grounded AUC and observed soft IoU must fall at least 0.15 below;
- the share of moving vehicles that turn or stop within 8 s (at least 1/3), and of scenes with occluded
  vehicles at some waypoint (at least 1/2).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ofmpnet.data import read_scenes
from ofmpnet.extrapolation import constant_velocity_prediction
from ofmpnet.grids import build_grids
from ofmpnet.metrics import MetricsAccumulator
from ofmpnet.sim.stats import scene_statistics
from ofmpnet.sim.writer import shard_path, write_dataset
from ofmpnet.task import TaskConfig

HERE = Path(__file__).resolve().parent
CHALLENGE_CONFIG = HERE.parents[0] / ".." / "shared" / "data" / "womd" / "challenge_config.textproto"
_WAYMO_PARSE = """
import sys, tensorflow as tf
from waymo_open_dataset.utils import occupancy_flow_data
count = 0
for record in tf.data.TFRecordDataset(sys.argv[1]):
    inputs = occupancy_flow_data.parse_tf_example(record)
    assert inputs["state/current/x"].shape == (128, 1), inputs["state/current/x"].shape
    count += 1
print(count)
"""
_FIELDS = ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")


def grid_parity(records: Path, scenes: list, config_path: Path, reference_python: str, count: int, work: Path) -> dict:
    """Cells where our grids differ from the reference's, over the first `count` scenes."""
    subset = work / "parity.tfrecord"
    with open(records, "rb") as source, open(subset, "wb") as target:
        # The first `count` records, framed as they are: 8-byte length, 4-byte crc, payload, 4-byte crc.
        for _ in range(count):
            header = source.read(12)
            length = int.from_bytes(header[:8], "little")
            target.write(header + source.read(length + 4))
    out = work / "reference"
    subprocess.run([reference_python, str(HERE / "parity" / "reference_grids.py"), "--records", str(subset),
                    "--config", str(config_path), "--out", str(out)], check=True, capture_output=True)
    config = TaskConfig.load(config_path)
    differing, cells, keys = 0, 0, set()
    for index, scene in enumerate(scenes[:count]):
        ours = build_grids(scene, config).to_numpy(0)
        with np.load(out / f"{index}.npz") as reference:
            for key in reference.files:
                diff = int((ours[key] != reference[key]).sum())
                differing += diff
                cells += reference[key].size
                if diff:
                    keys.add(key)
    return {"scenes": count, "cells_compared": cells, "cells_differing": differing, "keys_differing": sorted(keys)}


def baseline_gap(scenes: list, config: TaskConfig) -> dict:
    """Waymo's metrics (mean over scenes) of the perfect and the constant-velocity predictions."""
    perfect, baseline = MetricsAccumulator(config), MetricsAccumulator(config)
    for start in range(0, len(scenes), 8):
        batch = scenes[start : start + 8]
        grids = build_grids(batch, config, keys=[f"waypoint/vehicles/{f}" for f in _FIELDS])
        true = {f: grids[f"waypoint/vehicles/{f}"].float() for f in _FIELDS}
        perfect.update(true, {f: true[f] for f in _FIELDS[:3]})
        baseline.update(true, constant_velocity_prediction(batch, config))
    perfect, baseline = perfect.compute(), baseline.compute()
    names = (
        "vehicles_flow_warped_occupancy_auc", "vehicles_observed_iou", "vehicles_observed_auc", "vehicles_flow_epe"
    )
    return {name: {"perfect": round(perfect[name], 4), "constant_velocity": round(baseline[name], 4)} for name in names}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--recipe", default="default")
    parser.add_argument("--parity", type=int, default=16, help="scenes to compare with the reference grids")
    parser.add_argument("--reference-python", default="/work/refvenv/bin/python")
    parser.add_argument("--task", type=Path, default=CHALLENGE_CONFIG, help="task config (default: the challenge's)")
    args = parser.parse_args()
    config = TaskConfig.load(args.task)
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        write_dataset(work, seed=args.seed, num_scenes=args.scenes, splits=["validation"], recipe=args.recipe)
        records = shard_path(work, "tf_example", "validation", 0, 1)
        scenes = list(read_scenes(records))
        waymo = subprocess.run([args.reference_python, "-c", _WAYMO_PARSE, str(records)], check=True,
                               capture_output=True, text=True).stdout.split()[-1]
        parity = grid_parity(records, scenes, args.task, args.reference_python, args.parity, work)
    gap = baseline_gap(scenes, config)
    stats = scene_statistics(scenes, config)
    turn_or_stop = stats["moving_vehicles_within_8s"]["turning_or_stopping"]
    occluded = stats["vehicle_cells_per_waypoint"]["scenes_with_occluded"]
    auc, iou = gap["vehicles_flow_warped_occupancy_auc"], gap["vehicles_observed_iou"]
    result = {
        "scenes": args.scenes,
        "read_by_ofmpnet": len(scenes),
        "parsed_by_waymo": int(waymo),
        "grid_parity": parity,
        "metrics": gap,
        "turning_or_stopping": stats["moving_vehicles_within_8s"],
        "scenes_with_occluded_vehicles": occluded,
        "pass": {
            "records_parse": len(scenes) == int(waymo) == args.scenes,
            "grids_equal_reference": parity["cells_differing"] == 0,
            "flow_auc_gap": auc["perfect"] - auc["constant_velocity"] >= 0.15,
            "observed_iou_gap": iou["perfect"] - iou["constant_velocity"] >= 0.15,
            "turn_or_stop_share": turn_or_stop >= 1 / 3,
            "occluded_share": occluded >= 0.5,
        },
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
