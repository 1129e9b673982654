"""`ofmpnet train`: train a model of a run config on record shards (PyTorch Lightning)."""

from __future__ import annotations

import argparse
import json
import os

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
    parser.add_argument("--config", required=True, help="run config YAML, e.g. configs/small/ofmpnet_swin_t.yaml")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                        help="config overrides with dotted keys, e.g. data.batch_size=8 trainer.max_epochs=3")
    earlier = parser.add_mutually_exclusive_group()
    earlier.add_argument("--resume", nargs="?", const=True, default=False, metavar="CKPT",
                         help="continue from RUN/checkpoints/last.ckpt, or from CKPT")
    earlier.add_argument("--overwrite", action="store_true",
                         help="a fresh run where one is already: remove its checkpoints, logs and config.yaml first")
    parser.add_argument("--max-time", default=None, help="stop after this long: 90s, 30m, 2h, DD:HH:MM:SS")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    parser.add_argument("--devices", type=_devices, default=None,
                        help="devices per node: a count, 'auto', or ids like '0,1'")


def run(args: argparse.Namespace) -> int:
    """Trains and prints where the outputs are (on the first process of a multi-process run)."""
    from ofmpnet.train import train  # Lightning loads only for training

    run_config = load_run_config(args.config, args.overrides)
    run_dir = train(run_config, resume=args.resume, overwrite=args.overwrite, max_time=args.max_time,
                    max_steps=args.max_steps, devices=args.devices)
    if int(os.environ.get("LOCAL_RANK", 0)) == 0 and int(os.environ.get("NODE_RANK", 0)) == 0:
        print(json.dumps({"run": str(run_dir), "checkpoints": str(run_dir / "checkpoints"),
                          "tensorboard": str(run_dir / "tensorboard")}))
    return 0
