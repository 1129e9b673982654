"""`ofmpnet simulate`: write a synthetic WOMD-like data set, or (`--stats`) describe one beside real WOMD
samples."""

from __future__ import annotations

import argparse
import json
import os

from tqdm import tqdm

from ofmpnet.commands.options import add_quiet, add_task, count, positive_int
from ofmpnet.data import read_scenes
from ofmpnet.data.womd import RECORD_FORMATS, SPLITS, split_folder
from ofmpnet.errors import UsageError
from ofmpnet.sim.stats import scene_statistics
from ofmpnet.sim.world import RECIPES
from ofmpnet.sim.writer import write_dataset
from ofmpnet.task import TaskConfig

HELP = "write a synthetic WOMD-like data set; --stats PATH describes one"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", help="data set folder to write (WOMD layout)")
    parser.add_argument("--scenes", type=positive_int, help="scenes per split")
    parser.add_argument("--seed", type=count, default=0, help="world seed (default: 0)")
    parser.add_argument("--shards", type=positive_int, default=1, help="shards per split (default: 1)")
    parser.add_argument("--recipe", choices=sorted(RECIPES), default="default",
                        help="world recipe: which road layouts, how much traffic (default: default)")
    parser.add_argument("--format", choices=RECORD_FORMATS, default="tf_example",
                        help="record type (default: tf_example)")
    parser.add_argument("--splits", default=",".join(SPLITS), help="comma-separated splits to write (default: all)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="processes, one shard at a time each (default: 1)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the shards and id lists of these splits that --out already holds")
    parser.add_argument("--stats", metavar="PATH",
                        help="instead of writing: figures of a data set folder (its validation split) or of TFRecords")
    parser.add_argument("--real", metavar="PATH", help="with --stats: real WOMD records to describe alongside")
    add_task(parser, "with --stats, the grid of the figures (default: the challenge's)")
    add_quiet(parser)


def _records(path: str) -> list[str]:
    """TFRecords of a data set folder's validation split, or the path (a file or glob) itself."""
    for fmt in RECORD_FORMATS:
        if (split := split_folder(path, "validation", fmt)).is_dir():
            return sorted(str(p) for p in split.glob("*.tfrecord-*"))
    return [path]


def run(args: argparse.Namespace) -> int:
    """Writes the data set (or its figures) and prints a JSON summary."""
    if args.stats:
        config = TaskConfig.load(args.task) if args.task else TaskConfig()
        result = {"synthetic": scene_statistics(read_scenes(_records(args.stats)), config)}
        if args.real:
            result["real"] = scene_statistics(read_scenes(_records(args.real)), config)
        print(json.dumps(result, indent=2))
        return 0
    if not args.out or args.scenes is None:
        raise UsageError("simulate needs --out and --scenes (or --stats PATH)")
    splits = [name.strip() for name in args.splits.split(",") if name.strip()]
    total = args.shards * len(splits)
    with tqdm(total=total, desc="shards", unit="shard", disable=args.quiet) as progress:
        counts = write_dataset(
            args.out, seed=args.seed, num_scenes=args.scenes, shards=args.shards, splits=splits,
            recipe=args.recipe, fmt=args.format, workers=args.workers, on_shard=lambda path, count: progress.update(1),
            overwrite=args.overwrite,
        )
    print(json.dumps({"written": counts, "out": os.fspath(args.out), "format": args.format}))
    return 0
