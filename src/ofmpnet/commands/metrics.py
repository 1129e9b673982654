"""`ofmpnet metrics`: the Waymo occupancy-flow metrics of one prediction npz against its truth npz."""

from __future__ import annotations

import argparse
import json

from ofmpnet.commands.options import add_task
from ofmpnet.metrics import metrics_of_files

HELP = "Waymo occupancy-flow metrics of a prediction, as JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--truth", required=True, help="npz with the golden waypoint/vehicles/* keys")
    parser.add_argument("--pred", required=True, help="npz with observed_occupancy, occluded_occupancy, flow")
    add_task(parser, "the grids' size and waypoints", required=True)


def run(args: argparse.Namespace) -> int:
    print(json.dumps(metrics_of_files(args.truth, args.pred, args.task), indent=2))
    return 0
