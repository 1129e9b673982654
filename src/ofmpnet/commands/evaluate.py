"""`ofmpnet evaluate`: the seven Waymo metrics of models over a data set, as one table (`ofmpnet.evaluate`)."""

from __future__ import annotations

import argparse

from ofmpnet.commands.options import (
    add_build_on,
    add_data,
    add_model_source,
    add_runtime,
    add_scenario_ids,
    add_task,
    device_of,
    process_group,
)
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import UsageError
from ofmpnet.evaluate import evaluate_models, format_report, write_results

HELP = "Waymo's occupancy-flow metrics of models over a data set, as one table"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_source(parser, repeatable=True)
    parser.add_argument("--name", dest="names", action="append", metavar="NAME",
                        help="row names, one per model in order (default: model name, plus file stem for a checkpoint)")
    add_data(parser)
    add_task(parser, "must match the models' task (default: the models' task)")
    add_scenario_ids(parser, "evaluate only the scenarios listed in FILE")
    parser.add_argument("--out", metavar="DIR", help="also write DIR/metrics.json and DIR/metrics.md")
    add_runtime(parser)
    add_build_on(parser)


def run(args: argparse.Namespace) -> int:
    """Prints the report; with --out, writes it and the rows too. Launched by torchrun (WORLD_SIZE > 1),
    every process scores its share of the scenes on its own GPU (or CPU, over gloo) and the first prints
    and writes the whole result."""
    if not args.sources:
        raise UsageError("evaluate needs --checkpoint CKPT or --model NAME (each repeatable)")
    with process_group(device_of(args)) as device:
        first = rank_and_world_size()[0] == 0  # of the group process_group joined
        rows = evaluate_models(
            args.sources, args.data, names=args.names, config=args.task, preset=args.preset,
            scenario_ids=args.scenario_ids,
            batch_size=args.batch_size, num_workers=args.workers, device=device, precision=args.precision,
            progress=not args.quiet and first, build_on=args.build_on, weights=args.weights,
        )
        if first:
            print(format_report(rows))
            if args.out:
                write_results(rows, args.out)
    return 0
