"""The options that several commands share, declared once: where a model comes from, which data, which
scenes, which task file, and the runtime (device, workers, batch size, progress); and the process group
of the commands that torchrun may launch as several processes."""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import torch
import torch.distributed as dist

from ofmpnet import models
from ofmpnet.data.womd import split_folder
from ofmpnet.distributed import local_rank, torchrun_world_size
from ofmpnet.errors import OfmpnetError, UsageError
from ofmpnet.inference import PRECISIONS, WEIGHTS, is_model_name, read_scenario_ids
from ofmpnet.models.registry import PRESETS
from ofmpnet.samples import BUILD_ON

AUTO_DEVICE = "auto"


def registered_model(name: str) -> str:
    """argparse type of a `--model NAME` flag: a registered model name, else a usage error listing them."""
    known = models.list_models()
    if name not in known:
        raise argparse.ArgumentTypeError(f"unknown model {name!r}; known: {', '.join(known)}")
    return name


def checkpoint_path(path: str) -> str:
    """argparse type of a `--checkpoint PATH` flag: the path, spelt so that `load_model` never reads it as a
    registered model name (a checkpoint file called `cv`, say)."""
    return os.path.join(".", path) if is_model_name(path) else path


def _whole_number(text: str, least: int) -> int:
    """`text` as an integer of at least `least`, else an argparse type error saying which."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be at least {least}, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type of a count that must be at least 1."""
    return _whole_number(text, 1)


def count(text: str) -> int:
    """argparse type of a count that may be 0 (workers, a seed)."""
    return _whole_number(text, 0)


def records(text: str) -> str:
    """argparse type of a record file or glob: a folder is a usage error that suggests the glob of its
    records (of its validation split, for a data set in WOMD's layout)."""
    folder = Path(text)
    if not folder.is_dir():
        return text
    split = split_folder(folder, "validation")
    suggestion = split / "*" if split.is_dir() else folder / "*.tfrecord*"
    raise argparse.ArgumentTypeError(f"{text} is a folder; did you mean '{suggestion}'?")


def boolean(text: str) -> bool:
    """argparse type of a true/false flag value."""
    value = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def add_model_source(parser: argparse.ArgumentParser, *, repeatable: bool = False, precision: bool = True) -> None:
    """`--checkpoint CKPT` or `--model NAME` (with `--preset`), a checkpoint's `--weights`, and with
    `precision` the `--precision` it predicts at. One of them, into `args.checkpoint` and `args.model`;
    `repeatable`: any number of both, in order, into `args.sources`."""
    checkpoint_help = "a checkpoint written by `ofmpnet train`"
    model_help = "a registered model (e.g. cv, the constant-velocity baseline; fresh weights)"
    if repeatable:
        parser.add_argument("--checkpoint", dest="sources", action="append", type=checkpoint_path, metavar="CKPT",
                            help=f"{checkpoint_help}; repeatable, rows keep the order of --checkpoint and --model")
        parser.add_argument("--model", dest="sources", action="append", type=registered_model, metavar="NAME",
                            help=f"{model_help}; repeatable")
    else:
        source = parser.add_mutually_exclusive_group(required=True)
        source.add_argument("--checkpoint", type=checkpoint_path, metavar="CKPT", help=checkpoint_help)
        source.add_argument("--model", type=registered_model, metavar="NAME", help=model_help)
    if repeatable:
        parser.add_argument("--preset", choices=PRESETS, default=None,
                            help="model size of a --model (default: that of the checkpoints' grid, or of --task; "
                                 "else paper, the challenge's 256x256 grid)")
    else:
        parser.add_argument("--preset", choices=PRESETS, default="paper",
                            help="model size of a --model (default: paper, the challenge's 256x256 grid)")
    parser.add_argument("--weights", choices=WEIGHTS, default="ema",
                        help="a checkpoint's weights: ema, the moving average where the run kept one "
                             "(trainer.ema_decay), else the trained ones; trained, those (default: ema)")
    if precision:
        parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                            help="bf16: bf16 autocast, faster on CPUs with AMX-BF16 and on GPUs (default: fp32)")


def add_data(parser: argparse.ArgumentParser, help: str = "TFRecord files or globs") -> None:
    """`--data GLOB [GLOB ...]`, required."""
    parser.add_argument("--data", nargs="+", required=True, type=records, metavar="GLOB", help=help)


def scenario_id_list(path: str) -> frozenset[str]:
    """argparse type of a `--scenario-ids FILE` flag: the ids the file lists, read as the line is parsed, so
    that an unreadable or empty list is a usage error before any work."""
    try:
        return read_scenario_ids(path)
    except (OfmpnetError, OSError) as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_scenario_ids(parser: argparse.ArgumentParser, help: str = "only the scenarios listed in FILE") -> None:
    """`--scenario-ids FILE` into `args.scenario_ids`: the frozenset of ids of a list, one a line (as Waymo's
    `validation_scenario_ids.txt`), or None."""
    parser.add_argument("--scenario-ids", metavar="FILE", type=scenario_id_list,
                        help=f"{help} (one id a line, as validation_scenario_ids.txt)")


def add_task(parser: argparse.ArgumentParser, help: str, required: bool = False) -> None:
    """`--task FILE`: a task config, Waymo's textproto or our YAML, or a built-in name (`ofmpnet.configs`)."""
    parser.add_argument("--task", metavar="FILE", required=required,
                        help=f"task config, Waymo's textproto, our YAML or a built-in name (challenge, small_grid): "
                             f"{help}")


def add_runtime(parser: argparse.ArgumentParser, *, batches: bool = True) -> None:
    """`--device`, and with `batches` `--batch-size` and `--workers`; `--quiet`."""
    parser.add_argument("--device", default=AUTO_DEVICE,
                        help="torch device: cpu, cuda, cuda:1, ... (default: auto, cuda if available, else cpu)")
    if batches:
        parser.add_argument("--batch-size", type=positive_int, default=4, help="scenes per batch (default: 4)")
        parser.add_argument("--workers", type=count, default=0, help="DataLoader worker processes (default: 0)")
    add_quiet(parser)


def add_build_on(parser: argparse.ArgumentParser) -> None:
    """`--build-on`: where a model's samples are built (`samples.BUILD_ON`)."""
    parser.add_argument("--build-on", choices=BUILD_ON, default="auto",
                        help="where samples are built: in the loader workers, or on the device a batch at a time, "
                             "the workers only parsing (default: auto, device on a GPU)")


def add_quiet(parser: argparse.ArgumentParser) -> None:
    """`--quiet`: no progress bar."""
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def device_of(args: argparse.Namespace) -> str:
    """The `--device` to use: `auto` is cuda where there is one, else cpu; a device this machine cannot
    give is a usage error."""
    if args.device == AUTO_DEVICE:
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise UsageError(f"--device {args.device}: not a torch device (cpu, cuda, cuda:1, ... or auto)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {args.device}: this machine (or this torch build) has no CUDA device")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise UsageError(f"--device {args.device}: this machine has CUDA devices 0 to {torch.cuda.device_count() - 1}")
    return args.device


@contextlib.contextmanager
def process_group(device: str) -> Iterator[str]:
    """Yields the device this process runs on. Launched by torchrun (WORLD_SIZE > 1), it joins the process
    group for the block (nccl on this process's GPU, LOCAL_RANK, when `device` is CUDA; else gloo) and
    leaves it after; one process: `device`, and no group."""
    if torchrun_world_size() <= 1:
        yield device
        return
    cuda = torch.device(device).type == "cuda"
    if cuda:
        device = f"cuda:{local_rank()}"
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if cuda else "gloo")
    try:
        yield device
    finally:
        dist.destroy_process_group()
