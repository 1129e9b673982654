"""`ofmpnet` command line: one subcommand per module of `ofmpnet.commands`, found there (`ofmpnet <command>
--help`).

Errors of the user's making (`OfmpnetError`, `OSError`) end in one line on stderr and exit status 2 (a
usage mistake as argparse's do: the usage line, then the message), and so does a DataLoader worker that
died; anything else is a bug and shows its traceback. SIGINT (Ctrl-C) and SIGTERM stop a command with one
line and exit status 130 or 143, leaving no half-written file (`train` first saves its step). `--debug`,
before or after the subcommand, shows the traceback of any error. A reader that closes the pipe early
(`| head`) ends the command quietly.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Sequence
from importlib.metadata import version

from ofmpnet.commands import command_modules
from ofmpnet.errors import OfmpnetError, UsageError
from ofmpnet.signals import raising_signals


def build_parser() -> argparse.ArgumentParser:
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error, not one line")
    parser = argparse.ArgumentParser(prog="ofmpnet", description="Occupancy and flow prediction toolkit.",
                                     parents=[debug])
    parser.add_argument("--version", action="version", version=f"ofmpnet {version('ofmpnet')}")
    subcommands = parser.add_subparsers(dest="command", required=True)
    for name, module in command_modules().items():
        command = subcommands.add_parser(name, help=module.HELP, description=module.HELP, parents=[debug])
        module.add_arguments(command)
        command.set_defaults(run=module.run, parser=command)
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line's namespace. A command with `key=value` overrides takes them anywhere on the line, in
    their order, and never as a flag's value (`--resume data.val_scenes=2` resumes from last.ckpt)."""
    parser = build_parser()
    words = list(sys.argv[1:] if argv is None else argv)
    args, unknown = parser.parse_known_args(words)
    if hasattr(args, "overrides"):
        from ofmpnet.run_config import is_override

        args, unknown = parser.parse_known_args([word for word in words if not is_override(word)])
        unknown += args.overrides  # the positional now holds only words that are not overrides
        args.overrides = [word for word in words if is_override(word)]
    if unknown:  # the subcommand's usage, not the top level's
        args.parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        with raising_signals():
            return args.run(args)
    except KeyboardInterrupt as stop:  # signals.Interrupted, or Ctrl-C before the handlers were set
        if debug:
            raise
        print(f"ofmpnet {args.command}: {stop or 'interrupted by SIGINT'}", file=sys.stderr)
        return getattr(stop, "exit_status", 128 + signal.SIGINT)
    except BrokenPipeError:  # the reader went away (`ofmpnet metrics ... | head`): nothing more to say
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail again
        return 1
    except UsageError as error:
        if debug:
            raise
        args.parser.error(str(error))
    except (OfmpnetError, OSError, RuntimeError, EOFError) as error:
        failure = error
        if not isinstance(error, OfmpnetError):  # a DataLoader worker that died; else an OSError's line, or a bug
            from ofmpnet.inference import worker_error

            failure = worker_error(error) or (error if isinstance(error, OSError) else None)
        if debug or failure is None:
            raise
        print(f"ofmpnet {args.command}: error: {failure} (--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
