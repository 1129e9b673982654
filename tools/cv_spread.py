"""What spreading constant velocity's flow around its boxes does to its metrics, with no training: the
measurement behind `layers.present.FLOW_SPREAD_CELLS` (docs/demo.md).

    .venv/bin/python tools/cv_spread.py --seed 11 --scenes 200 [--cells 0,4,8,16,32] [--json]

It simulates the validation split of world `--seed` (or reads `--data`, a folder in WOMD's layout) and
scores, on the small preset's grid, the box extrapolation with its flow unspread and spread by each `--cells`
(16 is the registered `cv`). It prints a markdown table, or JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

from ofmpnet.data.io import expand_paths, read_scenes
from ofmpnet.data.womd import split_glob
from ofmpnet.evaluate import format_table
from ofmpnet.metrics import MetricsAccumulator
from ofmpnet.models.base import small_feature_config
from ofmpnet.models.layers.present import spread_flow
from ofmpnet.samples import build_sample
from ofmpnet.sim.writer import write_dataset

BATCH = 20


def score(files: list[str], cells: list[int]) -> list[dict]:
    """Rows in `evaluate`'s format: the box extrapolation unspread, then spread by each of `cells`."""
    config = small_feature_config()
    accumulators = {radius: MetricsAccumulator(config.task) for radius in [0, *cells]}
    scenes = list(read_scenes(files))
    for start in tqdm(range(0, len(scenes), BATCH), desc="cv spread", unit="batch"):
        sample = build_sample(scenes[start:start + BATCH], config)
        occupancy, flow = sample.inputs.constant_velocity_parts()
        truth = sample.targets.truth_grids()
        for radius, accumulator in accumulators.items():
            spread = spread_flow(flow, occupancy, radius)
            accumulator.update(truth, {"observed_occupancy": occupancy[..., None],
                                       "occluded_occupancy": 0 * occupancy[..., None],
                                       "flow": spread.movedim(2, -1)})
    return [{"name": "boxes, flow unspread" if radius == 0 else f"boxes, flow spread {radius} cells",
             "model": "cv_unspread" if radius == 0 else "cv_spread", **accumulator.compute(),
             "num_scenes": accumulator.num_scenes()} for radius, accumulator in accumulators.items()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", help="a data folder in WOMD's layout (default: simulate one)")
    parser.add_argument("--seed", type=int, default=11, help="world seed to simulate (default: 11)")
    parser.add_argument("--scenes", type=int, default=200, help="validation scenes to simulate (default: 200)")
    parser.add_argument("--cells", default="4,8,16,32", help="spreads to score, comma-separated (default: 4,8,16,32)")
    parser.add_argument("--json", action="store_true", help="print JSON rows instead of the table")
    args = parser.parse_args(argv)
    cells = [int(part) for part in args.cells.split(",") if part]
    with tempfile.TemporaryDirectory() as temp:
        root = Path(args.data) if args.data else Path(temp)
        if not args.data:
            write_dataset(root, seed=args.seed, num_scenes=args.scenes, shards=2, splits=["validation"])
        rows = score(expand_paths(split_glob(root, "validation")), cells)
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
