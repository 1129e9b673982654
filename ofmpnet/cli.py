"""`ofmpnet` command line: `grids`, `metrics`, `simulate`, `train`, `evaluate`, `predict`, `submit`, `visualize`,
`demo` and `models` (`ofmpnet <command> --help`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ofmpnet import demo as demo_command
from ofmpnet import evaluate as evaluate_command
from ofmpnet import submission, viz
from ofmpnet.atomic import atomic_path
from ofmpnet.config import TaskConfig
from ofmpnet.data import read_scenes
from ofmpnet.errors import OfmpnetError, UsageError
from ofmpnet.grids import ALL_KEYS, TRAINING_KEYS, build_grids
from ofmpnet.sim import command as simulate_command
from ofmpnet.training_config import add_train_arguments

GRID_KEY_SETS = {"all": ALL_KEYS, "training": TRAINING_KEYS}


def _grids(args: argparse.Namespace) -> int:
    config = TaskConfig.load(args.config)
    keys = GRID_KEY_SETS[args.keys]
    out = Path(args.out)
    save = np.savez if args.no_compress else np.savez_compressed
    scenes = read_scenes(args.records, on_error=args.on_error)
    written = 0
    for scene in tqdm(scenes, desc="grids", unit="scene", disable=args.quiet):
        arrays = build_grids(scene, config, keys=keys, device=args.device).to_numpy(0)
        with atomic_path(out / f"{scene.scenario_id}.npz") as temp:
            with open(temp, "wb") as file:
                save(file, **arrays)
        written += 1
    summary = {"written": written, "skipped": scenes.skipped, "out": str(out)}
    print(json.dumps(summary))
    return 0


def _train(args: argparse.Namespace) -> int:
    from ofmpnet.train import run_command  # Lightning loads only for training

    return run_command(args)


def _metrics(args: argparse.Namespace) -> int:
    from ofmpnet.metrics import metrics_command

    print(json.dumps(metrics_command(args.truth, args.pred, args.config), indent=2))
    return 0


def model_card(name: str, preset: str, threads: int, repeat: int) -> dict[str, object]:
    """Parameters, multiply-adds and CPU forward latency (batch 1, no gradients, best of `repeat`
    after a warm-up; `repeat` 0 skips it) of model `name` at `preset`."""
    import torch

    from ofmpnet import models
    from ofmpnet.models.registry import count_macs, count_parameters

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        model = models.create(name, preset).eval()
        inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(0))
        task = model.feature_config.task
        card: dict[str, object] = {
            "model": name, "params": count_parameters(model), "macs": count_macs(model, inputs),
            "grid": f"{task.grid_height_cells}x{task.grid_width_cells}", "latency_ms": None,
        }
        if repeat:
            best = float("inf")
            with torch.no_grad():
                for _ in range(repeat + 1):
                    start = time.perf_counter()
                    model(inputs)
                    best = min(best, time.perf_counter() - start)
            card["latency_ms"] = round(1000 * best, 1)
        return card
    finally:
        torch.set_num_threads(previous)


def _models(args: argparse.Namespace) -> int:
    from ofmpnet import models

    names = args.names or models.list_models()
    cards = [model_card(name, args.preset, args.threads, args.repeat) for name in names]
    if args.json:
        print(json.dumps(cards, indent=2))
        return 0
    print(f"{'model':<22} {'grid':>8} {'params (M)':>11} {'GMACs':>8} {f'CPU ms ({args.threads} thr)':>15}")
    for card in cards:
        latency = "-" if card["latency_ms"] is None else f"{card['latency_ms']:.0f}"
        print(f"{card['model']:<22} {card['grid']:>8} {card['params'] / 1e6:>11.2f} {card['macs'] / 1e9:>8.1f}"
              f" {latency:>15}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ofmpnet", description="Occupancy and flow prediction toolkit.")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error, not one line")
    commands = parser.add_subparsers(dest="command", required=True)

    grids = commands.add_parser("grids", help="write Waymo-exact ground-truth grids, one npz per scenario")
    grids.add_argument("records", nargs="+", help="TFRecord files or globs (motion tf.Examples or Scenarios)")
    grids.add_argument("--config", required=True, help="task config: Waymo textproto or our YAML")
    grids.add_argument("--out", required=True, help="output folder; writes OUT/<scenario_id>.npz")
    grids.add_argument("--keys", choices=sorted(GRID_KEY_SETS), default="all", help="which grids (default: all)")
    grids.add_argument("--on-error", choices=["raise", "skip"], default="raise", help="skip and count bad records")
    grids.add_argument("--device", default=None, help="torch device, e.g. cuda (default: cpu)")
    grids.add_argument("--no-compress", action="store_true", help="write uncompressed npz (faster, larger)")
    grids.add_argument("--quiet", action="store_true", help="no progress bar")
    grids.set_defaults(run=_grids, parser=grids)

    metrics = commands.add_parser("metrics", help="Waymo occupancy-flow metrics of a prediction, as JSON")
    metrics.add_argument("--truth", required=True, help="npz with the golden waypoint/vehicles/* keys")
    metrics.add_argument("--pred", required=True, help="npz with observed_occupancy, occluded_occupancy, flow")
    metrics.add_argument("--config", required=True, help="task config: Waymo textproto or our YAML")
    metrics.set_defaults(run=_metrics, parser=metrics)

    # Commands whose module defines its own flags: (name, help, add_arguments, run).
    modules = (
        ("simulate", "write a synthetic WOMD-like data set; --stats PATH describes one",
         simulate_command.add_arguments, simulate_command.run),
        ("train", "train a model on record shards (PyTorch Lightning)", add_train_arguments, _train),
        ("evaluate", "the seven Waymo metrics of models over a data set, as one table",
         evaluate_command.add_arguments, evaluate_command.run),
        ("predict", "a model's predictions of a split as challenge submission shards",
         submission.add_predict_arguments, submission.run_predict),
        ("submit", "pack submission shards into the server's tar.gz, or --check one",
         submission.add_submit_arguments, submission.run_submit),
        ("visualize", "PNG frames, GIFs and an index page of predictions beside the truth", viz.add_arguments, viz.run),
        ("demo", "the whole pipeline in ~15 minutes on a CPU: simulate, train, evaluate beside constant "
         "velocity, render", demo_command.add_arguments, demo_command.run),
    )
    for name, description, add_arguments, run in modules:
        command = commands.add_parser(name, help=description)
        add_arguments(command)
        command.set_defaults(run=run, parser=command)

    zoo = commands.add_parser("models", help="table of every model: parameters, multiply-adds, CPU latency")
    zoo.add_argument("names", nargs="*", help="models to show (default: all registered)")
    zoo.add_argument("--preset", choices=["paper", "small"], default="paper",
                     help="model size (default: paper, the 256x256 challenge grid)")
    zoo.add_argument("--threads", type=int, default=2, help="CPU threads for the latency (default: 2)")
    zoo.add_argument("--repeat", type=int, default=3, help="timed forwards, best kept; 0: no latency (default: 3)")
    zoo.add_argument("--json", action="store_true", help="print JSON instead of a table")
    zoo.set_defaults(run=_models, parser=zoo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except UsageError as error:
        args.parser.error(str(error))
    except (OfmpnetError, OSError) as error:
        if args.debug:
            raise
        print(f"ofmpnet {args.command}: error: {error} (--debug shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
