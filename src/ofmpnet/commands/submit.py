"""`ofmpnet submit`: pack submission shards into the server's tar.gz, or `--check` an archive."""

from __future__ import annotations

import argparse
import json
import sys

from ofmpnet.commands.options import add_scenario_ids, add_task
from ofmpnet.errors import UsageError
from ofmpnet.submission import CHALLENGE_TASK, check_submission, pack_submission
from ofmpnet.task import TaskConfig

HELP = "pack submission shards into the server's tar.gz, or --check one"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folder", nargs="?", help="folder of binproto shards (from `ofmpnet predict`) to pack")
    parser.add_argument("--out", help="the .tar.gz to write")
    parser.add_argument("--check", metavar="ARCHIVE",
                        help="instead: decode ARCHIVE (or a shard folder) and report problems")
    add_scenario_ids(parser, "with --check: the split's scenarios, FILE; without it missing and extra scenarios "
                             "are not checked")
    add_task(parser, "with --check, the grids' (default: the challenge's)")


def run(args: argparse.Namespace) -> int:
    """Packs (prints the archive and shard count) or checks (prints the report as JSON; exit status 1 when it
    finds problems)."""
    if args.check:
        if args.folder or args.out:
            raise UsageError("submit --check takes no folder or --out")
        task = TaskConfig.load(args.task) if args.task else CHALLENGE_TASK
        report = check_submission(args.check, args.scenario_ids, task)
        print(json.dumps(report.to_dict(), indent=2))
        if not report.ok:
            print(f"ofmpnet submit: {args.check} is not a valid submission", file=sys.stderr)
        return 0 if report.ok else 1
    if not (args.folder and args.out):
        raise UsageError("submit needs a shard folder and --out ARCHIVE, or --check ARCHIVE")
    names = pack_submission(args.folder, args.out)
    print(json.dumps({"archive": args.out, "shards": len(names)}))
    return 0
