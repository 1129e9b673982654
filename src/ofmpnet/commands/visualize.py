"""`ofmpnet visualize`: PNG frames, GIFs and an index page of a model's predictions beside the truth."""

from __future__ import annotations

import argparse
import json

from ofmpnet.commands.options import (
    add_build_on,
    add_data,
    add_model_source,
    add_runtime,
    add_scenario_ids,
    device_of,
    positive_int,
)
from ofmpnet.viz import visualize

HELP = "PNG frames, GIFs and an index page of predictions beside the truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_source(parser)
    add_data(parser, "TFRecord files or globs with the scenes to show")
    parser.add_argument("--out", required=True,
                        help="output folder: OUT/index.html, OUT/<id>.gif, OUT/<id>/waypoint_<k>.png")
    parser.add_argument("--scenes", type=positive_int, default=8,
                        help="at most this many scenes, in file order (default: 8)")
    add_scenario_ids(parser, "only the scenes listed in FILE")
    parser.add_argument("--scale", type=positive_int,
                        help="pixels per grid cell (default: panels about 384 pixels wide)")
    add_runtime(parser, batches=False)
    add_build_on(parser)


def run(args: argparse.Namespace) -> int:
    """Renders the scenes and prints where they are."""
    index, shown = visualize(args.checkpoint or args.model, args.data, args.out, scenes=args.scenes,
                             preset=args.preset,
                             scenario_ids=args.scenario_ids,
                             scale=args.scale, device=device_of(args), precision=args.precision,
                             progress=not args.quiet, build_on=args.build_on, weights=args.weights)
    print(json.dumps({"scenes": len(shown), "out": str(index.parent), "index": str(index)}))
    return 0
