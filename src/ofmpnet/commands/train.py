"""`ofmpnet train`: train a model of a run config on record shards (PyTorch Lightning)."""

from __future__ import annotations

import argparse
import json
import shlex

from ofmpnet.run_config import load_run_config

HELP = "train a model on record shards (PyTorch Lightning)"


def _devices(text: str) -> int | str:
    """argparse type of `--devices`: a count, 'auto', or device ids like '0,1'."""
    if text.isdigit():
        if int(text) < 1:
            raise argparse.ArgumentTypeError("a device count is at least 1; device 0 alone is written '0,'")
        return int(text)
    if text == "auto" or all(part.strip().isdigit() for part in text.rstrip(",").split(",")):
        return text
    raise argparse.ArgumentTypeError(f"expected a count, 'auto' or ids like '0,1', got {text!r}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="run config: a YAML file or a built-in name "
                        "(`ofmpnet configs` lists them), e.g. small/ofmpnet_swin_t")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides with dotted keys, anywhere on the line: data.batch_size=8 "
                        "trainer.max_epochs=3")
    earlier = parser.add_mutually_exclusive_group()
    earlier.add_argument("--resume", nargs="?", const=True, default=False, metavar="CKPT",
                         help="continue from RUN/checkpoints/last.ckpt, or from CKPT")
    earlier.add_argument("--overwrite", action="store_true",
                         help="a fresh run where one is already: remove its checkpoints, logs and config.yaml first")
    parser.add_argument("--max-time", default=None, help="stop after this long: 90s, 30m, 2h, DD:HH:MM:SS")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop after this many optimizer steps (-1: no bound, lifting the config's)")
    parser.add_argument("--devices", type=_devices, default=None,
                        help="devices per node: a count, 'auto', or device ids like '0,1'")


def resume_command(args: argparse.Namespace) -> str:
    """The command that continues this run from its `last.ckpt`: this one's config, overrides and bounds,
    with `--resume` (and without `--overwrite`)."""
    words = ["ofmpnet", "train", "--config", args.config, *args.overrides]
    for flag, value in (("--max-time", args.max_time), ("--max-steps", args.max_steps), ("--devices", args.devices)):
        if value is not None:
            words += [flag, str(value)]
    return shlex.join([*words, "--resume"])


def run(args: argparse.Namespace) -> int:
    """Trains and prints where the outputs are (on the first process of a multi-process run). A stop signal,
    a checkpoint that cannot be written or a data-loading worker that dies ends it with one line that says
    what `last.ckpt` holds and the command that resumes from it."""
    from ofmpnet.distributed import is_first_process
    from ofmpnet.errors import ConfigError, WriteError
    from ofmpnet.inference import worker_error
    from ofmpnet.signals import Interrupted
    from ofmpnet.training import saved_step, train  # Lightning loads only for training

    run_config = load_run_config(args.config, args.overrides)
    first = is_first_process()
    try:
        run_dir = train(run_config, resume=args.resume, overwrite=args.overwrite, max_time=args.max_time,
                        max_steps=args.max_steps, devices=args.devices)
    except Interrupted as stop:
        if not stop.detail:  # before the first step: nothing new to resume from
            raise
        raise Interrupted(stop.signum, f"{stop.detail}: resume with {resume_command(args)}") from None
    except ConfigError as error:  # found as the run is built (a model that its overrides break, data paths)
        if str(args.config) in str(error):
            raise
        raise ConfigError(f"{args.config}: {error}") from error
    except (WriteError, RuntimeError, OSError, EOFError) as error:
        failure = error if isinstance(error, WriteError) else worker_error(error)
        if failure is None:
            raise
        raise type(failure)(f"{failure}; {saved_step(run_config.run_dir)}: resume with "
                            f"{resume_command(args)}") from error
    if first:
        print(json.dumps({"run": str(run_dir), "checkpoints": str(run_dir / "checkpoints"),
                          "tensorboard": str(run_dir / "tensorboard")}))
    return 0
