"""`ofmpnet` command line: `ofmpnet grids ...`, `ofmpnet metrics ...`."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ofmpnet.atomic import atomic_path
from ofmpnet.config import ConfigError, TaskConfig
from ofmpnet.data import OfmpnetDataError, read_scenes
from ofmpnet.grids import ALL_KEYS, TRAINING_KEYS, build_grids

GRID_KEY_SETS = {"all": ALL_KEYS, "training": TRAINING_KEYS}


def _grids(args: argparse.Namespace) -> int:
    config = TaskConfig.load(args.config)
    keys = GRID_KEY_SETS[args.keys]
    out = Path(args.out)
    save = np.savez if args.no_compress else np.savez_compressed
    scenes = read_scenes(args.records, on_error=args.on_error)
    written = 0
    for scene in tqdm(scenes, desc="grids", unit="scene", disable=args.quiet):
        arrays = build_grids(scene, config, keys=keys, device=args.device).to_numpy(0)
        with atomic_path(out / f"{scene.scenario_id}.npz") as temp:
            with open(temp, "wb") as file:
                save(file, **arrays)
        written += 1
    summary = {"written": written, "skipped": scenes.skipped, "out": str(out)}
    print(json.dumps(summary))
    return 0


def _metrics(args: argparse.Namespace) -> int:
    from ofmpnet.metrics import metrics_command

    print(json.dumps(metrics_command(args.truth, args.pred, args.config), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ofmpnet", description="Occupancy and flow prediction toolkit.")
    commands = parser.add_subparsers(dest="command", required=True)

    grids = commands.add_parser("grids", help="write Waymo-exact ground-truth grids, one npz per scenario")
    grids.add_argument("records", nargs="+", help="TFRecord files or globs (motion tf.Examples or Scenarios)")
    grids.add_argument("--config", required=True, help="task config: Waymo textproto or our YAML")
    grids.add_argument("--out", required=True, help="output folder; writes OUT/<scenario_id>.npz")
    grids.add_argument("--keys", choices=sorted(GRID_KEY_SETS), default="all", help="which grids (default: all)")
    grids.add_argument("--on-error", choices=["raise", "skip"], default="raise", help="skip and count bad records")
    grids.add_argument("--device", default=None, help="torch device, e.g. cuda (default: cpu)")
    grids.add_argument("--no-compress", action="store_true", help="write uncompressed npz (faster, larger)")
    grids.add_argument("--quiet", action="store_true", help="no progress bar")
    grids.set_defaults(run=_grids)

    metrics = commands.add_parser("metrics", help="Waymo occupancy-flow metrics of a prediction, as JSON")
    metrics.add_argument("--truth", required=True, help="npz with the golden waypoint/vehicles/* keys")
    metrics.add_argument("--pred", required=True, help="npz with observed_occupancy, occluded_occupancy, flow")
    metrics.add_argument("--config", required=True, help="task config: Waymo textproto or our YAML")
    metrics.set_defaults(run=_metrics)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (OfmpnetDataError, ConfigError, ValueError, KeyError, OSError) as error:
        print(f"ofmpnet {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
