"""`ofmpnet models`: the model zoo as a table of parameters and multiply-adds, and with `--repeat N` the CPU
latency (best of N forwards)."""

from __future__ import annotations

import argparse
import json

import torch
from tqdm import tqdm

from ofmpnet import models
from ofmpnet.commands.options import add_quiet, count, positive_int
from ofmpnet.inference import Predictor
from ofmpnet.models.registry import PRESETS, count_macs, count_parameters
from ofmpnet.timing import best_seconds

HELP = "table of every model: parameters, multiply-adds, CPU latency"


def model_card(name: str, preset: str, threads: int, repeat: int) -> dict[str, object]:
    """Parameters, multiply-adds and CPU forward latency (batch 1, `inference.Predictor` at fp32, the best of
    `repeat` after a warm-up, `timing.best_seconds`; `repeat` 0 skips it) of model `name` at `preset`."""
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
        if repeat:  # as benchmarks/models.py times a forward: Predictor's (eval, inference mode), 1 warm-up
            predictor = Predictor(model, "fp32")
            card["latency_ms"] = round(1000 * best_seconds(lambda: predictor(inputs), repeat=repeat), 1)
        return card
    finally:
        torch.set_num_threads(previous)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help="models to show (default: all registered)")
    parser.add_argument("--preset", choices=PRESETS, default="paper",
                        help="model size (default: paper, the 256x256 challenge grid)")
    parser.add_argument("--threads", type=positive_int, default=2, help="CPU threads for the latency (default: 2)")
    parser.add_argument("--repeat", type=count, default=0,
                        help="time N forwards for the CPU latency, best kept (default: 0, no latency column: the "
                             "full timing of every model takes minutes)")
    parser.add_argument("--quick", action="store_true",
                        help="seconds, not minutes: the small preset, no latency (--preset small --repeat 0)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    add_quiet(parser)


def run(args: argparse.Namespace) -> int:
    names = args.names or models.list_models()
    preset, repeat = ("small", 0) if args.quick else (args.preset, args.repeat)
    cards = [model_card(name, preset, args.threads, repeat)
             for name in tqdm(names, desc="models", unit="model", disable=args.quiet, leave=False)]
    if args.json:
        print(json.dumps(cards, indent=2))
        return 0
    print(f"{'model':<22} {'grid':>8} {'params (M)':>11} {'GMACs':>8} {f'CPU ms ({args.threads} thr)':>15}")
    for card in cards:
        latency = "-" if card["latency_ms"] is None else f"{card['latency_ms']:.0f}"
        print(f"{card['model']:<22} {card['grid']:>8} {card['params'] / 1e6:>11.2f} {card['macs'] / 1e9:>8.1f}"
              f" {latency:>15}")
    return 0
