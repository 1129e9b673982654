"""`ofmpnet grids`: Waymo-exact ground-truth grids of record files, one npz per scenario."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ofmpnet.atomic import atomic_path
from ofmpnet.commands.options import add_runtime, add_task, device_of, records
from ofmpnet.data import read_scenes
from ofmpnet.grids import ALL_KEYS, TRAINING_KEYS, build_grids
from ofmpnet.task import TaskConfig

HELP = "write Waymo-exact ground-truth grids, one npz per scenario"
KEY_SETS = {"all": ALL_KEYS, "training": TRAINING_KEYS}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("records", nargs="+", type=records,
                        help="TFRecord files or globs (motion tf.Examples or Scenarios)")
    add_task(parser, "the grids' size and waypoints", required=True)
    parser.add_argument("--out", required=True, help="output folder; writes OUT/<scenario_id>.npz")
    parser.add_argument("--keys", choices=sorted(KEY_SETS), default="all", help="which grids (default: all)")
    parser.add_argument("--on-error", choices=["raise", "skip"], default="raise", help="skip and count bad records")
    parser.add_argument("--no-compress", action="store_true", help="write uncompressed npz (faster, larger)")
    add_runtime(parser, batches=False)


def run(args: argparse.Namespace) -> int:
    """Writes the grids and prints how many, as JSON."""
    config = TaskConfig.load(args.task)
    device = device_of(args)
    out = Path(args.out)
    save = np.savez if args.no_compress else np.savez_compressed
    scenes = read_scenes(args.records, on_error=args.on_error)
    written = 0
    for scene in tqdm(scenes, desc="grids", unit="scene", disable=args.quiet):
        arrays = build_grids(scene, config, keys=KEY_SETS[args.keys], device=device).to_numpy(0)
        with atomic_path(out / f"{scene.scenario_id}.npz") as temp:
            with open(temp, "wb") as file:
                save(file, **arrays)
        written += 1
    print(json.dumps({"written": written, "skipped": scenes.skipped, "out": str(out)}))
    return 0
