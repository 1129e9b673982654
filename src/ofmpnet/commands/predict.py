"""`ofmpnet predict`: a model's predictions of a split as challenge submission shards (`ofmpnet.submission`),
in one process or, launched by torchrun, split over several."""

from __future__ import annotations

import argparse
import json

from ofmpnet.commands.options import (
    add_build_on,
    add_data,
    add_model_source,
    add_runtime,
    add_scenario_ids,
    boolean,
    device_of,
    process_group,
)
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.inference import load_model
from ofmpnet.models.registry import count_parameters
from ofmpnet.submission import (
    METADATA_FIELDS,
    build_metadata,
    format_parameter_count,
    pack_submission,
    read_metadata_file,
    write_submission,
)

HELP = "a model's predictions of a split as challenge submission shards"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One metadata flag per ChallengeSubmission field."""
    add_model_source(parser)
    add_data(parser, "the split's TFRecord shards or globs (validation or testing); one output shard each")
    parser.add_argument("--out", required=True, help="folder for the binproto shards")
    add_scenario_ids(parser, "predict only the scenarios listed in FILE (e.g. testing_scenario_ids.txt)")
    parser.add_argument("--archive", help="also pack the shards into this .tar.gz")
    parser.add_argument("--metadata", help="YAML of submission metadata, a file or a built-in name "
                        "(`ofmpnet configs show submission.example` prints one to edit)")
    metadata = parser.add_argument_group("submission metadata (override --metadata)")
    for name, (kind, repeated) in METADATA_FIELDS.items():
        flag = "--" + name.replace("_", "-")
        if kind is bool:
            metadata.add_argument(flag, type=boolean, metavar="{true,false}")
        else:
            metadata.add_argument(flag, nargs="+" if repeated else None)
    parser.add_argument("--allow-any-task", action="store_true",
                        help="write models of grids other than the challenge's (for tests; the server rejects them)")
    add_runtime(parser)
    add_build_on(parser)


def run(args: argparse.Namespace) -> int:
    """Writes the shards (and the archive), prints a JSON summary. Launched by torchrun (WORLD_SIZE > 1),
    every process predicts its share of each file's scenes on its own GPU (or CPU, over gloo) and the first
    writes the shards one process would write, packs the archive and prints the summary."""
    values = read_metadata_file(args.metadata) if args.metadata else {}
    values.update({name: getattr(args, name) for name in METADATA_FIELDS if getattr(args, name) is not None})
    with process_group(device_of(args)) as device:
        model = load_model(args.checkpoint or args.model, preset=args.preset, device=device, weights=args.weights)
        if values.get("num_model_parameters") is None:  # absent, or left empty in the YAML
            values["num_model_parameters"] = format_parameter_count(count_parameters(model))
        metadata = build_metadata(values)
        first = rank_and_world_size()[0] == 0  # of the group process_group joined
        summary = write_submission(model, args.data, args.out, metadata, scenario_ids=args.scenario_ids,
                                   batch_size=args.batch_size, num_workers=args.workers,
                                   allow_any_task=args.allow_any_task, precision=args.precision,
                                   progress=not args.quiet and first, build_on=args.build_on)
        if first:
            if args.archive:
                pack_submission(args.out, args.archive)
            print(json.dumps({**summary, "archive": args.archive}))
    return 0
